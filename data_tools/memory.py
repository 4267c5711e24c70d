"""Predicted peak memory of a training step: the costliest batch of a config, from shards or a face count.

``mwl-data memory SHARDS --config configs/paper.yaml`` (or ``--preset paper``, ``--faces
16000``) prints the parts in GiB and ``peak_gib=`` (docs/training.md, Memory). A tool above
both the memory model (``mwl.model.memory``) and ``mwl.data``, which knows nothing of the
model; the model's coefficients are refitted by ``python -m benchmarks.memory_calibration``.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import yaml

if TYPE_CHECKING:
    from mwl.model.config import ModelConfig
    from mwl.model.memory import BatchCost, MemoryEstimate, Precision

GIB = 2**30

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
        with open(path) as handle:
            raw = yaml.safe_load(handle) or {}
        arch = dict((raw.get("model") or {}).get("arch") or {})
        from mwl.model.config import ModelConfig  # torch: imported when the command runs, not for --help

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
        from mwl.model.memory import BatchCost

        return BatchCost(self.model, self.precision, self.num_points, self.ddp)


def largest_uniform_batch(run: RunConfig, rows: int, voxels: int) -> tuple[int, MemoryEstimate]:
    """How many samples of ``rows`` x ``voxels`` one batch of ``run`` holds (``max_batch_size``,
    ``max_tokens`` and, when set, ``max_memory_gb``), and that batch's estimate."""
    from mwl.model.memory import combine, estimate_bytes

    cost = run.cost()
    size = max(1, min(run.max_batch_size, run.max_tokens // max(rows, 1)))
    if run.max_memory_gb is not None:
        while size > 1 and cost.bytes([(rows, voxels)] * size) > run.max_memory_gb * GIB:
            size -= 1
    sizes = combine([cost.sample(rows, voxels)] * size, run.num_points)
    return size, estimate_bytes(sizes, run.model, run.precision, ddp=run.ddp, params=cost.params)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "shards", nargs="*", help="train shards (folders, patterns): report their largest batch"
    )
    parser.add_argument("--config", help="an `mwl fit` config: model, precision, batching")
    parser.add_argument(
        "--preset", choices=("tiny", "small", "paper"), help="model preset (over the config's)"
    )
    parser.add_argument("--faces", type=int, help="report the largest batch of meshes of this many faces")
    parser.add_argument("--voxels", type=int, default=DEFAULT_VOXELS, help="voxels per mesh with --faces")
    parser.add_argument("--precision", help="override the config's precision (fp32 or bf16)")
    parser.add_argument("--checkpointing", choices=("on", "off"), help="override decoder grad_checkpointing")
    parser.add_argument(
        "--encoder-checkpointing", choices=("on", "off"), help="override encoder_checkpointing"
    )
    parser.add_argument("--max-memory-gb", type=float, help="override data.max_memory_gb")


def main(args: argparse.Namespace) -> int:
    """``mwl-data memory``: the largest batch's predicted cost; 2 for contradictory arguments."""
    if args.config:
        run = RunConfig.from_yaml(args.config, args.preset)
    else:
        from mwl.model.config import ModelConfig

        run = RunConfig(ModelConfig.preset(args.preset or "tiny"))
    from mwl.model.memory import PRECISIONS

    if args.precision:
        if args.precision not in PRECISIONS:
            print(f"mwl-data memory: --precision must be one of {', '.join(PRECISIONS)}", file=sys.stderr)
            return 2
        run.precision = args.precision
    if args.checkpointing:
        run.model = replace(run.model, grad_checkpointing=args.checkpointing == "on")
    if args.encoder_checkpointing:
        run.model = replace(run.model, encoder_checkpointing=args.encoder_checkpointing == "on")
    if args.max_memory_gb is not None:
        run.max_memory_gb = args.max_memory_gb
    if bool(args.shards) == (args.faces is not None):
        print("mwl-data memory: give train shards or --faces (one of them)", file=sys.stderr)
        return 2
    if args.faces is not None:
        rows = math.ceil(ROWS_PER_FACE * args.faces)
        if run.max_length is not None and rows > run.max_length:
            message = f"{args.faces} faces ~ {rows} rows > data.max_length {run.max_length}: dropped"
            print(f"mwl-data memory: {message}", file=sys.stderr)
            return 2
        size, estimate = largest_uniform_batch(run, rows, args.voxels)
        print(
            f"{size} meshes x {args.faces} faces (~{rows} rows, {args.voxels} voxels each) per batch;"
            f" {size * run.accumulate} per optimizer step and device"
        )
    else:
        estimate = largest_shard_batch(run, args.shards)
    switch = {True: "on", False: "off"}
    print(
        f"{run.precision}, decoder grad_checkpointing {switch[run.model.grad_checkpointing]},"
        f" encoder_checkpointing {switch[run.model.encoder_checkpointing]}"
    )
    print(estimate.table())
    print(f"peak_gib={estimate.total / GIB:.2f}")
    return 0


def largest_shard_batch(run: RunConfig, shards: Sequence[str]) -> MemoryEstimate:
    """The estimate of the costliest batch ``run`` packs from ``shards`` (epoch 0's plan)."""
    from mwl.data import ShardIndex, pack_batches, resolve_shards
    from mwl.model.memory import combine, estimate_bytes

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
