"""The streaming mode of training: shards read front to back, for sources that cannot be read
by byte offset (``pipe:`` commands, object stores without range reads, ``.tar.gz``).

Each rank and loader worker reads its own share of the shards (whole shards while there are at
least as many as readers, else every ``S``-th record of each), buffers ``bucket_size`` samples,
packs them under the same token / memory budget as the indexed mode (:func:`pack_batches`) and
yields exactly its share of ``batches`` per epoch, cycling through the shards as often as that
takes. So every DDP rank gets the same number of batches whatever the shards hold, which is what
keeps a webdataset-style stream from deadlocking DDP at the end of an epoch.
"""

from __future__ import annotations

import itertools
import json
import tarfile
import warnings
import zlib
from collections.abc import Iterator, Sequence

import numpy as np
from braceexpand import braceexpand
from torch.utils.data import IterableDataset, get_worker_info

from mwl.batch import MeshBatch
from mwl.data.batching import CostModel, collate, pack_batches
from mwl.data.loading import OnlineAugmentation
from mwl.data.shards import _canonical, resolve_shards
from mwl.preprocess import draw_points
from mwl.schema import FIELDS, MESH_FIELDS, META_FIELD, load_npy, open_binary, split_member


def open_stream(location: str):
    """A binary stream of one shard: a ``pipe:`` command's standard output (webdataset's opener,
    which reports a failing command), an fsspec URL or a local path."""
    if location.startswith("pipe:"):
        import webdataset as wds

        return wds.gopen(location, "rb")
    return open_binary(location)


def stream_records(location: str, fields: Sequence[str]) -> Iterator[tuple[str, dict]]:
    """``(key, record)`` of each complete record of the shard at ``location``, in order: its
    arrays among ``fields`` by name stem (``allow_pickle=False``) and ``meta`` (the parsed
    ``meta.json``). A damaged or cut-off shard warns, naming it, and ends after its last complete
    record. Compressed tars (``.tar.gz``) are read too."""
    key, record = None, {}
    try:
        with open_stream(location) as raw, tarfile.open(fileobj=raw, mode="r|*") as tar:
            for member in tar:
                parts = split_member(member.name) if member.isfile() else None
                if parts is None:
                    continue
                if parts[0] != key:
                    if key is not None and _complete(record, fields):
                        yield key, record
                    key, record = parts[0], {}
                if parts[1] in fields or parts[1] == META_FIELD:
                    data = tar.extractfile(member).read()
                    name = f"{location}:{member.name}"
                    stem = parts[1].split(".")[0]
                    record[stem] = json.loads(data) if parts[1] == META_FIELD else load_npy(data, name)
    except (tarfile.TarError, EOFError, OSError, zlib.error) as error:
        warnings.warn(f"{location}: {error}; the stream goes on after its last complete record", stacklevel=2)
        return
    if key is not None and _complete(record, fields):
        yield key, record


def stream_locations(spec: str | Sequence[str]) -> list[str]:
    """The shards a streaming spec names, in order: ``pipe:`` commands with their brace patterns
    expanded (``pipe:cat shards/train-{000000..000009}.tar``), everything else as
    :func:`resolve_shards` finds it (folders with ``index.json``, patterns, fsspec URLs)."""
    found: list[str] = []
    for item in [spec] if isinstance(spec, str) else list(spec):
        text = str(item)
        found += (
            list(braceexpand(text))
            if text.startswith("pipe:")
            else [str(p) for p in resolve_shards(text, "train")]
        )
    return found


def _complete(record: dict, fields: Sequence[str]) -> bool:
    return all(field.split(".")[0] in record for field in fields)


class StreamBatches(IterableDataset):
    """Yields exactly ``batches`` ``MeshBatch``es per epoch on this rank, read front to back from
    ``shards`` (any mix of ``pipe:`` commands, fsspec URLs and paths; see the module docstring).

    ``epoch`` and ``skip`` are set before each iteration, as for ``ShardBatches``: epoch ``e``
    starts at pass ``e`` of the shard order (seeded by ``(seed, pass)`` when shuffling), and a
    resumed epoch reads and drops its first ``skip`` batches. ``expected_tokenizer``: refuse
    records whose ``meta.json`` names another tokenizer.
    """

    def __init__(
        self,
        shards: Sequence[str],
        *,
        batches: int,
        max_tokens: int,
        max_batch_size: int,
        bucket_size: int,
        shuffle: bool,
        seed: int,
        num_points: int | None,
        max_length: int | None = None,
        world_size: int = 1,
        rank: int = 0,
        augmentation: OnlineAugmentation | None = None,
        cost: CostModel | None = None,
        max_bytes: float | None = None,
        expected_tokenizer: dict | None = None,
    ) -> None:
        if not shards:
            raise ValueError("streaming: no shards given")
        if batches < 1:
            raise ValueError(f"streaming needs batches per rank and epoch >= 1, got {batches}")
        self.shards = [str(s) for s in shards]
        self.batches = batches
        self.pack_args = dict(
            max_tokens=max_tokens, max_batch_size=max_batch_size, cost=cost, max_bytes=max_bytes
        )
        self.bucket_size, self.shuffle, self.seed = bucket_size, shuffle, seed
        self.num_points, self.max_length = num_points, max_length
        self.world_size, self.rank = world_size, rank
        self.augmentation = augmentation
        self.fields = FIELDS + (MESH_FIELDS if augmentation is not None else ())
        self.expected_tokenizer = expected_tokenizer
        self.epoch = 0
        self.skip = 0

    def __len__(self) -> int:
        return self.batches

    def __iter__(self) -> Iterator[MeshBatch]:
        """Batch ``k`` of this rank is batch ``k // W`` of worker ``k % W``'s own stream (the
        DataLoader's round robin), so each worker yields its ``k`` in ``[skip, batches)``."""
        worker = get_worker_info()
        workers, w = (worker.num_workers, worker.id) if worker is not None else (1, 0)
        if w >= self.batches:
            return
        for j, batch in enumerate(self._batches(self.rank * workers + w, self.world_size * workers)):
            k = j * workers + w
            if k >= self.batches:
                return
            if k >= self.skip:
                yield batch

    def _batches(self, slot: int, slots: int) -> Iterator[MeshBatch]:
        """Endless batches of reader ``slot`` of ``slots``: buffers of samples packed under the budget."""
        buffer: list[dict] = []
        rng = np.random.default_rng([self.seed, self.epoch, slot])
        for sample in self._samples(slot, slots, rng):
            buffer.append(sample)
            if len(buffer) == self.bucket_size:
                yield from self._pack(buffer, rng)
                buffer = []

    def _pack(self, buffer: list[dict], rng: np.random.Generator) -> Iterator[MeshBatch]:
        lengths = np.array([len(s["tokens"]) for s in buffer])
        voxels = np.array([len(s["voxels"]) for s in buffer])
        plan = pack_batches(
            lengths, bucket_size=len(buffer), shuffle=False, seed=0, epoch=0, voxels=voxels, **self.pack_args
        )
        for i in rng.permutation(len(plan)) if self.shuffle else range(len(plan)):
            yield collate([buffer[row] for row in plan[i]])

    def _samples(self, slot: int, slots: int, rng: np.random.Generator) -> Iterator[dict]:
        """This reader's samples, pass after pass over the shards, from pass ``epoch`` on."""
        whole = len(self.shards) >= slots
        for passes in itertools.count(self.epoch):
            order = np.arange(len(self.shards))
            if self.shuffle:
                order = np.random.default_rng([self.seed, passes]).permutation(len(self.shards))
            found = 0
            for shard in order[slot::slots] if whole else order:
                for position, (key, record) in enumerate(stream_records(self.shards[shard], self.fields)):
                    if not whole and position % slots != slot:
                        continue
                    if self.max_length is not None and len(record["tokens"]) > self.max_length:
                        continue
                    self._check(self.shards[shard], key, record)
                    found += 1
                    yield self._sample(record, rng)
            if found == 0:
                raise ValueError(
                    f"streaming: reader {slot} of {slots} found no records in a pass over the shards"
                )

    def _check(self, shard: str, key: str, record: dict) -> None:
        meta = record.get("meta")
        if self.expected_tokenizer is None or meta is None or "tokenizer" not in meta:
            return
        if _canonical(meta["tokenizer"]) != _canonical(self.expected_tokenizer):
            raise ValueError(
                f"{shard}:{key}: tokenized with {_canonical(meta['tokenizer'])}, but the model's tokenizer is "
                f"{_canonical(self.expected_tokenizer)}"
            )

    def _sample(self, record: dict, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """The training arrays of one record: an augmented copy (online augmentation), else the
        stored arrays with ``num_points`` points drawn."""
        if self.augmentation is not None:
            points = self.num_points or len(record["points"])
            sample = self.augmentation.sample(record["mesh_vertices"], record["mesh_faces"], points, rng)
            if sample is not None:
                return sample
        arrays = {key: record[key] for key in ("tokens", "voxels", "points")}
        if self.num_points is not None:
            arrays["points"] = draw_points(arrays["points"], self.num_points, self.shuffle, rng)
        return arrays
