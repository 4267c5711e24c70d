"""MeshWeaver: encoders + hierarchical decoder, the teacher-forced training forward with
subvolume pruning (paper §3.4), and the entry point of generation."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mwl.batch import MeshBatch
from mwl.model.config import ModelConfig
from mwl.model.decoder import Decoder, LevelHead, VertexEmbedding
from mwl.model.encoder import PointCloudEncoder, SparseVoxelEncoder
from mwl.model.generate import DEFAULT_SAMPLING, SamplingConfig
from mwl.model.grid import PAD, Grid, VoxelLevels, read_sizes
from mwl.pretrained import load_state, read_pretrained
from mwl.sparse import PackedGroups, SparseTensor, group_slots, use_packed
from mwl.sparse.tensor import group_counts


class MeshWeaver(nn.Module):
    """Point cloud + sparse voxels -> multi-level vertex tokens (see ``mwl.model`` docs)."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.grid = Grid(config.tokenizer())
        # Without VF, CA and the pointer head nothing reads voxel features; the scaffold only needs occupancy.
        needs_feats = config.vertex_repr == "voxel" or config.cross_attention or config.pointer_head
        self.voxel_encoder = SparseVoxelEncoder(config) if needs_feats else None
        self.point_encoder = PointCloudEncoder(config)
        self.embedding = VertexEmbedding(config, self.grid)
        self.decoder = Decoder(config, self.grid)
        self.apply(_init_weights)

    # ------------------------------------------------------------------ conditions
    @classmethod
    def from_pretrained(cls, source: str) -> MeshWeaver:
        """A model in eval mode from a folder written by ``mwl export``, a Hugging Face Hub repo id
        (needs ``huggingface_hub``) or a Lightning checkpoint; see :mod:`mwl.pretrained`."""
        pretrained = read_pretrained(source)
        model = cls(ModelConfig.from_dict(pretrained.model))
        load_state(model, pretrained)
        return model.eval()

    def encode(self, voxel_coords: Tensor, points: Tensor) -> tuple[VoxelLevels, Tensor]:
        """Voxel hierarchy with features F[l], and the global condition tokens ``[B, G, dim]``."""
        if self.voxel_encoder is not None:
            feats = self.voxel_encoder(voxel_coords, points)
        else:
            feats = occupancy_pyramid(voxel_coords, self.config.partition, points.shape[0], points)
        return VoxelLevels.build(feats, self.config.partition), self.point_encoder(points)

    def head_logits(
        self,
        level: int,
        h: Tensor,
        group: Tensor,
        voxels: VoxelLevels,
        kv_cache: Tensor | None = None,
        candidates: bool = False,
        anchors: tuple[Tensor, Tensor] | None = None,
        *,
        key_cache: Tensor | None = None,
        per_row: bool = False,
        group_sizes: Sequence[int] | None = None,
    ) -> Tensor | tuple[Tensor, Tensor]:
        """Level-``level`` logits ``[N, V_l]`` of hidden rows ``[N, D]`` whose cross-attention groups
        (batch item at level 0, parent cell above) are ``group`` ``[N]``.

        Rows of one group attend together to that group's feature rows only. ``kv_cache``
        (``[M_l + 1, 2, H, hd]``, from :meth:`project_kv`) skips re-projecting F[l]. With the
        pointer head every occupied cell of the group adds the score ``q . k(F[l][cell])`` to
        its class; ``key_cache`` (``[M_l, D]``, from :meth:`project_keys`) skips re-projecting
        the keys. With the locality bias it also adds a learned function of the cell's
        distances to the row's ``anchors``: fine cells ``[N, 2, 3]`` of the current patch center
        and of the previous vertex, with flags ``[N, 2]`` saying whether they exist yet (see
        :meth:`anchors`). ``candidates=True`` also returns the bool mask ``[N, V_l]`` of the
        classes the scaffold allows: occupied cells of the group, and BOS/EOS at level 0.
        ``per_row``: score every row as a group of its own (:meth:`QueryGroups.per_row`; what
        generation's one row per input asks for), with no host sync. Else the rows of a group
        attend together (:meth:`QueryGroups.of`), sized by ``group_sizes`` where the caller has
        read them (:meth:`supervised_rows` does for every level at once), else with one host sync.
        """
        head = self.decoder.heads[level]
        vocab = self.grid.vocab_sizes[level]
        if head.cross is None and head.pointer is None and not candidates:
            return head(h)
        if per_row:
            rows = QueryGroups.per_row(group)
        else:
            rows = QueryGroups.of(group, voxels.masks[level].sum(1), group_sizes)
        queries = rows.queries  # (U, Q)
        table, mask = voxels.tables[level][rows.groups], voxels.masks[level][rows.groups]  # (U, S)
        feats = voxels.feats[level].feats  # (M, C)
        context = None
        if head.cross is not None:
            context = self.cross_context(head, h, rows, table, mask, feats, kv_cache)
        logits = head(h, context)  # (N, V)
        if head.pointer is None and not candidates:
            return logits
        # Class column of every slot; the null slot and padding go to a dummy column V.
        m = feats.shape[0]
        live = mask[:, 1:]  # (U, S - 1)
        slots = table[:, 1:].clamp(max=m - 1)  # feature rows of the slots (padding on the last row, masked)
        column = torch.where(live, voxels.classes[level][slots], vocab)  # (U, S - 1)
        order = rows.flat(queries)  # (N,) query rows in grouped order
        column_q = rows.per_group(column)  # (N, S - 1)
        if level == 0 and self.grid.center_vocab:  # a center id points at the same cell
            center = torch.where(column_q < vocab, column_q + self.grid.center_offset, vocab)
            column_q = torch.cat([column_q, center], dim=1)
        if head.pointer is not None:
            keys = (head.pointer_keys(feats) if key_cache is None else key_cache)[slots]  # (U, S - 1, D)
            query = head.pointer_query(h, context)[queries.clamp(min=0)]  # (U, Q, D)
            scores = torch.einsum("uqd,usd->uqs", query, keys) * query.shape[-1] ** -0.5
            scores = rows.flat(scores)  # (N, S - 1)
            if head.locality is not None:
                if anchors is None:  # no patch state given: as before the first vertex
                    anchors = (
                        h.new_zeros(h.shape[0], 2, 3, dtype=torch.long),
                        h.new_zeros(h.shape[0], 2, dtype=torch.bool),
                    )
                cells = rows.per_group(voxels.feats[level].coords[slots, 1:])  # (N, S - 1, 3)
                position, present = anchors[0][order], anchors[1][order]  # (N, 2, 3), (N, 2)
                scale = self.grid.resolution // self.grid.resolutions[level]
                offset = (position[:, None].to(h.dtype) + 0.5) / scale - (cells[:, :, None].to(h.dtype) + 0.5)
                scores = scores + head.locality(offset.norm(dim=-1), present)  # (N, S - 1)
            if column_q.shape[1] != scores.shape[1]:
                scores = torch.cat([scores, scores], dim=1)
            pointer = logits.new_zeros(logits.shape[0], vocab + 1)
            pointer[order] = pointer[order].scatter(1, column_q, scores.to(logits.dtype))
            logits = logits + pointer[:, :vocab]
        if not candidates:
            return logits
        allowed = torch.zeros(logits.shape[0], vocab + 1, dtype=torch.bool, device=logits.device)
        allowed[order] = allowed[order].scatter(1, column_q, True)
        allowed = allowed[:, :vocab]
        if level == 0:
            allowed[:, self.grid.eos] = True
            if self.grid.bos is not None:
                allowed[:, self.grid.bos] = True
        return logits, allowed

    def cross_context(
        self,
        head: LevelHead,
        h: Tensor,
        rows: QueryGroups,
        table: Tensor,
        mask: Tensor,
        feats: Tensor,
        kv_cache: Tensor | None,
    ) -> Tensor:
        """Cross-attention context ``[N, D]`` of hidden rows ``h`` ``[N, D]`` grouped by ``rows``
        to their groups' feature rows ``table`` ``[U, S]`` (valid where ``mask``; column 0 the
        null slot) of ``feats`` ``[M, C]``, or of the projected ``kv_cache`` ``[M + 1, 2, H, hd]``.
        Padded or packed as ``config.attention`` says, the packed layout sized by ``rows``; rows
        grouped :meth:`QueryGroups.per_row` always padded (one query per group wastes no query
        slot, and the packed layout's group sizes would be host syncs)."""
        queries = rows.queries  # (U, Q)

        def keys_values(slot: Tensor) -> Tensor:
            """Projected keys and values ``[*slot.shape, 2, H, hd]`` of slot indices (0 = null)."""
            if kv_cache is not None:
                return kv_cache[slot]
            return head.cross.project(head.cross.with_null(feats)[slot])

        if use_packed(self.config.attention, h.device) and not rows.single:
            # (N,) rows by group
            packed_rows = PackedGroups.from_counts(
                rows.flat(queries), (queries >= 0).sum(1), rows.query_sizes
            )
            # (T,) slots by group: the null slot, then the group's feature rows (left-packed in the table)
            width = mask.sum(1)  # (U,)
            total, fewest, most = rows.slot_sizes
            slots = table.flatten()[left_packed(width, table.shape[1], total)[0]]  # (T,)
            slots = PackedGroups.from_counts(slots, width, (fewest, most))
            kv = keys_values(slots.order)  # (T, 2, H, hd)
            packed = head.attend_packed(h[packed_rows.order], kv, packed_rows, slots)  # (N, D) in group order
            context = packed.new_empty(h.shape)  # (N, D)
            context[packed_rows.order] = packed
            return context
        kv = keys_values(table)  # (U, S, 2, H, hd)
        grouped = head.attend(h[queries.clamp(min=0)], kv, mask)  # (U, Q, D)
        context = grouped.new_empty(h.shape)  # (N, D)
        context[rows.flat(queries)] = rows.flat(grouped)
        return context

    def anchors(self, tokens: Tensor) -> tuple[Tensor, Tensor]:
        """What the input of each row ``t`` of ``tokens`` ``[B, T, n]`` knows of the current patch:
        fine cells ``[B, T, 2, 3]`` of the last center and the last vertex among rows ``< t``, and
        whether each exists ``[B, T, 2]`` (the same state generation keeps, see ``generate``)."""
        b, t, _ = tokens.shape
        fine = self.grid.cells(tokens)[-1]  # (B, T, 3)
        tok0 = tokens[..., 0]
        vertex = self.grid.is_vertex(tok0)
        if self.grid.center_vocab:
            center = self.grid.is_center(tok0)
        else:
            before = torch.cat([torch.full_like(tok0[:, :1], PAD), tok0[:, :-1]], dim=1)
            center = vertex & (before == self.grid.bos)
        index = torch.arange(t, device=tokens.device).expand(b, t)
        marks = []
        for flag in (center, vertex):
            last = torch.cummax(torch.where(flag, index, -1), dim=1).values  # (B, T) last row <= t
            marks.append(torch.cat([torch.full_like(last[:, :1], -1), last[:, :-1]], dim=1))  # rows < t
        last = torch.stack(marks, dim=-1)  # (B, T, 2)
        gathered = torch.gather(fine, 1, last.clamp(min=0).reshape(b, -1, 1).expand(-1, -1, 3))
        return gathered.view(b, t, 2, 3), last >= 0

    def project_kv(self, level: int, voxels: VoxelLevels) -> Tensor | None:
        """The cross-attention KV cache of level ``level``: F[l] projected once, null slot last."""
        cross = self.decoder.heads[level].cross
        return None if cross is None else cross.project(cross.with_null(voxels.feats[level].feats))

    def project_keys(self, level: int, voxels: VoxelLevels) -> Tensor | None:
        """The pointer-key cache of level ``level``: the keys ``[M_l, D]`` of F[l] projected once
        (None without the pointer head). Generation keeps it with :meth:`project_kv`'s: without
        it every row would project the keys of all the level's voxels again (at the paper's
        34K-225K level-1 voxels, 27-177 GFLOP a row against the decoder's ~1.2)."""
        head = self.decoder.heads[level]
        return None if head.pointer is None else head.pointer_keys(voxels.feats[level].feats)

    # ------------------------------------------------------------------ training
    def forward(self, batch: MeshBatch) -> dict[str, Tensor]:
        """Teacher-forced losses: ``loss`` (sum over levels), ``loss_l{i}``, ``acc_l{i}`` and, in
        eval mode, ``sacc_l{i}``.

        ``acc`` is the accuracy of the logits the loss sees (masked by the scaffold with
        ``scaffold_loss``); ``sacc`` the accuracy once empty cells are masked, i.e. what
        scaffold sampling sees, comparable between models trained with and without the mask.
        In training mode level-l>0 rows are pruned to ``prune_subvolumes`` random parent
        cells per sample; in eval mode every row counts.
        """
        prune = self.config.prune_subvolumes if self.training else None
        masked = self.config.scaffold_loss
        out: dict[str, Tensor] = {}
        total = 0.0
        levels = self.level_logits(batch, prune, candidates=masked or not self.training)
        for lv, (logits, target, _, allowed) in enumerate(levels):
            scaffolded = None
            if allowed is not None:
                scaffolded = scaffold_masked(logits, allowed, target)
            if masked:
                logits = scaffolded
            if target.numel():
                loss = F.cross_entropy(logits.float(), target)
                acc = (logits.argmax(-1) == target).float().mean()
                if not self.training:
                    out[f"sacc_l{lv}"] = (scaffolded.argmax(-1) == target).float().mean()
            else:
                loss = logits.sum() * 0.0
                acc = loss.detach()
                if not self.training:
                    out[f"sacc_l{lv}"] = acc
            out[f"loss_l{lv}"], out[f"acc_l{lv}"] = loss, acc.detach()
            total = total + loss
        out["loss"] = total
        return out

    def sequence_logprobs(self, batch: MeshBatch) -> Tensor:
        """Log-probability ``[B]`` of each whole sequence under teacher forcing: the sum over its
        rows and levels of ``log p(token)``, every row counted (no pruning), with the logits the
        loss sees (scaffold-masked with ``scaffold_loss``). What preference optimisation compares
        between the policy and its reference (``mwl.lit.preference_loss``)."""
        total = batch.points.new_zeros(batch.batch_size, dtype=torch.float32)  # (B,)
        for logits, target, rows, allowed in self.level_logits(batch, None, self.config.scaffold_loss):
            if allowed is not None:
                logits = scaffold_masked(logits, allowed, target)
            picked = torch.log_softmax(logits.float(), -1).gather(1, target[:, None])[:, 0]  # (N_l,)
            total = total.index_add(0, rows[:, 0], picked)
        return total

    def level_logits(
        self, batch: MeshBatch, prune: float | None, candidates: bool = False
    ) -> list[tuple[Tensor, Tensor, Tensor, Tensor | None]]:
        """Per level: (logits ``[N_l, V_l]``, targets ``[N_l]``, rows ``[N_l, 2]`` as (b, t), and
        with ``candidates`` the scaffold's allowed classes ``[N_l, V_l]``, else None).

        The level-l head at row t sees rows < t and row t's levels < l (teacher forcing).
        Level 0 covers every row < length; level l > 0 the vertex rows, pruned to ``prune``
        random parent cells per sample when given (:meth:`supervised_rows`).
        """
        tokens, lengths = batch.tokens, batch.lengths
        b, t, n = tokens.shape
        voxels, prefix = self.encode(batch.voxel_coords, batch.points)
        g = prefix.shape[1]
        batch_idx = torch.arange(b, device=tokens.device)
        prev_rows = tokens[:, :-1].reshape(-1, n)  # rows 0..T-2 are the inputs of rows 1..T-1
        prev_batch = batch_idx.repeat_interleave(t - 1)
        emb = self.embedding(prev_rows, prev_batch, voxels.feats).view(b, t - 1, self.config.dim)
        x = torch.cat([prefix, self.embedding.start(b), emb], dim=1)  # (B, G + T, D)
        none = torch.full((b, g), PAD, dtype=tokens.dtype, device=tokens.device)
        results = []
        anchor_cells, anchor_present = self.anchors(tokens)  # (B, T, 2, 3), (B, T, 2)
        plan = self.supervised_rows(tokens, lengths, voxels, prune)

        def score(lv: int, h: Tensor) -> Tensor:
            """Level ``lv``'s logits of every row it supervises (``h``: ``[B, G + T, D]``); the
            known tokens feed the next level."""
            rows, group, sizes = plan[lv]
            hidden = h[rows[:, 0], g + rows[:, 1]]  # (N, D)
            target = tokens[rows[:, 0], rows[:, 1], lv]  # (N,)
            anchors = (anchor_cells[rows[:, 0], rows[:, 1]], anchor_present[rows[:, 0], rows[:, 1]])
            if candidates:
                logits, allowed = self.head_logits(
                    lv, hidden, group, voxels, None, True, anchors, group_sizes=sizes
                )
            else:
                logits = self.head_logits(lv, hidden, group, voxels, anchors=anchors, group_sizes=sizes)
                allowed = None
            results.append((logits, target, rows, allowed))
            return torch.cat([none, tokens[:, :, lv]], dim=1)  # (B, G + T)

        self.decoder.cascade(x, score)
        return results

    def supervised_rows(
        self, tokens: Tensor, lengths: Tensor, voxels: VoxelLevels, prune: float | None
    ) -> list[tuple[Tensor, Tensor, list[int]]]:
        """Per level, the rows its head supervises ``[N_l, 2]`` as (b, t) in row order, their head
        groups ``[N_l]`` and the sizes of that grouping (:meth:`QueryGroups.sizes`, on the host).

        Level 0 covers every row < length of ``tokens`` ``[B, T, n_levels]``; level l > 0 the
        vertex rows, pruned to ``prune`` random parent cells per sample when given
        (:func:`sample_groups`). Groups and sizes are computed for all ``B x T`` rows with ops of
        fixed shape and read to the host in one transfer, then a second for what pruning keeps
        (its draws need the number of groups first): two host syncs for all the levels (one
        without pruning), where each level would pay several (row count, distinct groups, table
        width, boolean-mask gathers). Pruning draws what it drew when each level grouped its own
        rows: one uniform per distinct group, level after level (nothing else in the forward draws
        between them, so moving the draws before the decoder keeps them).
        """
        b, t, _ = tokens.shape
        valid = torch.arange(t, device=tokens.device)[None] < lengths[:, None]  # (B, T)
        item = torch.arange(b * t, device=tokens.device) // t  # (B T,) batch item of each row
        pruned = [lv > 0 and prune is not None for lv in range(self.grid.n_levels)]
        levels, wanted = [], []
        for lv in range(self.grid.n_levels):
            supervised = (valid & (tokens[:, :, lv] >= 0)).reshape(-1)  # (B T,)
            parent = None if lv == 0 else self.grid.cells(tokens, upto=lv)[lv - 1].reshape(-1, 3)  # (B T, 3)
            group = voxels.group_of(lv, item, parent)  # (B T,) meaningful where supervised
            slot_counts = voxels.masks[lv].sum(1)  # (G,) feature slots of each group, the null one included
            counts = group.new_zeros(slot_counts.shape[0]).index_add_(0, group, supervised.long())  # (G,)
            sizes = (counts > 0).sum()[None] if pruned[lv] else QueryGroups.sizes(counts, slot_counts)
            wanted.append(torch.cat([supervised.sum()[None], sizes]))
            levels.append((supervised, group, slot_counts))
        # per level: the row count, then the distinct groups (pruned levels) or the group sizes
        first = read_sizes(wanted)
        plan, wanted = [], []
        for lv, ((supervised, group, slot_counts), sizes) in enumerate(zip(levels, first, strict=True)):
            rows = true_positions(supervised, sizes[0])  # (N,) flat rows b * T + t, ascending
            group = group[rows]  # (N,)
            keep = None
            if pruned[lv]:
                keep = sample_groups(group, item[rows], prune, slot_counts.shape[0], b, sizes[1])  # (N,)
                counts = group.new_zeros(slot_counts.shape[0]).index_add_(0, group, keep.long())  # (G,)
                wanted.append(torch.cat([keep.sum()[None], QueryGroups.sizes(counts, slot_counts)]))
            plan.append((rows, group, keep, sizes[1:]))
        kept = iter(read_sizes(wanted))  # per pruned level: the rows kept, then their group sizes
        out = []
        for rows, group, keep, sizes in plan:
            if keep is not None:
                count, *sizes = next(kept)
                chosen = true_positions(keep, count)  # (N',)
                rows, group = rows[chosen], group[chosen]
            out.append((torch.stack([rows // t, rows % t], dim=1), group, sizes))
        return out

    # ------------------------------------------------------------------ inference
    def generate(
        self,
        voxel_coords: Tensor,
        points: Tensor,
        sampling: SamplingConfig = DEFAULT_SAMPLING,
        *,
        generator: torch.Generator | Sequence[torch.Generator] | None = None,
        use_cache: bool = True,
        use_cross_cache: bool = True,
        progress: Callable[[int, Tensor, Tensor], None] | None = None,
    ) -> list[np.ndarray]:
        """Sample token arrays ``[L, n_levels]`` (int64), one per batch item, each ending with
        its EOS row when one was produced within ``sampling.steps_limit`` rows. See
        :func:`mwl.model.generate.sample`."""
        from mwl.model.generate import sample

        out = sample(
            self,
            voxel_coords,
            points,
            sampling,
            generator=generator,
            use_cache=use_cache,
            use_cross_cache=use_cross_cache,
            progress=progress,
        )
        tokens = out.tokens.cpu().numpy()
        return [tokens[i, : int(n)] for i, n in enumerate(out.lengths.cpu())]


@dataclass(frozen=True)
class QueryGroups:
    """Hidden rows ``[N]`` by cross-attention group: ``groups`` ``[U]`` the group ids and
    ``queries`` ``[U, Q]`` the rows of each (row indices, ``-1`` padding). ``single``: one row
    per entry, in row order (U = N, Q = 1), built without a shape that depends on the data.
    Else ``slots`` ``[N]`` are the flat positions ``u * Q + rank`` of the filled query slots in
    grouped order and ``owner`` ``[N]`` their groups ``u`` (gathers instead of boolean masks, so
    no host sync), and ``query_sizes`` (the fewest and most rows of a group) and ``slot_sizes``
    (the groups' feature slots in all, the fewest and the most of a group) size the packed layout.
    """

    groups: Tensor
    queries: Tensor
    single: bool
    slots: Tensor | None = None
    owner: Tensor | None = None
    query_sizes: tuple[int, int] | None = None
    slot_sizes: tuple[int, int, int] | None = None

    @staticmethod
    def sizes(counts: Tensor, slot_counts: Tensor) -> Tensor:
        """What sizes the grouping of rows that fall ``counts`` ``[G]`` to each group id, whose
        groups hold ``slot_counts`` ``[G]`` feature slots: ``[6]`` int64 on the device (distinct
        groups U, the most and the fewest rows of a group, the U groups' slots in all, the most and
        the fewest of a group; zeros without rows), for :meth:`of` once read to the host."""
        present = counts > 0  # (G,)
        most_rows = counts.max()
        slots = torch.where(present, slot_counts, 0)  # (G,)
        most_slots = slots.max()
        fewest_rows = torch.where(present, counts, most_rows).min()
        fewest_slots = torch.where(present, slot_counts, most_slots).min()
        return torch.stack([present.sum(), most_rows, fewest_rows, slots.sum(), most_slots, fewest_slots])

    @classmethod
    def of(cls, group: Tensor, slot_counts: Tensor, sizes: Sequence[int] | None = None) -> QueryGroups:
        """The rows of each distinct group of ``group`` ``[N]`` (ids in ``[0, G)``, groups of
        ``slot_counts`` ``[G]`` feature slots) together, groups in ascending order, rows in row
        order (training's many rows per group). ``sizes``: :meth:`sizes` of them read to the host
        by the caller (a plan reads those of many groupings at once), else read here: one sync."""
        counts = group_counts(group, slot_counts.shape[0])  # (G,) rows per group id
        if sizes is None:
            sizes = read_sizes([cls.sizes(counts, slot_counts)])[0]
        distinct, most_rows, fewest_rows, slots, most_slots, fewest_slots = sizes
        inverse = distinct_rank(counts)[group]  # (N,) each row's group among the distinct ones
        unique = group.new_empty(distinct).scatter_(0, inverse, group)  # (U,) ascending
        members = counts[unique]  # (U,) rows per group
        queries = group_slots(inverse, distinct, members, most_rows)[0]  # (U, Q)
        position, owner = left_packed(members, most_rows, group.shape[0])  # (N,), (N,)
        return cls(
            unique,
            queries,
            False,
            position,
            owner,
            (fewest_rows, most_rows),
            (slots, fewest_slots, most_slots),
        )

    @classmethod
    def per_row(cls, group: Tensor) -> QueryGroups:
        """Every row of ``group`` ``[N]`` a group of its own: rows that share a group attend to
        it apart, to the same result. Generation's rows (one per input, each of its own input's
        group but for BOS / EOS rows' null group above level 0) are scored so, with no host sync."""
        return cls(group, torch.arange(group.shape[0], device=group.device)[:, None], True)

    def flat(self, x: Tensor) -> Tensor:
        """The entries ``[N, ...]`` of the filled query slots of ``x`` ``[U, Q, ...]``, in grouped
        order (``flat(queries)``: the row of each)."""
        return x[:, 0] if self.single else x.flatten(0, 1)[self.slots]

    def per_group(self, x: Tensor) -> Tensor:
        """The entry of each query's group of ``x`` ``[U, ...]``: ``[N, ...]`` in grouped order
        (:meth:`flat` of ``x`` repeated over the query slots)."""
        return x if self.single else x[self.owner]


def distinct_rank(counts: Tensor) -> Tensor:
    """The rank ``[G]`` of each group id among those that hold elements (``counts`` ``[G]`` > 0):
    indexed by the elements' group ids, the ``inverse`` of ``torch.unique`` without its host sync."""
    return torch.cumsum(counts > 0, 0) - 1


def left_packed(counts: Tensor, width: int, total: int) -> tuple[Tensor, Tensor]:
    """Flat positions ``[total]`` of the first ``counts[u]`` entries of each row ``u`` of a
    ``[U, width]`` table, row by row, and the row of each ``[total]``: ``table[mask]`` as one
    gather where ``mask`` holds those entries (a boolean mask is a host sync); ``total`` is
    ``counts.sum()``, known to the caller."""
    row = torch.repeat_interleave(
        torch.arange(counts.shape[0], device=counts.device), counts, output_size=total
    )
    starts = torch.cumsum(counts, 0) - counts  # (U,)
    return row * width + torch.arange(total, device=counts.device) - starts[row], row


def true_positions(mask: Tensor, count: int) -> Tensor:
    """The indices ``[count]`` of the true entries of ``mask`` ``[M]`` in ascending order, what
    ``mask.nonzero()[:, 0]`` gives, when their ``count`` is known (read by a plan): no host sync."""
    position = torch.where(mask, torch.cumsum(mask, 0) - 1, count)  # (M,) false entries to a spare slot
    out = torch.empty(count + 1, dtype=torch.long, device=mask.device)
    return out.scatter_(0, position, torch.arange(mask.shape[0], device=mask.device))[:count]


def scaffold_masked(logits: Tensor, allowed: Tensor, target: Tensor) -> Tensor:
    """``logits`` ``[N, V]`` with the classes the scaffold forbids pushed far down (the target
    always stays a candidate): what the scaffold-masked loss ranks and ``sacc`` scores."""
    return logits.masked_fill(~allowed.scatter(1, target[:, None], True), -1e4)


def sample_groups(
    group: Tensor, batch: Tensor, k: float, n_groups: int, batch_size: int, distinct: int
) -> Tensor:
    """Subvolume pruning: keep the rows ``[N]`` whose group is among the distinct groups drawn
    uniformly per batch item: ``k`` of them for ``k >= 1``, else the share ``k`` of the item's
    groups (rounded up, at least one). ``group`` ``[N]`` holds ids in ``[0, n_groups)``, ``distinct``
    of them different (read to the host by the caller: the draw is one uniform per group), ``batch``
    ``[N]`` items in ``[0, batch_size)``. Returns a bool mask ``[N]``; no host sync."""
    inverse = distinct_rank(group_counts(group, n_groups))[group]  # (N,) as torch.unique's
    owner = torch.zeros(distinct, dtype=torch.long, device=group.device)
    owner.scatter_(0, inverse, batch)  # (U,) batch item of each group
    score = owner.double() + torch.rand(distinct, device=group.device, dtype=torch.float64)
    order = torch.argsort(score)
    counts = group_counts(owner, batch_size)  # (B,) groups per item
    starts = torch.cumsum(counts, 0) - counts
    rank = torch.empty_like(order)
    rank[order] = torch.arange(order.shape[0], device=group.device) - starts[owner[order]]
    if k >= 1:
        return (rank < int(k))[inverse]
    budget = torch.ceil(counts.double() * k).clamp(min=1)  # (B,) groups kept per item
    return (rank < budget[owner])[inverse]


def occupancy_pyramid(
    voxel_coords: Tensor, partition: tuple[int, ...], batch: int, like: Tensor
) -> list[SparseTensor]:
    """Occupied cells at every level's resolution, with zero-width features (scaffold only)."""
    r = int(np.prod(partition))
    fine = SparseTensor.from_coords(voxel_coords, like.new_zeros(voxel_coords.shape[0], 0), r, batch)
    out = [fine]
    for d in reversed(partition[1:]):
        coords, _ = out[0].coarsen(d)
        r //= d
        out.insert(0, SparseTensor(coords, like.new_zeros(coords.shape[0], 0), r, batch))
    return out


def _init_weights(module: nn.Module) -> None:
    if isinstance(module, nn.Linear):
        nn.init.normal_(module.weight, std=0.02)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.Embedding):
        nn.init.normal_(module.weight, std=0.02)
