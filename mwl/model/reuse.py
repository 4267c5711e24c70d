"""The vertex pointer (ours, off by default: ``ModelConfig.vertex_pointer``): a row may reuse a
vertex that an earlier row wrote by pointing at that row, instead of naming its cell anew.

MeshWeaver names every vertex by its cells, level by level, so a ring row that should close a
face onto a vertex written hundreds of rows before must hit that vertex's exact cells; a miss of
one cell leaves a seam (docs/learning.md). The pointer lets the row pick the earlier row itself,
after pointer-generator networks (See et al., 2017) and PolyGen's face model, which points at the
vertices it generated (Nash et al., 2020). At every level ``l`` the head's class distribution
becomes the mixture

    p(c) = (1 - g) * p_head(c) + g * sum over earlier vertex rows s of class c of a(s)

with a gate ``g = sigmoid(w . h)`` from the row's level-``l`` hidden state and ``a`` a softmax
over the earlier vertex rows whose cells above level ``l`` are the row's own (at level 0 every
earlier vertex row), scored by ``query(h_l) . key(row s)``, plus with ``pointer_recency`` a
learned bias per level and power of two of the gap ``t - s`` (rows back: the scores alone
say nothing of distance, docs/model.md). A row's key is the level-0 hidden
state at the position that reads it, so training (all rows at once) and generation (one row a
step, keys kept) see the same keys. The mixture is a distribution over the same classes, so
the grammar, the scaffold and the guards mask it as they mask the head, the loss and DPO read
it as they read the head, and tokens and shards are unchanged. Its cost is one score per pair
of rows and level: O(T^2) time and memory per sequence in training (docs/model.md).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mwl.model.grid import Grid

GATE_BIAS = -3.0
"""Initial gate logit: a new pointer starts at sigmoid(-3) = 5 % of the mass, so switching it on
over trained weights (``init_weights``) starts near the trained model's distribution."""
RECENCY_BUCKETS = 16
"""Gap buckets of the recency bias: ``floor(log2(t - s))``, the last one holding every gap of
``2**15`` rows and more."""
RECENCY_GAIN = 20.0
"""The recency bias is read as ``RECENCY_GAIN * parameter``: AdamW moves a parameter by about
the learning rate a step, so an unscaled bias moved by at most ~0.15 over a 369-step fine-tune at
lr 6e-4 (measured: +-0.13, still growing); the gain lets it reach a few nats in as many steps."""
NO_MASS = -1e4
"""Log-mass of a class no candidate row names (finite: no NaN in the gradients)."""


class VertexPointer(nn.Module):
    """Per level a gate, a query and a key projection, and with ``recency`` a bias per gap
    bucket ``[n_levels, RECENCY_BUCKETS]`` (times :data:`RECENCY_GAIN`; zero at first: the
    scores alone; see the module docstring)."""

    def __init__(self, dim: int, n_levels: int, *, recency: bool = False) -> None:
        super().__init__()
        self.key_norm = nn.RMSNorm(dim)
        self.query_norm = nn.ModuleList(nn.RMSNorm(dim) for _ in range(n_levels))
        self.keys = nn.ModuleList(nn.Linear(dim, dim, bias=False) for _ in range(n_levels))
        self.queries = nn.ModuleList(nn.Linear(dim, dim, bias=False) for _ in range(n_levels))
        self.gates = nn.ModuleList(nn.Linear(dim, 1) for _ in range(n_levels))
        self.recency = nn.Parameter(torch.zeros(n_levels, RECENCY_BUCKETS)) if recency else None

    def reset_gates(self) -> None:
        """The gates' initial bias (:data:`GATE_BIAS`); the model's weight init zeroes biases."""
        for gate in self.gates:
            nn.init.constant_(gate.bias, GATE_BIAS)

    def row_keys(self, h0: Tensor) -> list[Tensor]:
        """Each level's keys ``[B, n, D]`` of the rows that the level-0 hidden states ``h0``
        ``[B, n, D]`` read (position ``p`` holds the key of the row that is its input)."""
        normed = self.key_norm(h0).float()
        return [key(normed) for key in self.keys]

    def log_mass(
        self,
        level: int,
        *,
        h: Tensor,
        keys: Tensor,
        valid: Tensor,
        classes: Tensor,
        gaps: Tensor,
        vocab: int,
    ) -> Tensor:
        """The pointer's log-probability of each class ``[B, n, V]`` (float32) for the hidden
        states ``h`` ``[B, n, D]`` against their sequence's candidate rows: ``keys`` ``[B, S, D]``,
        ``valid`` bool ``[B, n, S]`` (an earlier vertex row in the same cell above ``level``),
        ``classes`` ``[B, S]`` (each candidate's level-``level`` class) and ``gaps`` ``[n, S]``
        (rows from the candidate to the row, >= 1 where valid). One score per pair of rows, by
        batched matmul."""
        query = self.queries[level](self.query_norm[level](h).float())  # (B, n, D)
        scores = query @ keys.transpose(1, 2) * query.shape[-1] ** -0.5  # (B, n, S)
        if self.recency is not None:
            scores = scores + RECENCY_GAIN * self.recency[level][gap_bucket(gaps)]  # (n, S) over B
        return class_log_mass(scores, valid, classes[:, None].expand_as(scores), vocab)

    def combine(self, level: int, *, logits: Tensor, h: Tensor, log_mass: Tensor) -> Tensor:
        """The mixture's log-probabilities ``[N, V]`` (float32) of head logits ``[N, V]``, hidden
        rows ``h`` ``[N, D]`` (the gate's input) and the pointer's :meth:`log_mass` ``[N, V]``.
        A row without candidates keeps the head's distribution: its pointer part has no mass,
        which the softmax of the loss or the sampler renormalises away."""
        gate = self.gates[level](h.float())  # (N, 1)
        head = torch.log_softmax(logits.float(), -1)
        return torch.logaddexp(F.logsigmoid(-gate) + head, F.logsigmoid(gate) + log_mass)


def class_log_mass(scores: Tensor, valid: Tensor, classes: Tensor, vocab: int) -> Tensor:
    """``log sum_{s valid, class s = c} softmax_s(scores)`` ``[..., V]`` of candidate scores
    ``[..., S]`` over the valid candidates, per class (:data:`NO_MASS` where none)."""
    masked = scores.masked_fill(~valid, NO_MASS)
    top = masked.amax(-1, keepdim=True).detach()  # (..., 1)
    weight = torch.exp(masked - top) * valid  # (..., S)
    mass = weight.new_zeros(*weight.shape[:-1], vocab).scatter_add(-1, classes.clamp(0, vocab - 1), weight)
    total = mass.sum(-1, keepdim=True)
    found = mass > 0
    return torch.where(found, torch.log(torch.where(found, mass / total.clamp_min(1e-30), 1.0)), NO_MASS)


def gap_bucket(gaps: Tensor) -> Tensor:
    """The recency bucket ``floor(log2(gap))`` ``[...]`` of row gaps ``[...]`` (a gap below 1,
    never a candidate, falls in bucket 0)."""
    return torch.log2(gaps.clamp(min=1).float()).floor().long().clamp(max=RECENCY_BUCKETS - 1)


def row_classes(grid: Grid, rows: Tensor, level: int) -> Tensor:
    """Level-``level`` class ``[...]`` that reusing each row of ``rows`` ``[..., n_levels]``
    writes: the ring id of its cell at level 0 (a center id folds onto its cell), its level
    index above (meaningless for non-vertex rows, which are never candidates)."""
    if level == 0:
        return rows[..., 0].clamp(min=0) % grid.cells0
    return rows[..., level].clamp(min=0)


def prefix_code(grid: Grid, rows: Tensor, level: int) -> Tensor:
    """One integer ``[...]`` per row of ``rows`` ``[..., n_levels]`` naming its cell at level
    ``level - 1`` (zero at level 0): two rows may share a level-``level`` class only where these
    agree."""
    if level == 0:
        return torch.zeros(rows.shape[:-1], dtype=torch.long, device=rows.device)
    return cell_code(grid, grid.cells(rows, upto=level)[level - 1], level)


def cell_code(grid: Grid, cell: Tensor, level: int) -> Tensor:
    """:func:`prefix_code` of a row from its cell ``[..., 3]`` at level ``level - 1``."""
    if level == 0:
        return torch.zeros(cell.shape[:-1], dtype=torch.long, device=cell.device)
    r = grid.resolutions[level - 1]
    return (cell[..., 0] * r + cell[..., 1]) * r + cell[..., 2]


def candidate_log_mass(
    pointer: VertexPointer,
    grid: Grid,
    *,
    level: int,
    h: Tensor,
    keys: Tensor,
    written: Tensor,
    code: Tensor,
    gaps: Tensor,
    earlier: Tensor | None = None,
) -> Tensor:
    """The pointer's class log-probabilities ``[B, n, V_level]`` for the hidden states ``h``
    ``[B, n, D]`` against the rows ``written`` ``[B, S, n_levels]`` (their keys ``[B, S, D]``,
    ``gaps`` ``[n, S]`` rows back from each row). The one rule of what a row may point at: the
    vertex rows whose cell above ``level`` is the one the row is in (``code`` ``[B, n]``,
    :func:`prefix_code`), and with ``earlier`` (bool ``[n, S]``) only those."""
    written_code = prefix_code(grid, written, level)  # (B, S)
    valid = grid.is_vertex(written[..., 0])[:, None] & (
        code[:, :, None] == written_code[:, None]
    )  # (B, n, S)
    if earlier is not None:
        valid = valid & earlier
    classes = row_classes(grid, written, level)  # (B, S)
    vocab = grid.vocab_sizes[level]
    return pointer.log_mass(level, h=h, keys=keys, valid=valid, classes=classes, gaps=gaps, vocab=vocab)


def teacher_log_mass(
    pointer: VertexPointer, grid: Grid, *, level: int, h: Tensor, keys: Tensor, tokens: Tensor
) -> Tensor:
    """The pointer's class log-probabilities ``[B, T, V_level]`` of every row of ``tokens``
    ``[B, T, n_levels]`` under teacher forcing: ``h`` ``[B, T, D]`` are the level's hidden states
    that predict each row, ``keys`` ``[B, T - 1, D]`` those of rows ``0 .. T - 2``. Row ``t``'s
    candidates are the vertex rows ``s < t`` in the cell of row ``t``'s target above ``level``."""
    t = tokens.shape[1]
    positions = torch.arange(t, device=tokens.device)
    gaps = positions[:, None] - positions[None, : t - 1]  # (T, S): t - s
    earlier = gaps > 0
    return candidate_log_mass(
        pointer,
        grid,
        level=level,
        h=h,
        keys=keys,
        written=tokens[:, : t - 1],
        code=prefix_code(grid, tokens, level),
        gaps=gaps,
        earlier=earlier,
    )


class WrittenKeys:
    """Generation's pointer state: every level's keys ``[B, max_steps, D]`` of the rows written so
    far, filled one row a step (the key of row ``t - 1`` comes with row ``t``'s level-0 hidden
    state), read against the rows themselves (the sampler's ``tokens``)."""

    def __init__(self, pointer: VertexPointer, *, batch: int, max_steps: int, device: torch.device) -> None:
        self.pointer = pointer
        self.keys = [torch.zeros(batch, max_steps, key.out_features, device=device) for key in pointer.keys]

    def add(self, step: int, h0: Tensor) -> None:
        """Keep the keys of row ``step - 1``, read by the level-0 hidden state ``h0`` ``[B, D]`` of
        row ``step``."""
        if step == 0:
            return
        for keys, key in zip(self.keys, self.pointer.row_keys(h0[:, None]), strict=True):
            keys[:, step - 1] = key[:, 0]

    def mix(
        self, grid: Grid, *, level: int, step: int, logits: Tensor, h: Tensor, tokens: Tensor, parent: Tensor
    ) -> Tensor:
        """Row ``step``'s mixture ``[B, V]`` at ``level`` of head logits ``[B, V]`` and hidden
        states ``[B, D]``; ``tokens`` ``[B, >= step, n_levels]`` the rows so far, ``parent``
        ``[B, 3]`` the row's chosen cell at level ``level - 1``. Without earlier rows the pointer
        has no mass (as in training)."""
        if step == 0:
            log_mass = torch.full(logits.shape, NO_MASS, device=logits.device)
            return self.pointer.combine(level, logits=logits, h=h, log_mass=log_mass)
        log_mass = candidate_log_mass(
            self.pointer,
            grid,
            level=level,
            h=h[:, None],
            keys=self.keys[level][:, :step],
            written=tokens[:, :step],
            code=cell_code(grid, parent, level)[:, None],
            gaps=step - torch.arange(step, device=logits.device)[None],  # (1, S)
        )[:, 0]  # (B, V)
        return self.pointer.combine(level, logits=logits, h=h, log_mass=log_mass)
