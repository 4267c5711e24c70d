"""Host syncs of the teacher-forced level heads: a small constant per training step.

The heads' rows, groups, table widths and what pruning keeps are sized in one planning pass
(``MeshWeaver.supervised_rows``, ``VoxelLevels.build``) and read to the host in a transfer or
two, then sliced and gathered by index: no ``nonzero``, ``unique`` or boolean-mask gather per
level, in the forward or the backward, however many rows or meshes the batch holds.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable

import pytest
import torch

from benchmarks.counters import SyncCounter
from mwl.batch import MeshBatch
from mwl.model import MeshWeaver, ModelConfig
from mwl.model.groups import QueryGroups

CONFIGS = {
    "tiny (4, 8)": dict(partition=(4, 8)),
    "tiny (4, 8), pruned to a share": dict(partition=(4, 8), prune_subvolumes=0.5),
    "linear heads, plain loss, pruned to a count": dict(
        partition=(4, 8), prune_subvolumes=2, pointer_head=False, scaffold_loss=False
    ),
    "(16, 8), pruned": dict(partition=(16, 8), prune_subvolumes=0.5),
    "(8, 4, 4), pruned": dict(partition=(8, 4, 4), prune_subvolumes=0.5),
}


def host_syncs(fn: Callable[[], object]) -> Counter[str]:
    """The host syncs of ``fn()`` by op (:class:`SyncCounter`, which also counts ``Tensor.tolist``:
    a copy to the host that is no aten op on the CPU, and how a plan reads its sizes)."""
    with SyncCounter() as counter:
        fn()
    return counter.by_op


def head_syncs(model: MeshWeaver, batch: MeshBatch) -> Counter[str]:
    """The syncs of a training step (forward and backward) less those of the two encoders alone."""

    def step() -> None:
        model(batch)["loss"].backward()

    def encoders() -> None:
        feats = model.voxel_encoder(batch.voxel_coords, batch.points)
        (sum(f.feats.sum() for f in feats) + model.point_encoder(batch.points).sum()).backward()

    total = host_syncs(step)
    total.subtract(host_syncs(encoders))
    return +total  # ops with a positive count


def single(batch: MeshBatch, i: int) -> MeshBatch:
    """Mesh ``i`` of ``batch`` as a batch of one."""
    coords = batch.voxel_coords[batch.voxel_coords[:, 0] == i]
    return MeshBatch(
        tokens=batch.tokens[i : i + 1, : int(batch.lengths[i])],
        lengths=batch.lengths[i : i + 1],
        voxel_coords=torch.cat([torch.zeros_like(coords[:, :1]), coords[:, 1:]], dim=1),
        points=batch.points[i : i + 1],
    )


@pytest.mark.parametrize("overrides", list(CONFIGS.values()), ids=list(CONFIGS))
def test_heads_sync_at_most_twice_per_level_for_any_batch(batch_of, overrides):
    torch.manual_seed(0)
    model = MeshWeaver(ModelConfig.preset("tiny", **overrides)).train()
    both = batch_of(model.config)
    assert both.lengths[0] != both.lengths[1]
    counts = {
        name: head_syncs(model, batch)
        for name, batch in {"both": both, "first": single(both, 0), "second": single(both, 1)}.items()
    }
    assert all(count == counts["both"] for count in counts.values()), counts
    assert counts["both"].total() <= 2 * model.config.n_levels, counts["both"]


def test_the_packed_layout_sizes_its_groups_with_no_sync_of_its_own(batch_of, monkeypatch):
    """On the CPU the nested-tensor math kernel reads each group's length on the host (CUDA's fused
    kernels do not), so the heads' packed attention runs on a stand-in here: what remains, the
    packed bookkeeping, costs what the padded layout's does."""
    monkeypatch.setattr("mwl.model.layers.packed_attention", lambda q, k, v, q_groups, kv_groups: q * 1.0)
    counts = {}
    for layout in ("padded", "packed"):
        torch.manual_seed(0)
        config = ModelConfig.preset("tiny", partition=(16, 8), prune_subvolumes=0.5, attention=layout)
        model = MeshWeaver(config).train()
        counts[layout] = head_syncs(model, batch_of(model.config))
    assert counts["packed"] == counts["padded"], counts


def _reference_rows(model: MeshWeaver, batch: MeshBatch, prune: float | None) -> list[tuple]:
    """The supervised rows and groups as the heads formed them before the plan, level by level with
    ``nonzero``, ``torch.unique`` and ``bincount`` (each a host sync), drawing one uniform per group."""
    voxels, _ = model.encode(batch.voxel_coords, batch.points)
    tokens = batch.tokens
    valid = torch.arange(tokens.shape[1])[None] < batch.lengths[:, None]
    out = []
    for lv in range(model.grid.n_levels):
        rows = (valid & (tokens[:, :, lv] >= 0)).nonzero()  # (N, 2)
        parent = None if lv == 0 else model.grid.cells(tokens[rows[:, 0], rows[:, 1]], upto=lv)[lv - 1]
        group = voxels.group_of(lv, rows[:, 0], parent)
        if lv > 0 and prune is not None:
            unique, inverse = torch.unique(group, return_inverse=True)
            owner = torch.zeros_like(unique).scatter_(0, inverse, rows[:, 0])
            order = torch.argsort(owner.double() + torch.rand(unique.shape[0], dtype=torch.float64))
            counts = torch.bincount(owner)
            rank = torch.empty_like(order)
            rank[order] = torch.arange(order.shape[0]) - (torch.cumsum(counts, 0) - counts)[owner[order]]
            budget = prune if prune >= 1 else torch.ceil(counts.double() * prune).clamp(min=1)[owner]
            keep = (rank < budget)[inverse]
            rows, group = rows[keep], group[keep]
        out.append((rows, group))
    return out


@pytest.mark.parametrize("prune", [None, 0.5, 0.25, 1, 3])
def test_the_plan_keeps_the_rows_the_per_level_grouping_kept_with_the_same_draws(batch_of, prune):
    torch.manual_seed(0)
    model = MeshWeaver(ModelConfig.preset("tiny", partition=(8, 4, 4)))
    batch = batch_of(model.config)
    voxels, _ = model.encode(batch.voxel_coords, batch.points)
    torch.manual_seed(1)
    plan = model.supervised_rows(batch.tokens, batch.lengths, voxels, prune)
    after = torch.get_rng_state()
    torch.manual_seed(1)
    reference = _reference_rows(model, batch, prune)
    assert torch.equal(torch.get_rng_state(), after)  # as many draws
    for (rows, group, sizes), (ref_rows, ref_group) in zip(plan, reference, strict=True):
        assert torch.equal(rows, ref_rows) and torch.equal(group, ref_group)
        members = torch.unique(ref_group, return_counts=True)[1]  # (U,) rows per group
        assert sizes[:3] == [members.shape[0], int(members.max()), int(members.min())]
    every = model.supervised_rows(batch.tokens, batch.lengths, voxels, None)
    assert all(
        (rows.shape[0] < full.shape[0]) == (prune is not None)
        for (rows, *_), (full, *_) in zip(plan[1:], every[1:], strict=True)
    )


def test_query_groups_group_as_torch_unique_and_gather_what_the_mask_reads():
    torch.manual_seed(0)
    group = torch.randint(0, 9, (40,))
    group[group == 4] = 5  # an id without rows
    slot_counts = torch.randint(1, 6, (9,))
    rows = QueryGroups.of(group, slot_counts)  # reads its own sizes
    sizes = QueryGroups.sizes(torch.bincount(group, minlength=9), slot_counts).tolist()
    planned = QueryGroups.of(group, slot_counts, sizes)
    unique = torch.unique(group)
    filled = rows.queries >= 0  # (U, Q)
    for grouped in (rows, planned):
        assert torch.equal(grouped.groups, unique)
        assert torch.equal(grouped.queries, rows.queries)
        assert torch.equal(grouped.queries[filled].sort().values, torch.arange(40))
        assert torch.equal(group[grouped.queries[filled]], unique[filled.nonzero()[:, 0]])
        x = torch.randn(*rows.queries.shape, 3)
        assert torch.equal(grouped.flat(x), x[filled])
        assert torch.equal(grouped.per_group(unique), unique[:, None].expand_as(filled)[filled])
        assert grouped.query_sizes == (int(filled.sum(1).min()), int(filled.sum(1).max()))
        chosen = slot_counts[unique]
        assert grouped.slot_sizes == (int(chosen.sum()), int(chosen.min()), int(chosen.max()))
