"""SparsePlan against the stage-by-stage construction it replaces: the same cells, parents, window
groupings and attention layouts at every stage (its one host read: tests/test_syncs.py)."""

from __future__ import annotations

import pytest
import torch

from mwl.sparse import SparseDownsample, SparsePlan, SparseTensor, WindowPartition, window_partition

WINDOWS = [(4, 0), (4, 2), (2, 1)]


def sparse(resolution: int, per_item: list[int], seed: int = 0) -> SparseTensor:
    """Random cells, ``per_item[b]`` of them in item ``b`` (uneven items; 0 for an empty one), half
    of each item's cells packed into one corner so that windows are very uneven."""
    g = torch.Generator().manual_seed(seed)
    coords = []
    for b, n in enumerate(per_item):
        corner = torch.randperm((resolution // 4) ** 3, generator=g)[: n // 2]
        corner = torch.stack([corner // (resolution // 4) ** 2, corner // (resolution // 4), corner], 1)
        corner = corner % (resolution // 4)
        flat = torch.randperm(resolution**3, generator=g)
        rest = torch.stack([flat // resolution**2, (flat // resolution) % resolution, flat % resolution], 1)
        rest = rest[(rest >= resolution // 4).any(1)][: n - len(corner)]
        xyz = torch.cat([corner, rest])
        coords.append(torch.cat([torch.full((len(xyz), 1), b), xyz], 1))
    coords = torch.cat(coords)
    return SparseTensor.from_coords(coords, torch.zeros(len(coords), 3), resolution, len(per_item))


def stage_by_stage(x: SparseTensor, n_stages: int) -> tuple[list[SparseTensor], list[torch.Tensor]]:
    """Each stage's cells by ``coarsen`` from the one before, and each stage's parent rows."""
    stages, parents = [x.replace(x.feats[:, :0])], []
    for _ in range(n_stages - 1):
        coords, parent = stages[-1].coarsen(2)
        stages.append(
            SparseTensor(coords, coords.new_zeros(len(coords), 0), stages[-1].resolution // 2, x.batch_size)
        )
        parents.append(parent)
    return stages, parents


@pytest.mark.parametrize(
    "per_item", [[120], [150, 9, 1], [0, 40], [0]], ids=["one item", "uneven", "empty item", "no cells"]
)
def test_plan_equals_the_stage_by_stage_construction(per_item):
    x = sparse(16, per_item)
    plan = SparsePlan.build(x, 4, WINDOWS)
    stages, parents = stage_by_stage(x, 4)
    assert plan.item_width == max(per_item)
    assert [s.resolution for s in plan.stages] == [16, 8, 4, 2]
    for s, (planned, built) in enumerate(zip(plan.stages, stages, strict=True)):
        assert torch.equal(planned.coords, built.coords), s
        assert planned.feats.shape == (built.coords.shape[0], 0)
        if s < 3:
            coarse, parent = planned.parents(2)
            assert coarse is plan.stages[s + 1]
            assert torch.equal(parent, parents[s]), s
        for window, shift in WINDOWS:
            got, want = window_partition(planned, window, shift), WindowPartition.of(built, window, shift)
            assert torch.equal(got.group, want.group) and torch.equal(got.counts, want.counts), (s, shift)
            assert got.n_groups == want.n_groups
            assert got.sizes == (
                (int(want.counts.min()), int(want.counts.max())) if want.n_groups else (0, 0)
            )
            for layout in ("padded", "packed"):
                a, b = vars(getattr(got, layout)), vars(getattr(want, layout))
                assert a.keys() == b.keys()
                for name in a:
                    same = torch.equal(a[name], b[name]) if torch.is_tensor(a[name]) else a[name] == b[name]
                    assert same, (s, window, shift, layout, name)


def test_downsample_of_a_planned_stage_is_the_next_stage_with_its_partitions():
    torch.manual_seed(0)
    x = sparse(16, [60, 30])
    plan = SparsePlan.build(x, 2, WINDOWS[:1])
    down = SparseDownsample(3, 5)
    planned, built = down(plan.stages[0].replace(x.feats)), down(x)
    assert planned.cell_cache is plan.stages[1].cell_cache
    assert window_partition(planned, 4, 0) is window_partition(plan.stages[1], 4, 0)
    assert torch.equal(planned.coords, built.coords) and torch.equal(planned.feats, built.feats)
