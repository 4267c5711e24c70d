"""The hierarchical next-vertex decoder (paper §3.3, docs/model.md).

One LLaMA-style causal stack per partition level. Level 0 reads vertex embeddings;
level l + 1 reads ``proj(concat(hidden_l, embed(choice_l)))``. Each level's head
cross-attends to F[l] (for l > 0 only to the occupied cells inside the parent cell the
previous levels chose) and ends in a linear layer over that level's vocabulary.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from mwl.model.config import ModelConfig
from mwl.model.grid import Grid
from mwl.model.groups import HeadGroups
from mwl.model.layers import Block, CrossAttention, KVCache, rope_tables
from mwl.sparse import PackedGroups, SparseTensor

START, BOS_ROW, END_ROW = 0, 1, 2  # rows of VertexEmbedding.special


class VertexEmbedding(nn.Module):
    """Decoder input of a token row ``[n_levels]``.

    ``vertex_repr = "voxel"``: concat of F[l] at the vertex's level-l cell (a learned
    per-level vector where the cell is not occupied), projected; ``"vocab"``: concat of
    static per-level embeddings. BOS/EOS/PAD rows and the sequence start have learned
    vectors; with ``center_vocab`` patch centers add a learned role vector.
    """

    def __init__(self, config: ModelConfig, grid: Grid) -> None:
        super().__init__()
        self.grid = grid
        self.voxel = config.vertex_repr == "voxel"
        self.special = nn.Embedding(3, config.dim)
        if self.voxel:
            self.empty = nn.Parameter(torch.zeros(grid.n_levels, config.encoder_dim))
            self.proj = nn.Linear(grid.n_levels * config.encoder_dim, config.dim)
        else:
            sizes = (grid.vocab_sizes[0] - 1,) + grid.vocab_sizes[1:]  # level 0: vertex (+ center) ids
            self.tables = nn.ModuleList(nn.Embedding(n, config.dim) for n in sizes)
            self.proj = nn.Linear(grid.n_levels * config.dim, config.dim)
        self.center = nn.Parameter(torch.zeros(config.dim)) if grid.center_vocab else None

    def start(self, batch: int) -> Tensor:
        """The input that predicts the first row: ``[B, 1, dim]``."""
        return self.special.weight[START].expand(batch, 1, -1)

    def forward(self, rows: Tensor, batch: Tensor, feats: list[SparseTensor]) -> Tensor:
        """``rows`` ``[N, n_levels]``, ``batch`` ``[N]`` -> ``[N, dim]``."""
        tok0 = rows[:, 0]
        vertex = self.grid.is_vertex(tok0)  # (N,)
        if self.voxel:
            parts = []
            for lv, xyz in enumerate(self.grid.cells(rows)):
                idx = feats[lv].lookup(torch.cat([batch[:, None], xyz], dim=1))  # (N,)
                found = feats[lv].feats[idx.clamp(min=0)]  # (N, C)
                parts.append(torch.where((idx >= 0)[:, None], found, self.empty[lv].to(found.dtype)))
        else:
            safe = torch.where(vertex[:, None], rows, 0).clamp(min=0)
            parts = [table(safe[:, lv]) for lv, table in enumerate(self.tables)]
        x = self.proj(torch.cat(parts, dim=-1))  # (N, dim)
        if self.center is not None:
            x = x + self.grid.is_center(tok0)[:, None] * self.center
        bos = tok0 == self.grid.bos if self.grid.bos is not None else torch.zeros_like(vertex)
        special = self.special(torch.where(bos, BOS_ROW, END_ROW))  # (N, dim)
        return torch.where(vertex[:, None], x, special)


class LevelHead(nn.Module):
    """``hidden -> [+ cross-attention to F[l]] -> logits over vocab_sizes[l]``.

    With ``pointer`` the head also scores each candidate cell by the dot product of a
    query from the hidden row and a key from that cell's voxel feature (added to the
    linear logit of the cell's class): the voxel features that describe the surface
    then also name the cells to pick, instead of a table learned per class.
    """

    def __init__(
        self, *, dim: int, feat_dim: int, heads: int, vocab: int, cross_attention: bool, pointer: bool = False
    ) -> None:
        super().__init__()
        self.cross = CrossAttention(dim, feat_dim, heads) if cross_attention else None
        self.norm_q = nn.RMSNorm(dim) if cross_attention else None
        self.norm = nn.RMSNorm(dim)
        self.out = nn.Linear(dim, vocab, bias=False)
        self.pointer = nn.Linear(dim, dim, bias=False) if pointer else None
        self.keys = nn.Linear(feat_dim, dim, bias=False) if pointer else None

    def pointer_query(self, h: Tensor, context: Tensor | None) -> Tensor:
        """Pointer queries ``[N, dim]`` of hidden rows plus their cross-attention context."""
        return self.pointer(self.norm(h if context is None else h + context))

    def pointer_keys(self, feats: Tensor) -> Tensor:
        """Pointer keys ``[M, dim]`` of voxel feature rows ``[M, C]``."""
        return self.keys(feats)

    def logits(
        self, h: Tensor, groups: HeadGroups, context: Tensor | None, *, key_cache: Tensor | None = None
    ) -> Tensor:
        """Logits ``[N, V]`` of hidden rows ``h`` ``[N, dim]`` plus their cross-attention context,
        grouped by ``groups``. With the pointer each candidate cell of a row's group adds the
        scaled dot product of the row's pointer query and the cell's key to the logit of its class
        (with center_vocab at level 0 also to its center id, which points at the same cell).
        ``key_cache``: the keys ``[M, dim]`` of the level's feature rows (:meth:`pointer_keys`)
        projected once, else projected here."""
        logits = self(h, context)  # (N, V)
        if self.pointer is None:
            return logits
        feats = groups.voxels.feats[groups.level].feats  # (M, C)
        keys = (self.pointer_keys(feats) if key_cache is None else key_cache)[groups.slots]  # (U, S - 1, dim)
        query = self.pointer_query(h, context)[groups.rows.queries.clamp(min=0)]  # (U, Q, dim)
        scores = torch.einsum("uqd,usd->uqs", query, keys) * query.shape[-1] ** -0.5
        scores = groups.rows.flat(scores)  # (N, S - 1) in grouped order
        columns = groups.columns  # (N, S - 1) or (N, 2 (S - 1)), V for an empty slot
        if columns.shape[1] != scores.shape[1]:
            scores = torch.cat([scores, scores], dim=1)
        vocab = logits.shape[1]
        pointer = logits.new_zeros(logits.shape[0], vocab + 1)  # column V: the empty slots
        pointer[groups.order] = pointer[groups.order].scatter(1, columns, scores.to(logits.dtype))
        return logits + pointer[:, :vocab]

    def attend(self, h: Tensor, kv: Tensor, mask: Tensor) -> Tensor:
        """Cross-attention context of grouped queries ``[G, Q, dim]`` (``kv`` ``[G, S, 2, H, hd]``,
        ``mask`` ``[G, S]``) -> ``[G, Q, dim]``."""
        return self.cross(self.norm_q(h), kv, mask)

    def attend_packed(self, h: Tensor, kv: Tensor, queries: PackedGroups, slots: PackedGroups) -> Tensor:
        """:meth:`attend` on packed rows: queries ``[N, dim]`` packed by ``queries``, ``kv``
        ``[T, 2, H, hd]`` packed by ``slots`` -> ``[N, dim]``."""
        return self.cross.forward_packed(self.norm_q(h), kv, queries, slots)

    def forward(self, h: Tensor, context: Tensor | None = None) -> Tensor:
        """Logits ``[..., V]`` of hidden rows ``[..., dim]`` plus their cross-attention context."""
        if context is not None:
            h = h + context
        return self.out(self.norm(h))


class Decoder(nn.Module):
    """Per-level causal stacks, level-to-level input projections and the level heads."""

    def __init__(self, config: ModelConfig, grid: Grid) -> None:
        super().__init__()
        d = config.dim
        self.heads_n = config.heads
        self.rope_base = config.rope_base
        self.checkpointing = config.grad_checkpointing
        hidden = config.mlp_hidden(d)
        self.levels = nn.ModuleList(
            nn.ModuleList(Block(d, config.heads, hidden) for _ in range(n)) for n in config.layers
        )
        # Level l's choice (index V_l = none: condition tokens, BOS/EOS rows) feeds level l + 1.
        self.choice = nn.ModuleList(nn.Embedding(v + 1, d) for v in grid.vocab_sizes[:-1])
        self.level_in = nn.ModuleList(nn.Linear(2 * d, d, bias=False) for _ in grid.vocab_sizes[1:])
        self.heads = nn.ModuleList(
            LevelHead(
                dim=d,
                feat_dim=config.encoder_dim,
                heads=config.heads,
                vocab=v,
                cross_attention=config.cross_attention,
                pointer=config.pointer_head,
            )
            for v in grid.vocab_sizes
        )

    def new_caches(self, capacity: int) -> list[list[KVCache]]:
        """Empty self-attention caches for every block of every level."""
        return [[KVCache(capacity) for _ in level] for level in self.levels]

    def run_level(self, level: int, x: Tensor, start: int = 0, caches: list[KVCache] | None = None) -> Tensor:
        """Level ``level``'s causal stack on positions ``start .. start + n``: ``[B, n, D] -> [B, n, D]``."""
        hd = x.shape[-1] // self.heads_n
        rope = rope_tables(torch.arange(start, start + x.shape[1], device=x.device), hd, self.rope_base)
        for i, block in enumerate(self.levels[level]):
            if caches is not None:
                x = block(x, rope, True, caches[i])
            elif self.checkpointing and torch.is_grad_enabled():
                x = checkpoint(block, x, rope, True, use_reentrant=False)
            else:
                x = block(x, rope, True)
        return x

    def cascade(
        self,
        x: Tensor,
        choose: Callable[[int, Tensor], Tensor],
        run: Callable[[int, Tensor], Tensor] | None = None,
    ) -> None:
        """The level cascade (paper §3.3), the one loop that training and sampling share.

        Level 0 reads ``x`` ``[B, n, D]``; level ``l``'s hidden states ``h_l`` ``[B, n, D]``
        go to ``choose(l, h_l)``, which returns that level's choices ``[B, n]`` (PAD = none:
        condition tokens, BOS/EOS rows); level ``l + 1`` reads ``next_input(l, h_l, choices)``.
        Teacher forcing passes a ``choose`` that scores ``h_l`` and returns the known tokens;
        sampling one that picks them. ``run(l, x)`` runs a level's stack (default
        :meth:`run_level` from position 0; sampling passes its cached one)."""
        run = run or self.run_level
        for level in range(len(self.levels)):
            h = run(level, x)
            choice = choose(level, h)
            if level + 1 < len(self.levels):
                x = self.next_input(level, h, choice)

    def next_input(self, level: int, h: Tensor, choice: Tensor) -> Tensor:
        """Input of level ``level + 1`` from level-``level`` hidden ``[B, n, D]`` and choices
        ``[B, n]`` (PAD = none)."""
        none = self.choice[level].num_embeddings - 1
        e = self.choice[level](torch.where(choice >= 0, choice, none))  # (B, n, D)
        return self.level_in[level](torch.cat([h, e], dim=-1))
