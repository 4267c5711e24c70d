"""Token <-> cell maths of a space partition, in torch (twin of ``mwl.tokenizer.levels``),
and the per-batch voxel hierarchy the decoder heads and the scaffold read from."""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from mwl.batch import PAD
from mwl.sparse import SparseTensor, group_slots
from mwl.sparse.tensor import group_counts
from mwl.tokenizer import MeshTokenizer

__all__ = ["PAD", "Grid", "VoxelLevels", "read_sizes"]


def read_sizes(sizes: Sequence[Tensor]) -> list[list[int]]:
    """Integer device tensors (scalars or 1-D), read to the host in one transfer, one list per
    tensor: one host sync for all the sizes that shape a step, where an ``int()`` each would be
    one sync each. No sync for an empty ``sizes``."""
    if not sizes:
        return []
    flat = torch.cat([size.reshape(-1) for size in sizes]).tolist()
    ends = list(itertools.accumulate(size.numel() for size in sizes))
    return [flat[end - size.numel() : end] for size, end in zip(sizes, ends, strict=True)]


class Grid:
    """Level vocabularies and cell coordinates of a tokenizer's partition, in torch
    (docs/tokenizer.md). The vocabulary (BOS, EOS, center range, sizes per level) is the
    tokenizer's own, read from it, so the two cannot disagree.

    Level ``l`` has resolution ``r_l = D_0 ... D_l``; a level-``l`` index is
    ``(dx * D + dy) * D + dz`` of the digits inside the parent cell.
    """

    def __init__(self, tokenizer: MeshTokenizer) -> None:
        self.partition = tuple(tokenizer.partition)
        self.n_levels = tokenizer.n_levels
        self.resolutions = tuple(math.prod(self.partition[: lv + 1]) for lv in range(self.n_levels))
        self.resolution = tokenizer.resolution
        self.cells0 = self.partition[0] ** 3
        self.center_vocab = tokenizer.center_vocab
        self.bos, self.eos, self.center_offset = tokenizer.bos, tokenizer.eos, tokenizer.center_offset
        self.vocab_sizes = tuple(tokenizer.vocab_sizes)

    @staticmethod
    def digits(index: Tensor, d: int) -> Tensor:
        """Level index ``[...]`` -> digits ``[..., 3]``."""
        return torch.stack([index // (d * d), (index // d) % d, index % d], dim=-1)

    @staticmethod
    def index(digits: Tensor, d: int) -> Tensor:
        """Digits ``[..., 3]`` -> level index ``[...]``."""
        return (digits[..., 0] * d + digits[..., 1]) * d + digits[..., 2]

    def is_vertex(self, tok0: Tensor) -> Tensor:
        """Rows that carry a vertex (ring vertex or, with center_vocab, a center)."""
        top = 2 * self.cells0 if self.center_vocab else self.cells0
        return (tok0 >= 0) & (tok0 < top)

    def is_center(self, tok0: Tensor) -> Tensor:
        """center_vocab rows that start a patch (always false in the BOS form)."""
        if not self.center_vocab:
            return torch.zeros_like(tok0, dtype=torch.bool)
        return (tok0 >= self.cells0) & (tok0 < 2 * self.cells0)

    def cells(self, rows: Tensor, upto: int | None = None) -> list[Tensor]:
        """Cell coordinates ``[..., 3]`` at each level ``< upto`` of vertex rows ``[..., n_levels]``.

        Entries of non-vertex rows are meaningless but in range.
        """
        upto = self.n_levels if upto is None else upto
        cell0 = rows[..., 0] % self.cells0  # center ids (second range) fold onto their cell
        xyz = self.digits(cell0.clamp(min=0), self.partition[0])
        out = [xyz]
        for lv in range(1, upto):
            d = self.partition[lv]
            xyz = xyz * d + self.digits(rows[..., lv].clamp(0, d**3 - 1), d)
            out.append(xyz)
        return out

    def vertex_row(self, fine: Tensor) -> Tensor:
        """The ring-vertex row ``[..., n_levels]`` that writes the fine cell ``fine`` ``[..., 3]``
        (the inverse of :meth:`cells` for ring vertices)."""
        levels = []
        for lv, d in enumerate(self.partition):
            xyz = fine // (self.resolution // self.resolutions[lv])  # (..., 3) at level resolution
            levels.append(self.index(xyz if lv == 0 else xyz % d, d))
        return torch.stack(levels, dim=-1)

    def children(self, parent: Tensor, level: int) -> Tensor:
        """All level-``level`` cells ``[..., D^3, 3]`` inside parent cells ``[..., 3]`` (level - 1).

        For ``level = 0`` pass parents of shape ``[..., 3]`` filled with zeros (the root)."""
        d = self.partition[level]
        offsets = self.digits(torch.arange(d**3, device=parent.device), d)  # (D^3, 3)
        return parent[..., None, :] * d + offsets


@dataclass
class VoxelLevels:
    """Encoder features of one batch, one :class:`SparseTensor` per level, plus lookups.

    ``tables[l]`` ``[G_l, S_l]`` lists the feature rows a level-l head may attend to, one
    table row per group (level 0: one group per batch item; level l > 0: one group per
    occupied level-(l-1) cell, plus a final empty group for unoccupied parents). Column 0
    is the null slot (index ``M_l``); padding also points at ``M_l`` with ``masks`` False.
    ``capacity[l]`` ``[M_l]`` counts the finest occupied voxels inside each level-l cell.
    ``classes[l]`` ``[M_l]`` is each feature row's level-l class id: its cell's index inside
    its parent cell (at level 0 the coarse cell's index).
    """

    feats: list[SparseTensor]
    tables: list[Tensor]
    masks: list[Tensor]
    capacity: list[Tensor]
    classes: list[Tensor]

    @classmethod
    def build(cls, feats: list[SparseTensor], partition: tuple[int, ...]) -> VoxelLevels:
        """The lookups of encoder features ``feats`` (one tensor per level) of a ``partition``.
        The tables' widths (each level's largest group) are read to the host together: one host
        sync for all levels."""
        groups, counts, classes = [], [], []
        for lv, f in enumerate(feats):
            d = partition[lv]
            local = f.coords[:, 1:] % d  # (M_l, 3) digits inside the parent cell
            index = (local[:, 0] * d + local[:, 1]) * d + local[:, 2]
            classes.append(index)
            if lv == 0:
                group, n_groups = f.coords[:, 0], f.batch_size
            else:
                group = feats[lv - 1].lookup(parent_coords(f.coords, partition[lv]))  # (M_l,)
                n_groups = feats[lv - 1].coords.shape[0] + 1
            groups.append(group)
            counts.append(group_counts(group, n_groups))  # (G_l,)
        widths = read_sizes([torch.stack([count.max() for count in counts])])[0]
        tables, masks = [], []
        for f, group, count, width in zip(feats, groups, counts, widths, strict=True):
            table = group_slots(group, count.shape[0], count, width)[0]  # (G, n)
            null = torch.full((count.shape[0], 1), -1, dtype=torch.long, device=table.device)
            table = torch.cat([null, table], dim=1)  # (G, 1 + n)
            mask = table >= 0
            mask[:, 0] = True
            tables.append(torch.where(table >= 0, table, f.coords.shape[0]))
            masks.append(mask)
        capacity = [torch.ones(feats[-1].coords.shape[0], dtype=torch.long, device=feats[-1].coords.device)]
        for lv in range(len(feats) - 1, 0, -1):
            coarse = torch.zeros(feats[lv - 1].coords.shape[0], dtype=torch.long, device=groups[lv].device)
            capacity.insert(0, coarse.index_add_(0, groups[lv], capacity[0]))
        return cls(feats, tables, masks, capacity, classes)

    def group_of(self, level: int, batch: Tensor, parent_xyz: Tensor | None) -> Tensor:
        """Head group of queries ``[N]``: the batch item (level 0) or the row of the parent cell
        ``parent_xyz`` ``[N, 3]`` in level ``level - 1`` (the empty group where unoccupied)."""
        if level == 0:
            return batch
        prev = self.feats[level - 1]
        row = prev.lookup(torch.cat([batch[:, None], parent_xyz], dim=1))
        return torch.where(row >= 0, row, prev.coords.shape[0])

    def occupancy(self, level: int, batch: Tensor, cells: Tensor) -> Tensor:
        """Fine voxels inside each query cell ``[N, K, 3]`` at level ``level`` (0 = empty): ``[N, K]``."""
        query = torch.cat([batch[:, None, None].expand(*cells.shape[:2], 1), cells], dim=-1)
        row = self.feats[level].lookup(query)  # (N, K)
        cap = self.capacity[level][row.clamp(min=0)]
        return torch.where(row >= 0, cap, 0)


def parent_coords(coords: Tensor, factor: int) -> Tensor:
    """``[M, 4]`` cells -> their parent cells ``[M, 4]`` one level up (``xyz // factor``)."""
    return torch.cat([coords[:, :1], coords[:, 1:] // factor], dim=1)
