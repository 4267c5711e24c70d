"""Stride-2 sparse down-sampling: a kernel-2, stride-2 sparse convolution.

Each coarse cell concatenates the features of its 2^3 children (zeros for empty ones,
slot = the child's offset ``(x%2, y%2, z%2)``) and applies one linear layer; the same
as a dense ``conv3d(kernel_size=2, stride=2)`` evaluated at the occupied coarse cells.
"""

from __future__ import annotations

from torch import nn

from mwl.sparse.tensor import SparseTensor


class SparseDownsample(nn.Module):
    """``SparseTensor`` at resolution R with C channels -> resolution R/2 with ``out_dim``."""

    def __init__(self, in_dim: int, out_dim: int) -> None:
        super().__init__()
        self.in_dim = in_dim
        self.linear = nn.Linear(8 * in_dim, out_dim)

    def forward(self, x: SparseTensor) -> SparseTensor:
        """The coarse cells (:meth:`SparseTensor.parents`: planned, or built on the first call for
        these cells) with features ``[Mp, out_dim]``."""
        coarse, parent = x.parents(2)  # (Mp cells), (M,)
        offset = x.coords[:, 1:] % 2  # (M, 3)
        slot = (offset[:, 0] * 2 + offset[:, 1]) * 2 + offset[:, 2]  # (M,)
        children = x.feats.new_zeros(coarse.coords.shape[0], 8, self.in_dim)  # (Mp, 8, C)
        children = children.index_put((parent, slot), x.feats)
        return coarse.replace(self.linear(children.flatten(1)))  # (Mp, out_dim)
