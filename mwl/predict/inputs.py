"""Prediction inputs: finding, naming and reading them, conditioning each one, batching them."""

from __future__ import annotations

import glob
import logging
import os
import warnings
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from mwl.geometry import Normalization
from mwl.io import MESH_SUFFIXES, POINT_SUFFIXES, load_mesh, load_points
from mwl.predict.sampling import input_seed
from mwl.preprocess import condition_from_mesh, condition_from_points

log = logging.getLogger("mwl.predict")


INPUT_SUFFIXES = tuple(sorted(set(MESH_SUFFIXES) | set(POINT_SUFFIXES)))
# Batches carry their inputs' names and indices themselves; Lightning's batch-index tracking is not needed.
warnings.filterwarnings("ignore", message=r"Couldn't infer the batch indices fetched from your dataloader")


@dataclass(frozen=True)
class ShardRecord:
    """One record of a prepared shard as a prediction input, named ``SHARD.tar:KEY`` (a shard
    named alone stands for all its records). It is conditioned on its stored voxels and points,
    the condition training saw, in the prepared frame (normalised, turned to +Y, augmented as
    stored), and its output is written in that frame. Named by its key."""

    shard: Path
    key: str

    @property
    def stem(self) -> str:  # what input_names names an input by
        return self.key

    @property
    def suffix(self) -> str:
        return ".tar"

    def __str__(self) -> str:
        return f"{self.shard}:{self.key}"


def _shard_records(item: str) -> list[ShardRecord] | None:
    """The records ``item`` names (``SHARD.tar:KEY``, or ``SHARD.tar`` for all of them); None when
    it names no shard."""
    shard, _, key = item.rpartition(":") if ".tar:" in item else (item, "", "")
    path = Path(shard)
    if path.suffix != ".tar" or not path.is_file():
        return None
    if key:
        return [ShardRecord(path.resolve(), key)]
    from mwl.schema import shard_table

    keys = shard_table(path).keys
    if not keys:
        raise ValueError(
            f"{path}: no records of a prepared shard in it (mwl predict reads .tar files as shards;"
            " unpack an archive of meshes and name the folder)"
        )
    return [ShardRecord(path.resolve(), k) for k in keys]


def find_inputs(spec: str | Sequence[str], exclude: Path | None = None) -> list[Path | ShardRecord]:
    """Inputs named by ``spec``: files, folders (searched recursively), globs, records of prepared
    shards (``SHARD.tar:KEY``, or ``SHARD.tar`` for all its records), or ``.txt`` lists of these.

    Only files with a mesh or point-cloud suffix are taken from folders and globs, and none inside
    ``exclude`` (the outputs' folder: a run over ``.`` must not take its own outputs for inputs
    when it is run again); a named file is taken as is (a bad one is reported when it is read).
    """
    items = [spec] if isinstance(spec, str | os.PathLike) else list(spec)
    outside = _outside(exclude)
    found: list[Path | ShardRecord] = []
    for item in map(str, items):
        path = Path(item)
        records = _shard_records(item)
        if records is not None:
            found += records
        elif path.is_dir():
            found += sorted(
                p
                for p in path.rglob("*")
                if p.is_file() and p.suffix.lower() in INPUT_SUFFIXES and outside(p)
            )
        elif path.suffix.lower() == ".txt" and path.is_file() and not _is_point_text(path):
            lines = [line.strip() for line in path.read_text().splitlines()]
            found += find_inputs(
                [str(path.parent / line) for line in lines if line and not line.startswith("#")], exclude
            )
        elif glob.has_magic(item):
            found += sorted(
                Path(p)
                for p in glob.glob(item, recursive=True)
                if Path(p).suffix.lower() in INPUT_SUFFIXES and outside(Path(p))
            )
        else:
            found.append(path)
    unique = list(dict.fromkeys(p.resolve() if isinstance(p, Path) and p.exists() else p for p in found))
    return unique


def _outside(folder: Path | None) -> Callable[[Path], bool]:
    """Whether a found file lies outside ``folder`` (always, without one)."""
    if folder is None:
        return lambda path: True
    root = folder.resolve()
    return lambda path: root not in path.resolve().parents


def _is_point_text(path: Path) -> bool:
    """A ``.txt`` whose first line holds numbers is a point cloud, not a list of paths."""
    with open(path, errors="replace") as handle:
        first = handle.readline().replace(",", " ").split()
    try:
        [float(x) for x in first]
    except ValueError:
        return False
    return len(first) in (3, 6)


def input_names(paths: Sequence[Path | ShardRecord]) -> list[str]:
    """Output names: the file stem; `stem_suffix` where stems collide, numbered `stem_suffix_N` if
    that still collides. A number is never one another input's name already is (``a_obj_0`` as a
    file of its own), so no two inputs share an output."""
    stems = Counter(p.stem for p in paths)
    base = [f"{p.stem}_{p.suffix.lstrip('.').lower()}" if stems[p.stem] > 1 else p.stem for p in paths]
    repeats = Counter(base)
    taken = {name for name in base if repeats[name] == 1}
    names, number = [], Counter()
    for name in base:  # same stem and suffix in different folders: number them
        if repeats[name] > 1:
            while f"{name}_{number[name]}" in taken:
                number[name] += 1
            numbered = f"{name}_{number[name]}"
            taken.add(numbered)
            name = numbered
        names.append(name)
    return names


def is_point_cloud(path: Path) -> bool:
    """Whether ``path`` is read as a point cloud: npy/xyz/txt/pts always, ply when it has no faces."""
    suffix = path.suffix.lower()
    if suffix in (".npy", ".xyz", ".txt", ".pts"):
        return True
    if suffix != ".ply":
        return False
    header = b""
    with open(path, "rb") as handle:  # the whole header, however long its comments
        while b"end_header" not in header and (chunk := handle.read(65536)):
            header += chunk
    header = header.split(b"end_header")[0]
    return b"element face 0" in header or b"element face" not in header


def read_input(path: Path) -> tuple[str, np.ndarray, np.ndarray | None]:
    """(kind, vertices or points, faces or None) of one input; ``ValueError`` naming the file when bad."""
    if is_point_cloud(path):
        return "points", load_points(path), None
    vertices, faces = load_mesh(path)
    return "mesh", vertices, faces


@dataclass
class PredictItem:
    """One input, conditioned (or the reason it could not be), with the input as read
    (``source``: vertices or points, ``source_faces``: faces or None), which the writer scores
    and draws against, so each input is read from disk once."""

    index: int
    name: str
    path: str
    kind: str = ""
    voxels: np.ndarray | None = None  # (M, 3) int16
    points: np.ndarray | None = None  # (P, 6) float32
    normalization: Normalization | None = None
    error: str | None = None
    source: np.ndarray | None = None  # (V, 3) vertices, or (N, 3 | 6) points, in the input's frame
    source_faces: np.ndarray | None = None  # (F, 3) faces of a mesh input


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
        paths: Sequence[Path | ShardRecord],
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
        self._tables: dict = {}  # shard -> its record table (mwl.schema.ShardTable), read once

    def __len__(self) -> int:
        return -(-len(self.paths) // self.batch_size)

    def condition(self, position: int) -> PredictItem:
        path, index = self.paths[position], self.indices[position]
        item = PredictItem(index=index, name=self.names[position], path=str(path))
        rng = np.random.default_rng(input_seed(self.seed, self.names[position]))
        if isinstance(path, ShardRecord):
            return self.stored_condition(item, path, rng)
        try:
            item.kind, data, faces = read_input(path)
            item.source, item.source_faces = data, faces
            if faces is None:
                condition = condition_from_points(data, self.resolution, self.num_points, rng)
            else:
                condition = condition_from_mesh(data, faces, self.resolution, self.num_points, rng)
        except (ValueError, OSError) as error:  # a bad file, or a missing or unreadable one
            message = str(error)
            item.error = message if str(path) in message else f"{path}: {message}"
            return item
        item.voxels, item.points, item.normalization = (
            condition.voxels,
            condition.points,
            condition.normalization,
        )
        return item

    def stored_condition(
        self, item: PredictItem, record: ShardRecord, rng: np.random.Generator
    ) -> PredictItem:
        """``item`` conditioned on ``record``'s stored voxels and its first ``num_points`` stored
        points (drawn with repeats when it has fewer), as the evaluation loader reads them; the
        stored points stand in for the input surface, in the prepared frame."""
        from mwl.preprocess import draw_points
        from mwl.schema import read_record, shard_table

        item.kind = "record"
        try:
            if record.shard not in self._tables:  # one read of a shard's table for all its records
                self._tables[record.shard] = shard_table(record.shard)
            table = self._tables[record.shard]
            arrays = read_record(record.shard, record.key, ("voxels.npy", "points.npy"), table)
        except (OSError, ValueError) as error:
            item.error = f"{record}: {error}"
            return item
        points = arrays["points"].astype(np.float32)  # (P, 6)
        item.voxels = arrays["voxels"]
        item.points = draw_points(points, self.num_points, len(points) < self.num_points, rng)
        item.source, item.source_faces = points, None
        item.normalization = Normalization((0.0, 0.0, 0.0), 1.0)
        return item

    def __iter__(self) -> Iterator[PredictBatch]:
        batches = range(len(self))
        worker = get_worker_info()
        if worker is not None:
            batches = batches[worker.id :: worker.num_workers]
        for batch in batches:
            positions = range(batch * self.batch_size, min((batch + 1) * self.batch_size, len(self.paths)))
            yield collate_predictions([self.condition(position) for position in positions])


def prediction_loader(
    spec: str | Sequence[str],
    *,
    resolution: int,
    num_points: int,
    num_workers: int,
    batch_size: int,
    seed: int = 0,
    world_size: int = 1,
    rank: int = 0,
    is_done: Callable[[str], bool] | None = None,
    check_shards: Callable[[list[str]], None] | None = None,
    exclude: Path | None = None,
) -> DataLoader:
    """The DataLoader of ``mwl predict``: this rank's inputs (input ``i`` goes to rank
    ``i % world_size``) without those ``is_done`` reports finished, in batches of ``batch_size``,
    conditioned at ``resolution`` with ``num_points`` points from the input's own ``seed`` stream.
    ``check_shards`` is called with the shards whose records are inputs (``mwl.data`` passes its
    tokenizer check, which refuses those of another tokenizer than the model's); folders and
    globs skip what lies in ``exclude`` (the outputs' folder)."""
    paths = find_inputs(spec, exclude)
    if not paths:
        raise ValueError(f"no prediction inputs found in {spec}")
    shards = sorted({str(p.shard) for p in paths if isinstance(p, ShardRecord)})
    if shards and check_shards is not None:  # stored voxels and cells are the shard's grid
        check_shards(shards)
    names = input_names(paths)
    pending = [i for i in range(len(paths)) if not (is_done is not None and is_done(names[i]))]
    if len(pending) < len(paths) and rank == 0:
        log.warning("skipping %d of %d inputs whose outputs exist", len(paths) - len(pending), len(paths))
    mine = pending[rank::world_size]
    dataset = PredictionInputs(
        [paths[i] for i in mine], [names[i] for i in mine], mine, resolution, num_points, batch_size, seed
    )
    return DataLoader(dataset, batch_size=None, num_workers=num_workers)
