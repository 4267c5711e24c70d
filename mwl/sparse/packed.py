"""Attention over packed rows: variable-size groups without padding.

The padded layout (:func:`mwl.sparse.group_table`) pads every group to the largest one and
passes a key-padding mask to ``scaled_dot_product_attention``; a mask rules out SDPA's
flash kernels on CUDA and every padded slot costs memory and FLOPs. The packed layout
keeps the rows of all groups back to back, sorted by group, with ``offsets`` ``[G + 1]``
(group ``g`` is ``order[offsets[g]:offsets[g + 1]]``), and runs SDPA on nested jagged
tensors (``torch.nested.nested_tensor_from_jagged``): on CUDA that dispatches to the
flash / memory-efficient kernels with no padding and no mask, on CPU to the math kernel
(one matmul per group: slow, used by the tests to compare both layouts).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor

from mwl.sparse.tensor import group_counts

AttentionLayout = Literal["auto", "padded", "packed"]
LAYOUTS = ("auto", "padded", "packed")


def use_packed(layout: str, device: torch.device) -> bool:
    """Whether attention runs on packed rows: ``"packed"``, or ``"auto"`` on CUDA (the
    padded layout stays the CPU path: the math kernel of packed rows is slower there)."""
    if layout not in LAYOUTS:
        raise ValueError(f"attention layout must be one of {LAYOUTS}, got {layout!r}")
    return layout == "packed" or (layout == "auto" and device.type == "cuda")


@dataclass
class PackedGroups:
    """Rows of a grouping, sorted by group: ``order`` ``[N]`` (row indices, ascending within a
    group), ``offsets`` ``[G + 1]`` int64, and the smallest / largest group size."""

    order: Tensor
    offsets: Tensor
    min_len: int
    max_len: int

    @classmethod
    def from_counts(cls, order: Tensor, counts: Tensor, sizes: tuple[int, int] | None = None) -> PackedGroups:
        """Packed groups of ``order`` ``[N]`` (already grouped) with group sizes ``counts`` ``[G]``;
        the smallest and largest size are ``sizes`` when the caller knows them (a
        :class:`mwl.sparse.SparsePlan` reads them with the rest of its sizes), else read on the
        host here (two syncs)."""
        offsets = F.pad(torch.cumsum(counts, 0), (1, 0))  # (G + 1,)
        if sizes is not None:
            return cls(order, offsets, *sizes)
        if counts.numel() == 0:
            return cls(order, offsets, 0, 0)
        return cls(order, offsets, int(counts.min()), int(counts.max()))


def pack_groups(group: Tensor, n_groups: int) -> PackedGroups:
    """Group ids ``[N]`` in ``[0, G)`` -> the packed layout; the same rows as the padded
    ``group_table(group, n_groups)`` read row by row without its ``-1`` slots."""
    counts = group_counts(group, n_groups)  # (G,)
    order = torch.argsort(group, stable=True)  # (N,)
    return PackedGroups.from_counts(order, counts)


def _jagged(values: Tensor, groups: PackedGroups) -> Tensor:
    """Packed rows ``[T, H, hd]`` -> nested jagged ``[G, H, j, hd]`` (SDPA's layout)."""
    nested = torch.nested.nested_tensor_from_jagged(
        values.contiguous(), groups.offsets, min_seqlen=groups.min_len, max_seqlen=groups.max_len
    )
    return nested.transpose(1, 2)


def packed_attention(
    q: Tensor, k: Tensor, v: Tensor, q_groups: PackedGroups, kv_groups: PackedGroups
) -> Tensor:
    """Attention of each group's queries to the same group's keys, on packed rows.

    ``q`` ``[Tq, H, hd]`` packed by ``q_groups``, ``k`` / ``v`` ``[Tk, H, hd]`` packed by
    ``kv_groups`` (same group count) -> ``[Tq, H, hd]``, packed like ``q``. Groups must be
    non-empty for the fused CUDA kernels (an empty one sends SDPA to the math kernel).
    """
    out = F.scaled_dot_product_attention(_jagged(q, q_groups), _jagged(k, kv_groups), _jagged(v, kv_groups))
    return out.transpose(1, 2).values()  # (Tq, H, hd)
