"""Training forward: losses, teacher-forcing causality, subvolume pruning, what a level head
sees, the pointer head, the scaffold-masked loss and the nearest-point voxel features."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from mwl.model import MeshWeaver, ModelConfig, SamplingConfig
from mwl.model.groups import HeadGroups


def tiny(**overrides) -> MeshWeaver:
    torch.manual_seed(0)
    return MeshWeaver(ModelConfig.preset("tiny", **overrides))


@pytest.mark.parametrize("partition", [(16, 8), (8, 16), (8, 4, 4)])
@pytest.mark.parametrize("center_vocab", [False, True])
def test_forward_backward_all_partitions(batch_of, partition, center_vocab):
    model = tiny(partition=partition, center_vocab=center_vocab)
    out = model(batch_of(model.config))
    n = len(partition)
    assert set(out) == {"loss"} | {f"loss_l{i}" for i in range(n)} | {f"acc_l{i}" for i in range(n)}
    assert torch.isclose(out["loss"], sum(out[f"loss_l{i}"] for i in range(n)))
    out["loss"].backward()
    missing = [name for name, p in model.named_parameters() if p.grad is None]
    assert not missing, missing  # every parameter is in the graph (DDP without find_unused_parameters)


def _logits(model, batch):
    model.eval()
    with torch.no_grad():
        return model.level_logits(batch, prune=None)


def test_a_later_row_never_changes_an_earlier_logit(batch_of):
    model = tiny(partition=(8, 4, 4))
    batch = batch_of(model.config)
    before = _logits(model, batch)
    cut = 30
    changed = dataclasses.replace(batch, tokens=batch.tokens.clone())
    vertex = model.grid.is_vertex(changed.tokens[:, cut:, 0])
    changed.tokens[:, cut:, 1:][vertex] = (changed.tokens[:, cut:, 1:][vertex] + 5) % 64
    changed.tokens[:, cut - 1, -1] = (changed.tokens[:, cut - 1, -1] + 1) % 64  # own last level: not an input
    after = _logits(model, changed)
    for (lb, _, rows, _), (la, _, rows_a, _) in zip(before, after, strict=True):
        assert torch.equal(rows, rows_a)
        early = rows[:, 1] < cut
        torch.testing.assert_close(lb[early], la[early], atol=1e-5, rtol=1e-5)
        assert not torch.allclose(lb[rows[:, 1] > cut], la[rows[:, 1] > cut], atol=1e-4)


def test_level_head_sees_only_the_chosen_parent(batch_of):
    model = tiny()
    model.eval()
    batch = batch_of(model.config)
    with torch.no_grad():
        voxels, _ = model.encode(batch.voxel_coords, batch.points)
        f1 = voxels.feats[1]
        parent = voxels.feats[0].coords[5]  # (4,) an occupied level-0 cell
        group = voxels.group_of(1, parent[:1], parent[None, 1:])
        h = torch.randn(3, model.config.dim)
        groups = group.expand(3)

        def level1(voxels, kv_cache=None):
            return model.head_logits(
                HeadGroups(level=1, group=groups, voxels=voxels, grid=model.grid), h, kv_cache
            )

        ref = level1(voxels)
        inside = (f1.coords[:, 0] == parent[0]) & (f1.coords[:, 1:] // 8 == parent[1:]).all(1)
        assert 0 < int(inside.sum()) < f1.coords.shape[0]
        noise = torch.randn_like(f1.feats) * 10
        outside = dataclasses.replace(
            voxels, feats=[voxels.feats[0], f1.replace(f1.feats + noise * ~inside[:, None])]
        )
        torch.testing.assert_close(level1(outside), ref)
        cache = model.project_kv(1, outside)
        torch.testing.assert_close(level1(outside, cache), ref, atol=1e-5, rtol=1e-5)
        moved = dataclasses.replace(
            voxels, feats=[voxels.feats[0], f1.replace(f1.feats + noise * inside[:, None])]
        )
        assert not torch.allclose(level1(moved), ref, atol=1e-3)


def test_pruning_keeps_k_parents_per_sample(batch_of):
    model = tiny(partition=(8, 4, 4), prune_subvolumes=2)
    batch = batch_of(model.config)
    full = model.level_logits(batch, prune=None)
    pruned = model.level_logits(batch, prune=2)
    assert torch.equal(full[0][2], pruned[0][2])  # level 0 is never pruned
    for level in (1, 2):
        rows = pruned[level][2]
        assert 0 < rows.shape[0] < full[level][2].shape[0]
        for b in range(2):
            cells = model.grid.cells(batch.tokens[b, rows[rows[:, 0] == b, 1]], upto=level)[level - 1]
            assert torch.unique(cells, dim=0).shape[0] == 2
    model.train()
    assert torch.isfinite(model(batch)["loss"])


@pytest.mark.parametrize(
    "switch",
    [
        {"vertex_repr": "vocab"},
        {"cross_attention": False},
        {"vertex_repr": "vocab", "cross_attention": False, "pointer_head": False},
        {"pointer_head": False, "scaffold_loss": False, "voxel_neighbours": 0},
    ],
)
def test_ablations_forward_backward_generate(batch_of, switch):
    model = tiny(**switch)
    batch = batch_of(model.config)
    out = model(batch)
    out["loss"].backward()
    assert all(p.grad is not None for p in model.parameters())
    if not model.config.cross_attention and model.config.vertex_repr == "vocab":
        assert model.voxel_encoder is None  # nothing reads voxel features; the scaffold still works
    model.eval()
    tokens = model.generate(batch.voxel_coords, batch.points, SamplingConfig(max_steps=12, scaffold=True))
    assert len(tokens) == 2 and all(t.shape[1] == 2 for t in tokens)


def _parents(model, batch, rows, b):
    """Level-0 parent cells of batch item ``b``'s rows among ``rows`` ``[N, 2]``."""
    return model.grid.cells(batch.tokens[b, rows[rows[:, 0] == b, 1]], upto=1)[0]


def test_pruning_by_share_keeps_that_share_of_parents(batch_of):
    model = tiny(partition=(8, 4, 4))
    batch = batch_of(model.config)
    full = model.level_logits(batch, prune=None)
    for share in (0.25, 0.5):
        pruned = model.level_logits(batch, prune=share)
        rows, all_rows = pruned[1][2], full[1][2]
        for b in range(2):
            total = torch.unique(_parents(model, batch, all_rows, b), dim=0).shape[0]
            kept = torch.unique(_parents(model, batch, rows, b), dim=0).shape[0]
            assert kept == max(1, math.ceil(share * total))


def test_scaffold_candidates_hold_every_target_and_only_occupied_cells(batch_of):
    model = tiny(partition=(4, 8))
    batch = batch_of(model.config)
    model.eval()
    with torch.no_grad():
        levels = model.level_logits(batch, prune=None, candidates=True)
        voxels, _ = model.encode(batch.voxel_coords, batch.points)
    for logits, target, _, allowed in levels:
        assert allowed.shape == logits.shape
        assert allowed[torch.arange(len(target)), target].all()  # the scaffold never hides the truth
        share = allowed.float().mean()
        assert 0 < share < 0.9  # empty cells are ruled out
    # level 0: exactly the occupied coarse cells of the item, plus BOS and EOS
    coarse = voxels.feats[0].coords
    logits, target, rows, allowed = levels[0]
    for b in range(2):
        cells = coarse[coarse[:, 0] == b, 1:]
        ids = set(model.grid.index(cells, model.grid.partition[0]).tolist()) | {
            model.grid.bos,
            model.grid.eos,
        }
        row = allowed[(rows[:, 0] == b).nonzero()[0, 0]]
        assert set(row.nonzero()[:, 0].tolist()) == ids


@pytest.mark.parametrize("scaffold_loss", [True, False])
def test_scaffold_loss_ignores_empty_cells(batch_of, scaffold_loss):
    model = tiny(partition=(4, 8), scaffold_loss=scaffold_loss)
    batch = batch_of(model.config)
    model.train()
    with torch.no_grad():
        base = model(batch)["loss_l1"]
        allowed = model.level_logits(batch, prune=None, candidates=True)[1][3]
        never = ~allowed.any(0)  # level-1 classes no row may pick
        assert never.any()
        torch.manual_seed(1)
        noise = torch.randn_like(model.decoder.heads[1].out.weight[never]) * 5
        model.decoder.heads[1].out.weight[never] += noise  # change only those classes' logits
        changed = model(batch)["loss_l1"]
    if scaffold_loss:
        torch.testing.assert_close(changed, base)
    else:
        assert not torch.isclose(changed, base, atol=1e-3)


def test_pointer_head_scores_the_voxel_features(batch_of):
    model = tiny(partition=(4, 8), pointer_head=True)
    batch = batch_of(model.config)
    model.eval()
    with torch.no_grad():
        ref = model.level_logits(batch, prune=None)[1][0]
        model.decoder.heads[1].keys.weight.zero_()  # no keys: the pointer adds nothing
        plain = model.level_logits(batch, prune=None)[1][0]
    assert not torch.allclose(ref, plain, atol=1e-4)


def test_every_voxel_pools_its_nearest_points():
    from mwl.model.encoder import nearest_points

    torch.manual_seed(0)
    xyz = torch.rand(2, 50, 3) - 0.5
    centers = torch.rand(30, 3) - 0.5
    batch = torch.tensor([0] * 10 + [1] * 20)
    index = nearest_points(batch, centers, xyz, k=4, chunk=7)
    flat = xyz.reshape(-1, 3)
    for m in range(30):
        item = int(batch[m])
        brute = torch.cdist(centers[m : m + 1], xyz[item])[0].argsort()[:4] + item * 50
        assert set(index[m].tolist()) == set(brute.tolist())
        assert (index[m] // 50 == item).all()
    assert torch.isfinite(flat[index]).all()
