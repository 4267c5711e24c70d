"""The sizes of a batch that its training step's memory depends on: exactly from a collated
batch (:func:`batch_shape`, by the same grouping code the model runs) or estimated from the two
counts a shard's record table holds per sample (:func:`estimated_sample`), and how samples
combine into a batch as the code pads them (:func:`combine`)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from mwl.batch import MeshBatch
from mwl.model.config import ModelConfig
from mwl.model.grid import Grid, VoxelLevels
from mwl.model.meshweaver import occupancy_pyramid
from mwl.sparse import SparseTensor, window_groups

# Per-sample sizes estimated from (token rows, voxels) alone, measured on the 107 shared meshes
# (partition 16 x 8, window 8; see docs/training.md): each a high percentile, so that the
# estimate errs towards more memory.
STAGE_FITS: tuple[tuple[float, float], ...] = ((0.342, 0.982), (0.136, 0.933), (0.170, 0.80))
"""Occupied cells of the stage 1, 2, 3 halvings below R: ``a * voxels ** b`` (a log-log fit of
the meshes, ``a`` raised to its largest residual: 1.20, 1.23, 1.69); further stages use the last,
every stage at most r^3 cells and at most the stage above."""
GROUP_FILL = 0.62
"""Most occupied cells in one window (and children of one parent cell) / window edge^3: 90th percentile."""
WINDOW_FILL = 1.15
"""Occupied cells per window / window edge^2 (a surface), the median."""
VERTEX_SHARE = 0.9
"""Rows that carry a vertex (levels >= 1 score only those): 0.85-0.88 on the meshes."""
QUERY_SLOTS_PER_ROW = 10.5
"""Padded query slots of a level >= 1 head (groups x most rows in one group) / its rows: 5.5 median,
10.5 at the 90th percentile (rows crowd into the cells of detailed parts)."""


@dataclass(frozen=True)
class SampleShape:
    """The sizes of one sample that its share of a batch's memory depends on.

    rows:    token rows T (EOS row included).
    stages:  occupied cells per encoder stage, resolution R, R/2, …, D_0.
    windows: per encoder block (stage-major, shift alternating): (windows, most cells in one).
    heads:   per decoder level: (rows scored, attention groups, most rows in one group,
             slots of the widest group including the null slot).
    exact:   computed from the sample's arrays (else estimated from rows and voxels).
    """

    rows: int
    stages: tuple[int, ...]
    windows: tuple[tuple[int, int], ...]
    heads: tuple[tuple[int, int, int, int], ...]
    exact: bool = True


@dataclass(frozen=True)
class BatchSizes:
    """The sizes of a batch that the saved bytes are affine in (:func:`columns`): sums over the
    samples, the longest sample, and the padded slots of the attention groups.

    samples, batch_rows, max_rows, points: B, B x longest T, longest T, B x points.
    rows, query_slots, key_slots, row_slots: per level, the scored rows N; groups x most rows in
        one group (queries padded); groups x widest group (keys padded, null slot included);
        N x widest group without the null slot (the pointer head's candidate columns).
    voxels: occupied cells per encoder stage; window_slots: windows x fullest window per block.
    """

    samples: int
    batch_rows: int
    max_rows: int
    points: int
    rows: tuple[int, ...]
    query_slots: tuple[int, ...]
    key_slots: tuple[int, ...]
    row_slots: tuple[int, ...]
    voxels: tuple[int, ...]
    window_slots: tuple[int, ...]

    def vector(self) -> list[int]:
        """The fields flattened in a fixed order (what :class:`BatchCost` takes dot products with)."""
        return [
            self.samples,
            self.batch_rows,
            self.max_rows,
            self.points,
            *self.rows,
            *self.query_slots,
            *self.key_slots,
            *self.row_slots,
            *self.voxels,
            *self.window_slots,
        ]

    @classmethod
    def unit(cls, like: BatchSizes, index: int | None) -> BatchSizes:
        """The record shaped like ``like`` with field ``index`` of :meth:`vector` 1, all others 0."""
        flat = [int(i == index) for i in range(len(like.vector()))]
        out, at = [], 0
        for value in (
            like.samples,
            like.batch_rows,
            like.max_rows,
            like.points,
            like.rows,
            like.query_slots,
            like.key_slots,
            like.row_slots,
            like.voxels,
            like.window_slots,
        ):
            width = len(value) if isinstance(value, tuple) else 1
            out.append(tuple(flat[at : at + width]) if isinstance(value, tuple) else flat[at])
            at += width
        return cls(*out)


@dataclass(frozen=True)
class BatchShape:
    """Samples batched as the code pads them: the decoder pads every sample to the longest, a
    window or head group table is as wide as the widest group of the batch."""

    samples: tuple[SampleShape, ...]
    points: int = 4096

    def sizes(self) -> BatchSizes:
        """The :class:`BatchSizes` of this batch."""
        return combine(self.samples, self.points)


def combine(samples: Sequence[SampleShape], points: int) -> BatchSizes:
    """Sums, maxima and padded slots of a batch of ``samples`` with ``points`` points each."""
    first = samples[0]
    longest = max(s.rows for s in samples)
    levels, blocks = range(len(first.heads)), range(len(first.windows))
    rows = [sum(s.heads[lv][0] for s in samples) for lv in levels]
    groups = [sum(s.heads[lv][1] for s in samples) for lv in levels]
    most = [max(s.heads[lv][2] for s in samples) for lv in levels]
    widest = [max(s.heads[lv][3] for s in samples) for lv in levels]
    return BatchSizes(
        samples=len(samples),
        batch_rows=len(samples) * longest,
        max_rows=longest,
        points=len(samples) * points,
        rows=tuple(rows),
        query_slots=tuple(g * q for g, q in zip(groups, most, strict=True)),
        key_slots=tuple(g * w for g, w in zip(groups, widest, strict=True)),
        row_slots=tuple(n * (w - 1) for n, w in zip(rows, widest, strict=True)),
        voxels=tuple(sum(s.stages[i] for s in samples) for i in range(len(first.stages))),
        window_slots=tuple(
            sum(s.windows[k][0] for s in samples) * max(s.windows[k][1] for s in samples) for k in blocks
        ),
    )


def stage_resolutions(config: ModelConfig) -> list[int]:
    """Encoder stage resolutions R, R/2, …, D_0 (as ``SparseVoxelEncoder`` builds them)."""
    stages, r = [], config.resolution
    while r >= config.partition[0]:
        stages.append(r)
        r //= 2
    return stages


def level_resolutions(config: ModelConfig) -> list[int]:
    """Resolutions D_0, D_0 x D_1, … of the partition levels (the feature levels F[l])."""
    return [math.prod(config.partition[: lv + 1]) for lv in range(config.n_levels)]


def sample_shapes(batch: MeshBatch, config: ModelConfig) -> list[SampleShape]:
    """Exact sizes of every sample of ``batch``, by the same grouping code the model runs."""
    b = batch.batch_size
    empty = batch.points.new_zeros(batch.voxel_coords.shape[0], 0)
    x = SparseTensor.from_coords(batch.voxel_coords, empty, config.resolution, b)
    stages: list[list[int]] = []
    windows: list[list[tuple[int, int]]] = []
    for i, _ in enumerate(stage_resolutions(config)):
        if i > 0:
            coords, _ = x.coarsen(2)
            x = SparseTensor(coords, x.feats.new_zeros(coords.shape[0], 0), x.resolution // 2, b)
        item = x.coords[:, 0]  # (M,)
        stages.append(torch.bincount(item, minlength=b).tolist())
        for block in range(config.encoder_depth):
            group, n_groups = window_groups(x, config.window, config.window // 2 if block % 2 else 0)
            windows.append(_per_sample_groups(group, n_groups, item, b))
    levels = VoxelLevels.build(
        occupancy_pyramid(batch.voxel_coords, config.partition, b, batch.points), config.partition
    )
    grid = Grid(config.tokenizer())
    tokens = batch.tokens  # (B, T, n_levels)
    valid = torch.arange(tokens.shape[1], device=tokens.device)[None] < batch.lengths[:, None]  # (B, T)
    heads: list[list[tuple[int, int, int, int]]] = []
    for lv in range(config.n_levels):
        rows = (valid & (tokens[:, :, lv] >= 0)).nonzero()  # (N, 2)
        parent = None if lv == 0 else grid.cells(tokens[rows[:, 0], rows[:, 1]], upto=lv)[lv - 1]
        group = levels.group_of(lv, rows[:, 0], parent)  # (N,)
        heads.append(_per_sample_heads(levels, lv, rows[:, 0], group, b))
    return [
        SampleShape(
            rows=int(batch.lengths[i]),
            stages=tuple(s[i] for s in stages),
            windows=tuple(w[i] for w in windows),
            heads=tuple(h[i] for h in heads),
        )
        for i in range(b)
    ]


def _per_sample_groups(
    group: torch.Tensor, n_groups: int, item: torch.Tensor, b: int
) -> list[tuple[int, int]]:
    """(groups, largest group) of each batch item, for a grouping ``group`` ``[M]`` of cells of items ``item``."""
    counts = torch.bincount(group, minlength=n_groups)  # (G,)
    owner = torch.zeros(n_groups, dtype=torch.long, device=group.device).scatter_(0, group, item)  # (G,)
    per_item = torch.bincount(owner, minlength=b).tolist()
    largest = torch.zeros(b, dtype=torch.long, device=group.device).scatter_reduce(0, owner, counts, "amax")
    return list(zip(per_item, largest.tolist(), strict=True))


def _per_sample_heads(
    levels, level: int, item: torch.Tensor, group: torch.Tensor, b: int
) -> list[tuple[int, int, int, int]]:
    """(rows, groups, most rows in a group, widest group's slots) of each batch item at ``level``:
    rows of items ``item`` ``[N]`` in head groups ``group`` ``[N]``. A group's slots are its
    occupied cells plus the null slot; the table is as wide as the widest group of the batch,
    used or not (``VoxelLevels.tables``)."""
    width = levels.masks[level].sum(1)  # (G,) valid slots per group
    if level == 0:
        owner = torch.arange(b, device=width.device)
    else:  # groups are the parent level's cells, then one empty group
        prev = levels.feats[level - 1].coords[:, 0]
        owner = torch.cat([prev, prev.new_full((1,), -1)])
    out = []
    for i in range(b):
        mine = group[item == i]
        _, inverse = torch.unique(mine, return_inverse=True)
        most = int(torch.bincount(inverse).max()) if len(mine) else 0
        slots = int(width[owner == i].max()) if bool((owner == i).any()) else 1
        out.append((len(mine), int(inverse.max()) + 1 if len(mine) else 0, most, slots))
    return out


def batch_shape(batch: MeshBatch, config: ModelConfig) -> BatchShape:
    """The exact :class:`BatchShape` of a collated batch."""
    return BatchShape(tuple(sample_shapes(batch, config)), points=batch.points.shape[1])


def estimated_sample(rows: int, voxels: int, config: ModelConfig) -> SampleShape:
    """The sizes of a sample known only by its token rows and voxels at resolution R (what a
    shard's record table holds), from the measured factors above."""
    stages = [max(1, voxels)]
    for i, r in enumerate(stage_resolutions(config)[1:]):
        a, b = STAGE_FITS[min(i, len(STAGE_FITS) - 1)]
        stages.append(max(1, min(r**3, stages[-1], math.ceil(a * stages[0] ** b))))
    w = config.window
    windows = []
    for m in stages:
        windows += [(math.ceil(m / (WINDOW_FILL * w * w)), max(1, min(m, math.ceil(GROUP_FILL * w**3))))]
    windows = [pair for pair in windows for _ in range(config.encoder_depth)]
    cells = dict(zip(stage_resolutions(config), stages, strict=True))
    level_cells = [cells[r] for r in level_resolutions(config)]
    heads = [(rows, 1, rows, level_cells[0] + 1)]
    scored = math.ceil(VERTEX_SHARE * rows)
    for lv in range(1, config.n_levels):
        parents = max(1, min(level_cells[lv - 1], scored))
        most = min(scored, math.ceil(QUERY_SLOTS_PER_ROW * scored / parents))
        children = min(level_cells[lv], math.ceil(GROUP_FILL * config.partition[lv] ** 3))
        heads.append((scored, parents, most, children + 1))
    return SampleShape(rows, tuple(stages), tuple(windows), tuple(heads), exact=False)
