"""Bytes from sizes: what a training step on a batch of given :class:`BatchSizes` holds, part by
part: the saved tensors of every group (units x fitted bytes per unit), the parameters and optimizer
state, and the transient at the start of the backward pass."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Literal

import torch

from mwl.model.config import ModelConfig
from mwl.model.memory.coefficients import COEFFICIENTS
from mwl.model.memory.shapes import (
    BatchSizes,
    combine,
    estimated_sample,
    level_resolutions,
    stage_resolutions,
)
from mwl.model.meshweaver import MeshWeaver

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


CHECKPOINTED_GROUPS: dict[str, tuple[str, ...]] = {"+ckpt": ("decoder",), "+enc": ("windows", "points")}
"""The groups each checkpointing switch changes, by the suffix of its :data:`COEFFICIENTS` keys
(``precision + suffix``): ``grad_checkpointing`` the decoder blocks, ``encoder_checkpointing``
the sparse window-attention blocks and the point-cloud encoder (its blocks are a part of it)."""


def predicted_saved(
    sizes: BatchSizes,
    config: ModelConfig,
    precision: Precision = "bf16",
    checkpointing: bool | None = None,
    coefficients: dict[str, dict[str, float]] | None = None,
    encoder_checkpointing: bool | None = None,
) -> dict[str, float]:
    """Bytes each group saves for the backward pass (``checkpointing``: of the decoder blocks,
    ``encoder_checkpointing``: of the encoder blocks; None: the config's)."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    ckpt = config.grad_checkpointing if checkpointing is None else checkpointing
    encoder = config.encoder_checkpointing if encoder_checkpointing is None else encoder_checkpointing
    table = coefficients or COEFFICIENTS
    units = columns(sizes, config)
    coef = dict.fromkeys(units, table[precision])
    for suffix, on in (("+ckpt", ckpt), ("+enc", encoder)):
        if on:
            coef.update(dict.fromkeys(CHECKPOINTED_GROUPS[suffix], table[precision + suffix]))
    return {
        group: sum(n * coef[group][name] for name, n in counts.items()) for group, counts in units.items()
    }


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


def backward_bytes(
    sizes: BatchSizes, config: ModelConfig, precision: str, ckpt: bool
) -> tuple[float, float, float]:
    """The candidates of the transient peak of the backward pass: the fp32 gradient of the
    level-0 logits (and of their fp32 copy); the gradients flowing through one decoder block
    (input, output, the SwiGLU hidden), with ``ckpt`` plus that block's recomputed activations;
    with ``encoder_checkpointing``, the same for a sparse block at resolution R
    (:func:`_sparse_block_backward`, else 0). Each is affine in ``sizes``; the estimate takes
    the largest."""
    logits = 2 * 4.0 * sizes.rows[0] * _vocab_sizes(config)[0]
    positions = sizes.samples * config.cond_tokens + sizes.batch_rows
    element = 2.0 if precision == "bf16" else 4.0
    block = positions * (2 * 4.0 * config.dim + 3 * element * config.mlp_hidden(config.dim))
    if ckpt:
        block += predicted_saved(sizes, config, precision, False)["decoder"] / sum(config.layers)
    encoder = _sparse_block_backward(sizes, config, precision, ckpt) if config.encoder_checkpointing else 0.0
    return logits, block, encoder


def _sparse_block_backward(sizes: BatchSizes, config: ModelConfig, precision: str, ckpt: bool) -> float:
    """What the backward pass of a recomputed sparse block at resolution R (the largest; it runs
    last, the encoder being the first part of the forward) adds to the saved bytes: its
    activations (the average block of that stage), the gradients of its input, output, SwiGLU
    hidden and padded q, k, v; minus what the parts downstream of the encoder (decoder, level
    inputs, vertex embedding, heads) saved, which autograd has freed by then. The point-cloud
    encoder's recomputed blocks (under 20 MB per sample at the paper's size) are left out."""
    depth, c = config.encoder_depth, config.encoder_dim
    stage0 = replace(
        sizes,
        voxels=sizes.voxels[:1] + (0,) * (len(sizes.voxels) - 1),
        window_slots=sizes.window_slots[:depth] + (0,) * (len(sizes.window_slots) - depth),
    )
    recomputed = predicted_saved(stage0, config, precision, encoder_checkpointing=False)["windows"] / depth
    element = 2.0 if precision == "bf16" else 4.0
    slots = sum(sizes.window_slots[:depth]) / depth
    grads = sizes.voxels[0] * (2 * 4.0 * c + 3 * element * config.mlp_hidden(c)) + slots * 3 * element * c
    saved = predicted_saved(sizes, config, precision, ckpt)
    freed = sum(saved[group] for group in ("decoder", "levels", "embedding", "heads"))
    return recomputed + grads - freed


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
