"""The per-file work of ``mwl-data prepare``, run inside worker processes.

``process_source`` turns one source file into its journal entry (status,
reason, per-copy summaries) and its shard records; it never raises for bad
input. Randomness comes only from ``--seed`` and the file's content hash, so a
file gives the same records in any worker, in any order, on any re-run.
"""

from __future__ import annotations

import hashlib
import json
import resource
import time
from collections import Counter
from pathlib import Path

import numpy as np

from data_tools.sources import Source
from mwl.augment import Augmentation, draw
from mwl.geometry import Normalization
from mwl.schema import json_bytes, npy_bytes


def classify(message: str) -> str:
    """A stable drop-reason key from a loader's ``ValueError`` message."""
    for needle, reason in (
        ("unsupported format", "unsupported_format"),
        ("empty file", "empty_file"),
        ("file too large", "file_too_large"),
        ("not a file", "missing_file"),
        ("cannot parse", "parse_error"),
        ("no triangles", "no_triangles"),
        ("NaN", "nan_or_inf"),
        ("zero extent", "degenerate"),
        ("coordinates too large", "huge_coordinates"),
        ("without vertices", "degenerate"),
        ("needs the Python module", "missing_module"),
        ("truncated STL file", "truncated"),
        ("unsupported glTF extension", "unsupported_extension"),
    ):
        if needle in message:
            return reason
    return "invalid_mesh"


_CONFIG: dict = {}


def preload() -> None:
    """Import what every worker runs (numpy, scipy and the project's numpy layers; not trimesh,
    which plain OBJ files never need) in the parent before the pool forks, so no worker pays
    for it, nor each replacement worker after ``maxtasksperchild``."""
    import data_tools.mesh_repair  # noqa: F401
    import mwl.io  # noqa: F401
    import mwl.preprocess  # noqa: F401
    import mwl.tokenizer  # noqa: F401
    import mwl.topology  # noqa: F401


def init_worker(config: dict) -> None:
    """Per-process setup: the run's settings and a tokenizer (built once per worker)."""
    from mwl.tokenizer import MeshTokenizer

    _CONFIG.clear()
    _CONFIG.update(config)
    _CONFIG["tokenizer_object"] = MeshTokenizer.from_config(config["tokenizer"])


def mark_dropped(entry: dict, reason: str, message: str) -> dict:
    """Turn a journal entry into a dropped one (no samples) with its reason and message."""
    entry.update(status="dropped", reason=reason, message=message, samples=[])
    return entry


class _Drop(Exception):
    """A source that cannot be used: ``reason`` is the stats key, the message says why."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


FLOAT32_MAX = float(np.finfo(np.float32).max)


def _missing_companions(path: Path, content: bytes) -> list[str]:
    """Material libraries (OBJ ``mtllib``) and external buffers or images (glTF ``uri``) a text
    mesh names but that are not beside it: harmless for the geometry, reported in the stats."""
    names: list[str] = []
    if path.suffix.lower() == ".obj" and b"mtllib" in content:
        for line in content.splitlines():
            if line.startswith(b"mtllib"):
                names += line.decode("utf-8", "replace").split()[1:]
    elif path.suffix.lower() == ".gltf":
        try:
            document = json.loads(content)
        except ValueError:
            return []  # the loader names the parse error
        for kind in ("buffers", "images"):
            for item in document.get(kind, []) if isinstance(document, dict) else []:
                uri = item.get("uri") if isinstance(item, dict) else None
                if isinstance(uri, str) and not uri.startswith("data:"):
                    names.append(uri)
    return sorted({name for name in names if not (path.parent / name).is_file()})


def _load(source: Source, config: dict, entry: dict) -> tuple[np.ndarray, np.ndarray, Normalization]:
    """Read, hash, check, turn to +Y up and normalise one source (optionally repaired and decimated);
    raises ``_Drop``.

    Coordinates are rounded to float32 first, so the same geometry saved as float32 (STL,
    most glb) and as float64 (text formats) gives the same quantised mesh, the same tokens
    and the same geometry hash. Closed parts wound inside out are turned the right way
    (``mwl.topology.orient_closed_parts``; counted in ``flipped_parts``).
    """
    from data_tools.mesh_repair import repair
    from mwl.augment import up_to_y
    from mwl.geometry import clean, normalize
    from mwl.io import load_mesh
    from mwl.topology import orient_closed_parts

    path = Path(source.path)
    size = path.stat().st_size if path.is_file() else None
    if size is not None and size > config["max_file_bytes"]:
        raise _Drop("file_too_large", f"{path}: {size / 2**20:.1f} MiB > --max-file-mb")
    content = path.read_bytes() if size is not None else b""
    entry["hash"] = hashlib.sha1(content).hexdigest() if size is not None else None
    missing = _missing_companions(path, content)
    if missing:
        entry["missing_companions"] = missing
    try:
        vertices, faces = load_mesh(path, max_bytes=config["max_file_bytes"])
        if len(faces) > config["max_input_faces"]:
            raise _Drop("too_many_input_faces", f"{path}: {len(faces)} faces > --max-input-faces")
        entry["input_faces"] = int(len(faces))
        if np.abs(vertices).max(initial=0.0) > FLOAT32_MAX:
            raise ValueError(f"{path}: coordinates too large for float32 (|coordinate| > {FLOAT32_MAX:.3g})")
        vertices = (
            vertices.astype(np.float32).astype(np.float64) @ up_to_y(source.up_axis or config["up_axis"]).T
        )
        if (
            config["repair"] or config["decimate_above"]
        ):  # both need shared vertices; quantising merges anyway
            vertices, faces = clean(vertices, faces)
        vertices, normalization = normalize(vertices, faces)
    except ValueError as error:
        message = str(error) if str(path) in str(error) else f"{path}: {error}"
        raise _Drop(classify(message), message) from error
    if config["repair"]:
        vertices, faces, entry["repaired"] = repair(vertices, faces)
        if entry["repaired"]:
            vertices, faces = clean(vertices, faces)
    if config["decimate_above"] and len(faces) > config["decimate_above"]:
        import fast_simplification

        reduction = 1 - config["decimate_above"] / len(faces)
        vertices, faces = fast_simplification.simplify(vertices, faces, target_reduction=reduction)
        vertices, faces = clean(np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64))
        entry["decimated"] = True
    faces, flipped = orient_closed_parts(vertices, faces)
    if flipped:
        entry["flipped_parts"] = flipped
    return vertices, faces, normalization


def geometry_hash(vertices: np.ndarray, faces: np.ndarray, resolution: int) -> str:
    """The canonical hash of a normalised mesh: sha1 of its quantised, cleaned mesh in canonical
    order (``mwl.geometry.quantize_mesh``), so it does not depend on the file format, the
    vertex or face order or (with ``_load``'s float32 rounding) the float width."""
    from mwl.geometry import quantize_mesh

    cells, qfaces = quantize_mesh(vertices, faces, resolution, normalized=True)
    digest = hashlib.sha1(np.ascontiguousarray(cells, dtype="<i8").tobytes())
    digest.update(np.ascontiguousarray(qfaces, dtype="<i8").tobytes())
    return digest.hexdigest()


SHAPE_GRID = 1e-3  # the rounding of shape_hash's figures, in units of the normalised cube


def shape_hash(vertices: np.ndarray, faces: np.ndarray) -> str:
    """A hash that also matches near-duplicates: the face count and the surface area, enclosed
    volume, area-weighted centroid and second moments of a normalised mesh, each rounded to
    ``SHAPE_GRID``. The exact :func:`geometry_hash` changes when a last-digit difference (a
    float64 text file against a float32 binary one) moves a vertex lying on a cell border into
    the next cell; these figures move by about 1e-7 then, so they round alike unless one lies
    within that of a rounding step. Splits are drawn from it."""
    corners = vertices[faces]  # (F, 3, 3)
    cross = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])  # (F, 3)
    area = np.linalg.norm(cross, axis=1) / 2  # (F,)
    total = max(float(area.sum()), 1e-300)
    centers = corners.mean(axis=1)  # (F, 3)
    centroid = (area[:, None] * centers).sum(axis=0) / total
    offsets = centers - centroid
    moments = np.einsum("f,fi,fj->ij", area, offsets, offsets)[np.triu_indices(3)] / total
    volume = np.einsum("fi,fi->", corners[:, 0], np.cross(corners[:, 1], corners[:, 2])) / 6
    figures = np.round(np.concatenate([[total, volume], centroid, moments]) / SHAPE_GRID).astype(np.int64)
    return hashlib.sha1(np.concatenate([[len(faces)], figures]).astype("<i8").tobytes()).hexdigest()


def record_stem(entry: dict) -> str:
    """The first part of a source's record keys: its content hash, and with manifest options
    (an up axis, a split, ...) a hash of both, so that the same bytes under other options (a file
    listed twice, a row whose up axis changed) never give two records one key."""
    if not entry.get("options"):
        return entry["hash"][:16]
    options = json.dumps(entry["options"], sort_keys=True)
    return hashlib.sha1(f"{entry['hash']}\n{options}".encode()).hexdigest()[:16]


def _record(
    sample: dict, entry: dict, copy: int, augmentation: Augmentation, normalizations: dict, config: dict
):
    """The shard record of one prepared copy and its summary for the journal."""
    from mwl.topology import surface_report

    key = f"{record_stem(entry)}_{copy:03d}"
    topology = surface_report(sample["vertices"], sample["faces"])
    faces, tokens = int(len(sample["faces"])), int(len(sample["tokens"]))
    summary = {"key": key, "faces": faces, "tokens": tokens, "voxels": int(len(sample["voxels"])), **topology}
    meta = {
        "source": entry["source"],
        "source_hash": entry["hash"],
        "geometry_hash": entry["geometry"],
        "shape_hash": entry["shape"],
        "key": key,
        "split": entry["split"],
        "copy": copy,
        "faces": faces,
        "vertices": int(len(sample["vertices"])),
        "tokens": tokens,
        "up_axis": entry["up_axis"],
        "augmentation": augmentation.to_json(),
        "normalization": {
            name: {"center": list(n.center), "scale": n.scale} for name, n in normalizations.items()
        },
        "tokenizer": config["tokenizer"],
        "version": config["version"],
        **{name: value for name, value in entry.get("options", {}).items() if name in ("weight", "tags")},
        **topology,
    }
    record = {
        "__key__": key,
        "tokens.npy": npy_bytes(sample["tokens"]),
        "voxels.npy": npy_bytes(sample["voxels"]),
        "points.npy": npy_bytes(sample["points"]),
        "meta.json": json_bytes(meta),
    }
    if config["store_mesh"]:  # the normalised copy, for online augmentation in the DataModule
        record["mesh_vertices.npy"] = npy_bytes(sample["mesh_vertices"].astype(np.float32))
        record["mesh_faces.npy"] = npy_bytes(sample["mesh_faces"].astype(np.int32))
    return record, summary


def process_source(index: int, source: Source) -> tuple[dict, list[tuple[str, dict]], dict]:
    """One source file -> (journal entry, records for the shards, CPU seconds per stage + peak RSS).

    Never raises for bad input: the entry says why the file was dropped. Each
    of the ``--augment`` copies is re-normalised, re-quantised and filtered on
    its own; the source is dropped only when no copy survives.
    """
    from mwl.geometry import normalize
    from mwl.preprocess import SampleRejected, prepare_sample

    config, tokenizer = _CONFIG, _CONFIG["tokenizer_object"]
    timings: dict[str, float] = {}
    entry = new_entry(index, source)
    started = time.process_time()
    try:
        vertices, faces, source_normalization = _load(source, config, entry)
    except _Drop as drop:
        return mark_dropped(entry, drop.reason, str(drop)), [], timings
    finally:
        timings["load"] = time.process_time() - started
    hashing = time.process_time()
    entry["geometry"] = geometry_hash(vertices, faces, tokenizer.resolution)
    entry["shape"] = shape_hash(vertices, faces)
    timings["quantize"] = time.process_time() - hashing  # prepare_sample adds its quantising

    # augmentation draws follow the file, the split follows the shape: a shape saved twice
    # (other format, order or float width) can never land in train and in val
    rng = np.random.default_rng([config["seed"], int(entry["hash"][:16], 16)])
    drawn = "val" if int(entry["shape"][-8:], 16) / 2**32 < config["val_fraction"] else "train"
    entry.update(split=source.split or drawn, up_axis=source.up_axis or config["up_axis"], samples=[])
    records, drops, messages = [], Counter(), []
    for copy in range(config["augment"]):
        if copy == 0 and config["keep_original"]:
            augmentation = Augmentation.identity()
        else:
            augmentation = draw(  # about +Y: every source is turned to +Y up in _load
                rng, config["rotation"], config["scale_min"], config["scale_max"], "y"
            )
        try:
            copy_vertices, copy_normalization = normalize(augmentation.apply(vertices), faces)
            sample = prepare_sample(
                copy_vertices, faces, tokenizer, config["points"], rng,
                min_faces=config["min_faces"], max_faces=config["max_faces"], timings=timings,
            )  # fmt: skip
        except SampleRejected as rejected:
            drops[rejected.reason] += 1
            messages.append(f"copy {copy}: {rejected}")
            continue
        except ValueError as error:
            drops[classify(str(error))] += 1
            messages.append(f"copy {copy}: {error}")
            continue
        sample["mesh_vertices"], sample["mesh_faces"] = copy_vertices, faces
        normalizations = {"source": source_normalization, "copy": copy_normalization}
        record, summary = _record(sample, entry, copy, augmentation, normalizations, config)
        records.append((entry["split"], record))
        entry["samples"].append(summary)
    entry["copy_drops"] = dict(sorted(drops.items()))
    if records:
        entry.update(status="ok", reason=None, message=None)
    else:
        reason = drops.most_common(1)[0][0] if drops else "no_copies"
        entry.update(status="dropped", reason=reason, message="; ".join(messages) or "no copies")
    timings["cpu"] = time.process_time() - started
    timings["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return entry, records, timings


def duplicate_keys(entries) -> dict[tuple[str, str], str]:
    """``(kind, hash) -> source`` for kept entries: what a later source is compared with."""
    out = {}
    for entry in entries:
        for kind in ("geometry", "shape"):
            out.setdefault((kind, entry[kind]), entry["source"])
    return out


def duplicate_of(entry: dict, seen: dict[tuple[str, str], str]) -> str | None:
    """The earlier source a kept ``entry`` duplicates (same geometry hash, or same shape hash:
    a near-duplicate), or None."""
    if entry["status"] != "ok":
        return None
    for kind in ("geometry", "shape"):
        if (kind, entry[kind]) in seen:
            return seen[(kind, entry[kind])]
    return None


def new_entry(index: int, source: Source) -> dict:
    """The journal entry of ``source`` before it is processed: its position, path and options."""
    entry = {"index": index, "source": source.path, "copy_drops": {}}
    if source.options():
        entry["options"] = source.options()
    return entry


def safe_process(index: int, source: Source) -> tuple[dict, list, dict]:
    """``process_source`` that turns any unexpected exception into a dropped entry (the run goes on)."""
    try:
        return process_source(index, source)
    except Exception as error:  # a bug or a library crash on one file must not stop a 100K-file job
        message = f"{source.path}: {type(error).__name__}: {error}"
        return mark_dropped(new_entry(index, source), "error", message), [], {}
