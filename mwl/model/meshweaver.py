"""MeshWeaver: encoders + hierarchical decoder, the teacher-forced training forward with
subvolume pruning (paper §3.4), and the entry point of generation."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mwl.batch import MeshBatch
from mwl.model.config import ModelConfig
from mwl.model.coverage import CoverageBias, teacher_counts
from mwl.model.decoder import Decoder, LevelHead, VertexEmbedding
from mwl.model.encoder import PointCloudEncoder, SparseVoxelEncoder
from mwl.model.generate import DEFAULT_SAMPLING, SamplingConfig, sample
from mwl.model.grid import PAD, Grid, VoxelLevels, read_sizes
from mwl.model.groups import HeadGroups, QueryGroups, distinct_rank, left_packed
from mwl.model.reuse import VertexPointer, teacher_log_mass
from mwl.pretrained import load_state, read_pretrained
from mwl.sparse import PackedGroups, SparseTensor, use_packed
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
        self.reuse = (
            VertexPointer(config.dim, config.n_levels, recency=config.pointer_recency)
            if config.vertex_pointer
            else None
        )
        self.coverage = CoverageBias(config.dim, config.n_levels) if config.coverage_bias else None
        self.apply(_init_weights)
        if self.reuse is not None:
            self.reuse.reset_gates()
        if self.coverage is not None:
            self.coverage.reset()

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
        groups: HeadGroups,
        h: Tensor,
        kv_cache: Tensor | None = None,
        *,
        key_cache: Tensor | None = None,
    ) -> Tensor:
        """Level ``groups.level``'s logits ``[N, V_l]`` of hidden rows ``h`` ``[N, D]`` grouped by
        ``groups`` (their cross-attention groups: batch item at level 0, parent cell above).

        Rows of one group attend together to that group's feature rows only. ``kv_cache``
        (``[M_l + 1, 2, H, hd]``, from :meth:`project_kv`) skips re-projecting F[l]. With the
        pointer head every occupied cell of the group adds its pointer score to its class
        (:meth:`LevelHead.logits`); ``key_cache`` (``[M_l, D]``, from :meth:`project_keys`) skips
        re-projecting the keys.
        """
        head = self.decoder.heads[groups.level]
        context = None if head.cross is None else self.cross_context(head, h, groups, kv_cache)
        return head.logits(h, groups, context, key_cache=key_cache)

    def allowed_cells(self, groups: HeadGroups) -> Tensor:
        """Bool ``[N, V_l]``: the classes the scaffold allows the rows grouped by ``groups``: the
        occupied cells of each row's group (with center_vocab also their center ids), and BOS /
        EOS at level 0. What the scaffold-masked loss ranks."""
        vocab = self.grid.vocab_sizes[groups.level]
        order = groups.order  # (N,)
        allowed = torch.zeros(order.shape[0], vocab + 1, dtype=torch.bool, device=order.device)
        allowed[order] = allowed[order].scatter(1, groups.columns, True)
        allowed = allowed[:, :vocab]  # the dummy column V of empty slots dropped
        if groups.level == 0:
            allowed[:, self.grid.eos] = True
            if self.grid.bos is not None:
                allowed[:, self.grid.bos] = True
        return allowed

    def cross_context(
        self, head: LevelHead, h: Tensor, groups: HeadGroups, kv_cache: Tensor | None
    ) -> Tensor:
        """Cross-attention context ``[N, D]`` of hidden rows ``h`` ``[N, D]`` to the feature rows
        of their groups (``groups``: the table ``[U, S]``, valid where its mask says, column 0 the
        null slot, of the level's features ``[M, C]``), or of the projected ``kv_cache``
        ``[M + 1, 2, H, hd]``. Padded or packed as ``config.attention`` says, the packed layout
        sized by the grouping; rows grouped :meth:`QueryGroups.per_row` always padded (one query
        per group wastes no query slot, and the packed layout's group sizes would be host syncs)."""
        rows, table, mask = groups.rows, groups.table, groups.mask
        queries = rows.queries  # (U, Q)
        feats = groups.voxels.feats[groups.level].feats  # (M, C)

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

    def sequence_logprobs(self, batch: MeshBatch, focus: Tensor | None = None) -> Tensor:
        """Log-probability ``[B]`` of each whole sequence under teacher forcing: the sum over its
        rows and levels of ``log p(token)``, every row counted (no pruning), with the logits the
        loss sees (scaffold-masked with ``scaffold_loss``). What preference optimisation compares
        between the policy and its reference (``mwl.lit.preference_loss``). ``focus`` (bool
        ``[B, T]``): count only these rows (masked DPO)."""
        total = batch.points.new_zeros(batch.batch_size, dtype=torch.float32)  # (B,)
        for logits, target, rows, allowed in self.level_logits(batch, None, self.config.scaffold_loss):
            if allowed is not None:
                logits = scaffold_masked(logits, allowed, target)
            picked = torch.log_softmax(logits.float(), -1).gather(1, target[:, None])[:, 0]  # (N_l,)
            if focus is not None:
                picked = picked * focus[rows[:, 0], rows[:, 1]]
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
        plan = self.supervised_rows(tokens, lengths, voxels, prune)
        row_keys: list[Tensor] = []  # with the vertex pointer: per level the keys of rows 0 .. T-2

        def score(lv: int, h: Tensor) -> Tensor:
            """Level ``lv``'s logits of every row it supervises (``h``: ``[B, G + T, D]``); the
            known tokens feed the next level."""
            rows, group, sizes = plan[lv]
            hidden = h[rows[:, 0], g + rows[:, 1]]  # (N, D)
            target = tokens[rows[:, 0], rows[:, 1], lv]  # (N,)
            groups = HeadGroups(level=lv, group=group, voxels=voxels, grid=self.grid, sizes=sizes)
            logits = self.head_logits(groups, hidden)
            if self.reuse is not None:
                if lv == 0:  # position g + s + 1 reads row s
                    row_keys.extend(self.reuse.row_keys(h[:, g + 1 :]))
                mass = teacher_log_mass(
                    self.reuse, self.grid, level=lv, h=h[:, g:], keys=row_keys[lv], tokens=tokens
                )  # (B, T, V)
                logits = self.reuse.combine(
                    lv, logits=logits, h=hidden, log_mass=mass[rows[:, 0], rows[:, 1]]
                )
            if self.coverage is not None:
                counts = teacher_counts(self.grid, level=lv, tokens=tokens, rows=rows)  # (N, 2, D^3)
                logits = self.coverage(self.grid, level=lv, logits=logits, h=hidden, counts=counts)
            allowed = self.allowed_cells(groups) if candidates else None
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
