"""Sparse voxel tensors in plain PyTorch (docs/model.md): linearised-key lookup, stride-2
down-sampling and shifted-window self-attention. CPU and GPU, autograd everywhere."""

from mwl.sparse.attention import SparseWindowAttention, window_groups
from mwl.sparse.downsample import SparseDownsample
from mwl.sparse.tensor import SparseTensor, group_table

__all__ = ["SparseDownsample", "SparseTensor", "SparseWindowAttention", "group_table", "window_groups"]
