"""Hidden rows by the cross-attention group a level head scores them in: :class:`QueryGroups`
(the grouping) and :class:`HeadGroups` (a head's rows with what its groups hold), shared by the
teacher-forced forward (``MeshWeaver.level_logits``), generation and the heads themselves."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import torch
from torch import Tensor

from mwl.model.grid import Grid, VoxelLevels, read_sizes
from mwl.sparse import group_slots
from mwl.sparse.tensor import group_counts


@dataclass(frozen=True)
class QueryGroups:
    """Hidden rows ``[N]`` by cross-attention group: ``groups`` ``[U]`` the group ids and
    ``queries`` ``[U, Q]`` the rows of each (row indices, ``-1`` padding). ``single``: one row
    per entry, in row order (U = N, Q = 1), built without a shape that depends on the data.
    Else ``slots`` ``[N]`` are the flat positions ``u * Q + rank`` of the filled query slots in
    grouped order and ``owner`` ``[N]`` their groups ``u`` (gathers instead of boolean masks, so
    no host sync), and ``query_sizes`` (the fewest and most rows of a group) and ``slot_sizes``
    (the groups' feature slots in all, the fewest and the most of a group) size the packed layout.
    """

    groups: Tensor
    queries: Tensor
    single: bool
    slots: Tensor | None = None
    owner: Tensor | None = None
    query_sizes: tuple[int, int] | None = None
    slot_sizes: tuple[int, int, int] | None = None

    @staticmethod
    def sizes(counts: Tensor, slot_counts: Tensor) -> Tensor:
        """What sizes the grouping of rows that fall ``counts`` ``[G]`` to each group id, whose
        groups hold ``slot_counts`` ``[G]`` feature slots: ``[6]`` int64 on the device (distinct
        groups U, the most and the fewest rows of a group, the U groups' slots in all, the most and
        the fewest of a group; zeros without rows), for :meth:`of` once read to the host."""
        present = counts > 0  # (G,)
        most_rows = counts.max()
        slots = torch.where(present, slot_counts, 0)  # (G,)
        most_slots = slots.max()
        fewest_rows = torch.where(present, counts, most_rows).min()
        fewest_slots = torch.where(present, slot_counts, most_slots).min()
        return torch.stack([present.sum(), most_rows, fewest_rows, slots.sum(), most_slots, fewest_slots])

    @classmethod
    def of(cls, group: Tensor, slot_counts: Tensor, sizes: Sequence[int] | None = None) -> QueryGroups:
        """The rows of each distinct group of ``group`` ``[N]`` (ids in ``[0, G)``, groups of
        ``slot_counts`` ``[G]`` feature slots) together, groups in ascending order, rows in row
        order (training's many rows per group). ``sizes``: :meth:`sizes` of them read to the host
        by the caller (a plan reads those of many groupings at once), else read here: one sync."""
        counts = group_counts(group, slot_counts.shape[0])  # (G,) rows per group id
        if sizes is None:
            sizes = read_sizes([cls.sizes(counts, slot_counts)])[0]
        distinct, most_rows, fewest_rows, slots, most_slots, fewest_slots = sizes
        inverse = distinct_rank(counts)[group]  # (N,) each row's group among the distinct ones
        unique = group.new_empty(distinct).scatter_(0, inverse, group)  # (U,) ascending
        members = counts[unique]  # (U,) rows per group
        queries = group_slots(inverse, distinct, members, most_rows)[0]  # (U, Q)
        position, owner = left_packed(members, most_rows, group.shape[0])  # (N,), (N,)
        return cls(
            unique,
            queries,
            False,
            position,
            owner,
            (fewest_rows, most_rows),
            (slots, fewest_slots, most_slots),
        )

    @classmethod
    def per_row(cls, group: Tensor) -> QueryGroups:
        """Every row of ``group`` ``[N]`` a group of its own: rows that share a group attend to
        it apart, to the same result. Generation's rows (one per input, each of its own input's
        group but for BOS / EOS rows' null group above level 0) are scored so, with no host sync."""
        return cls(group, torch.arange(group.shape[0], device=group.device)[:, None], True)

    def flat(self, x: Tensor) -> Tensor:
        """The entries ``[N, ...]`` of the filled query slots of ``x`` ``[U, Q, ...]``, in grouped
        order (``flat(queries)``: the row of each)."""
        return x[:, 0] if self.single else x.flatten(0, 1)[self.slots]

    def per_group(self, x: Tensor) -> Tensor:
        """The entry of each query's group of ``x`` ``[U, ...]``: ``[N, ...]`` in grouped order
        (:meth:`flat` of ``x`` repeated over the query slots)."""
        return x if self.single else x[self.owner]


@dataclass(eq=False, kw_only=True)
class HeadGroups:
    """The hidden rows ``[N]`` of level ``level``'s head with their cross-attention groups
    ``group`` ``[N]`` (batch item at level 0, parent cell above: ids into ``voxels.tables[level]``),
    and what the head and the scaffold read of them, each computed when first asked for (a
    linear head reads none of it; the pointer and the scaffold share the candidate columns).

    ``per_row``: score every row as a group of its own (:meth:`QueryGroups.per_row`; what
    generation's one row per input asks for), with no host sync. Else the rows of a group attend
    together (:meth:`QueryGroups.of`), sized by ``sizes`` where the caller has read them
    (``MeshWeaver.supervised_rows`` does for every level at once), else with one host sync."""

    level: int
    group: Tensor
    voxels: VoxelLevels
    grid: Grid
    per_row: bool = False
    sizes: Sequence[int] | None = None

    @cached_property
    def rows(self) -> QueryGroups:
        """The rows by group."""
        if self.per_row:
            return QueryGroups.per_row(self.group)
        return QueryGroups.of(self.group, self.voxels.masks[self.level].sum(1), self.sizes)

    @cached_property
    def table(self) -> Tensor:
        """Feature rows ``[U, S]`` of each group's slots (column 0 the null slot, padding ``M``)."""
        return self.voxels.tables[self.level][self.rows.groups]

    @cached_property
    def mask(self) -> Tensor:
        """Bool ``[U, S]``: the filled slots of :attr:`table`."""
        return self.voxels.masks[self.level][self.rows.groups]

    @cached_property
    def slots(self) -> Tensor:
        """Feature rows ``[U, S - 1]`` of the candidate slots (padding on the last row: its
        :attr:`columns` entry is the dummy class)."""
        return self.table[:, 1:].clamp(max=self.voxels.classes[self.level].shape[0] - 1)

    @cached_property
    def order(self) -> Tensor:
        """The query rows ``[N]`` in grouped order."""
        return self.rows.flat(self.rows.queries)

    @cached_property
    def columns(self) -> Tensor:
        """Class ``[N, S - 1]`` of each grouped row's candidate slots, ``V_l`` (a dummy column)
        where a slot is empty; at level 0 with center_vocab ``[N, 2 (S - 1)]``: each cell's center
        id follows, a center pointing at the same cell as its vertex id."""
        vocab = self.grid.vocab_sizes[self.level]
        classes = self.voxels.classes[self.level][self.slots]  # (U, S - 1)
        column = torch.where(self.mask[:, 1:], classes, vocab)  # (U, S - 1)
        column = self.rows.per_group(column)  # (N, S - 1)
        if self.level > 0 or not self.grid.center_vocab:
            return column
        center = torch.where(column < vocab, column + self.grid.center_offset, vocab)
        return torch.cat([column, center], dim=1)


def distinct_rank(counts: Tensor) -> Tensor:
    """The rank ``[G]`` of each group id among those that hold elements (``counts`` ``[G]`` > 0):
    indexed by the elements' group ids, the ``inverse`` of ``torch.unique`` without its host sync."""
    return torch.cumsum(counts > 0, 0) - 1


def left_packed(counts: Tensor, width: int, total: int) -> tuple[Tensor, Tensor]:
    """Flat positions ``[total]`` of the first ``counts[u]`` entries of each row ``u`` of a
    ``[U, width]`` table, row by row, and the row of each ``[total]``: ``table[mask]`` as one
    gather where ``mask`` holds those entries (a boolean mask is a host sync); ``total`` is
    ``counts.sum()``, known to the caller."""
    row = torch.repeat_interleave(
        torch.arange(counts.shape[0], device=counts.device), counts, output_size=total
    )
    starts = torch.cumsum(counts, 0) - counts  # (U,)
    return row * width + torch.arange(total, device=counts.device) - starts[row], row
