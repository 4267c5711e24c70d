"""The coverage bias (ours, off by default: ``ModelConfig.coverage_bias``): every candidate cell's
logit learns from how many vertices the rows so far wrote in that cell and next to it.

The learning model's samples leave seams where a row writes a new vertex one cell away from a
vertex a neighbouring patch wrote, lay a quarter of their faces on faces written before, and
never write a third of the surface (docs/posttraining.md). The decoder sees the rows so far only
through attention over their embeddings, so "a vertex already stands here" or "next to here" is
a fact it must infer from hundreds of rows. This module hands it that fact. At level ``l`` each of
the ``D_l^3`` candidate cells (the children of the row's cell at level ``l - 1``; at level 0 every
cell) is described by two counts over the earlier vertex rows at the level's resolution: the rows
in the cell itself (``own``) and in its 26 neighbours (``around``, across the parent cell's border
too). The two counts, bucketed by powers of two, pick one of ``BUCKETS**2`` biases that a linear
map of the row's hidden state gives, and the bias is added to the cell's logit (with center_vocab
also to its center id). The map starts at zero, so switching the bias on over trained weights
(``init_weights``) starts from the trained model's distribution. Tokens and shards are unchanged;
training (all rows at once, :func:`teacher_counts`) and generation (one row a step,
:func:`written_counts`) count with the same function, :func:`neighbourhood_counts`.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mwl.model.grid import Grid

BUCKETS = 6
"""Count buckets: 0, 1, 2-3, 4-7, 8-15 and 16 or more rows."""
PAIRS_PER_CHUNK = 1 << 22
"""Teacher forcing counts rows against earlier rows in chunks of at most this many pairs (the
``[n, T, 3]`` cell differences of a chunk: 100 MB at int64)."""


class CoverageBias(nn.Module):
    """Per level a linear map from the row's hidden state to the ``BUCKETS**2`` biases of the
    (own, around) count buckets; zero at first (:meth:`reset`)."""

    def __init__(self, dim: int, n_levels: int) -> None:
        super().__init__()
        self.maps = nn.ModuleList(nn.Linear(dim, BUCKETS * BUCKETS) for _ in range(n_levels))

    def reset(self) -> None:
        """Zero every map: the bias starts at nothing (the model's weight init draws them)."""
        for linear in self.maps:
            nn.init.zeros_(linear.weight)
            nn.init.zeros_(linear.bias)

    def forward(self, grid: Grid, *, level: int, logits: Tensor, h: Tensor, counts: Tensor) -> Tensor:
        """``logits`` ``[N, V_level]`` with each candidate cell's bias added, from the hidden rows
        ``h`` ``[N, D]`` and the counts ``[N, 2, D_level^3]`` (own, around) of
        :func:`neighbourhood_counts`. At level 0 the cells are the first ``D_0^3`` classes (and,
        with center_vocab, the center ids after them); BOS and EOS get no bias."""
        table = self.maps[level](h.float())  # (N, BUCKETS^2)
        combo = count_bucket(counts[:, 0]) * BUCKETS + count_bucket(counts[:, 1])  # (N, D^3)
        bias = table.gather(1, combo)  # (N, D^3)
        cells = bias.shape[1]
        parts = [logits[:, :cells].float() + bias]
        if level == 0 and grid.center_vocab:
            parts.append(logits[:, cells : 2 * cells].float() + bias)
        parts.append(logits[:, len(parts) * cells :].float())
        return torch.cat(parts, dim=1)


def count_bucket(count: Tensor) -> Tensor:
    """Bucket ``[...]`` of row counts ``[...]`` (float, whole numbers): 0 for none, else
    ``floor(log2(count)) + 1``, capped at ``BUCKETS - 1``."""
    bucket = torch.log2(count.clamp(min=1)).floor().long() + 1
    return torch.where(count > 0.5, bucket, 0).clamp(max=BUCKETS - 1)


def neighbourhood_counts(cells: Tensor, valid: Tensor, parent: Tensor, d: int) -> Tensor:
    """Counts ``[N, 2, d^3]`` (float): for each of the ``d^3`` children of each row's ``parent``
    cell ``[N, 3]`` (in :meth:`Grid.index` order), how many of the row's candidates ``cells``
    ``[N, S, 3]`` (cells at the children's resolution, counted where ``valid`` ``[N, S]``) lie in
    the child (``own``) and in its 26 neighbours (``around``). Candidates are counted in the
    ``(d + 2)^3`` block of the children and a border of one cell, then summed over each child's
    3x3x3 neighbourhood."""
    n = cells.shape[0]
    width = d + 2
    rel = cells - (parent * d - 1)[:, None]  # (N, S, 3) in the block where 0 <= rel < width
    inside = valid & ((rel >= 0) & (rel < width)).all(-1)  # (N, S)
    slot = (rel[..., 0] * width + rel[..., 1]) * width + rel[..., 2]
    slot = torch.where(inside, slot, width**3)  # one spare slot for everything outside
    block = torch.zeros(n, width**3 + 1, device=cells.device)
    block = block.scatter_add_(1, slot, inside.float())[:, : width**3].view(n, 1, width, width, width)
    box = torch.round(F.avg_pool3d(block, 3, stride=1) * 27)  # (N, 1, d, d, d) the 3x3x3 sums
    own = block[:, :, 1:-1, 1:-1, 1:-1]
    return torch.cat([own, box - own], dim=1).reshape(n, 2, d**3)


def teacher_counts(grid: Grid, *, level: int, tokens: Tensor, rows: Tensor) -> Tensor:
    """The counts ``[N, 2, D_level^3]`` of :func:`neighbourhood_counts` for the supervised rows
    ``rows`` ``[N, 2]`` (b, t) of ``tokens`` ``[B, T, n_levels]`` under teacher forcing: row ``t``
    counts the vertex rows ``s < t`` of its sequence, around the children of its target's cell at
    level ``level - 1``. Chunked so that no chunk holds more than :data:`PAIRS_PER_CHUNK` pairs."""
    t = tokens.shape[1]
    d = grid.partition[level]
    levels = grid.cells(tokens, upto=level + 1)  # per level (B, T, 3)
    cells = levels[level]
    vertex = grid.is_vertex(tokens[..., 0])  # (B, T)
    if level == 0:
        parent = rows.new_zeros(rows.shape[0], 3)
    else:
        parent = levels[level - 1][rows[:, 0], rows[:, 1]]  # (N, 3)
    positions = torch.arange(t, device=tokens.device)
    chunk = max(1, PAIRS_PER_CHUNK // max(t, 1))
    out = []
    for start in range(0, rows.shape[0], chunk):
        part = rows[start : start + chunk]
        valid = vertex[part[:, 0]] & (positions[None] < part[:, 1:2])  # (n, T)
        out.append(neighbourhood_counts(cells[part[:, 0]], valid, parent[start : start + chunk], d))
    if not out:
        return torch.zeros(0, 2, d**3, device=tokens.device)
    return torch.cat(out)


def written_counts(grid: Grid, *, level: int, written: Tensor, parent: Tensor) -> Tensor:
    """The counts ``[B, 2, D_level^3]`` of :func:`neighbourhood_counts` for the row each input
    writes next, from the rows written so far ``written`` ``[B, S, n_levels]`` (PAD where an
    input is done) and the row's chosen cell ``parent`` ``[B, 3]`` at level ``level - 1``
    (zeros at level 0)."""
    cells = grid.cells(written, upto=level + 1)[level]  # (B, S, 3)
    return neighbourhood_counts(cells, grid.is_vertex(written[..., 0]), parent, grid.partition[level])
