"""Each sparse op against a dense reference on small grids."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from benchmarks.counters import count_syncs
from mwl.sparse import (
    SparseDownsample,
    SparseTensor,
    SparseWindowAttention,
    group_slots,
    group_table,
    window_groups,
    window_partition,
)
from mwl.sparse.tensor import group_counts


def random_sparse(resolution: int, batch: int, per_item: int, channels: int, seed: int = 0) -> SparseTensor:
    g = torch.Generator().manual_seed(seed)
    coords = []
    for b in range(batch):
        flat = torch.randperm(resolution**3, generator=g)[:per_item]
        xyz = torch.stack([flat // resolution**2, (flat // resolution) % resolution, flat % resolution], 1)
        coords.append(torch.cat([torch.full((per_item, 1), b), xyz], 1))
    coords = torch.cat(coords)
    feats = torch.randn(coords.shape[0], channels, generator=g)
    return SparseTensor.from_coords(coords, feats, resolution, batch)


def to_dense(x: SparseTensor) -> torch.Tensor:
    """``[B, C, R, R, R]`` with zeros in empty cells."""
    dense = x.feats.new_zeros(x.batch_size, x.resolution, x.resolution, x.resolution, x.feats.shape[1])
    b, i, j, k = x.coords.unbind(1)
    dense[b, i, j, k] = x.feats
    return dense.permute(0, 4, 1, 2, 3)


def test_from_coords_sorts_and_lookup_matches_dense_index():
    x = random_sparse(8, 2, 40, 3)
    assert torch.all(x.keys[1:] > x.keys[:-1])
    index = torch.full((2, 8, 8, 8), -1, dtype=torch.long)
    b, i, j, k = x.coords.unbind(1)
    index[b, i, j, k] = torch.arange(x.coords.shape[0])
    grid = torch.stack(torch.meshgrid(*[torch.arange(n) for n in (2, 8, 8, 8)], indexing="ij"), -1).view(
        -1, 4
    )
    assert torch.equal(x.lookup(grid), index.view(-1))
    outside = torch.tensor([[0, -1, 0, 0], [0, 8, 0, 0], [2, 0, 0, 0], [-1, 0, 0, 0]])
    assert torch.equal(x.lookup(outside), torch.full((4,), -1))


def test_from_coords_rejects_duplicates_and_out_of_grid():
    with pytest.raises(ValueError, match="duplicate"):
        SparseTensor.from_coords(torch.tensor([[0, 1, 1, 1], [0, 1, 1, 1]]), torch.zeros(2, 1), 4, 1)
    with pytest.raises(ValueError, match="outside"):
        SparseTensor.from_coords(torch.tensor([[0, 4, 1, 1]]), torch.zeros(1, 1), 4, 1)


def test_coarsen_is_integer_division():
    x = random_sparse(8, 2, 60, 1)
    coords, parent = x.coarsen(4)
    expected = torch.unique(torch.cat([x.coords[:, :1], x.coords[:, 1:] // 4], 1), dim=0)
    assert torch.equal(coords, expected)
    assert torch.equal(coords[parent][:, 1:], x.coords[:, 1:] // 4)


def test_group_table_lists_each_group_in_order():
    group = torch.tensor([2, 0, 2, 2, 0])
    table = group_table(group, 4)
    assert table.tolist() == [[1, 4, -1], [-1, -1, -1], [0, 2, 3], [-1, -1, -1]]


def test_group_slots_read_rows_laid_out_like_the_table_back_in_element_order():
    group = torch.tensor([2, 0, 2, 2, 0])
    table, slot = group_slots(group, 4)
    assert torch.equal(table, group_table(group, 4))
    assert torch.equal(table.flatten()[slot], torch.arange(5))
    assert torch.equal(group_counts(group, 4), torch.bincount(group, minlength=4))


def test_from_coords_checks_its_cells_in_one_host_sync():
    x = random_sparse(8, 2, 40, 3)
    shuffled = torch.randperm(x.coords.shape[0], generator=torch.Generator().manual_seed(1))
    _, syncs = count_syncs(lambda: SparseTensor.from_coords(x.coords[shuffled], x.feats[shuffled], 8, 2))
    assert syncs.by_op == {"_local_scalar_dense": 1}


def test_downsample_equals_dense_stride2_conv():
    torch.manual_seed(0)
    x = random_sparse(8, 2, 50, 3)
    down = SparseDownsample(3, 5)
    y = down(x)
    w = down.linear.weight.view(5, 2, 2, 2, 3).permute(0, 4, 1, 2, 3)  # (out, C, 2, 2, 2)
    dense = F.conv3d(to_dense(x), w, down.linear.bias, stride=2)  # (B, out, 4, 4, 4)
    b, i, j, k = y.coords.unbind(1)
    assert y.resolution == 4
    torch.testing.assert_close(y.feats, dense.permute(0, 2, 3, 4, 1)[b, i, j, k], atol=1e-5, rtol=1e-5)
    assert y.coords.shape[0] == torch.unique(x.coords[:, 1:] // 2 + 4 * x.coords[:, :1], dim=0).shape[0]


@pytest.mark.parametrize("shifted", [False, True])
def test_window_attention_equals_dense_masked_attention(shifted):
    torch.manual_seed(0)
    x = random_sparse(8, 2, 70, 8)
    attn = SparseWindowAttention(8, heads=2, window=4, shifted=shifted)
    out = attn(x)
    group, _ = window_groups(x, 4, attn.shift)
    same = group[:, None] == group[None, :]  # (M, M)
    q, k, v = attn.qkv(x.feats).view(-1, 3, 2, 4).permute(1, 2, 0, 3)  # (H, M, hd)
    scores = (q @ k.transpose(1, 2)) / 2.0  # hd = 4
    ref = torch.softmax(scores.masked_fill(~same, float("-inf")), -1) @ v  # (H, M, hd)
    ref = attn.proj(ref.transpose(0, 1).reshape(-1, 8))
    torch.testing.assert_close(out, ref, atol=1e-5, rtol=1e-5)


def test_window_groups_follow_the_shift():
    x = SparseTensor.from_coords(torch.tensor([[0, 1, 0, 0], [0, 2, 0, 0]]), torch.zeros(2, 1), 8, 1)
    plain, n_plain = window_groups(x, 4, 0)
    shifted, n_shifted = window_groups(x, 4, 2)
    assert n_plain == 1 and plain[0] == plain[1]
    assert n_shifted == 2 and shifted[0] != shifted[1]


def test_window_partition_is_built_once_per_cells_and_shift():
    """Blocks after the first at one resolution and shift make no host sync, forward or backward."""
    x = random_sparse(8, 2, 70, 8)
    attn = SparseWindowAttention(8, heads=2, window=4, shifted=True, layout="padded")
    _, first = count_syncs(lambda: attn(x))
    assert first.by_op == {"_unique2": 1, "_local_scalar_dense": 1}  # window count, table width
    feats = x.feats.clone().requires_grad_()
    _, later = count_syncs(lambda: attn(x.replace(feats)).sum().backward())
    assert later.total == 0, later.by_op
    assert window_partition(x.replace(feats), 4, 2) is window_partition(x, 4, 2)
    assert window_partition(x, 4, 0) is not window_partition(x, 4, 2)
    assert SparseDownsample(8, 8)(x).cell_cache == {}  # other cells, other partitions


def test_sparse_ops_backward_on_cpu():
    x = random_sparse(8, 1, 30, 4)
    feats = x.feats.clone().requires_grad_(True)
    y = SparseDownsample(4, 4)(x.replace(feats))
    out = SparseWindowAttention(4, 1, 4, True)(y).sum()
    out.backward()
    assert feats.grad is not None and torch.isfinite(feats.grad).all() and feats.grad.abs().sum() > 0
