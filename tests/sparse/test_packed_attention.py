"""Packed-row attention (mwl.sparse.packed) against today's padded layout.

On CPU the packed path runs SDPA's math kernel on nested jagged tensors, forward and
backward, so both layouts are compared here; on CUDA (fused kernels) the comparison
runs again when a GPU is present.
"""

from __future__ import annotations

import pytest
import torch

from mwl.model.layers import CrossAttention
from mwl.sparse import (
    SparseTensor,
    SparseWindowAttention,
    group_table,
    pack_groups,
    packed_attention,
    use_packed,
    window_groups,
)

pytestmark = pytest.mark.filterwarnings("ignore:The PyTorch API of nested tensors:UserWarning")
CUDA = pytest.mark.skipif(
    not torch.cuda.is_available(),
    reason="no CUDA device: the fused (flash / efficient) packed kernels need one",
)


def uneven_sparse(dtype: torch.dtype, channels: int = 8, seed: int = 0) -> SparseTensor:
    """Two grids at 16^3 (window 4) with very uneven windows: one full 4^3 window, a half-full
    one, isolated single-voxel windows, a thin line; item 1 holds a single voxel."""
    g = torch.Generator().manual_seed(seed)
    axis = torch.arange(4)
    full = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), -1).view(-1, 3)  # (64, 3)
    half = full[torch.randperm(64, generator=g)[:32]] + torch.tensor([4, 0, 0])
    singles = torch.tensor([[13, 13, 13], [9, 1, 14], [1, 14, 6], [15, 0, 0]])
    line = torch.stack([torch.arange(8, 16), torch.full((8,), 8), torch.full((8,), 9)], 1)
    item0 = torch.cat([full, half, singles, line])
    coords = torch.cat(
        [torch.cat([torch.zeros(len(item0), 1, dtype=torch.long), item0], 1), torch.tensor([[1, 7, 7, 7]])]
    )
    feats = torch.randn(coords.shape[0], channels, generator=g, dtype=dtype)
    return SparseTensor.from_coords(coords, feats, 16, 2)


def test_use_packed_auto_is_packed_on_cuda_only():
    assert not use_packed("auto", torch.device("cpu"))
    assert use_packed("auto", torch.device("cuda"))
    assert use_packed("packed", torch.device("cpu"))
    assert not use_packed("padded", torch.device("cuda"))
    with pytest.raises(ValueError, match="layout"):
        use_packed("ragged", torch.device("cpu"))
    with pytest.raises(ValueError, match="layout"):
        SparseWindowAttention(8, 2, 4, False, layout="ragged")


@pytest.mark.parametrize("n_groups", [2, 5, 9])
def test_packed_rows_are_the_padded_table_without_its_padding(n_groups):
    g = torch.Generator().manual_seed(n_groups)
    group = torch.randint(0, n_groups, (40,), generator=g)
    group[group == n_groups - 1] = 0  # the last group is empty
    table = group_table(group, n_groups)  # (G, n)
    packed = pack_groups(group, n_groups)
    assert torch.equal(packed.order, table[table >= 0])  # row by row, padding left out
    assert torch.equal(packed.offsets.diff(), (table >= 0).sum(1))
    assert packed.offsets[0] == 0 and packed.offsets[-1] == group.shape[0]
    assert (packed.min_len, packed.max_len) == (0, table.shape[1])
    for gid in range(n_groups):
        rows = packed.order[packed.offsets[gid] : packed.offsets[gid + 1]]
        assert torch.all(group[rows] == gid) and torch.all(rows.diff() > 0)


def test_pack_groups_of_nothing():
    packed = pack_groups(torch.zeros(0, dtype=torch.long), 0)
    assert packed.order.numel() == 0 and packed.offsets.tolist() == [0]
    assert (packed.min_len, packed.max_len) == (0, 0)


def _window_grads(attn: SparseWindowAttention, x: SparseTensor, layout: str) -> tuple[torch.Tensor, ...]:
    """Output and gradients (features, qkv, proj) of ``attn`` run in ``layout``."""
    attn.layout = layout
    attn.zero_grad()
    feats = x.feats.detach().clone().requires_grad_()
    out = attn(x.replace(feats))  # (M, C)
    weight = torch.linspace(-1, 1, out.numel(), dtype=out.dtype, device=out.device).view_as(out)
    (out * weight).sum().backward()
    return out.detach(), feats.grad, attn.qkv.weight.grad.clone(), attn.proj.weight.grad.clone()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("shifted", [False, True])
def test_window_attention_packed_matches_padded_forward_and_backward(dtype, shifted):
    x = uneven_sparse(dtype)
    group, n_groups = window_groups(x, 4, 2 if shifted else 0)
    sizes = torch.bincount(group, minlength=n_groups)
    assert int(sizes.max()) >= 13 and int((sizes == 1).sum()) >= 3  # very uneven, single-voxel windows
    torch.manual_seed(0)
    attn = SparseWindowAttention(8, heads=2, window=4, shifted=shifted).to(dtype)
    padded = _window_grads(attn, x, "padded")
    packed = _window_grads(attn, x, "packed")
    for a, b in zip(packed, padded, strict=True):
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize("layout", ["padded", "packed"])
def test_window_attention_on_an_empty_tensor(layout):
    attn = SparseWindowAttention(8, 2, 4, True, layout=layout)
    empty = SparseTensor(torch.zeros(0, 4, dtype=torch.long), torch.zeros(0, 8), 16, 1)
    assert attn(empty).shape == (0, 8)


def test_packed_attention_single_rows_attend_to_themselves():
    """A window of one voxel: softmax over one key returns that key's value."""
    v = torch.randn(3, 2, 4)
    groups = pack_groups(torch.arange(3), 3)
    out = packed_attention(torch.randn(3, 2, 4), torch.randn(3, 2, 4), v, groups, groups)
    torch.testing.assert_close(out, v)


def _cross_case(dtype: torch.dtype, device: str = "cpu"):
    """Queries and key slots of 4 groups of very different sizes (1..7 queries, 1..20 slots)."""
    g = torch.Generator().manual_seed(3)
    q_sizes, k_sizes = torch.tensor([1, 7, 2, 3]), torch.tensor([20, 1, 5, 2])
    q_group = torch.repeat_interleave(torch.arange(4), q_sizes)[torch.randperm(13, generator=g)]
    x = torch.randn(13, 16, generator=g, dtype=dtype)
    kv = torch.randn(28, 2, 2, 8, generator=g, dtype=dtype)  # (T, 2, H, hd) packed by group
    return x.to(device), kv.to(device), q_group.to(device), k_sizes.to(device)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_cross_attention_packed_matches_padded(dtype):
    x, kv, q_group, k_sizes = _cross_case(dtype)
    torch.manual_seed(0)
    cross = CrossAttention(16, 4, heads=2).to(dtype)
    results = []
    for layout in ("padded", "packed"):
        cross.zero_grad()
        xi, kvi = x.clone().requires_grad_(), kv.clone().requires_grad_()
        queries = group_table(q_group, 4)  # (G, Q)
        filled = queries >= 0
        if layout == "padded":
            slots = group_table(torch.repeat_interleave(torch.arange(4), k_sizes), 4)  # (G, S)
            mask = slots >= 0
            grouped = cross(xi[queries.clamp(min=0)], kvi[slots.clamp(min=0)], mask)  # (G, Q, D)
            out = grouped.new_empty(xi.shape)
            out[queries[filled]] = grouped[filled]
        else:
            rows = pack_groups(q_group, 4)
            slots = pack_groups(torch.repeat_interleave(torch.arange(4), k_sizes), 4)
            out = xi.new_empty(xi.shape)
            out[rows.order] = cross.forward_packed(xi[rows.order], kvi[slots.order], rows, slots)
        weight = torch.linspace(-1, 1, out.numel(), dtype=dtype).view_as(out)
        (out * weight).sum().backward()
        results.append(
            (out.detach(), xi.grad, kvi.grad, cross.q.weight.grad.clone(), cross.proj.weight.grad.clone())
        )
    for a, b in zip(*results, strict=True):
        torch.testing.assert_close(a, b)


@CUDA
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_window_attention_packed_matches_padded_on_cuda(dtype):
    x = uneven_sparse(torch.float32, channels=64)
    x = SparseTensor(x.coords.cuda(), x.feats.cuda().to(dtype), x.resolution, x.batch_size)
    torch.manual_seed(0)
    attn = SparseWindowAttention(64, heads=2, window=4, shifted=True).cuda().to(dtype)
    tolerance = {} if dtype == torch.float32 else {"atol": 3e-2, "rtol": 3e-2}
    for a, b in zip(_window_grads(attn, x, "packed"), _window_grads(attn, x, "padded"), strict=True):
        torch.testing.assert_close(a.float(), b.float(), **tolerance)
