"""The sparse voxel tensor: occupied cells of a batch of grids and one feature row per cell.

Cells are identified by a linearised key ``((b * R + x) * R + y) * R + z``; rows are kept
sorted by key, so neighbour and parent lookups are one ``searchsorted`` (no hash table,
no CUDA extension), in the style of ocnn's octree keys.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import torch
from torch import Tensor


def linear_keys(coords: Tensor, resolution: int) -> Tensor:
    """``[..., 4]`` int ``[b, x, y, z]`` -> ``[...]`` int64 keys, ordered by (b, x, y, z)."""
    c = coords.long()
    r = resolution
    return ((c[..., 0] * r + c[..., 1]) * r + c[..., 2]) * r + c[..., 3]


def keys_to_coords(keys: Tensor, resolution: int) -> Tensor:
    """Inverse of :func:`linear_keys`: ``[N]`` int64 -> ``[N, 4]`` int64."""
    r = resolution
    z = keys % r
    y = (keys // r) % r
    x = (keys // (r * r)) % r
    b = keys // (r * r * r)
    return torch.stack([b, x, y, z], dim=-1)


def group_counts(group: Tensor, n_groups: int) -> Tensor:
    """Elements per group ``[G]`` of group ids ``[N]`` in ``[0, G)``. ``torch.bincount`` would do
    the same but reads the largest id on the host to size its output (a hidden sync on CUDA)."""
    return torch.zeros(n_groups, dtype=torch.long, device=group.device).index_add_(
        0, group, torch.ones_like(group)
    )


def group_slots(
    group: Tensor, n_groups: int, counts: Tensor | None = None, width: int | None = None
) -> tuple[Tensor, Tensor]:
    """:func:`group_table` of ``group`` ``[N]`` plus each element's slot ``[N]`` in it: its flat
    position ``g * n_max + rank`` in the table, so that rows laid out like the table
    (``[G * n_max, ...]``) come back in element order with one gather (no boolean mask, so no
    host sync). ``counts`` ``[G]``: the group sizes when the caller has them.

    The table's width is the largest group: ``width`` when the caller knows it (a
    :class:`mwl.sparse.SparsePlan` reads it with the rest of its sizes), else read on the host
    here, the one sync of a grouping.
    """
    n = group.shape[0]
    counts = group_counts(group, n_groups) if counts is None else counts  # (G,)
    if width is None:
        width = int(counts.max()) if n > 0 else 0
    order = torch.argsort(group, stable=True)  # (N,)
    starts = torch.cumsum(counts, 0) - counts  # (G,)
    sorted_group = group[order]
    rank = torch.arange(n, device=group.device) - starts[sorted_group]  # (N,) rank inside the group
    table = torch.full((n_groups, width), -1, dtype=torch.long, device=group.device)
    table[sorted_group, rank] = order
    slot = torch.empty_like(order)
    slot[order] = sorted_group * width + rank
    return table, slot


def group_table(group: Tensor, n_groups: int) -> Tensor:
    """Pad a grouping into a table: ``[N]`` group ids in ``[0, G)`` -> ``[G, n_max]`` int64.

    Row ``g`` lists the element indices of group ``g`` in ascending order, then ``-1``.
    This is how variable-size sets (windows, subvolumes, sequences) become dense
    batches for ``scaled_dot_product_attention``.
    """
    return group_slots(group, n_groups)[0]


def parents_key(factor: int) -> tuple[str, int]:
    """The ``cell_cache`` key of :meth:`SparseTensor.parents` for ``factor``."""
    return ("parents", factor)


@dataclass
class SparseTensor:
    """Occupied cells ``coords`` ``[M, 4]`` int64 ``[b, x, y, z]`` (unique, sorted by key) at
    ``resolution`` per axis, with features ``feats`` ``[M, C]``, for ``batch_size`` grids.

    ``cell_cache`` holds what depends on the cells alone (the window partitions of
    :func:`mwl.sparse.window_partition` and the parent cells of :meth:`parents`, keyed by their
    parameters); every tensor that :meth:`replace` makes shares it, so the blocks of one
    resolution build a partition once (and its host syncs happen once) instead of once per
    block. A :class:`mwl.sparse.SparsePlan` fills it for every stage of an encoder up front.
    """

    coords: Tensor
    feats: Tensor
    resolution: int
    batch_size: int
    cell_cache: dict[Any, Any] = field(default_factory=dict, repr=False, compare=False)

    @classmethod
    def from_coords(cls, coords: Tensor, feats: Tensor, resolution: int, batch_size: int) -> SparseTensor:
        """Sort unsorted unique ``coords`` (and ``feats`` with them); ValueError on duplicates
        or cells outside the grid."""
        coords = coords.long()
        if coords.ndim != 2 or coords.shape[1] != 4:
            raise ValueError(f"sparse coords must have shape (M, 4), got {tuple(coords.shape)}")
        outside = ((coords[:, 1:] < 0) | (coords[:, 1:] >= resolution)).any()
        outside |= ((coords[:, 0] < 0) | (coords[:, 0] >= batch_size)).any()
        keys = linear_keys(coords, resolution)
        order = torch.argsort(keys)
        keys = keys[order]
        duplicate = (keys[1:] == keys[:-1]).any()
        if bool(outside | duplicate):  # both checks in one host sync; which one failed only on error
            if bool(outside):
                raise ValueError(f"sparse coords outside the {batch_size} x {resolution}^3 grid")
            raise ValueError("sparse coords contain duplicate cells")
        return cls(coords[order], feats[order], resolution, batch_size)

    @cached_property
    def keys(self) -> Tensor:
        """Linearised keys ``[M]`` (ascending), computed once per tensor."""
        return linear_keys(self.coords, self.resolution)

    def replace(self, feats: Tensor) -> SparseTensor:
        """Same cells (and their ``cell_cache``), new features ``[M, C']``."""
        return SparseTensor(self.coords, feats, self.resolution, self.batch_size, self.cell_cache)

    def lookup(self, coords: Tensor) -> Tensor:
        """Row index of each query cell ``[..., 4]``, ``-1`` where the cell is empty or outside."""
        inside = (coords[..., 1:] >= 0).all(-1) & (coords[..., 1:] < self.resolution).all(-1)
        inside &= (coords[..., 0] >= 0) & (coords[..., 0] < self.batch_size)
        if self.coords.shape[0] == 0:
            return torch.full(coords.shape[:-1], -1, dtype=torch.long, device=coords.device)
        keys = self.keys
        query = linear_keys(coords.clamp(min=0), self.resolution)
        pos = torch.searchsorted(keys, query).clamp(max=keys.shape[0] - 1)
        found = inside & (keys[pos] == query)
        return torch.where(found, pos, torch.full_like(pos, -1))

    def coarsen(self, factor: int) -> tuple[Tensor, Tensor]:
        """Parent cells at ``resolution // factor``: (coords ``[Mp, 4]`` sorted, parent row of
        every cell ``[M]``). Coarse occupancy is exactly the integer division of fine cells."""
        if self.resolution % factor:
            raise ValueError(f"resolution {self.resolution} is not divisible by {factor}")
        coarse = torch.cat([self.coords[:, :1], self.coords[:, 1:] // factor], dim=1)
        keys, inverse = torch.unique(linear_keys(coarse, self.resolution // factor), return_inverse=True)
        return keys_to_coords(keys, self.resolution // factor), inverse

    def parents(self, factor: int) -> tuple[SparseTensor, Tensor]:
        """The parent cells at ``resolution // factor`` as a tensor with no feature channels
        (``[Mp, 0]``; its own ``cell_cache``) and the parent row of every cell ``[M]``: :meth:`coarsen`
        on the first call (one host sync), then read from ``cell_cache`` (where a plan puts them)."""
        key = parents_key(factor)
        if key not in self.cell_cache:
            coords, parent = self.coarsen(factor)  # (Mp, 4), (M,)
            empty = self.feats.new_zeros(coords.shape[0], 0)
            coarse = SparseTensor(coords, empty, self.resolution // factor, self.batch_size)
            self.cell_cache[key] = coarse, parent
        return self.cell_cache[key]
