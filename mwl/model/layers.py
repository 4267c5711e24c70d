"""Transformer building blocks shared by the encoders and the decoder (LLaMA style):
RMSNorm, rotary position embedding, SwiGLU MLP, self-attention with a KV cache,
cross-attention over padded or packed feature groups, Fourier features of coordinates."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mwl.sparse.packed import PackedGroups, packed_attention


def fourier_features(u: Tensor, n_freqs: int) -> Tensor:
    """``[..., d]`` coordinates in about [0, 1] -> ``[..., 2 d n_freqs]`` float32 sin/cos features.

    Always float32, whatever ``u``'s dtype: the highest angle is ``2^(n_freqs - 1) pi u``, and in
    bf16 (8 significant bits) its rounding alone moves the sin/cos by up to ~0.8 at 8 frequencies
    on a 128^3 grid. None of these ops is one that autocast casts, so the features stay float32
    up to the Linear that reads them (which autocast casts like any other Linear)."""
    u = u.float()
    freqs = (2.0 ** torch.arange(n_freqs, device=u.device, dtype=torch.float32)) * math.pi  # (n_freqs,)
    angles = (u[..., None] * freqs).flatten(-2)  # (..., d * n_freqs)
    return torch.cat([angles.sin(), angles.cos()], dim=-1)


def cell_coordinates(cells: Tensor, resolution: int) -> Tensor:
    """Integer cell indices ``[..., d]`` of a ``resolution``^d grid -> their centers ``[..., d]``
    in (0, 1), in float32 (``(c + 0.5) / resolution``): the input of :func:`fourier_features` in
    the sparse-voxel encoder. Not in the features' dtype: bf16 cannot hold ``(c + 0.5) / 128``."""
    return (cells.float() + 0.5) / resolution


def positional_feature_error(resolution: int, n_freqs: int, device: str | torch.device = "cpu") -> float:
    """Largest absolute difference between the sparse-voxel encoder's positional features computed
    under bf16 autocast and in float32, over every cell index ``0 .. resolution - 1`` of each axis
    (the features of one axis do not depend on the others, so the diagonal cells cover them all).
    What a precision benchmark reports: about 0 when the features stay float32 under autocast."""
    device = torch.device(device)
    cells = torch.arange(resolution, device=device)[:, None].expand(-1, 3)  # (R, 3)
    reference = fourier_features(cell_coordinates(cells, resolution), n_freqs)  # (R, 6 n_freqs)
    with torch.autocast(device.type, dtype=torch.bfloat16):
        mixed = fourier_features(cell_coordinates(cells, resolution), n_freqs)
    return (mixed.float() - reference).abs().max().item()


def rope_tables(positions: Tensor, head_dim: int, base: float) -> tuple[Tensor, Tensor]:
    """cos and sin tables ``[n, head_dim / 2]`` for integer ``positions`` ``[n]``."""
    inv = base ** (-torch.arange(0, head_dim, 2, device=positions.device, dtype=torch.float32) / head_dim)
    angles = positions.float()[:, None] * inv[None, :]  # (n, hd/2)
    return angles.cos(), angles.sin()


def apply_rope(x: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """Rotate channel pairs of ``x`` ``[B, H, n, hd]`` by the position angles."""
    x1, x2 = x.float().unflatten(-1, (-1, 2)).unbind(-1)  # (B, H, n, hd/2) each
    out = torch.stack([x1 * cos - x2 * sin, x1 * sin + x2 * cos], dim=-1).flatten(-2)
    return out.type_as(x)


class SwiGLU(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.gate_up = nn.Linear(dim, 2 * hidden, bias=False)
        self.down = nn.Linear(hidden, dim, bias=False)

    def forward(self, x: Tensor) -> Tensor:
        gate, up = self.gate_up(x).chunk(2, dim=-1)
        return self.down(F.silu(gate) * up)


class KVCache:
    """Keys and values of one self-attention layer, ``[B, H, capacity, hd]``, allocated on the
    first append with that call's dtype (so it follows autocast)."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self.k: Tensor | None = None
        self.v: Tensor | None = None
        self.length = 0

    def append(self, k: Tensor, v: Tensor) -> tuple[Tensor, Tensor]:
        """Store ``[B, H, n, hd]`` new keys/values; return all keys/values so far."""
        if self.k is None:
            shape = (*k.shape[:2], self.capacity, k.shape[3])
            self.k, self.v = k.new_zeros(shape), v.new_zeros(shape)
        n = k.shape[2]
        self.k[:, :, self.length : self.length + n] = k
        self.v[:, :, self.length : self.length + n] = v
        self.length += n
        return self.k[:, :, : self.length], self.v[:, :, : self.length]


class SelfAttention(nn.Module):
    """Multi-head self-attention; causal with RoPE in the decoder, full without in encoders."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"dim {dim} is not divisible by heads {heads}")
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim, bias=False)
        self.proj = nn.Linear(dim, dim, bias=False)

    def forward(
        self,
        x: Tensor,
        rope: tuple[Tensor, Tensor] | None = None,
        causal: bool = False,
        cache: KVCache | None = None,
    ) -> Tensor:
        b, n, c = x.shape
        q, k, v = (
            self.qkv(x).view(b, n, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        )  # (B, H, n, hd)
        if rope is not None:
            q, k = apply_rope(q, *rope), apply_rope(k, *rope)
        past = 0
        if cache is not None:
            past = cache.length
            k, v = cache.append(k, v)  # (B, H, past + n, hd)
        mask = None
        if causal and n > 1 and past > 0:
            rows = torch.arange(n, device=x.device)[:, None] + past
            mask = rows >= torch.arange(past + n, device=x.device)[None, :]  # (n, past + n)
        is_causal = causal and n > 1 and past == 0
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, is_causal=is_causal)  # (B, H, n, hd)
        return self.proj(out.transpose(1, 2).reshape(b, n, c))


class Block(nn.Module):
    """Pre-norm transformer block: ``x + attn(norm(x))``, then ``x + mlp(norm(x))``."""

    def __init__(self, dim: int, heads: int, mlp_hidden: int) -> None:
        super().__init__()
        self.norm1 = nn.RMSNorm(dim)
        self.attn = SelfAttention(dim, heads)
        self.norm2 = nn.RMSNorm(dim)
        self.mlp = SwiGLU(dim, mlp_hidden)

    def forward(
        self,
        x: Tensor,
        rope: tuple[Tensor, Tensor] | None = None,
        causal: bool = False,
        cache: KVCache | None = None,
    ) -> Tensor:
        x = x + self.attn(self.norm1(x), rope, causal, cache)
        return x + self.mlp(self.norm2(x))


class CrossAttention(nn.Module):
    """Queries attend to groups of feature rows (one group per query set), padded
    (:meth:`forward`) or packed (:meth:`forward_packed`, :mod:`mwl.sparse.packed`).

    Keys/values are projected once per feature row (:meth:`project`). With ``null_slot``
    every group also holds a learned null row (:meth:`with_null`), so a query whose
    group is empty (e.g. an unoccupied parent cell) still gets a well-defined output.
    """

    def __init__(self, dim: int, feat_dim: int, heads: int, null_slot: bool = True) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"dim {dim} is not divisible by heads {heads}")
        self.heads = heads
        self.q = nn.Linear(dim, dim, bias=False)
        self.kv = nn.Linear(feat_dim, 2 * dim, bias=False)
        self.proj = nn.Linear(dim, dim, bias=False)
        self.null = nn.Parameter(torch.zeros(feat_dim)) if null_slot else None

    def with_null(self, feats: Tensor) -> Tensor:
        """Feature rows ``[M, C]`` plus the null slot as row ``M``: ``[M + 1, C]``."""
        return torch.cat([feats, self.null[None].to(feats.dtype)], dim=0)

    def project(self, feats: Tensor) -> Tensor:
        """Keys and values of feature rows ``[..., C]`` -> ``[..., 2, H, hd]``."""
        kv = self.kv(feats)
        return kv.unflatten(-1, (2, self.heads, -1))

    def forward(self, x: Tensor, kv: Tensor, mask: Tensor) -> Tensor:
        """``x`` ``[G, Q, D]`` queries, ``kv`` ``[G, S, 2, H, hd]``, ``mask`` ``[G, S]`` valid slots."""
        g, nq, d = x.shape
        q = self.q(x).view(g, nq, self.heads, -1).transpose(1, 2)  # (G, H, Q, hd)
        k, v = kv.permute(2, 0, 3, 1, 4)  # (G, H, S, hd) each
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask[:, None, None, :])  # (G, H, Q, hd)
        return self.proj(out.transpose(1, 2).reshape(g, nq, d))

    def forward_packed(self, x: Tensor, kv: Tensor, queries: PackedGroups, slots: PackedGroups) -> Tensor:
        """``x`` ``[N, D]`` queries packed by ``queries``, ``kv`` ``[T, 2, H, hd]`` packed by ``slots``
        (same groups, in the same order) -> ``[N, D]``: :meth:`forward` without padding or mask."""
        n, d = x.shape
        q = self.q(x).view(n, self.heads, -1)  # (N, H, hd)
        k, v = kv.unbind(1)  # (T, H, hd) each
        out = packed_attention(q, k, v, queries, slots)  # (N, H, hd)
        return self.proj(out.reshape(n, d))
