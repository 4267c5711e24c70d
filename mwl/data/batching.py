"""The batch plan: samples packed under a token (and memory) budget, dealt so that every rank
gets the same number of batches, and collated into a ``MeshBatch``."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Protocol

import numpy as np
import torch

from mwl.batch import PAD, MeshBatch, PreferenceBatch


class CostModel(Protocol):
    """What prices a batch for the memory budget: the predicted peak bytes of a training step on
    samples known by their (token rows, voxels). ``mwl.model.memory.BatchCost`` is one; the data
    code takes any, so that it never depends on the model."""

    def bytes(self, samples: Iterable[tuple[int, int]]) -> float: ...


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
    cost: CostModel | None = None,
    max_bytes: float | None = None,
) -> list[np.ndarray]:
    """The global batch plan of one epoch: lists of sample rows, identical on every rank.

    Within each buffer of ``bucket_size`` samples (after an epoch-seeded shuffle)
    samples are sorted by length and packed greedily while ``B * max(L) <=
    max_tokens`` and ``B <= max_batch_size`` and, with a ``cost`` model and
    ``max_bytes``, while the batch's predicted training-step bytes (from the rows and
    ``voxels`` of its samples, :class:`CostModel`) stay within ``max_bytes``, so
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


def collate_pairs(samples: Sequence[dict[str, np.ndarray]]) -> PreferenceBatch:
    """Stack preference pairs (``tokens`` chosen, ``rejected``, one condition each) into a
    ``PreferenceBatch``: the chosen sequences first, then the rejected ones with the same conditions."""
    chosen = [{key: s[key] for key in ("tokens", "voxels", "points")} for s in samples]
    rejected = [{**c, "tokens": s["rejected"]} for c, s in zip(chosen, samples, strict=True)]
    return PreferenceBatch(collate(chosen + rejected))
