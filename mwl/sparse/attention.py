"""Shifted-window sparse self-attention (Swin-style windows over occupied voxels).

Cells are grouped into cubic windows of ``window`` cells per axis (offset by
``window // 2`` in shifted layers so information crosses window borders), each
window's cells are attended with ``scaled_dot_product_attention``, in one of two layouts
(:mod:`mwl.sparse.packed`): padded to the largest window under a key-padding mask (the CPU
path), or packed back to back as nested jagged tensors (the CUDA path: no padded slots, no
mask, so SDPA's fused kernels run).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mwl.sparse.packed import AttentionLayout, pack_groups, packed_attention, use_packed
from mwl.sparse.tensor import SparseTensor, group_table


def window_groups(x: SparseTensor, window: int, shift: int) -> tuple[Tensor, int]:
    """Window id of every cell ``[M]`` (dense ids in ``[0, G)``) and the window count G."""
    per_axis = (x.resolution + shift + window - 1) // window
    w = (x.coords[:, 1:] + shift) // window  # (M, 3)
    wid = ((x.coords[:, 0] * per_axis + w[:, 0]) * per_axis + w[:, 1]) * per_axis + w[:, 2]
    unique, inverse = torch.unique(wid, return_inverse=True)
    return inverse, unique.shape[0]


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
        group, n_groups = window_groups(x, self.window, self.shift)
        if use_packed(self.layout, x.feats.device):
            return self.proj(self._packed(x.feats, group, n_groups))
        table = group_table(group, n_groups)  # (G, n)
        valid = table >= 0  # (G, n)
        qkv = self.qkv(x.feats).view(m, 3, self.heads, c // self.heads)  # (M, 3, H, hd)
        qkv = qkv[table.clamp(min=0)].permute(2, 0, 3, 1, 4)  # (3, G, H, n, hd)
        mask = valid[:, None, None, :]  # (G, 1, 1, n)
        out = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2], attn_mask=mask)  # (G, H, n, hd)
        out = out.transpose(1, 2).reshape(n_groups, -1, c)  # (G, n, C)
        rows = out.new_empty(m, c)
        rows[table[valid]] = out[valid]
        return self.proj(rows)

    def _packed(self, feats: Tensor, group: Tensor, n_groups: int) -> Tensor:
        """Attended rows ``[M, C]`` of ``feats`` ``[M, C]`` in windows ``group`` ``[M]``, packed."""
        m, c = feats.shape
        windows = pack_groups(group, n_groups)
        qkv = self.qkv(feats).view(m, 3, self.heads, c // self.heads)  # (M, 3, H, hd)
        q, k, v = qkv[windows.order].unbind(1)  # (M, H, hd) each, sorted by window
        out = packed_attention(q, k, v, windows, windows)  # (M, H, hd)
        rows = out.new_empty(m, self.heads, c // self.heads)
        rows[windows.order] = out
        return rows.view(m, c)
