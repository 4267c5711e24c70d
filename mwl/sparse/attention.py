"""Shifted-window sparse self-attention (Swin-style windows over occupied voxels).

Cells are grouped into cubic windows of ``window`` cells per axis (offset by
``window // 2`` in shifted layers so information crosses window borders), each
window's cells are attended with ``scaled_dot_product_attention``, in one of two layouts
(:mod:`mwl.sparse.packed`): padded to the largest window under a key-padding mask (the CPU
path), or packed back to back as nested jagged tensors (the CUDA path: no padded slots, no
mask, so SDPA's fused kernels run).

The window partition depends on the cells, the window and the shift alone, never on the
features: :func:`window_partition` builds it once per cells and shift and keeps it in the
tensor's ``cell_cache``, so the blocks of one resolution share it and the host syncs that size
its tables happen once per forward, however deep the encoder. An encoder plans the partitions of
all its resolutions and shifts at once (:class:`mwl.sparse.SparsePlan`), which leaves one host
read for all of them.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mwl.sparse.packed import AttentionLayout, PackedGroups, packed_attention, use_packed
from mwl.sparse.tensor import SparseTensor, group_slots


@dataclass
class PaddedWindows:
    """The padded layout of a window partition: ``rows`` ``[G, n]`` the cell of every table slot
    (padding points at cell 0), ``mask`` ``[G, 1, 1, n]`` the real slots (SDPA's key mask), and
    ``slot`` ``[M]`` each cell's flat position in the table (reads the output back)."""

    rows: Tensor
    mask: Tensor
    slot: Tensor


def window_ids(coords: Tensor, resolution: int, window: int, shift: int) -> Tensor:
    """Cells ``[..., 4]`` ``[b, x, y, z]`` -> key ``[...]`` int64 of the window of edge ``window``
    offset by ``shift`` that holds each, ordered by (batch item, window position)."""
    per_axis = (resolution + shift + window - 1) // window
    w = (coords[..., 1:] + shift) // window  # (..., 3)
    return ((coords[..., 0] * per_axis + w[..., 0]) * per_axis + w[..., 1]) * per_axis + w[..., 2]


class WindowPartition:
    """Which cells share a window: dense window ids ``group`` ``[M]`` in ``[0, n_groups)`` (ordered
    by window position) with the window sizes ``counts`` ``[G]``, and the two attention layouts of
    it, each built on first use. ``sizes``: the smallest and largest window, when known.

    Host syncs when built from the cells (:meth:`of`): one for the window count (``torch.unique``),
    one for the padded table's width, two for the packed layout's smallest and largest window.
    Built by a :class:`mwl.sparse.SparsePlan`, which knows all of them: none.
    """

    def __init__(self, group: Tensor, counts: Tensor, sizes: tuple[int, int] | None = None) -> None:
        self.group = group  # (M,)
        self.counts = counts  # (G,)
        self.n_groups = counts.shape[0]
        self.sizes = sizes

    @classmethod
    def of(cls, x: SparseTensor, window: int, shift: int) -> WindowPartition:
        """The partition of ``x``'s cells into windows of edge ``window`` offset by ``shift``."""
        wid = window_ids(x.coords, x.resolution, window, shift)  # (M,)
        _, group, counts = torch.unique(wid, return_inverse=True, return_counts=True)
        return cls(group, counts)

    @cached_property
    def padded(self) -> PaddedWindows:
        """Every window padded to the largest (the ``group_table`` layout)."""
        width = None if self.sizes is None else self.sizes[1]
        table, slot = group_slots(self.group, self.n_groups, self.counts, width)  # (G, n), (M,)
        return PaddedWindows(table.clamp(min=0), (table >= 0)[:, None, None, :], slot)

    @cached_property
    def packed(self) -> PackedGroups:
        """The cells sorted by window, back to back (the ``pack_groups`` layout)."""
        return PackedGroups.from_counts(torch.argsort(self.group, stable=True), self.counts, self.sizes)


def partition_key(window: int, shift: int) -> tuple[type, int, int]:
    """The ``cell_cache`` key of the window partition for ``window`` and ``shift``."""
    return (WindowPartition, window, shift)


def window_partition(x: SparseTensor, window: int, shift: int) -> WindowPartition:
    """The window partition of ``x``'s cells, built on the first call for these cells, ``window``
    and ``shift`` (unless a plan put it there) and then read from ``x.cell_cache`` (shared by every
    ``x.replace``)."""
    key = partition_key(window, shift)
    partition = x.cell_cache.get(key)
    if partition is None:
        partition = x.cell_cache[key] = WindowPartition.of(x, window, shift)
    return partition


def window_groups(x: SparseTensor, window: int, shift: int) -> tuple[Tensor, int]:
    """Window id of every cell ``[M]`` (dense ids in ``[0, G)``) and the window count G."""
    partition = window_partition(x, window, shift)
    return partition.group, partition.n_groups


class SparseWindowAttention(nn.Module):
    """Multi-head self-attention among the occupied cells of each (optionally shifted) window.

    ``layout``: ``"padded"``, ``"packed"`` or ``"auto"`` (packed on CUDA, padded elsewhere);
    both compute the same attention (tests/sparse/test_packed_attention.py).
    """

    def __init__(
        self, dim: int, heads: int, window: int, shifted: bool, layout: AttentionLayout = "auto"
    ) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"dim {dim} is not divisible by heads {heads}")
        use_packed(layout, torch.device("cpu"))  # validates the name
        self.heads = heads
        self.window = window
        self.shift = window // 2 if shifted else 0
        self.layout = layout
        self.qkv = nn.Linear(dim, 3 * dim, bias=False)
        self.proj = nn.Linear(dim, dim, bias=False)

    def forward(self, x: SparseTensor) -> Tensor:
        """``x.feats`` ``[M, C]`` -> attended features ``[M, C]``."""
        m, c = x.feats.shape
        if m == 0:  # no cells, no windows
            return self.proj(x.feats)
        windows = window_partition(x, self.window, self.shift)
        qkv = self.qkv(x.feats).view(m, 3, self.heads, c // self.heads)  # (M, 3, H, hd)
        if use_packed(self.layout, x.feats.device):
            return self.proj(self._packed(qkv, windows.packed))
        padded = windows.padded
        qkv = qkv[padded.rows].permute(2, 0, 3, 1, 4)  # (3, G, H, n, hd)
        out = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2], attn_mask=padded.mask)  # (G, H, n, hd)
        out = out.transpose(1, 2).reshape(-1, c)  # (G * n, C) in table order
        return self.proj(out[padded.slot])  # (M, C)

    def _packed(self, qkv: Tensor, windows: PackedGroups) -> Tensor:
        """Attended rows ``[M, C]`` of projections ``qkv`` ``[M, 3, H, hd]``, packed by window."""
        m, _, heads, hd = qkv.shape
        q, k, v = qkv[windows.order].unbind(1)  # (M, H, hd) each, sorted by window
        out = packed_attention(q, k, v, windows, windows)  # (M, H, hd)
        rows = out.new_empty(m, heads, hd)
        rows[windows.order] = out
        return rows.view(m, heads * hd)
