"""The per-file work of ``mwl-data prepare``, run inside worker processes.

``process_source`` turns one source file into its journal entry (status,
reason, per-copy summaries) and its shard records; it never raises for bad
input. Randomness comes only from ``--seed`` and the file's content hash, so a
file gives the same records in any worker, in any order, on any re-run.
"""

from __future__ import annotations

import hashlib
import resource
import time
from collections import Counter
from pathlib import Path

import numpy as np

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
    ):
        if needle in message:
            return reason
    return "invalid_mesh"


_CONFIG: dict = {}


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


def _load(path: Path, config: dict, entry: dict) -> tuple[np.ndarray, np.ndarray, Normalization]:
    """Read, hash, check and normalise one source (optionally repaired and decimated); raises ``_Drop``."""
    from data_tools.mesh_repair import repair
    from mwl.geometry import clean, normalize
    from mwl.io import load_mesh

    size = path.stat().st_size if path.is_file() else None
    if size is not None and size > config["max_file_bytes"]:
        raise _Drop("file_too_large", f"{size / 2**20:.1f} MiB > --max-file-mb")
    entry["hash"] = hashlib.sha1(path.read_bytes()).hexdigest() if size is not None else None
    try:
        vertices, faces = load_mesh(path, max_bytes=config["max_file_bytes"])
        if len(faces) > config["max_input_faces"]:
            raise _Drop("too_many_input_faces", f"{len(faces)} faces > --max-input-faces")
        entry["input_faces"] = int(len(faces))
        if (
            config["repair"] or config["decimate_above"]
        ):  # both need shared vertices; quantising merges anyway
            vertices, faces = clean(vertices, faces)
        vertices, normalization = normalize(vertices, faces)
    except ValueError as error:
        raise _Drop(classify(str(error)), str(error)) from error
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
    return vertices, faces, normalization


def _record(
    sample: dict, entry: dict, copy: int, augmentation: Augmentation, normalizations: dict, config: dict
):
    """The shard record of one prepared copy and its summary for the journal."""
    from data_tools.mesh_repair import edge_report

    key = f"{entry['hash'][:16]}_{copy:03d}"
    topology = edge_report(sample["faces"])
    faces, tokens = int(len(sample["faces"])), int(len(sample["tokens"]))
    summary = {"key": key, "faces": faces, "tokens": tokens, "voxels": int(len(sample["voxels"])), **topology}
    meta = {
        "source": entry["source"],
        "source_hash": entry["hash"],
        "key": key,
        "split": entry["split"],
        "copy": copy,
        "faces": faces,
        "vertices": int(len(sample["vertices"])),
        "tokens": tokens,
        "augmentation": augmentation.to_json(),
        "normalization": {
            name: {"center": list(n.center), "scale": n.scale} for name, n in normalizations.items()
        },
        "tokenizer": config["tokenizer"],
        "version": config["version"],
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


def process_source(index: int, source: str) -> tuple[dict, list[tuple[str, dict]], dict]:
    """One source file -> (journal entry, records for the shards, CPU seconds per stage + peak RSS).

    Never raises for bad input: the entry says why the file was dropped. Each
    of the ``--augment`` copies is re-normalised, re-quantised and filtered on
    its own; the source is dropped only when no copy survives.
    """
    from mwl.geometry import normalize
    from mwl.preprocess import SampleRejected, prepare_sample

    config, tokenizer = _CONFIG, _CONFIG["tokenizer_object"]
    timings: dict[str, float] = {}
    entry = {"index": index, "source": source, "copy_drops": {}}
    started = time.process_time()
    try:
        vertices, faces, source_normalization = _load(Path(source), config, entry)
    except _Drop as drop:
        return mark_dropped(entry, drop.reason, str(drop)), [], timings
    finally:
        timings["load"] = time.process_time() - started

    digest = entry["hash"]
    rng = np.random.default_rng([config["seed"], int(digest[:16], 16)])
    entry.update(
        split="val" if int(digest[-8:], 16) / 2**32 < config["val_fraction"] else "train", samples=[]
    )
    records, drops, messages = [], Counter(), []
    for copy in range(config["augment"]):
        if copy == 0 and config["keep_original"]:
            augmentation = Augmentation.identity()
        else:
            augmentation = draw(
                rng, config["rotation"], config["scale_min"], config["scale_max"], config["up_axis"]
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


def safe_process(index: int, source: str) -> tuple[dict, list, dict]:
    """``process_source`` that turns any unexpected exception into a dropped entry (the run goes on)."""
    try:
        return process_source(index, source)
    except Exception as error:  # a bug or a library crash on one file must not stop a 100K-file job
        entry = {"index": index, "source": source, "copy_drops": {}}
        return mark_dropped(entry, "error", f"{type(error).__name__}: {error}"), [], {}
