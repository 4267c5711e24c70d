"""Counters of what a GPU would stall on, measured on any device: host syncs and FLOPs.

A host sync is an op whose result the host must wait for: ``aten._local_scalar_dense``
(``int(t)``, ``t.item()``, ``bool(t)``, a Python ``if`` on a tensor) and every op whose
output shape depends on the data (``nonzero``, ``unique``, boolean-mask indexing and its
kin), since the host cannot size the output before the device has computed it. On a CPU
nothing waits, but the same ops run, so the count made here is the count a GPU pays.
``SyncCounter`` is a ``TorchDispatchMode``: it sees every aten op under it, autograd's
backward included. FLOPs come from the formulas of torch's ``FlopCounterMode`` (matmuls, convolutions
and attention; elementwise ops count zero).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from typing import Any

import torch
from torch.overrides import TorchFunctionMode
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import flop_registry, sdpa_backward_flop_count, sdpa_flop_count, shape_wrapper

# aten ops whose output size depends on the values of their inputs (the host must wait for them)
DATA_DEPENDENT_OPS = frozenset(
    {
        "_local_scalar_dense",
        "nonzero",
        "argwhere",
        "_unique",
        "_unique2",
        "unique_consecutive",
        "unique_dim",
        "masked_select",
        "masked_scatter",
        "masked_scatter_",
    }
)
# indexing syncs only with a boolean mask among its indices (it becomes a nonzero inside the kernel)
MASK_INDEX_OPS = frozenset({"index", "index_put", "index_put_", "_index_put_impl_"})


def op_syncs(name: str, args: tuple, kwargs: dict) -> bool:
    """Whether the aten op ``name`` called with ``args``/``kwargs`` makes the host wait."""
    if name in DATA_DEPENDENT_OPS:
        return True
    if name in MASK_INDEX_OPS:
        indices = args[1] if len(args) > 1 else kwargs.get("indices", ())
        return any(isinstance(i, torch.Tensor) and i.dtype == torch.bool for i in indices)
    if name == "repeat_interleave":  # the output size is known only when the caller gives it
        return kwargs.get("output_size") is None
    return False


# reads of a tensor into Python or numpy: each waits for the device (on a CPU they dispatch no aten
# op, so only a function mode sees them); counted as syncs, as they are on a GPU
HOST_READS = {torch.Tensor.tolist: "tolist", torch.Tensor.numpy: "numpy", torch.Tensor.cpu: "cpu"}


class _HostReads(TorchFunctionMode):
    """Counts :data:`HOST_READS` calls into ``by_op``."""

    def __init__(self, by_op: Counter[str]) -> None:
        super().__init__()
        self.by_op = by_op

    def __torch_function__(self, func, types, args=(), kwargs=None):
        if func in HOST_READS:
            self.by_op[HOST_READS[func]] += 1
        return func(*args, **(kwargs or {}))


class SyncCounter(TorchDispatchMode):
    """Counts host syncs by op name while active: ``with SyncCounter() as syncs: ...``, then
    ``syncs.total`` and ``syncs.by_op``. Besides the aten ops of :func:`op_syncs` it counts the
    reads of :data:`HOST_READS` (``tolist``, ``numpy``, ``cpu``): conservatively, since on a CPU
    every tensor is already on the host, each is counted as the device read it is on a GPU."""

    def __init__(self) -> None:
        super().__init__()
        self.by_op: Counter[str] = Counter()
        self._reads = _HostReads(self.by_op)

    def __enter__(self):
        self._reads.__enter__()
        return super().__enter__()

    def __exit__(self, *exc):
        try:
            return super().__exit__(*exc)
        finally:
            self._reads.__exit__(*exc)

    @property
    def total(self) -> int:
        return sum(self.by_op.values())

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        name = func.overloadpacket.__name__
        if op_syncs(name, args, kwargs):
            self.by_op[name] += 1
        return func(*args, **kwargs)


def count_syncs(fn: Callable[[], Any]) -> tuple[Any, SyncCounter]:
    """``fn()``'s result and the host syncs it made."""
    with SyncCounter() as syncs:
        result = fn()
    return result, syncs


def _cpu_attention_flops(query_shape, key_shape, value_shape, *args, out_shape=None, **kwargs) -> int:
    """CPU flash attention: the formula torch uses for the CUDA kernels (the whole score matrix,
    causal or not), which torch's counter does not register for the CPU kernel."""
    return sdpa_flop_count(query_shape, key_shape, value_shape)


def _cpu_attention_backward_flops(grad_shape, query_shape, key_shape, value_shape, *args, **kwargs) -> int:
    return sdpa_backward_flop_count(grad_shape, query_shape, key_shape, value_shape)


CPU_FLOP_FORMULAS = {
    torch.ops.aten._scaled_dot_product_flash_attention_for_cpu: shape_wrapper(_cpu_attention_flops),
    torch.ops.aten._scaled_dot_product_flash_attention_for_cpu_backward: shape_wrapper(
        _cpu_attention_backward_flops
    ),
}


class FlopCounter(TorchDispatchMode):
    """FLOPs of the ops run while active, by torch's own formulas (``flop_registry``: matmuls,
    convolutions, attention; elementwise ops count zero), the CPU attention kernels counted like
    the CUDA ones. Unlike ``FlopCounterMode`` it tracks no modules, so it also runs under
    activation checkpointing and through the views of leaf parameters that trip its tracker."""

    def __init__(self) -> None:
        super().__init__()
        self.formulas = {**flop_registry, **CPU_FLOP_FORMULAS}
        self.total = 0

    def get_total_flops(self) -> int:
        return self.total

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        formula = self.formulas.get(func.overloadpacket)
        if formula is None:  # as FlopCounterMode: an op without a formula may decompose into some
            with self:
                decomposed = func.decompose(*args, **kwargs)
            if decomposed is not NotImplemented:
                return decomposed
        out = func(*args, **kwargs)
        if formula is not None:
            self.total += int(formula(*args, **kwargs, out_val=out))
        return out


def flop_counter() -> FlopCounter:
    """A :class:`FlopCounter`: ``with flop_counter() as flops: ...``, then ``flops.get_total_flops()``."""
    return FlopCounter()


def count_flops(fn: Callable[[], Any]) -> tuple[Any, int]:
    """``fn()``'s result and its FLOP count (:func:`flop_counter`)."""
    with flop_counter() as counter:
        result = fn()
    return result, int(counter.get_total_flops())


def count_both(fn: Callable[[], Any]) -> tuple[Any, SyncCounter, int]:
    """``fn()``'s result, its host syncs and its FLOPs, counted in one run."""
    with SyncCounter() as syncs, flop_counter() as flops:
        result = fn()
    return result, syncs, flops.get_total_flops()
