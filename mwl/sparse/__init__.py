"""Sparse voxel tensors in plain PyTorch (docs/model.md): linearised-key lookup, stride-2
down-sampling and shifted-window self-attention, padded or on packed rows, and the plan of an
encoder's cells at every stage built up front with one host sync. CPU and GPU, autograd
everywhere."""

from mwl.sparse.attention import SparseWindowAttention, WindowPartition, window_groups, window_partition
from mwl.sparse.downsample import SparseDownsample
from mwl.sparse.packed import AttentionLayout, PackedGroups, pack_groups, packed_attention, use_packed
from mwl.sparse.plan import SparsePlan
from mwl.sparse.tensor import SparseTensor, group_slots, group_table

__all__ = [
    "AttentionLayout",
    "PackedGroups",
    "SparseDownsample",
    "SparsePlan",
    "SparseTensor",
    "SparseWindowAttention",
    "WindowPartition",
    "group_slots",
    "group_table",
    "pack_groups",
    "packed_attention",
    "use_packed",
    "window_groups",
    "window_partition",
]
