"""The host-sync and FLOP counters the paper rehearsal and the GPU check report."""

from __future__ import annotations

import torch

from benchmarks.counters import count_flops, count_syncs


def test_sync_counter_sees_each_kind_of_host_sync():
    x = torch.arange(6.0)

    def syncing():
        x[x > 1]  # boolean-mask index
        int(x.sum())  # scalar to the host
        torch.unique(x)
        x.repeat_interleave(torch.tensor([1, 2, 1, 0, 1, 1]))
        torch.where(x > 1)  # nonzero
        y = x.clone()
        y[x > 1] = 0  # boolean-mask assignment

    _, syncs = count_syncs(syncing)
    assert syncs.total == 6, syncs.by_op
    assert set(syncs.by_op) == {
        "index",
        "_local_scalar_dense",
        "_unique2",
        "repeat_interleave",
        "nonzero",
        "index_put_",
    }


def test_sync_counter_ignores_ops_of_known_size():
    x = torch.arange(6.0)

    def static():
        x[torch.tensor([0, 2])]  # integer index
        x.masked_fill(x > 1, 0.0)
        x.repeat_interleave(torch.tensor([1, 2, 1, 0, 1, 1]), output_size=6)
        torch.where(x > 1, x, 0.0)

    assert count_syncs(static)[1].total == 0


class _SyncInBackward(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x):
        return x.clone()

    @staticmethod
    def backward(ctx, grad):
        int(grad.sum())  # a sync that only the backward pass makes
        return grad


def test_backward_syncs_and_flops_are_counted_too():
    weight = torch.randn(4, 4, requires_grad=True)

    def step():
        loss = _SyncInBackward.apply(torch.randn(3, 4) @ weight).square().mean()
        loss.backward()
        return loss

    _, syncs = count_syncs(step)
    assert syncs.by_op == {"_local_scalar_dense": 1}
    _, flops = count_flops(step)
    assert flops == 2 * (2 * 3 * 4 * 4)  # the forward matmul and the weight's gradient


def test_cpu_attention_flops_are_counted_like_the_cuda_kernels():
    q = torch.randn(1, 2, 8, 4, requires_grad=True)

    def attention():
        out = torch.nn.functional.scaled_dot_product_attention(q, q, q, is_causal=True)
        out.sum().backward()

    _, flops = count_flops(attention)
    forward = 2 * (2 * 2 * 8 * 8 * 4)  # scores and values, per head: 2 * s * s * d each
    assert flops == forward * 7 // 2  # torch's backward formula: five matmuls of the two the forward makes
