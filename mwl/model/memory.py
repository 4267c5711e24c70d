"""Predicted memory of one training step: how many bytes a batch costs before it is run.

A training step holds the parameters, their gradients and the two AdamW moments (16 bytes
per parameter, 4 more for DDP's gradient buckets, 2 more for the bf16 weight copies autocast
keeps), the tensors autograd saves for the backward pass, and for a moment in the backward
pass the gradients of the largest of them. The saved tensors scale with a handful of sizes
of the batch (:class:`BatchShape`): decoder positions (every sample padded to the longest,
plus the condition tokens), the rows each level head scores, the occupied voxels of every
encoder stage, and the padded slots of the attention groups (windows of the sparse encoder,
parent cells of the level heads), which the code pads to the largest group of the batch.

Each part of the model (:data:`GROUPS`) saves ``sum(units * bytes per unit)``: the units
are products of a batch size and a width of the config (``decoder positions x blocks x
dim``, ``window slots x encoder heads``, …, see :func:`columns`) and the bytes per unit
(:data:`COEFFICIENTS`) are fitted by :func:`calibrate`, which counts the bytes autograd
saves (``torch.autograd.graph.saved_tensors_hooks``) in the real model on the CPU for
several configs and batches and solves a non-negative least-squares problem per part.
``python -m mwl.model.memory calibrate`` reruns that fit.

Sizes come either exactly from a batch (:func:`batch_shape`) or from the two counts the
shards' record tables hold per sample, token rows and voxels (:func:`estimated_sample`,
with conservative factors measured on real meshes, see ``docs/training.md``).
``python -m mwl.model.memory SHARDS --preset paper`` or ``--config configs/paper.yaml
--faces 16000`` prints what the largest batch costs.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Literal

import torch

from mwl.batch import MeshBatch
from mwl.model.config import ModelConfig

Precision = Literal["fp32", "bf16"]
PRECISIONS: tuple[str, ...] = ("fp32", "bf16")
GIB = 2**30

GROUPS: tuple[str, ...] = (
    "decoder",
    "levels",
    "embedding",
    "heads",
    "pointnet",
    "windows",
    "stages",
    "points",
)
"""Parts of the model whose saved tensors are fitted separately (module name prefixes below)."""

_GROUP_OF_MODULE: tuple[tuple[str, str], ...] = (  # first matching prefix of the innermost module's name
    ("decoder.levels", "decoder"),
    ("decoder.level_in", "levels"),
    ("decoder.choice", "levels"),
    ("decoder.heads", "heads"),
    ("embedding", "embedding"),
    ("voxel_encoder.pointnet", "pointnet"),
    ("voxel_encoder.blocks", "windows"),
    ("voxel_encoder", "stages"),
    ("point_encoder", "points"),
)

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


# --------------------------------------------------------------------------- shapes


def stage_resolutions(config: ModelConfig) -> list[int]:
    """Encoder stage resolutions R, R/2, …, D_0 (as ``SparseVoxelEncoder`` builds them)."""
    stages, r = [], config.resolution
    while r >= config.partition[0]:
        stages.append(r)
        r //= 2
    return stages


def level_resolutions(config: ModelConfig) -> list[int]:
    return [math.prod(config.partition[: lv + 1]) for lv in range(config.n_levels)]


def sample_shapes(batch: MeshBatch, config: ModelConfig) -> list[SampleShape]:
    """Exact sizes of every sample of ``batch``, by the same grouping code the model runs."""
    from mwl.model.grid import Grid, VoxelLevels
    from mwl.model.meshweaver import occupancy_pyramid
    from mwl.sparse import SparseTensor, window_groups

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


# --------------------------------------------------------------------------- the linear model


def columns(sizes: BatchSizes, config: ModelConfig) -> dict[str, dict[str, float]]:
    """Units of every group: ``{group: {column: count}}``; saved bytes = sum(count x coefficient).

    A column is a size of the batch times a width of the config: ``blk.*`` every decoder
    block, ``d0.D`` what level-0 blocks save more (their residual stream stays fp32 under
    autocast; finer levels start from the bf16 level-input projection), ``*.D`` dim, ``*.H``
    the SwiGLU width, ``*.h`` heads, ``*.C`` encoder_dim; see the module docstring. Every
    column is affine in the fields of ``sizes`` (:class:`BatchCost` relies on it).
    """
    c = config
    g = c.cond_tokens
    positions = sizes.samples * g + sizes.batch_rows  # decoder rows: every sample padded to the longest, + G
    embedded = sizes.batch_rows - sizes.samples  # rows 0..T-2 are the inputs of rows 1..T-1
    hidden, enc_hidden = c.mlp_hidden(c.dim), c.mlp_hidden(c.encoder_dim)
    first, blocks = c.layers[0], sum(c.layers)
    out: dict[str, dict[str, float]] = {}
    out["decoder"] = {
        "blk.D": positions * blocks * c.dim,
        "blk.H": positions * blocks * hidden,
        "blk.h": positions * blocks * c.heads,
        "blk.1": positions * blocks,
        "d0.D": positions * first * c.dim,
        "rope": (g + sizes.max_rows) * c.n_levels * c.dim // c.heads,
    }
    out["levels"] = {"lv.D": positions * (c.n_levels - 1) * c.dim, "lv.1": positions * (c.n_levels - 1)}
    width = c.encoder_dim if c.vertex_repr == "voxel" else c.dim
    out["embedding"] = {"e.C": embedded * c.n_levels * width, "e.D": embedded * c.dim, "e.1": embedded}
    stage_of = {r: i for i, r in enumerate(stage_resolutions(c))}
    level_cells = [sizes.voxels[stage_of[r]] for r in level_resolutions(c)]
    vocab = _vocab_sizes(c)
    center = [2 if lv == 0 and c.center_vocab else 1 for lv in range(c.n_levels)]
    out["heads"] = {
        "h.ND": sum(sizes.rows) * c.dim,
        "h.N": sum(sizes.rows),
        "h.NV": sum(n * v for n, v in zip(sizes.rows, vocab, strict=True)),
        "h.NS": sum(n * k for n, k in zip(sizes.row_slots, center, strict=True)),
        "h.QD": sum(sizes.query_slots) * c.dim,
        "h.Qh": sum(sizes.query_slots) * c.heads,
        "h.SC": sum(sizes.key_slots) * c.encoder_dim,
        "h.SD": sum(sizes.key_slots) * c.dim,
        "h.MC": sum(level_cells) * c.encoder_dim,
    }
    fine, k = sizes.voxels[0], c.voxel_neighbours
    out["pointnet"] = {
        "p.kP": fine * k * c.pointnet_dim,
        "p.k": fine * k,
        "p.P": fine * c.pointnet_dim,
        "p.C": fine * c.encoder_dim,
    }
    voxels, slots = sum(sizes.voxels) * c.encoder_depth, sum(sizes.window_slots)
    out["windows"] = {
        "w.MC": voxels * c.encoder_dim,
        "w.MH": voxels * enc_hidden,
        "w.M": voxels,
        "w.SC": slots * c.encoder_dim,
        "w.Sh": slots * c.encoder_heads,
        "w.S": slots,
    }
    out["stages"] = {
        "s.MC": sum(sizes.voxels) * c.encoder_dim,
        "s.MF": sum(sizes.voxels) * c.fourier_freqs,
        "s.down": sum(sizes.voxels[1:]) * 8 * c.encoder_dim,
        "s.LC": sum(level_cells) * c.encoder_dim,
    }
    cond = sizes.samples * g * c.cond_layers
    out["points"] = {
        "pt.D": sizes.points * c.dim,
        "pt.F": sizes.points * c.fourier_freqs,
        "pt.1": sizes.points,
        "pt.bD": cond * c.dim,
        "pt.bH": cond * hidden,
        "pt.GD": sizes.samples * g * c.dim,
    }
    return out


def _vocab_sizes(config: ModelConfig) -> list[int]:
    return list(config.tokenizer().vocab_sizes)


def _coefficient_key(precision: str, checkpointing: bool) -> str:
    return precision + ("+ckpt" if checkpointing else "")


def predicted_saved(
    sizes: BatchSizes,
    config: ModelConfig,
    precision: Precision = "bf16",
    checkpointing: bool | None = None,
    coefficients: dict[str, dict[str, float]] | None = None,
) -> dict[str, float]:
    """Bytes each group saves for the backward pass (``checkpointing`` None: the config's)."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    ckpt = config.grad_checkpointing if checkpointing is None else checkpointing
    table = coefficients or COEFFICIENTS
    plain, decoder = table[precision], table[_coefficient_key(precision, ckpt)]
    out = {}
    for group, units in columns(sizes, config).items():
        coef = decoder if group == "decoder" else plain
        out[group] = sum(count * coef[name] for name, count in units.items())
    return out


# --------------------------------------------------------------------------- the whole step


@dataclass
class MemoryEstimate:
    """Predicted bytes of one training step, by part (``parts``) and in all (``total``)."""

    parts: dict[str, float]

    @property
    def total(self) -> float:
        return sum(self.parts.values())

    def table(self) -> str:
        lines = [f"{name:>12}  {value / GIB:8.2f} GiB" for name, value in self.parts.items()]
        return "\n".join(lines + [f"{'total':>12}  {self.total / GIB:8.2f} GiB"])


def parameter_counts(config: ModelConfig) -> tuple[int, int]:
    """(all parameters, weights of linear layers: what autocast casts) of a model of ``config``."""
    from mwl.model import MeshWeaver

    with torch.device("meta"):
        model = MeshWeaver(config)
    total = sum(p.numel() for p in model.parameters())
    linear = sum(m.weight.numel() for m in model.modules() if isinstance(m, torch.nn.Linear))
    return total, linear


def static_bytes(params: tuple[int, int], precision: str, ddp: bool) -> dict[str, float]:
    """What a step holds whatever the batch: fp32 weights; gradients and AdamW's two moments
    (plus DDP's gradient buckets); under bf16 autocast the bf16 copies of the linear weights."""
    total, linear = params
    parts = {"weights": 4.0 * total, "grads+adamw": 12.0 * total + (4.0 * total if ddp else 0.0)}
    if precision == "bf16":
        parts["bf16 copies"] = 2.0 * linear
    return parts


def estimate_bytes(
    sizes: BatchSizes,
    config: ModelConfig,
    precision: Precision = "bf16",
    checkpointing: bool | None = None,
    ddp: bool = False,
    params: tuple[int, int] | None = None,
) -> MemoryEstimate:
    """Predicted peak bytes of one training step on a batch of ``sizes`` (see the module docstring).

    ``params`` (from :func:`parameter_counts`) skips building the model on the meta device.
    The ``backward`` part, gradients of the largest saved tensors while they are still held,
    is a bound from the shapes, not fitted; ``benchmarks/gpu_check.py`` measures the real peak.
    """
    ckpt = config.grad_checkpointing if checkpointing is None else checkpointing
    parts = static_bytes(params or parameter_counts(config), precision, ddp)
    parts.update(predicted_saved(sizes, config, precision, ckpt))
    parts["backward"] = max(backward_bytes(sizes, config, precision, ckpt))
    return MemoryEstimate(parts)


def backward_bytes(sizes: BatchSizes, config: ModelConfig, precision: str, ckpt: bool) -> tuple[float, float]:
    """The two candidates of the transient peak at the start of the backward pass: the fp32
    gradient of the level-0 logits (and of their fp32 copy), and the gradients flowing through
    one decoder block (input, output, the SwiGLU hidden), with checkpointing plus that block's
    recomputed activations. Each is affine in ``sizes``; the estimate takes the larger."""
    logits = 2 * 4.0 * sizes.rows[0] * _vocab_sizes(config)[0]
    positions = sizes.samples * config.cond_tokens + sizes.batch_rows
    element = 2.0 if precision == "bf16" else 4.0
    block = positions * (2 * 4.0 * config.dim + 3 * element * config.mlp_hidden(config.dim))
    if ckpt:
        block += predicted_saved(sizes, config, precision, False)["decoder"] / sum(config.layers)
    return logits, block


def estimate_batch_bytes(
    config: ModelConfig,
    rows: Sequence[int],
    voxels: Sequence[int],
    precision: Precision = "bf16",
    checkpointing: bool | None = None,
    points: int = 4096,
    ddp: bool = False,
) -> MemoryEstimate:
    """Predicted peak bytes of a training step on a batch of samples known by their token rows
    and voxel counts at resolution R (``rows[i]``, ``voxels[i]`` of sample i, as the shards'
    record tables list them: ``mwl.schema.shard_table``)."""
    if len(rows) != len(voxels) or not rows:
        raise ValueError("rows and voxels must list the same, non-zero number of samples")
    samples = [estimated_sample(int(r), int(v), config) for r, v in zip(rows, voxels, strict=True)]
    return estimate_bytes(combine(samples, points), config, precision, checkpointing, ddp=ddp)


class BatchCost:
    """The predicted bytes of batches of estimated samples, fast enough to pack every epoch's
    batches under a budget (~10 µs a batch): the saved bytes and both backward candidates are
    affine in :meth:`BatchSizes.vector`, so their weights are read off :func:`columns` once, on
    unit records, and each batch costs three dot products."""

    def __init__(
        self,
        config: ModelConfig,
        precision: Precision = "bf16",
        points: int = 4096,
        ddp: bool = False,
    ) -> None:
        self.config, self.precision, self.points, self.ddp = config, precision, points, ddp
        self.params = parameter_counts(config)
        self.static = sum(static_bytes(self.params, precision, ddp).values())
        self._samples: dict[tuple[int, int], SampleShape] = {}
        like = combine([estimated_sample(1, 1, config)], points)
        forms = []
        for part in (
            lambda z: sum(predicted_saved(z, config, precision).values()),
            lambda z: backward_bytes(z, config, precision, config.grad_checkpointing)[0],
            lambda z: backward_bytes(z, config, precision, config.grad_checkpointing)[1],
        ):
            base = part(BatchSizes.unit(like, None))
            weights = [part(BatchSizes.unit(like, i)) - base for i in range(len(like.vector()))]
            forms.append((base, weights))
        self._forms = forms

    def sample(self, rows: int, voxels: int) -> SampleShape:
        """The estimated shape of a sample of ``rows`` token rows and ``voxels`` voxels (cached)."""
        key = (int(rows), int(voxels))
        if key not in self._samples:
            self._samples[key] = estimated_sample(key[0], key[1], self.config)
        return self._samples[key]

    def bytes(self, samples: Iterable[tuple[int, int]]) -> float:
        """Predicted peak bytes of one training step on a batch of (rows, voxels) samples."""
        vector = combine([self.sample(r, v) for r, v in samples], self.points).vector()
        saved, logits, block = (
            base + sum(w * x for w, x in zip(weights, vector, strict=True)) for base, weights in self._forms
        )
        return self.static + saved + max(logits, block)


# --------------------------------------------------------------------------- calibration


def group_of_module(name: str) -> str:
    """The group of a module name; what MeshWeaver runs itself (gathers, logits, loss) is the heads'."""
    for prefix, group in _GROUP_OF_MODULE:
        if name.startswith(prefix):
            return group
    return "heads"


def measure_saved(
    model: torch.nn.Module, batch: MeshBatch, precision: Precision = "fp32"
) -> tuple[dict[str, int], int]:
    """One training forward + backward of ``model`` (a ``MeshWeaver``) on ``batch``: bytes of the
    distinct storages autograd saved for backward, per group of the module that saved them
    (parameters excluded), and the bytes of autocast's weight copies among them. The inputs of
    decoder blocks count as the decoder's: with ``grad_checkpointing`` autograd saves nothing
    inside a block, but the checkpoint saves its input (before the block runs) to recompute it."""
    names = {module: name for name, module in model.named_modules()}
    blocks = {
        f"decoder.levels.{lv}.{i}" for lv, level in enumerate(model.decoder.levels) for i in range(len(level))
    }
    params = {p.untyped_storage().data_ptr() for p in model.parameters()}
    stack = [""]
    seen: dict[int, tuple[int, str]] = {}

    def enter(module: torch.nn.Module, args: tuple) -> None:
        name = names.get(module, stack[-1])
        stack.append(name)
        if name in blocks and torch.is_grad_enabled():  # a block's input, saved by its norm or its checkpoint
            for t in (args[0], *args[1]):  # hidden rows, RoPE cos/sin tables
                remember(t, "decoder", claim=True)

    def leave(module: torch.nn.Module, args: object, output: object) -> None:
        stack.pop()

    def remember(t: torch.Tensor, group: str, claim: bool = False) -> None:
        storage = t.untyped_storage()
        ptr = storage.data_ptr()
        if ptr not in params and (claim or ptr not in seen):
            seen[ptr] = (storage.nbytes(), group)

    def pack(t: torch.Tensor) -> torch.Tensor:
        remember(t, "copies" if _is_weight_copy(t) else group_of_module(stack[-1]))
        return t

    hooks = [
        torch.nn.modules.module.register_module_forward_pre_hook(enter),
        torch.nn.modules.module.register_module_forward_hook(leave),
    ]
    try:
        with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
                loss = model(batch)["loss"]
    finally:
        for hook in hooks:
            hook.remove()
    loss.backward()
    out = dict.fromkeys(GROUPS, 0)
    copies = 0
    for nbytes, group in seen.values():
        if group == "copies":
            copies += nbytes
        else:
            out[group] += nbytes
    return out, copies


def _is_weight_copy(t: torch.Tensor, depth: int = 4) -> bool:
    """A tensor autocast cast from a parameter, or a view of one (a linear layer saves the
    transposed copy): through view nodes its grad_fn reaches a cast of a leaf."""
    fn = t.grad_fn
    for _ in range(depth):
        if fn is None:
            return False
        parents = [nxt for nxt, _ in fn.next_functions if nxt is not None]
        if type(fn).__name__ == "ToCopyBackward0":
            return any(type(nxt).__name__ == "AccumulateGrad" for nxt in parents)
        if len(parents) != 1 or not type(fn).__name__.startswith(_VIEWS):
            return False
        fn = parents[0]
    return False


_VIEWS = ("TBackward", "ViewBackward", "TransposeBackward", "PermuteBackward", "ExpandBackward", "UnsafeView")


@dataclass
class Measurement:
    """Saved bytes per group measured for one (config, batch, precision, checkpointing)."""

    config: ModelConfig
    sizes: BatchSizes
    precision: str
    checkpointing: bool
    saved: dict[str, int]


def measure(config: ModelConfig, batch: MeshBatch, precision: Precision, seed: int = 0) -> Measurement:
    """Build a model of ``config`` and measure one training step on ``batch`` (CPU)."""
    from mwl.model import MeshWeaver

    torch.manual_seed(seed)
    model = MeshWeaver(config).train()
    saved, _ = measure_saved(model, batch, precision)
    return Measurement(
        config, batch_shape(batch, config).sizes(), precision, config.grad_checkpointing, saved
    )


def fit(measurements: Sequence[Measurement]) -> dict[str, dict[str, float]]:
    """Bytes per unit of every column: one non-negative least-squares fit of the relative error
    per group and precision, and of the decoder blocks with checkpointing."""
    import numpy as np
    from scipy.optimize import nnls

    table: dict[str, dict[str, float]] = {}
    keys = sorted({(m.precision, m.checkpointing) for m in measurements})
    for precision, ckpt in keys:
        subset = [m for m in measurements if m.precision == precision and m.checkpointing == ckpt]
        target = table.setdefault(_coefficient_key(precision, ckpt), {})
        for group in ("decoder",) if ckpt else GROUPS:  # checkpointing changes the decoder blocks only
            names = list(columns(subset[0].sizes, subset[0].config)[group])
            a = np.array([[columns(m.sizes, m.config)[group][n] for n in names] for m in subset], dtype=float)
            y = np.array([m.saved[group] for m in subset], dtype=float)
            scale = np.maximum(np.abs(a).max(axis=0), 1.0)  # condition the columns
            solution, _ = nnls(a / scale / y[:, None].clip(1.0), np.ones_like(y) * (y > 0))
            target.update({n: round(float(v), 3) for n, v in zip(names, solution / scale, strict=True)})
    return table


CALIBRATION_CONFIGS: tuple[tuple[str, dict], ...] = (
    ("tiny", {}),
    ("tiny", {"dim": 96, "heads": 2, "mlp_ratio": 3.0}),
    ("tiny", {"dim": 64, "heads": 8, "layers": (1, 2), "mlp_ratio": 4.0}),
    ("tiny", {"dim": 128, "heads": 4, "layers": (1, 1)}),
    ("tiny", {"dim": 32, "heads": 2, "layers": (3, 1), "mlp_ratio": 5.0}),
    ("tiny", {"encoder_dim": 48, "encoder_heads": 4, "encoder_depth": 2, "pointnet_dim": 16}),
    ("tiny", {"encoder_dim": 24, "encoder_heads": 1, "voxel_neighbours": 4, "fourier_freqs": 6}),
    ("tiny", {"cond_tokens": 24, "cond_layers": 2, "pointnet_dim": 48, "window": 4}),
    ("small", {}),
)
"""Configs :func:`calibrate` measures: the presets, and ``tiny`` with the widths of one part varied
at a time (every column must vary on its own for the fit to separate them), each on the
partitions (4, 8) and (8, 4) so that both level vocabularies vary."""
CHECKPOINTED_BATCHES = 3
"""Batches measured again with ``grad_checkpointing`` (it changes only the decoder blocks)."""


def calibration_batches(partition: tuple[int, ...], seed: int = 0) -> list[MeshBatch]:
    """Small batches of synthetic meshes (spheres, boxes, tori…) tokenized for ``partition``:
    one to three samples, some truncated, so rows, voxels and padding vary independently."""
    import numpy as np
    import trimesh

    from mwl.data import collate
    from mwl.geometry import normalize
    from mwl.preprocess import prepare_sample
    from mwl.tokenizer import MeshTokenizer

    tokenizer = MeshTokenizer(partition=partition)
    rng = np.random.default_rng(seed)
    meshes = [
        trimesh.creation.icosphere(subdivisions=2),
        trimesh.creation.icosphere(subdivisions=3),
        trimesh.creation.torus(0.35, 0.12, major_sections=48, minor_sections=16),
        trimesh.creation.box().subdivide().subdivide(),
        trimesh.creation.capsule(height=0.6, radius=0.2, count=[24, 24]),
        trimesh.creation.cylinder(radius=0.3, height=0.8, sections=48),
    ]
    samples = []
    for mesh in meshes:
        vertices, _ = normalize(np.asarray(mesh.vertices), np.asarray(mesh.faces))
        s = prepare_sample(vertices, np.asarray(mesh.faces), tokenizer, 512, rng)
        samples.append({k: s[k] for k in ("tokens", "voxels", "points")})
    picks = [(0,), (1,), (2, 4, 5), (3,), (4,), (5,), (0, 3), (1, 2), (3, 5)]
    batches = []
    for pick in picks:
        chosen = []
        for index in pick:
            sample = dict(samples[index])
            cut = int(rng.integers(len(sample["tokens"]) // 2, len(sample["tokens"]) + 1))
            sample["tokens"] = sample["tokens"][:cut]
            chosen.append(sample)
        batches.append(collate(chosen))
    return batches


def calibrate(
    precisions: Sequence[str] = PRECISIONS,
    configs: Sequence[tuple[str, dict]] = CALIBRATION_CONFIGS,
    progress: Callable[[str], None] | None = None,
) -> dict[str, dict[str, float]]:
    """Measure every calibration config on every calibration batch (CPU), the first
    :data:`CHECKPOINTED_BATCHES` again with decoder checkpointing, and fit :data:`COEFFICIENTS`."""
    measurements = []
    for partition in ((4, 8), (8, 4)):
        batches = calibration_batches(partition)
        for preset, overrides in configs:
            for precision in precisions:
                for ckpt, chosen in ((False, batches), (True, batches[:CHECKPOINTED_BATCHES])):
                    config = ModelConfig.preset(
                        preset, partition=partition, grad_checkpointing=ckpt, **overrides
                    )
                    measurements += [measure(config, batch, precision) for batch in chosen]
                if progress is not None:
                    progress(f"{preset} {overrides} partition {partition} {precision}")
    return fit(measurements)


COEFFICIENTS: dict[str, dict[str, float]] = {
    "bf16": {
        "blk.D": 34.478,
        "blk.H": 8.015,
        "blk.h": 9.09,
        "blk.1": 0.0,
        "d0.D": 0.0,
        "rope": 4.42,
        "lv.D": 4.0,
        "lv.1": 8.0,
        "e.C": 2.0,
        "e.D": 0.0,
        "e.1": 27.0,
        "h.ND": 18.823,
        "h.N": 201.935,
        "h.NV": 4.774,
        "h.NS": 8.079,
        "h.QD": 16.31,
        "h.Qh": 2.686,
        "h.SC": 2.368,
        "h.SD": 6.06,
        "h.MC": 1.94,
        "p.kP": 6.0,
        "p.k": 12.0,
        "p.P": 2.0,
        "p.C": 0.0,
        "w.MC": 22.0,
        "w.MH": 8.0,
        "w.M": 16.0,
        "w.SC": 8.0,
        "w.Sh": 4.0,
        "w.S": 11.0,
        "s.MC": 0.501,
        "s.MF": 15.175,
        "s.down": 1.945,
        "s.LC": 7.671,
        "pt.D": 14.056,
        "pt.F": 12.051,
        "pt.1": 12.085,
        "pt.bD": 30.887,
        "pt.bH": 8.088,
        "pt.GD": 11.708,
    },
    "bf16+ckpt": {
        "blk.D": 2.0,
        "blk.H": 0.0,
        "blk.h": 0.0,
        "blk.1": 0.0,
        "d0.D": 2.0,
        "rope": 4.0,
    },
    "fp32": {
        "blk.D": 52.0,
        "blk.H": 16.0,
        "blk.h": 4.0,
        "blk.1": 8.0,
        "d0.D": 0.0,
        "rope": 4.0,
        "lv.D": 8.0,
        "lv.1": 8.0,
        "e.C": 4.0,
        "e.D": 0.0,
        "e.1": 27.0,
        "h.ND": 22.902,
        "h.N": 269.283,
        "h.NV": 4.488,
        "h.NS": 8.088,
        "h.QD": 24.28,
        "h.Qh": 4.613,
        "h.SC": 4.447,
        "h.SD": 12.042,
        "h.MC": 3.9,
        "p.kP": 12.0,
        "p.k": 24.0,
        "p.P": 4.0,
        "p.C": 0.0,
        "w.MC": 28.0,
        "w.MH": 16.0,
        "w.M": 16.0,
        "w.SC": 16.0,
        "w.Sh": 4.0,
        "w.S": 13.0,
        "s.MC": 0.488,
        "s.MF": 27.257,
        "s.down": 3.946,
        "s.LC": 7.673,
        "pt.D": 20.056,
        "pt.F": 24.051,
        "pt.1": 20.098,
        "pt.bD": 42.877,
        "pt.bH": 16.087,
        "pt.GD": 17.737,
    },
    "fp32+ckpt": {
        "blk.D": 4.0,
        "blk.H": 0.0,
        "blk.h": 0.0,
        "blk.1": 0.0,
        "d0.D": 0.0,
        "rope": 4.0,
    },
}
"""Bytes per unit of every column (see :func:`columns`), per ``precision`` and
``precision+ckpt`` (decoder blocks with ``grad_checkpointing``); made by :func:`calibrate`."""


def format_coefficients(table: dict[str, dict[str, float]]) -> str:
    """``table`` as the Python literal of :data:`COEFFICIENTS` (what ``calibrate`` prints)."""
    lines = ["COEFFICIENTS: dict[str, dict[str, float]] = {"]
    for key, values in table.items():
        lines.append(f'    "{key}": {{')
        lines += [f'        "{name}": {value!r},' for name, value in values.items()]
        lines.append("    },")
    return "\n".join(lines + ["}"])


# --------------------------------------------------------------------------- command line

ROWS_PER_FACE = 1.68
"""Token rows per face of a mesh (9 x the compression ratio): 0.173 on average, 0.186 at most
among the shared meshes; 1.68 = 9 x 0.187 (what ``--faces`` assumes)."""
DEFAULT_VOXELS = 160_000
"""Voxels at 128^3 that ``--faces`` assumes per mesh: above 95 % of the shared meshes (the
largest holds 225K); the count follows the surface area, not the face count."""


@dataclass
class RunConfig:
    """What a training config fixes of the memory of a step: the model, precision, DDP, batching."""

    model: ModelConfig
    precision: Precision = "bf16"
    ddp: bool = False
    max_tokens: int = 8192
    max_batch_size: int = 4
    max_length: int | None = None
    max_memory_gb: float | None = None
    num_points: int = 4096
    accumulate: int = 1

    @classmethod
    def from_yaml(cls, path: str, preset: str | None = None) -> RunConfig:
        """Read ``mwl fit`` config ``path`` (``preset``, ``model.arch``, ``data.*``, ``trainer.*``)."""
        import yaml

        with open(path) as handle:
            raw = yaml.safe_load(handle) or {}
        arch = dict((raw.get("model") or {}).get("arch") or {})
        model = ModelConfig.preset(preset or raw.get("preset") or "tiny", **arch)
        trainer, data = raw.get("trainer") or {}, raw.get("data") or {}
        devices = trainer.get("devices", 1)
        nodes = trainer.get("num_nodes", 1)
        many = (devices if isinstance(devices, int) else 2) * nodes > 1
        return cls(
            model=model,
            precision="bf16" if str(trainer.get("precision", "32")).startswith("bf16") else "fp32",
            ddp=many or str(trainer.get("strategy", "")).startswith("ddp"),
            max_tokens=int(data.get("max_tokens", 8192)),
            max_batch_size=int(data.get("max_batch_size", 4)),
            max_length=data.get("max_length"),
            max_memory_gb=data.get("max_memory_gb"),
            num_points=int(data.get("num_points") or 4096),
            accumulate=int(trainer.get("accumulate_grad_batches", 1)),
        )

    def cost(self) -> BatchCost:
        return BatchCost(self.model, self.precision, self.num_points, self.ddp)


def largest_uniform_batch(run: RunConfig, rows: int, voxels: int) -> tuple[int, MemoryEstimate]:
    """How many samples of ``rows`` x ``voxels`` one batch of ``run`` holds (``max_batch_size``,
    ``max_tokens`` and, when set, ``max_memory_gb``), and that batch's estimate."""
    cost = run.cost()
    size = max(1, min(run.max_batch_size, run.max_tokens // max(rows, 1)))
    if run.max_memory_gb is not None:
        while size > 1 and cost.bytes([(rows, voxels)] * size) > run.max_memory_gb * GIB:
            size -= 1
    sizes = combine([cost.sample(rows, voxels)] * size, run.num_points)
    return size, estimate_bytes(sizes, run.model, run.precision, ddp=run.ddp, params=cost.params)


def _parser():
    import argparse

    parser = argparse.ArgumentParser(
        prog="python -m mwl.model.memory",
        description="Predicted peak memory of a training step (mwl.model.memory). 'calibrate' refits the model.",
    )
    parser.add_argument(
        "shards", nargs="*", help="train shards (folders, patterns): report their largest batch"
    )
    parser.add_argument("--config", help="an `mwl fit` config: model, precision, batching")
    parser.add_argument(
        "--preset", choices=("tiny", "small", "paper"), help="model preset (over the config's)"
    )
    parser.add_argument("--faces", type=int, help="report the largest batch of meshes of this many faces")
    parser.add_argument("--voxels", type=int, default=DEFAULT_VOXELS, help="voxels per mesh with --faces")
    parser.add_argument("--precision", choices=PRECISIONS, help="override the config's precision")
    parser.add_argument("--checkpointing", choices=("on", "off"), help="override decoder grad_checkpointing")
    parser.add_argument("--max-memory-gb", type=float, help="override data.max_memory_gb")
    return parser


def main(argv: list[str] | None = None) -> int:
    """``python -m mwl.model.memory``: the largest batch's predicted cost; ``calibrate``: refit."""
    import sys
    from dataclasses import replace

    args_list = sys.argv[1:] if argv is None else list(argv)
    if args_list[:1] == ["calibrate"]:
        print(format_coefficients(calibrate(progress=lambda line: print(line, file=sys.stderr, flush=True))))
        return 0
    args = _parser().parse_args(args_list)
    if args.config:
        run = RunConfig.from_yaml(args.config, args.preset)
    else:
        run = RunConfig(ModelConfig.preset(args.preset or "tiny"))
    if args.precision:
        run.precision = args.precision
    if args.checkpointing:
        run.model = replace(run.model, grad_checkpointing=args.checkpointing == "on")
    if args.max_memory_gb is not None:
        run.max_memory_gb = args.max_memory_gb
    if bool(args.shards) == (args.faces is not None):
        _parser().error("give train shards or --faces (one of them)")
    if args.faces is not None:
        rows = math.ceil(ROWS_PER_FACE * args.faces)
        if run.max_length is not None and rows > run.max_length:
            _parser().error(f"{args.faces} faces ~ {rows} rows > data.max_length {run.max_length}: dropped")
        size, estimate = largest_uniform_batch(run, rows, args.voxels)
        print(
            f"{size} meshes x {args.faces} faces (~{rows} rows, {args.voxels} voxels each) per batch;"
            f" {size * run.accumulate} per optimizer step and device"
        )
    else:
        estimate = largest_shard_batch(run, args.shards)
    print(f"{run.precision}, decoder grad_checkpointing {'on' if run.model.grad_checkpointing else 'off'}")
    print(estimate.table())
    print(f"peak_gib={estimate.total / GIB:.2f}")
    return 0


def largest_shard_batch(run: RunConfig, shards: Sequence[str]) -> MemoryEstimate:
    """The estimate of the costliest batch ``run`` packs from ``shards`` (epoch 0's plan)."""
    from mwl.data import ShardIndex, pack_batches, resolve_shards

    index = ShardIndex.build(resolve_shards(list(shards), "train"), run.max_length)
    cost = run.cost()
    budget = run.max_memory_gb * GIB if run.max_memory_gb is not None else None
    plan = pack_batches(
        index.lengths,
        voxels=index.voxels,
        max_tokens=run.max_tokens,
        max_batch_size=run.max_batch_size,
        bucket_size=1024,
        shuffle=False,
        seed=0,
        epoch=0,
        cost=cost if budget is not None else None,
        max_bytes=budget,
    )
    worst = max(plan, key=lambda rows: cost.bytes(zip(index.lengths[rows], index.voxels[rows], strict=True)))
    samples = [cost.sample(r, v) for r, v in zip(index.lengths[worst], index.voxels[worst], strict=True)]
    print(f"{len(index)} samples in {len(plan)} batches; the costliest: {len(worst)} samples")
    print(f"  rows {index.lengths[worst].tolist()}, voxels {index.voxels[worst].tolist()}")
    sizes = combine(samples, run.num_points)
    return estimate_bytes(sizes, run.model, run.precision, ddp=run.ddp, params=cost.params)


if __name__ == "__main__":
    raise SystemExit(main())
