"""The batch that flows from the DataModule (and prediction inputs) into the model."""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch

PAD = -1


@dataclass
class MeshBatch:
    """Padded token grids plus the sparse-voxel and point conditions of B meshes.

    tokens:       (B, T, n_levels) int64, ``PAD = -1`` after each sequence's length
                  and in the levels >= 1 of BOS/EOS rows.
    lengths:      (B,) int64, rows used per sequence (EOS row included).
    voxel_coords: (M, 4) int64 ``[batch_index, x, y, z]`` occupied cells at the
                  quantisation resolution R, unique per batch item.
    points:       (B, P, 6) float32 surface samples (xyz in [-0.5, 0.5]^3, unit normals).
    """

    tokens: torch.Tensor
    lengths: torch.Tensor
    voxel_coords: torch.Tensor
    points: torch.Tensor

    @property
    def batch_size(self) -> int:
        return self.points.shape[0]

    def to(self, device: torch.device | str) -> MeshBatch:
        return MeshBatch(**{f.name: getattr(self, f.name).to(device) for f in fields(self)})

    def num_tokens(self) -> int:
        """Rows that carry a target (what throughput is counted in); a host sync when the batch is
        on a device (the training step logs :meth:`token_count` instead)."""
        return int(self.lengths.sum())

    def token_count(self) -> torch.Tensor:
        """:meth:`num_tokens` as a 0-d float32 tensor on the batch's device, read without waiting
        for the device (exact up to 2^24 rows, the precision Lightning logs in)."""
        return self.lengths.sum().float()


@dataclass
class PreferenceBatch:
    """B preference pairs (``mwl-data pairs``) as one ``MeshBatch`` of 2B sequences: items
    ``0 .. B-1`` the chosen sequences, ``B .. 2B-1`` the rejected ones, item ``B + i`` with the
    condition (voxels, points) of item ``i``. One batch, so the model encodes and decodes both
    halves in one pass."""

    both: MeshBatch

    @property
    def batch_size(self) -> int:
        """Pairs in the batch."""
        return self.both.batch_size // 2

    def to(self, device: torch.device | str) -> PreferenceBatch:
        return PreferenceBatch(self.both.to(device))

    def token_count(self) -> torch.Tensor:
        return self.both.token_count()
