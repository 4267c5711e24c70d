"""The cells of every stage of a sparse encoder, planned from its input cells in one pass.

An encoder that halves the resolution stage by stage and attends within shifted windows at each
stage needs, per stage, the coarse cells and every cell's parent (``torch.unique`` of the halved
coordinates) and, per stage and shift, the window grouping (``torch.unique`` of the window keys)
with the window count and the largest (and, packed, smallest) window: each of those is a host
sync when built where it is first used, 19 at 128^3 with 4 stages and 2 shifts (27 packed). All
of them depend
on the input cells alone, so :class:`SparsePlan` computes every key of every stage and partition
for each input cell, ranks them all with one batched sort, and reads the few sizes the host needs
in one transfer.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from itertools import accumulate, pairwise

import torch
from torch import Tensor

from mwl.sparse.attention import WindowPartition, partition_key, window_ids
from mwl.sparse.tensor import SparseTensor, group_counts, linear_keys, parents_key


def dense_ranks(keys: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Rank of every key among the distinct keys of its row, with no data-dependent shape (unlike
    ``torch.unique``, which sizes its output on the host).

    ``keys`` ``[K, N]`` -> ``ids`` ``[K, N]`` (the rank in ``[0, distinct)``: equal keys share it,
    ascending with the key, what ``torch.unique(row, return_inverse=True)`` gives),
    ``representative`` ``[K, N]`` bool (exactly one element of each distinct key) and ``distinct``
    ``[K]``.
    """
    ordered, order = keys.sort(dim=1)  # (K, N)
    new = torch.ones_like(ordered, dtype=torch.bool)  # (K, N) the first of each key, in sorted order
    new[:, 1:] = ordered[:, 1:] != ordered[:, :-1]
    ids = torch.empty_like(order).scatter_(1, order, new.cumsum(1) - 1)
    representative = torch.empty_like(new).scatter_(1, order, new)
    return ids, representative, new.sum(1)


@dataclass
class SparsePlan:
    """The cells of every stage of a sparse encoder and what its ops ask of them, built once per
    forward from the input cells with one host sync, however many stages and blocks follow.

    ``stages[s]``: the cells at ``resolution >> s`` (``s`` in ``[0, S)``; stage 0 the input cells),
    sorted by key, as a tensor with no feature channels (``[M_s, 0]``) whose ``cell_cache`` holds the
    window partition of each planned ``(window, shift)`` (read by
    :func:`mwl.sparse.window_partition`) and, for ``s < S - 1``, its parent cells ``stages[s + 1]``
    with the parent row of every cell (read by :meth:`SparseTensor.parents` with factor 2, hence by
    :class:`mwl.sparse.SparseDownsample`); ``replace`` gives a stage its features and keeps all that.
    ``item_width``: the most input cells of one batch item (the padded width of a per-item layout).

    The tables are those the stage-by-stage construction builds (``SparseTensor.coarsen`` and
    ``WindowPartition.of``; tests/sparse/test_plan.py), so a planned forward computes the same.
    """

    stages: list[SparseTensor]
    item_width: int

    @classmethod
    def build(cls, x: SparseTensor, n_stages: int, windows: Sequence[tuple[int, int]]) -> SparsePlan:
        """The plan of ``n_stages`` stages of ``x``'s cells, each partitioned into the windows of
        every ``(window, shift)`` in ``windows``.

        Each input cell's key at every stage and its window key in every partition (a row of
        ``[S + S W, M]`` keys each) are ranked together by :func:`dense_ranks`: a stage's ranks are
        the rows of its cells, a partition's the window ids. The cell counts of the stages, the
        window counts of the partitions with their smallest and largest window and the cells per
        batch item are read in one ``tolist()``, the plan's one sync; then every table is a slice
        or a gather of what is on the device.
        """
        m, n_parts = x.coords.shape[0], n_stages * len(windows)
        res = [x.resolution >> s for s in range(n_stages)]
        cells = [torch.cat([x.coords[:, :1], x.coords[:, 1:] >> s], 1) for s in range(n_stages)]  # S x (M, 4)
        keys = [linear_keys(c, r) for c, r in zip(cells, res, strict=True)]
        keys += [window_ids(c, r, w, h) for c, r in zip(cells, res, strict=True) for w, h in windows]
        ids, representative, distinct = dense_ranks(torch.stack(keys))  # (S + S W, M) x 2, (S + S W,)
        rows, groups = ids[:n_stages], ids[n_stages:]  # (S, M) stage rows, (S W, M) window ids
        # the first input cell of every stage cell (columns past a stage's cell count keep M)
        arange = torch.arange(m, device=x.coords.device).expand_as(rows)  # (S, M)
        first_cell = torch.full_like(rows, m).scatter_reduce_(1, rows, arange, "amin")  # (S, M)
        # stage cells per window: one representative input cell of each, counted (one column more
        # than windows can fill, so that no reduction is over nothing)
        owner = representative[:n_stages, None].expand(-1, len(windows), -1).reshape(n_parts, m)  # (S W, M)
        sizes = groups.new_zeros(n_parts, m + 1).scatter_add_(1, groups, owner.long())  # (S W, M + 1)
        largest = sizes.amax(1)  # (S W,)
        real = torch.arange(m + 1, device=x.coords.device) < distinct[n_stages:, None]  # (S W, M + 1)
        smallest = sizes.where(real, largest[:, None]).amin(1)  # (S W,)
        per_item = group_counts(x.coords[:, 0], x.batch_size)  # (B,)
        host = torch.cat([distinct, smallest, largest, per_item]).tolist()  # the plan's one host sync
        bounds = list(accumulate([0, n_stages, n_parts, n_parts, n_parts, x.batch_size]))
        n_cells, n_groups, lo, hi, per_item = (host[a:b] for a, b in pairwise(bounds))

        first_cells = [first_cell[s, :n] for s, n in enumerate(n_cells)]  # S x (M_s,)
        stages = [
            SparseTensor(c[f], x.feats.new_zeros(f.shape[0], 0), r, x.batch_size)  # (M_s, 4) sorted by key
            for c, f, r in zip(cells, first_cells, res, strict=True)
        ]
        for s, (stage, cell) in enumerate(zip(stages, first_cells, strict=True)):
            for j, (window, shift) in enumerate(windows):
                p = s * len(windows) + j
                partition = WindowPartition(groups[p, cell], sizes[p, : n_groups[p]], (lo[p], hi[p]))
                stage.cell_cache[partition_key(window, shift)] = partition
            if s + 1 < n_stages:
                stage.cell_cache[parents_key(2)] = stages[s + 1], rows[s + 1, cell]
        return cls(stages, max(per_item, default=0))
