"""`MeshDataModule`: token-budget batches of prepared samples from webdataset shards (docs/data.md).

Why random access instead of streaming: every rank must see the same number of
batches per epoch (or DDP deadlocks in the gradient all-reduce), batches are
bounded by a token budget, and ``--ckpt_path last`` must resume the data order
exactly. All three need the per-sample sequence lengths before the epoch starts,
so the shards are indexed once (tar headers + the 128-byte ``tokens.npy`` header
of every sample, no payload is read) and then read by offset. Shards must lie on
a file system (local disk, NFS, a mounted bucket); brace patterns name them.

Per epoch, every rank computes the same global plan from ``(seed, epoch)``:
shuffle, sort by length inside buffers of ``bucket_size`` samples, pack greedily
into batches whose padded size ``B * max(L)`` stays within ``max_tokens`` (and
``B <= max_batch_size``, and with ``max_memory_gb`` whose predicted training-step
memory, :mod:`mwl.model.memory`, stays within it), shuffle the batches, cycle or truncate the list to a
fixed ``world_size * batches_per_rank`` and deal batch ``i`` to rank
``i % world_size``. Worker ``w`` of a rank loads that rank's batches ``w, w +
num_workers, …``; the DataLoader's round-robin over workers keeps the plan order.
"""

from __future__ import annotations

import json
import os
import tarfile
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import lightning as L
import numpy as np
import torch
from braceexpand import braceexpand
from lightning.pytorch.utilities import rank_zero_info, rank_zero_warn
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from mwl.augment import ROTATIONS
from mwl.batch import PAD, MeshBatch
from mwl.model.memory import GIB, BatchCost
from mwl.schema import (
    ARRAY_FIELDS,
    FIELDS,
    INDEX_NAME,
    MESH_FIELDS,
    STATS_NAME,
    child_of,
    is_url,
    open_binary,
    parent_of,
    read_text,
    shard_table,
)

# Each worker loads its own slice of this rank's batch plan, so the length Lightning warns about is exact.
warnings.filterwarnings("ignore", message=r"Your `IterableDataset` has `__len__` defined")


DEFAULT_PREDICT_POINTS = 8192  # points per input when --data.num_points is null

# --------------------------------------------------------------------------- shard discovery


def _as_list(spec: str | Sequence[str]) -> list[str]:
    return [spec] if isinstance(spec, str | os.PathLike) else [str(s) for s in spec]


def _index_json(directory: Path) -> dict:
    path = directory / INDEX_NAME
    if not path.is_file():
        return {}
    return json.loads(path.read_text())


def _names_shards(url: str) -> bool:
    """A remote spec that names shards (a ``.tar`` or a brace pattern), not a folder."""
    return url.endswith(".tar") or "{" in url


def resolve_shards(spec: str | Sequence[str], split: str) -> list[Path | str]:
    """Shard locations of ``split`` ("train" or "val") named by ``spec``.

    ``spec`` is a brace pattern (``shards/train-{000000..000009}.tar``), a plain
    path, a directory (its ``index.json`` lists the split's shards, else
    ``<split>-*.tar`` inside it), or a list of these. Remote shards are fsspec URLs
    (``s3://``, ``gs://``, ``https://``, …, with the matching fsspec backend installed):
    a URL ending in ``.tar`` (brace patterns too) is a shard, any other URL a folder whose
    ``index.json`` lists them. Samples are read by byte offset (range requests), so
    ``pipe:`` streams cannot be read and are refused.
    """
    paths: list[Path | str] = []
    for item in _as_list(spec):
        text = str(item)
        if text.startswith("pipe:"):
            raise ValueError(
                f"{text}: pipe: streams cannot be read by byte offset; give the shards as paths or "
                "fsspec URLs (s3://, gs://, https://), which mwl reads with range requests"
            )
        if is_url(text):
            if _names_shards(text):
                paths += list(braceexpand(text))
                continue
            listing = read_text(child_of(text, INDEX_NAME))
            if listing is None:
                raise ValueError(
                    f"{text}: no {INDEX_NAME} there (a remote folder needs one to list its shards)"
                )
            paths += [child_of(text, name) for name in sorted(json.loads(listing).get(split, {}))]
            continue
        path = Path(item)
        if path.is_dir():
            listed = _index_json(path).get(split)
            names = (
                sorted(listed) if listed is not None else sorted(p.name for p in path.glob(f"{split}-*.tar"))
            )
            paths += [path / name for name in names]
        else:
            paths += [Path(p) for p in braceexpand(str(item))]
    missing = [str(p) for p in paths if not is_url(p) and not Path(p).is_file()]
    if missing:
        raise ValueError(
            f"{split} shards not found: {', '.join(missing[:5])}{' …' if len(missing) > 5 else ''}"
        )
    return paths


def sibling_val_spec(train: str | Sequence[str]) -> list[str]:
    """The ``val-*`` shards beside the train shards: what validation reads by default."""
    directories = set()
    for item in _as_list(train):
        if is_url(item):  # a remote folder, or the folder of a remote shard pattern
            directories.add(str(parent_of(item)) if _names_shards(str(item)) else str(item))
        else:
            directories.add(str(Path(item) if Path(item).is_dir() else Path(item).parent))
    return sorted(directories)


def _canonical(config: dict) -> str:
    return json.dumps(config, sort_keys=True)


def shard_tokenizer_config(directory: Path | str, first_shard: Path | str | None = None) -> dict | None:
    """The tokenizer config shards in ``directory`` were written with (stats.json, else a meta.json)."""
    stats = read_text(child_of(directory, STATS_NAME))
    if stats is not None:
        config = json.loads(stats).get("tokenizer")
        if config is not None:
            return config
    if first_shard is None:
        return None
    with open_binary(first_shard) as raw, tarfile.open(fileobj=raw, mode="r:") as tar:
        for member in tar:
            if member.name.endswith(".meta.json"):
                return json.loads(tar.extractfile(member).read()).get("tokenizer")
    return None


def check_tokenizer(shards: Sequence[Path | str], expected: dict) -> None:
    """Refuse shards whose tokenizer config differs from the model's, printing both."""
    by_directory: dict[Path | str, Path | str] = {}
    for shard in shards:
        by_directory.setdefault(parent_of(shard), shard)
    for directory, first in by_directory.items():
        found = shard_tokenizer_config(directory, first)
        if found is None:
            raise ValueError(
                f"{directory}: no tokenizer config in stats.json or meta.json; re-run `mwl-data prepare`"
            )
        if _canonical(found) != _canonical(expected):
            raise ValueError(
                f"{directory}: shards were tokenized with {_canonical(found)}, but the model's tokenizer is "
                f"{_canonical(expected)}; re-run `mwl-data prepare` with the model's partition/center_vocab "
                "or change the model config to match the shards"
            )


# --------------------------------------------------------------------------- index


@dataclass
class ShardIndex:
    """Where every sample's arrays lie inside the shards, and its token length.

    Compact numpy arrays so that worker processes get it cheaply.
    shard:   (N,) int32 index into ``paths``
    offsets: (N, 5) int64 byte offsets of the tokens/voxels/points payloads and of the optional
             mesh vertices/faces (``MESH_FIELDS``; -1 where the record has none)
    sizes:   (N, 5) int64 payload sizes
    lengths: (N,) int64 token rows L per sample
    keys:    (N,) str ``__key__`` per sample
    voxels:  (N,) int64 occupied voxels per sample (what the memory model needs besides L)
    """

    paths: list[str]
    shard: np.ndarray
    offsets: np.ndarray
    sizes: np.ndarray
    lengths: np.ndarray
    keys: np.ndarray
    voxels: np.ndarray

    def __len__(self) -> int:
        return len(self.lengths)

    @classmethod
    def build(cls, shards: Sequence[Path], max_length: int | None = None) -> ShardIndex:
        """Each shard's record table (``mwl.schema.shard_table``: its ``.records.json``, else a scan of
        the tar and array headers); drop samples longer than ``max_length``."""
        tables = []
        for path in shards:
            table = shard_table(path)
            if table.damage is not None:
                rank_zero_warn(
                    f"{path}: {table.damage}; using the {len(table.keys)} complete samples before it"
                )
            tables.append(table)
        width = len(ARRAY_FIELDS)
        index = cls(
            paths=[str(p) for p in shards],
            shard=np.concatenate(
                [np.full(len(t.keys), i, dtype=np.int32) for i, t in enumerate(tables)]
                or [np.zeros(0, np.int32)]
            ),
            offsets=np.concatenate([t.offsets for t in tables] or [np.zeros((0, width), np.int64)]),
            sizes=np.concatenate([t.sizes for t in tables] or [np.zeros((0, width), np.int64)]),
            lengths=np.concatenate([t.lengths for t in tables] or [np.zeros(0, np.int64)]),
            keys=np.asarray([k for t in tables for k in t.keys], dtype=str),
            voxels=np.concatenate([t.voxels for t in tables] or [np.zeros(0, np.int64)]),
        )
        if max_length is not None:
            keep = index.lengths <= max_length
            if not keep.all():
                rank_zero_warn(
                    f"dropping {(~keep).sum()} of {len(keep)} samples longer than max_length={max_length}"
                )
            index = index.subset(np.flatnonzero(keep))
        return index

    def subset(self, rows: np.ndarray) -> ShardIndex:
        return ShardIndex(
            self.paths,
            self.shard[rows],
            self.offsets[rows],
            self.sizes[rows],
            self.lengths[rows],
            self.keys[rows],
            self.voxels[rows],
        )


class _ShardFiles:
    """Open shard files once per process (worker processes get their own handles)."""

    def __init__(self, paths: Sequence[str]) -> None:
        self.paths = list(paths)
        self._handles: dict[int, object] = {}
        self._pid = os.getpid()

    def read(self, shard: int, offset: int, size: int):
        if self._pid != os.getpid():  # forked: never share file positions with the parent
            self._handles, self._pid = {}, os.getpid()
        handle = self._handles.get(shard)
        if handle is None:
            handle = self._handles[shard] = open_binary(self.paths[shard])  # kept open on purpose
        handle.seek(offset)
        return handle.read(size)

    def __getstate__(self) -> dict:
        return {"paths": self.paths}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["paths"])


def _load_npy(data: bytes, name: str) -> np.ndarray:
    import io

    try:
        return np.load(io.BytesIO(data), allow_pickle=False)
    except ValueError as error:
        raise ValueError(f"{name}: cannot decode .npy ({error})") from error


# --------------------------------------------------------------------------- batching


def pack_batches(
    lengths: np.ndarray,
    *,
    max_tokens: int,
    max_batch_size: int,
    bucket_size: int,
    shuffle: bool,
    seed: int,
    epoch: int,
    voxels: np.ndarray | None = None,
    cost: BatchCost | None = None,
    max_bytes: float | None = None,
) -> list[np.ndarray]:
    """The global batch plan of one epoch: lists of sample rows, identical on every rank.

    Within each buffer of ``bucket_size`` samples (after an epoch-seeded shuffle)
    samples are sorted by length and packed greedily while ``B * max(L) <=
    max_tokens`` and ``B <= max_batch_size`` and, with a ``cost`` model and
    ``max_bytes``, while the batch's predicted training-step bytes (from the rows and
    ``voxels`` of its samples, :mod:`mwl.model.memory`) stay within ``max_bytes``, so
    long and short meshes end up in different batches and padding stays small. A
    sample over a budget gets a batch of its own.
    """
    n = len(lengths)
    rng = np.random.default_rng([seed, epoch])
    order = rng.permutation(n) if shuffle else np.arange(n)
    budget = cost is not None and max_bytes is not None
    if budget and voxels is None:
        raise ValueError("packing under a memory budget needs the samples' voxel counts")
    batches: list[np.ndarray] = []
    for start in range(0, n, bucket_size):
        bucket = order[start : start + bucket_size]
        bucket = bucket[np.argsort(lengths[bucket], kind="stable")]
        begin = 0
        for i in range(1, len(bucket) + 1):
            size = i - begin
            full = (
                i == len(bucket) or size + 1 > max_batch_size or (size + 1) * lengths[bucket[i]] > max_tokens
            )
            if not full and budget:
                grown = bucket[begin : i + 1]
                full = cost.bytes(zip(lengths[grown], voxels[grown], strict=True)) > max_bytes
            if full:
                batches.append(bucket[begin:i])
                begin = i
    if shuffle:
        batches = [batches[i] for i in rng.permutation(len(batches))]
    return batches


def deal_batches(batches: list[np.ndarray], world_size: int, rank: int, per_rank: int) -> list[np.ndarray]:
    """This rank's share: cycle/truncate the plan to ``world_size * per_rank`` batches, deal round-robin.

    Every rank gets exactly ``per_rank`` batches, so DDP never waits on a rank
    that ran out; a short plan repeats its first batches.
    """
    if not batches:
        return []
    total = world_size * per_rank
    cycled = [batches[i % len(batches)] for i in range(total)]
    return cycled[rank::world_size]


def collate(samples: Sequence[dict[str, np.ndarray]]) -> MeshBatch:
    """Stack samples into a ``MeshBatch`` (tokens padded with PAD, voxels with their batch index)."""
    n_levels = samples[0]["tokens"].shape[1]
    lengths = [len(s["tokens"]) for s in samples]
    tokens = np.full((len(samples), max(lengths), n_levels), PAD, dtype=np.int64)  # (B, T, n_levels)
    for i, sample in enumerate(samples):
        tokens[i, : lengths[i]] = sample["tokens"]
    voxels = np.concatenate(  # (M, 4) [batch_index, x, y, z]
        [np.column_stack([np.full(len(s["voxels"]), i), s["voxels"]]) for i, s in enumerate(samples)]
    ).astype(np.int64)
    n_points = min(len(s["points"]) for s in samples)
    points = np.stack([s["points"][:n_points] for s in samples]).astype(np.float32)  # (B, P, 6)
    return MeshBatch(
        tokens=torch.from_numpy(tokens),
        lengths=torch.as_tensor(lengths, dtype=torch.int64),
        voxel_coords=torch.from_numpy(voxels),
        points=torch.from_numpy(points),
    )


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


class ShardBatches(IterableDataset):
    """Yields this rank's ``MeshBatch``es of one epoch; ``epoch`` and ``skip`` are set before each iteration.

    ``len()`` is the fixed number of batches per rank and epoch.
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
        cost: BatchCost | None = None,
        max_bytes: float | None = None,
    ) -> None:
        if len(index) == 0:
            raise ValueError(f"no samples in {', '.join(index.paths) or 'an empty shard list'}")
        self.index = index
        self.files = _ShardFiles(index.paths)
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
        return pack_batches(self.index.lengths, epoch=epoch, **self.plan_args)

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
        arrays = self._read(row, FIELDS)
        if self.num_points is not None:
            points = arrays["points"]
            rng = np.random.default_rng([self.seed, epoch, row])
            pick = rng.choice(len(points), self.num_points, replace=len(points) < self.num_points)
            arrays["points"] = points[np.sort(pick)] if self.shuffle else points[: self.num_points]
        return arrays

    def _read(self, row: int, fields: Sequence[str]) -> dict[str, np.ndarray]:
        """The arrays ``fields`` (members of ``ARRAY_FIELDS``) of sample ``row``, by name stem."""
        index = self.index
        name = f"{index.paths[index.shard[row]]}:{index.keys[row]}"
        columns = [ARRAY_FIELDS.index(field) for field in fields]
        return {
            field.split(".")[0]: _load_npy(
                self.files.read(int(index.shard[row]), int(index.offsets[row, i]), int(index.sizes[row, i])),
                f"{name}.{field}",
            )
            for field, i in zip(fields, columns, strict=True)
        }

    def __iter__(self) -> Iterator[MeshBatch]:
        batches = self.rank_batches(self.epoch)[self.skip :]
        worker = get_worker_info()
        if worker is not None:
            batches = batches[worker.id :: worker.num_workers]
        for rows in batches:
            yield collate([self.load(int(row), self.epoch) for row in rows])


class _PositionedLoader(DataLoader):
    """A DataLoader that asks its owner for (epoch, batches to skip) each time an epoch starts."""

    def __init__(self, dataset: ShardBatches, position: Callable[[], tuple[int, int]], **kwargs) -> None:
        super().__init__(dataset, batch_size=None, **kwargs)
        self._position = position

    def __iter__(self):
        self.dataset.epoch, self.dataset.skip = self._position()
        return super().__iter__()


# --------------------------------------------------------------------------- the DataModule


class MeshDataModule(L.LightningDataModule):
    """Train/val/test batches from prepared shards, plus prediction inputs for ``mwl predict``.

    Args:
        train: Train shards: a directory holding ``index.json`` (or ``train-*.tar``), a brace
            pattern such as ``shards/train-{000000..000009}.tar``, or a list of these.
        val: Validation shards; default: the ``val-*`` shards beside the train shards.
        test: Test shards; default: the validation shards.
        predict: Prediction inputs (meshes or point clouds): files, folders, globs or a
            ``.txt`` list; read by ``mwl predict`` (see ``mwl.predict``).
        max_tokens: Token budget per batch: ``batch size * longest sequence`` stays within it.
        max_batch_size: At most this many meshes per batch.
        max_memory_gb: Memory budget per batch (GiB): the model's predicted peak of a training
            step on the batch (:mod:`mwl.model.memory`: parameters, optimizer, activations of
            this architecture and precision) stays within it, as well as ``max_tokens``. Needs
            the model (a Trainer with a ``MeshWeaverModule``). ``None``: tokens only. Either way
            the predicted cost of the costliest training batch is logged at start-up.
        max_length: Drop samples with more token rows than this (``None``: keep all).
        num_points: Points per sample fed to the point encoder (random subset for training;
            ``None``: all stored points).
        bucket_size: Samples sorted by length together before packing (larger: less padding,
            less randomness in batch composition).
        shuffle: Shuffle training samples (seeded by ``seed`` and the epoch).
        seed: Seed of the data order; with the epoch it fixes every batch.
        num_workers: DataLoader worker processes per rank.
        augment_rotation: Online augmentation of the training samples in the workers (``none``:
            off): ``up`` rotates about ``up_axis`` by a random angle, ``so3`` uniformly; each
            sample is then re-quantised, re-tokenized, re-voxelized and re-sampled, deterministic
            per (seed, epoch, record). Needs shards prepared with ``--store-mesh``.
        augment_scale: Per-axis random scale range of the online augmentation; ``(1, 1)``: none.
        up_axis: The up axis of ``augment_rotation: up``.
    """

    def __init__(
        self,
        train: str | list[str] | None = None,
        val: str | list[str] | None = None,
        test: str | list[str] | None = None,
        predict: str | list[str] | None = None,
        max_tokens: int = 8192,
        max_batch_size: int = 4,
        max_memory_gb: float | None = None,
        max_length: int | None = None,
        num_points: int | None = 4096,
        bucket_size: int = 256,
        shuffle: bool = True,
        seed: int = 0,
        num_workers: int = 2,
        augment_rotation: Literal["none", "up", "so3"] = "none",
        augment_scale: tuple[float, float] = (1.0, 1.0),
        up_axis: Literal["x", "y", "z"] = "y",
    ) -> None:
        super().__init__()
        if augment_rotation not in ROTATIONS:
            raise ValueError(f"augment_rotation must be one of {ROTATIONS}, got {augment_rotation!r}")
        if not 0 < augment_scale[0] <= augment_scale[1]:
            raise ValueError(f"augment_scale must be (low, high) with 0 < low <= high, got {augment_scale}")
        if max_tokens < 1 or max_batch_size < 1 or bucket_size < 1:
            raise ValueError("max_tokens, max_batch_size and bucket_size must be positive")
        if max_memory_gb is not None and max_memory_gb <= 0:
            raise ValueError(f"max_memory_gb must be positive, got {max_memory_gb}")
        self.save_hyperparameters()
        self.train = train
        self.val = val
        self.test = test
        self.predict = predict
        self.max_tokens = max_tokens
        self.max_batch_size = max_batch_size
        self.max_memory_gb = max_memory_gb
        self.max_length = max_length
        self.num_points = num_points
        self.bucket_size = bucket_size
        self.shuffle = shuffle
        self.seed = seed
        self.num_workers = num_workers
        self.augment_rotation = augment_rotation
        self.augment_scale = (float(augment_scale[0]), float(augment_scale[1]))
        self.up_axis = up_axis
        self.expected_tokenizer: dict | None = None  # set by hand when used without a Trainer
        self.memory_model: BatchCost | None = None  # likewise, for max_memory_gb without a Trainer
        # prediction deals inputs to ranks, so a rank may get none (training ranks never do)
        self.allow_zero_length_dataloader_with_multiple_devices = True
        self._indexes: dict[str, ShardIndex] = {}
        self._resume: dict | None = None
        self._train_batches: ShardBatches | None = None

    # ---- shards

    def split_spec(self, split: str) -> str | list[str] | None:
        """What the user named for ``split``, with the defaults (val beside train, test = val)."""
        if split == "train":
            return self.train
        if split == "val":
            return (
                self.val if self.val is not None else (sibling_val_spec(self.train) if self.train else None)
            )
        return self.test if self.test is not None else self.split_spec("val")

    def _tokenizer_config(self) -> dict | None:
        trainer = self.trainer
        module = trainer.lightning_module if trainer is not None else None
        if module is not None and hasattr(module, "tokenizer"):
            return module.tokenizer.config()
        return self.expected_tokenizer

    def index(self, split: str) -> ShardIndex | None:
        """The (cached) index of ``split``; ``None`` when the split has no shards."""
        if split not in self._indexes:
            spec = self.split_spec(split)
            if spec is None:
                if split == "train":
                    raise ValueError("MeshDataModule: no train shards given (--data.train DIR_OR_PATTERN)")
                return None
            shards = resolve_shards(spec, "train" if split == "train" else "val")
            if not shards:
                if split == "train":
                    raise ValueError(f"no train shards in {spec}")
                return None
            expected = self._tokenizer_config()
            if expected is not None:
                check_tokenizer(shards, expected)
            self._indexes[split] = ShardIndex.build(shards, self.max_length)
            rank_zero_info(f"{split}: {len(self._indexes[split])} samples in {len(shards)} shards")
        return self._indexes[split]

    def setup(self, stage: str) -> None:
        splits = {"fit": ("train", "val"), "validate": ("val",), "test": ("test",)}.get(stage, ())
        for split in splits:
            self.index(split)

    # ---- loaders

    def _distributed(self) -> tuple[int, int]:
        trainer = self.trainer
        if trainer is not None:
            return trainer.world_size, trainer.global_rank
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            return torch.distributed.get_world_size(), torch.distributed.get_rank()
        return 1, 0

    def batches(self, split: str) -> ShardBatches | None:
        """This rank's batch stream of ``split`` (training shuffles, evaluation does not)."""
        index = self.index(split)
        if index is None:
            return None
        world_size, rank = self._distributed()
        augmentation = None
        if split == "train" and (self.augment_rotation != "none" or self.augment_scale != (1.0, 1.0)):
            tokenizer = self._tokenizer_config() or shard_tokenizer_config(parent_of(index.paths[0]))
            augmentation = OnlineAugmentation(
                tokenizer, self.augment_rotation, self.augment_scale, self.up_axis
            )
        cost = self._memory_model()
        if self.max_memory_gb is not None and cost is None:
            raise ValueError(
                "max_memory_gb needs the model's architecture: train through a Trainer with a "
                "MeshWeaverModule (or set the DataModule's memory_model to a mwl.model.memory.BatchCost)"
            )
        dataset = ShardBatches(
            index,
            max_tokens=self.max_tokens,
            max_batch_size=self.max_batch_size,
            bucket_size=self.bucket_size,
            shuffle=self.shuffle and split == "train",
            seed=self.seed,
            num_points=self.num_points,
            world_size=world_size,
            rank=rank,
            augmentation=augmentation,
            cost=cost,
            max_bytes=None if self.max_memory_gb is None else self.max_memory_gb * GIB,
        )
        if split == "train" and cost is not None:
            self._report_memory(dataset, cost)
        return dataset

    def _memory_model(self) -> BatchCost | None:
        """The memory model of the attached module's architecture, precision and world size."""
        trainer = self.trainer
        module = trainer.lightning_module if trainer is not None else None
        config = getattr(module, "config", None)
        if config is None:
            return self.memory_model
        precision = "bf16" if str(trainer.precision).startswith("bf16") else "fp32"
        return BatchCost(config, precision, self.num_points or DEFAULT_PREDICT_POINTS, trainer.world_size > 1)

    def _report_memory(self, dataset: ShardBatches, cost: BatchCost) -> None:
        """Log what the costliest batch of epoch 0 will take (and warn when it exceeds the budget)."""
        index, plan = dataset.index, dataset.plan(0)
        costs = [cost.bytes(zip(index.lengths[r], index.voxels[r], strict=True)) for r in plan]
        worst = int(np.argmax(costs))
        rows = plan[worst]
        message = (
            f"train: the costliest of {len(costs)} batches ({len(rows)} samples, up to "
            f"{int(index.lengths[rows].max())} rows) is predicted to take {costs[worst] / GIB:.1f} GiB per "
            f"device ({cost.precision}, decoder grad_checkpointing "
            f"{'on' if cost.config.grad_checkpointing else 'off'}; mwl.model.memory)"
        )
        rank_zero_info(message)
        if self.max_memory_gb is not None and costs[worst] > self.max_memory_gb * GIB:
            over = sum(c > self.max_memory_gb * GIB for c in costs)
            rank_zero_warn(
                f"{over} single-sample batches exceed max_memory_gb={self.max_memory_gb}: lower "
                "data.max_length or turn on grad_checkpointing"
            )

    def _loader(self, dataset: ShardBatches, position: Callable[[], tuple[int, int]]) -> DataLoader:
        return _PositionedLoader(dataset, position, num_workers=self.num_workers)

    def train_dataloader(self) -> DataLoader:
        self._train_batches = self.batches("train")
        return self._loader(self._train_batches, self._train_position)

    def val_dataloader(self) -> DataLoader | list:
        dataset = self.batches("val")
        return [] if dataset is None else self._loader(dataset, lambda: (0, 0))

    def test_dataloader(self) -> DataLoader | list:
        dataset = self.batches("test")
        return [] if dataset is None else self._loader(dataset, lambda: (0, 0))

    def predict_dataloader(self) -> DataLoader:
        from mwl.predict import prediction_loader, prediction_writer

        if self.predict is None:
            raise ValueError("MeshDataModule: no prediction inputs given (--data.predict FILES_OR_FOLDERS)")
        trainer = self.trainer
        if trainer is None or trainer.lightning_module is None:
            raise ValueError(
                "MeshDataModule: prediction needs the model attached (it sets the grid resolution)"
            )
        writer = prediction_writer(trainer)  # its seed and its finished outputs
        return prediction_loader(
            self.predict,
            resolution=trainer.lightning_module.tokenizer.resolution,
            num_points=self.num_points or DEFAULT_PREDICT_POINTS,
            num_workers=self.num_workers,
            batch_size=self.max_batch_size,
            seed=writer.sampling.seed if writer is not None else 0,
            world_size=trainer.world_size,
            rank=trainer.global_rank,
            is_done=writer.is_done if writer is not None else None,
        )

    # ---- resumable data order

    def _train_position(self) -> tuple[int, int]:
        """(epoch, batches already trained in it) for the epoch about to start."""
        trainer = self.trainer
        epoch = trainer.current_epoch if trainer is not None else 0
        resume, self._resume = self._resume, None
        if resume is None:
            return epoch, 0
        world_size, _ = self._distributed()
        if resume["world_size"] != world_size or resume["seed"] != self.seed:
            warnings.warn(
                f"resuming with world_size={world_size}, seed={self.seed} instead of "
                f"{resume['world_size']}, {resume['seed']}: the data order differs from the interrupted run",
                stacklevel=2,
            )
        if resume["batches"] >= len(self._train_batches):
            return resume["epoch"] + 1, 0
        return resume["epoch"], resume["batches"]

    def state_dict(self) -> dict:
        """Where the training data order stands: saved in every checkpoint."""
        trainer = self.trainer
        if trainer is None or self._train_batches is None:
            return {}
        world_size, _ = self._distributed()
        return {
            "epoch": trainer.current_epoch,
            "batches": trainer.fit_loop.epoch_loop.batch_progress.current.processed,
            "world_size": world_size,
            "seed": self.seed,
        }

    def load_state_dict(self, state_dict: dict) -> None:
        self._resume = dict(state_dict) if state_dict else None
