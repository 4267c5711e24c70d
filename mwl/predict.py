"""Batch prediction: meshes or point clouds in, clean meshes (+ JSON with metrics) out.

``mwl predict`` reads every input named by ``--data.predict`` (files, folders,
globs, ``.txt`` lists), builds its condition on the fly exactly as training did
(``mwl.preprocess.condition_from_mesh`` / ``condition_from_points``: normalise,
voxelize, sample points), generates in batches and hands the tokens to
``MeshPredictionWriter``, which decodes them, maps the mesh back into the
input's own frame and writes ``OUT/<name>.obj`` + ``OUT/<name>.json``.

- Each input goes to exactly one rank (input ``i`` to rank ``i % world_size``),
  so under DDP every input is written once.
- Inputs whose ``.obj`` and ``.json`` already exist are skipped, so an
  interrupted batch job is re-run with the same command.
- A bad input (unreadable, empty, NaN) is reported with its reason and skipped.
- Sampling settings live on the writer, never on the model: a checkpoint's
  hyper-parameters cannot override them.
"""

from __future__ import annotations

import glob
import hashlib
import logging
import os
import time
import warnings
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from lightning.pytorch.callbacks import BasePredictionWriter
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from mwl.geometry import Normalization, dequantize
from mwl.io import MESH_SUFFIXES, POINT_SUFFIXES, load_mesh, load_points, write_json, write_npy
from mwl.preprocess import condition_from_mesh, condition_from_points

log = logging.getLogger(__name__)

INPUT_SUFFIXES = tuple(sorted(set(MESH_SUFFIXES) | set(POINT_SUFFIXES)))
# Batches carry their inputs' names and indices themselves; Lightning's batch-index tracking is not needed.
warnings.filterwarnings("ignore", message=r"Couldn't infer the batch indices fetched from your dataloader")


# --------------------------------------------------------------------------- sampling settings


@dataclass(frozen=True)
class SamplingConfig:
    """How meshes are sampled; owned by the prediction writer (see the module docstring)."""

    temperature: float = 0.5
    top_p: float | None = None
    top_k: int | None = None
    seed: int = 0
    max_faces: int = 8000
    max_steps: int | None = None
    scaffold: bool | None = None
    orient: bool = True
    surface: bool = False

    @property
    def steps_limit(self) -> int:
        """Decoding rows allowed: ``max_steps``, else ``2 * max_faces`` (a mesh needs ~1.6 rows per face)."""
        return self.max_steps if self.max_steps is not None else 2 * self.max_faces


def sampling_of(trainer: L.Trainer) -> SamplingConfig:
    """The sampling settings of the trainer's ``MeshPredictionWriter`` (defaults when it has none)."""
    writers = [c for c in trainer.callbacks if isinstance(c, MeshPredictionWriter)]
    return writers[0].sampling if writers else SamplingConfig()


# --------------------------------------------------------------------------- inputs


def find_inputs(spec: str | Sequence[str]) -> list[Path]:
    """Input files named by ``spec``: files, folders (searched recursively), globs, or ``.txt`` lists of these.

    Only files with a mesh or point-cloud suffix are taken from folders and globs;
    a named file is taken as is (a bad one is reported when it is read).
    """
    items = [spec] if isinstance(spec, str | os.PathLike) else list(spec)
    found: list[Path] = []
    for item in map(str, items):
        path = Path(item)
        if path.is_dir():
            found += sorted(p for p in path.rglob("*") if p.is_file() and p.suffix.lower() in INPUT_SUFFIXES)
        elif path.suffix.lower() == ".txt" and path.is_file() and not _is_point_text(path):
            lines = [line.strip() for line in path.read_text().splitlines()]
            found += find_inputs(
                [str(path.parent / line) for line in lines if line and not line.startswith("#")]
            )
        elif glob.has_magic(item):
            found += sorted(
                Path(p) for p in glob.glob(item, recursive=True) if Path(p).suffix.lower() in INPUT_SUFFIXES
            )
        else:
            found.append(path)
    unique = list(dict.fromkeys(p.resolve() if p.exists() else p for p in found))
    return unique


def _is_point_text(path: Path) -> bool:
    """A ``.txt`` whose first line holds numbers is a point cloud, not a list of paths."""
    with open(path, errors="replace") as handle:
        first = handle.readline().replace(",", " ").split()
    try:
        [float(x) for x in first]
    except ValueError:
        return False
    return len(first) in (3, 6)


def input_names(paths: Sequence[Path]) -> list[str]:
    """Output names: the file stem; `stem_suffix` where stems collide, numbered `stem_suffix_N` if that still collides."""
    stems = Counter(p.stem for p in paths)
    base = [f"{p.stem}_{p.suffix.lstrip('.').lower()}" if stems[p.stem] > 1 else p.stem for p in paths]
    repeats, seen = Counter(base), Counter()
    names = []
    for name in base:  # same stem and suffix in different folders: number them
        names.append(f"{name}_{seen[name]}" if repeats[name] > 1 else name)
        seen[name] += 1
    return names


def is_point_cloud(path: Path) -> bool:
    """Whether ``path`` is read as a point cloud: npy/xyz/txt/pts always, ply when it has no faces."""
    suffix = path.suffix.lower()
    if suffix in (".npy", ".xyz", ".txt", ".pts"):
        return True
    if suffix != ".ply":
        return False
    with open(path, "rb") as handle:
        header = handle.read(4096).split(b"end_header")[0]
    return b"element face 0" in header or b"element face" not in header


def read_input(path: Path) -> tuple[str, np.ndarray, np.ndarray | None]:
    """(kind, vertices or points, faces or None) of one input; ``ValueError`` naming the file when bad."""
    if is_point_cloud(path):
        return "points", load_points(path), None
    vertices, faces = load_mesh(path)
    return "mesh", vertices, faces


@dataclass
class PredictItem:
    """One input, conditioned (or the reason it could not be)."""

    index: int
    name: str
    path: str
    kind: str = ""
    voxels: np.ndarray | None = None  # (M, 3) int16
    points: np.ndarray | None = None  # (P, 6) float32
    normalization: Normalization | None = None
    error: str | None = None


@dataclass
class PredictBatch:
    """The valid items of a prediction batch as model inputs, plus the items that failed."""

    voxel_coords: torch.Tensor  # (M, 4) [batch_index, x, y, z]
    points: torch.Tensor  # (B, P, 6)
    items: list[PredictItem] = field(default_factory=list)
    failed: list[PredictItem] = field(default_factory=list)

    @property
    def batch_size(self) -> int:
        return len(self.items)

    def to(self, device: torch.device | str) -> PredictBatch:
        return PredictBatch(self.voxel_coords.to(device), self.points.to(device), self.items, self.failed)


def collate_predictions(items: list[PredictItem]) -> PredictBatch:
    good = [item for item in items if item.error is None]
    bad = [item for item in items if item.error is not None]
    if not good:
        return PredictBatch(torch.zeros(0, 4, dtype=torch.int64), torch.zeros(0, 0, 6), [], bad)
    voxels = np.concatenate(
        [np.column_stack([np.full(len(it.voxels), i), it.voxels]) for i, it in enumerate(good)]
    ).astype(np.int64)  # (M, 4)
    points = np.stack([it.points for it in good]).astype(np.float32)  # (B, P, 6)
    return PredictBatch(torch.from_numpy(voxels), torch.from_numpy(points), good, bad)


class PredictionInputs(IterableDataset):
    """This rank's inputs as ``PredictBatch``es, conditioned in worker processes.

    Batches are formed before they are dealt to workers (worker ``w`` builds batches
    ``w, w + num_workers, …``), so ``len()`` is exact and Lightning, which stops after
    ``len()`` batches, never drops an input. Bad inputs come out in ``PredictBatch.failed``.
    """

    def __init__(
        self,
        paths: Sequence[Path],
        names: Sequence[str],
        indices: Sequence[int],
        resolution: int,
        num_points: int,
        batch_size: int,
        seed: int = 0,
    ) -> None:
        self.paths, self.names, self.indices = list(paths), list(names), list(indices)
        self.resolution, self.num_points, self.batch_size, self.seed = (
            resolution,
            num_points,
            batch_size,
            seed,
        )

    def __len__(self) -> int:
        return -(-len(self.paths) // self.batch_size)

    def condition(self, position: int) -> PredictItem:
        path, index = self.paths[position], self.indices[position]
        item = PredictItem(index=index, name=self.names[position], path=str(path))
        rng = np.random.default_rng(input_seed(self.seed, self.names[position]))
        try:
            item.kind, data, faces = read_input(path)
            if faces is None:
                condition = condition_from_points(data, self.resolution, self.num_points, rng)
            else:
                condition = condition_from_mesh(data, faces, self.resolution, self.num_points, rng)
        except ValueError as error:
            message = str(error)
            item.error = message if str(path) in message else f"{path}: {message}"
            return item
        item.voxels, item.points, item.normalization = (
            condition.voxels,
            condition.points,
            condition.normalization,
        )
        return item

    def __iter__(self) -> Iterator[PredictBatch]:
        batches = range(len(self))
        worker = get_worker_info()
        if worker is not None:
            batches = batches[worker.id :: worker.num_workers]
        for batch in batches:
            positions = range(batch * self.batch_size, min((batch + 1) * self.batch_size, len(self.paths)))
            yield collate_predictions([self.condition(position) for position in positions])


class GenerationProgress:
    """Logs a long generation's progress every ``interval`` seconds: rows decoded, rows/s, an
    estimate of the faces so far (ring rows less two per patch) and how many inputs are done."""

    def __init__(self, names: Sequence[str], bos: int | None, interval: float = 10.0) -> None:
        self.names, self.bos, self.interval = list(names), bos, interval
        self.start = self.last = time.perf_counter()

    def __call__(self, step: int, tokens: torch.Tensor, done: torch.Tensor) -> None:
        now = time.perf_counter()
        if now - self.last < self.interval:
            return
        self.last = now
        rows = (step + 1) * len(self.names)
        faces = ""
        if self.bos is not None:
            level0 = tokens[:, :, 0]
            patches = int((level0 == self.bos).sum())
            ring = int((level0 >= 0).sum()) - int((level0 >= self.bos).sum()) - patches
            faces = f", about {max(ring - patches, 0):,} faces"
        shown = ", ".join(self.names[:3]) + (
            f" and {len(self.names) - 3} more" if len(self.names) > 3 else ""
        )
        log.info(
            "generating %s: %d rows each, %.0f rows/s%s, %d of %d done",
            shown,
            step + 1,
            rows / (now - self.start),
            faces,
            int(done.sum()),
            len(self.names),
        )


def input_seed(seed: int, name: str) -> int:
    """The random stream of one input (its points and its sampling): a function of the run's
    seed and the input's name only, so an output never depends on batch size, order, ranks or
    which inputs a resumed run skips."""
    digest = hashlib.sha256(f"{seed}\0{name}".encode("utf-8", "surrogateescape")).digest()
    return int.from_bytes(digest[:8], "little") >> 1


def prediction_loader(
    spec: str | Sequence[str],
    trainer: L.Trainer | None,
    *,
    num_points: int | None,
    num_workers: int,
    batch_size: int,
) -> DataLoader:
    """The DataLoader of ``mwl predict``: this rank's inputs without finished outputs, in batches."""
    paths = find_inputs(spec)
    if not paths:
        raise ValueError(f"no prediction inputs found in {spec}")
    names = input_names(paths)
    world_size, rank = (trainer.world_size, trainer.global_rank) if trainer is not None else (1, 0)
    writers = (
        [c for c in trainer.callbacks if isinstance(c, MeshPredictionWriter)] if trainer is not None else []
    )
    module = trainer.lightning_module if trainer is not None else None
    resolution = module.tokenizer.resolution if module is not None else 128
    pending = [i for i in range(len(paths)) if not (writers and writers[0].is_done(names[i]))]
    if len(pending) < len(paths) and rank == 0:
        log.warning("skipping %d of %d inputs whose outputs exist", len(paths) - len(pending), len(paths))
    mine = pending[rank::world_size]
    dataset = PredictionInputs(
        [paths[i] for i in mine],
        [names[i] for i in mine],
        mine,
        resolution,
        num_points or 8192,
        batch_size,
        writers[0].sampling.seed if writers else 0,
    )
    return DataLoader(dataset, batch_size=None, num_workers=num_workers)


# --------------------------------------------------------------------------- the writer


def input_reference(path: Path, preset: str, seed: int):
    """Reference samples of the input surface for ``mwl.metrics``: the mesh, or the points as given.

    A point cloud has no faces to sample, so its own points (at most the preset's
    count, normals estimated when absent) stand in for the reference samples.
    """
    from scipy.spatial import cKDTree

    from mwl.metrics import PROTOCOLS, ReferenceSamples, eval_normalization, reference_samples
    from mwl.preprocess import estimate_normals

    kind, data, faces = read_input(path)
    if faces is not None:
        return reference_samples(data, faces, preset, seed)
    rng = np.random.default_rng(seed)
    n = PROTOCOLS[preset].samples
    data = data[rng.choice(len(data), n, replace=False)] if len(data) > n else data
    transform = eval_normalization(data[:, :3], None)
    xyz = transform.apply(data[:, :3])
    normals = data[:, 3:] if data.shape[1] == 6 else estimate_normals(xyz)
    normals = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    return ReferenceSamples(preset, seed, transform, xyz, normals, cKDTree(xyz))


class MeshPredictionWriter(BasePredictionWriter):
    """Decode generated tokens and write ``OUT/<name>.obj`` + ``OUT/<name>.json`` per input.

    Args:
        output_dir: Folder for the outputs (created).
        temperature: Sampling temperature (paper: 0.5); 0 = greedy.
        top_p: Nucleus sampling threshold (``None``: off).
        top_k: Keep the k most likely ids per level (``None``: off).
        seed: Sampling seed; input ``i`` of a run always gets the same stream.
        max_faces: Bounds generation to ``2 * max_faces`` decoding rows (unless ``max_steps``).
        max_steps: Decoding rows per mesh (overrides ``max_faces``).
        scaffold: Mask empty voxels while sampling; ``None``: the model config's default.
        orient: Orientation guard: mask cells that could only close a face facing against the
            input's surface normals (mesh face normals, or the estimated normals of a point
            cloud); on by default because the learning benchmark measured it better; ``false``
            samples as the paper does. See docs/model.md.
        surface: Surface guard: at the finest level, mask cells that would close a face whose
            centroid or new edges' midpoints lie off the input's occupied voxels (dilated by one
            cell). See docs/model.md.
        metrics: Score each output against its input surface with ``mwl.metrics``.
        metrics_preset: ``mwl.metrics`` preset (``default`` = 100K samples, ``10k``, ``bpt``).
        preview: Also write ``OUT/<name>.png`` (input and output, several views).
        suffix: Mesh format of the outputs (``obj``, ``ply``, ``glb``, ``stl``, ``off``).
        save_tokens: Also write the generated token rows as ``OUT/<name>.tokens.npy`` (int64
            ``[L, n_levels]``), for analyses of the sequences themselves.
    """

    def __init__(
        self,
        output_dir: str = "predictions",
        temperature: float = 0.5,
        top_p: float | None = None,
        top_k: int | None = None,
        seed: int = 0,
        max_faces: int = 8000,
        max_steps: int | None = None,
        scaffold: bool | None = None,
        orient: bool = True,
        surface: bool = False,
        metrics: bool = True,
        metrics_preset: str = "default",
        preview: bool = False,
        suffix: str = "obj",
        save_tokens: bool = False,
    ) -> None:
        super().__init__(write_interval="batch")
        if temperature < 0 or (top_p is not None and not 0 < top_p <= 1) or (top_k is not None and top_k < 1):
            raise ValueError("need temperature >= 0, 0 < top_p <= 1 and top_k >= 1")
        self.output_dir = Path(output_dir)
        self.sampling = SamplingConfig(
            temperature, top_p, top_k, seed, max_faces, max_steps, scaffold, orient, surface
        )
        self.metrics, self.metrics_preset, self.preview = metrics, metrics_preset, preview
        self.suffix = suffix.lstrip(".").lower()
        self.save_tokens = save_tokens
        self.written: list[dict[str, Any]] = []
        self.failed: list[str] = []

    def outputs(self, name: str) -> tuple[Path, Path]:
        return self.output_dir / f"{name}.{self.suffix}", self.output_dir / f"{name}.json"

    def is_done(self, name: str) -> bool:
        return all(p.is_file() for p in self.outputs(name))

    def on_predict_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self.output_dir.mkdir(parents=True, exist_ok=True)
        self.written, self.failed = [], []

    def write_on_batch_end(
        self,
        trainer: L.Trainer,
        pl_module: L.LightningModule,
        prediction: list[dict[str, Any]],
        batch_indices: Sequence[int] | None,
        batch: PredictBatch,
        batch_idx: int,
        dataloader_idx: int = 0,
    ) -> None:
        for item in batch.failed:
            self.failed.append(item.error)
            log.error("skipped input: %s", item.error)
        for item, result in zip(batch.items, prediction, strict=True):
            self.written.append(self.write(item, result, pl_module))

    def write(
        self, item: PredictItem, result: dict[str, Any], pl_module: L.LightningModule
    ) -> dict[str, Any]:
        """Decode, map back to the input's frame, write the mesh, the JSON and (optionally) a preview."""
        from mwl.io import save_mesh

        tokenizer = pl_module.tokenizer
        tokens = np.asarray(result["tokens"])
        cells, faces = tokenizer.decode(tokens)
        vertices = item.normalization.invert(dequantize(cells, tokenizer.resolution))  # (V, 3) input frame
        mesh_path, json_path = self.outputs(item.name)
        save_mesh(mesh_path, vertices, faces)
        if self.save_tokens:
            write_npy(self.output_dir / f"{item.name}.tokens.npy", tokens.astype(np.int64))
        record: dict[str, Any] = {
            "name": item.name,
            "input": item.path,
            "kind": item.kind,
            "output": str(mesh_path),
            "faces": int(len(faces)),
            "vertices": int(len(vertices)),
            "steps": int(result["steps"]),
            "eos": bool(len(tokens) and tokens[-1, 0] == tokenizer.eos),
            "seconds": float(result["seconds"]),
            "batch_size": int(result["batch_size"]),
            "sampling": asdict(self.sampling),
            "tokenizer": tokenizer.config(),
            "frame": "input",
            "normalization": {"center": list(item.normalization.center), "scale": item.normalization.scale},
            "metrics": self.score(item, vertices, faces) if self.metrics else None,
        }
        if self.preview:
            record["preview"] = str(self.render(item, vertices, faces))
        write_json(json_path, record)
        return record

    def score(self, item: PredictItem, vertices: np.ndarray, faces: np.ndarray) -> dict[str, Any]:
        """``mwl.metrics`` of the output against the input surface (NaN with ``ok: false`` on failure)."""
        from mwl.metrics import evaluate_meshes, failed_result, protocol_name

        if len(faces) == 0:
            return failed_result(
                protocol_name(self.metrics_preset, "each", self.sampling.seed), "prediction has no faces"
            )
        reference = input_reference(Path(item.path), self.metrics_preset, self.sampling.seed)
        result = evaluate_meshes(vertices, faces, reference=reference)
        if item.kind == "points":
            result["reference"] = f"input points ({len(reference.points)})"
        return result

    def render(self, item: PredictItem, vertices: np.ndarray, faces: np.ndarray) -> Path:
        from mwl.render import render_preview

        kind, data, ref_faces = read_input(Path(item.path))
        reference = (data, ref_faces) if ref_faces is not None else None
        return render_preview(
            vertices, faces, self.output_dir / f"{item.name}.png", reference=reference, title=item.name
        )

    def on_predict_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        rank = f"rank {trainer.global_rank}: " if trainer.world_size > 1 else ""
        log.warning(
            "%swrote %d meshes to %s, skipped %d bad inputs",
            rank,
            len(self.written),
            self.output_dir,
            len(self.failed),
        )
