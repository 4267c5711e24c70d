"""Loading planned batches in the DataLoader workers: ``ShardBatches`` reads samples by offset,
``OnlineAugmentation`` re-derives augmented samples from stored meshes, and the loader that
resumes mid-epoch."""

from __future__ import annotations

import multiprocessing
import multiprocessing.context
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from mwl.batch import MeshBatch
from mwl.data.batching import CostModel, collate, collate_pairs, deal_batches, pack_batches
from mwl.data.shards import ShardIndex, _ShardFiles, read_arrays
from mwl.preprocess import draw_points
from mwl.schema import ARRAY_FIELDS, FIELDS, MESH_FIELDS, PAIR_FIELDS, DamagedRecord, npy_shape

# Each worker loads its own slice of this rank's batch plan, so the length Lightning warns about is exact.
warnings.filterwarnings("ignore", message=r"Your `IterableDataset` has `__len__` defined")


@dataclass(frozen=True)
class OnlineAugmentation:
    """Per-step augmentation in the loader workers: a random rotation and per-axis scale of the
    record's normalised mesh, then re-normalised, quantised, tokenized, voxelized and sampled
    exactly as ``prepare`` does (``mwl.preprocess.prepare_sample``).

    Deterministic for a given (seed, epoch, record), so every DDP rank and a resumed run see the
    same samples. The batch plan packs by the stored token lengths; an augmented copy's length
    differs by a few rows, so a batch may exceed ``max_tokens`` slightly.
    """

    tokenizer: dict
    rotation: str = "up"
    scale: tuple[float, float] = (1.0, 1.0)
    up_axis: str = "y"

    def sample(
        self, vertices: np.ndarray, faces: np.ndarray, n_points: int, rng: np.random.Generator
    ) -> dict[str, np.ndarray] | None:
        """tokens, voxels, points of one augmented copy; None when it cannot be made (the caller
        then keeps the stored sample)."""
        from mwl.augment import draw
        from mwl.geometry import normalize
        from mwl.preprocess import SampleRejected, prepare_sample
        from mwl.tokenizer import MeshTokenizer

        augmentation = draw(rng, self.rotation, self.scale[0], self.scale[1], self.up_axis)
        moved, _ = normalize(augmentation.apply(vertices), faces)
        try:
            sample = prepare_sample(moved, faces, MeshTokenizer.from_config(self.tokenizer), n_points, rng)
        except (SampleRejected, ValueError):  # e.g. every face collapsed: train on the stored sample
            return None
        return {key: sample[key] for key in ("tokens", "voxels", "points")}


def pair_rows(index: ShardIndex, files: _ShardFiles | None = None) -> np.ndarray:
    """(N,) ``max(chosen rows, rejected rows)`` of every preference pair of ``index`` (the rejected
    rows from its ``.npy`` header); ``ValueError`` naming a record that holds no rejected sequence."""
    import io

    column = ARRAY_FIELDS.index(PAIR_FIELDS[0])
    missing = np.flatnonzero(index.offsets[:, column] < 0)
    if len(missing):
        first = f"{index.paths[index.shard[missing[0]]]}:{index.keys[missing[0]]}"
        raise ValueError(
            f"data.pairs needs preference pairs, but {len(missing)} samples have no rejected sequence"
            f" (e.g. {first}); make them with `mwl-data pairs`"
        )
    files = files or _ShardFiles(index.paths)
    rejected = np.array(
        [
            npy_shape(io.BytesIO(files.read(int(shard), int(offset), 256)), "rejected.npy")[0]
            for shard, offset in zip(index.shard, index.offsets[:, column], strict=True)
        ],
        dtype=np.int64,
    )
    return np.maximum(index.lengths, rejected)


class ShardBatches(IterableDataset):
    """Yields this rank's ``MeshBatch``es of one epoch; ``epoch`` and ``skip`` are set before each iteration.

    ``len()`` is the fixed number of batches per rank and epoch. With ``pairs`` the records are
    preference pairs (``mwl-data pairs``) and the batches ``PreferenceBatch``es; a pair is planned
    as ``2 * max(chosen rows, rejected rows)``, the rows it occupies in the padded batch, and with
    ``max_length`` a pair either of whose sequences is longer is left out (plain samples longer
    than it are dropped by ``ShardIndex.build``).
    """

    def __init__(
        self,
        index: ShardIndex,
        *,
        max_tokens: int,
        max_batch_size: int,
        bucket_size: int,
        shuffle: bool,
        seed: int,
        num_points: int | None,
        world_size: int = 1,
        rank: int = 0,
        augmentation: OnlineAugmentation | None = None,
        cost: CostModel | None = None,
        max_bytes: float | None = None,
        pairs: bool = False,
        max_length: int | None = None,
    ) -> None:
        files = _ShardFiles(index.paths)
        rows = pair_rows(index, files) if pairs else index.lengths
        if pairs and max_length is not None:  # the index kept the chosen sequences that fit; rejected too
            keep = np.flatnonzero(rows <= max_length)
            index, rows = index.subset(keep), rows[keep]
        if len(index) == 0:
            raise ValueError(f"no samples in {', '.join(index.paths) or 'an empty shard list'}")
        self.index = index
        self.files = files
        self.pairs = pairs
        self.lengths = 2 * rows if pairs else rows  # a pair occupies both sequences' padded rows
        if pairs and augmentation is not None:
            raise ValueError("preference pairs are trained as sampled: turn off the online augmentation")
        self.plan_args = dict(
            max_tokens=max_tokens,
            max_batch_size=max_batch_size,
            bucket_size=bucket_size,
            shuffle=shuffle,
            seed=seed,
            voxels=index.voxels,
            cost=cost,
            max_bytes=max_bytes,
        )
        self.seed = seed
        self.shuffle = shuffle
        self.num_points = num_points
        self.world_size = world_size
        self.rank = rank
        self.augmentation = augmentation
        if augmentation is not None:
            missing = np.flatnonzero(index.offsets[:, len(FIELDS)] < 0)
            if len(missing):
                first = f"{index.paths[index.shard[missing[0]]]}:{index.keys[missing[0]]}"
                raise ValueError(
                    f"online augmentation needs the records' meshes, but {len(missing)} samples have none "
                    f"(e.g. {first}); prepare the shards with `mwl-data prepare --store-mesh`"
                )
        self.per_rank = -(-len(self.plan(0)) // world_size)
        self.epoch = 0
        self.skip = 0

    def plan(self, epoch: int) -> list[np.ndarray]:
        return pack_batches(self.lengths, epoch=epoch, **self.plan_args)

    def rank_batches(self, epoch: int) -> list[np.ndarray]:
        """This rank's batches (sample rows) for ``epoch``, before skipping."""
        return deal_batches(self.plan(epoch), self.world_size, self.rank, self.per_rank)

    def __len__(self) -> int:
        return self.per_rank

    def load(self, row: int, epoch: int) -> dict[str, np.ndarray]:
        """Decode one sample (``allow_pickle=False``), subsampling points when ``num_points`` is set."""
        if self.augmentation is not None:  # a new copy from the stored mesh; stored arrays as fallback
            mesh = self._read(row, MESH_FIELDS)
            rng = np.random.default_rng([self.seed, epoch, row, 1])
            points = self.num_points or len(self._read(row, ("points.npy",))["points"])
            sample = self.augmentation.sample(mesh["mesh_vertices"], mesh["mesh_faces"], points, rng)
            if sample is not None:
                return sample
            return self._read(row, FIELDS)
        arrays = self._read(row, FIELDS + PAIR_FIELDS if self.pairs else FIELDS)
        if self.num_points is not None:
            rng = np.random.default_rng([self.seed, epoch, row])
            arrays["points"] = draw_points(arrays["points"], self.num_points, self.shuffle, rng)
        return arrays

    def _read(self, row: int, fields: Sequence[str]) -> dict[str, np.ndarray]:
        """The arrays ``fields`` (members of ``ARRAY_FIELDS``) of sample ``row``, by name stem."""
        return read_arrays(self.files, self.index, row, fields)

    def _load_intact(self, rows: np.ndarray) -> list[dict[str, np.ndarray]]:
        """The samples of ``rows``, leaving out (with a warning naming it) any whose bytes fail
        their CRC-32; a batch whose every sample is damaged stops training, naming them."""
        loaded, damaged = [], []
        for row in rows:
            try:
                loaded.append(self.load(int(row), self.epoch))
            except DamagedRecord as error:
                warnings.warn(f"{error}; left out of its batch", stacklevel=2)
                damaged.append(str(error))
        if not loaded:
            raise DamagedRecord(f"every sample of a batch is damaged: {'; '.join(damaged)}")
        return loaded

    def __iter__(self) -> Iterator[MeshBatch]:
        batches = self.rank_batches(self.epoch)[self.skip :]
        worker = get_worker_info()
        if worker is not None:
            batches = batches[worker.id :: worker.num_workers]
        stack = collate_pairs if self.pairs else collate
        for rows in batches:
            yield stack(self._load_intact(rows))


WORKER_STARTS = ("forkserver", "spawn", "fork")


def worker_context(method: str) -> multiprocessing.context.BaseContext:
    """The multiprocessing context the DataLoader starts its workers with (``MeshDataModule``'s
    ``worker_start``). A forkserver first imports this module, so each worker it forks starts
    with torch and mwl loaded: an epoch's workers start in well under a second, not a re-import.
    ``method`` is one of ``WORKER_STARTS`` (``MeshDataModule`` checks it when it is built)."""
    context = multiprocessing.get_context(method)
    if method == "forkserver":
        context.set_forkserver_preload([__name__])
    return context


class _PositionedLoader(DataLoader):
    """A DataLoader that asks its owner for (epoch, batches to skip) each time an epoch starts."""

    def __init__(self, dataset: ShardBatches, position: Callable[[], tuple[int, int]], **kwargs) -> None:
        super().__init__(dataset, batch_size=None, **kwargs)
        self._position = position

    def __iter__(self):
        self.dataset.epoch, self.dataset.skip = self._position()
        return super().__iter__()
