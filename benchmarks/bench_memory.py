"""Memory benchmark: how well ``mwl.model.memory`` predicts the bytes a training step saves, how far
its estimate from record counts lies above the exact shapes of real meshes, what the ``paper``
config costs per GPU, and ``torch.compile`` on CPU.

``python -m benchmarks.bench_memory [--quick]`` writes ``benchmarks/results/memory.md``. Saved bytes
are counted with ``torch.autograd.graph.saved_tensors_hooks`` (exact, device independent) on
batches the calibration never saw; real meshes come from ../shared/meshes (skipped without them).
One torch thread; fp32 and bf16 autocast on the CPU.
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from benchmarks import REPO, RESULTS, shared_meshes_dir
from benchmarks.common import (
    arguments,
    command_line,
    heading,
    table_lines,
    table_row,
    time_calls,
    write_result,
)

HELD_OUT = (  # (preset, partition, samples, precision, decoder checkpointing)
    ("tiny", (16, 8), 1, "fp32", False),
    ("tiny", (16, 8), 2, "bf16", True),
    ("tiny", (8, 8), 3, "bf16", False),
    ("small", (4, 8), 3, "fp32", False),
    ("small", (8, 8), 2, "bf16", False),
    ("small", (4, 8), 2, "bf16", True),
)


def held_out(quick: bool) -> list[str]:
    """Predicted vs measured saved bytes on unseen meshes, partitions and batch compositions."""
    sys.path.insert(0, str(REPO / "tests" / "model"))
    from test_memory import unseen_batch

    from benchmarks.memory_calibration import measure
    from mwl.model import ModelConfig, memory

    rows = []
    for preset, partition, count, precision, ckpt in HELD_OUT[:2] if quick else HELD_OUT:
        config = ModelConfig.preset(preset, partition=partition, grad_checkpointing=ckpt)
        batch = unseen_batch(partition, count, seed=len(partition) + count)
        measured = measure(config, batch, precision)
        predicted = memory.predicted_saved(measured.sizes, config, precision)
        total, guess = sum(measured.saved.values()), sum(predicted.values())
        errors = {g: predicted[g] / measured.saved[g] - 1 for g in memory.GROUPS if measured.saved[g]}
        worst = max(errors, key=lambda g: abs(errors[g]))
        cells = [preset, "x".join(map(str, partition)), count, int(batch.lengths.sum())]
        cells += [batch.voxel_coords.shape[0], precision, "on" if ckpt else "off", f"{total / 2**20:.1f}"]
        cells += [f"{guess / 2**20:.1f}", f"{100 * (guess / total - 1):+.2f} %"]
        rows.append([*cells, f"{worst} {100 * errors[worst]:+.1f} %"])
        print(table_row(rows[-1]), flush=True)
    header = "preset | partition | samples | rows | voxels | precision | ckpt | measured MiB | predicted MiB"
    return table_lines(header + " | error | worst part", rows, "llrrrllrrrl")


def shared_samples() -> list[tuple[str, dict]]:
    """Every shared mesh prepared for the default partition (16 x 8): tokens, voxels, points."""
    from mwl.geometry import normalize
    from mwl.io import load_mesh
    from mwl.preprocess import prepare_sample
    from mwl.tokenizer import MeshTokenizer

    folder = shared_meshes_dir()
    out = []
    for path in sorted(folder.glob("*.obj")) if folder.is_dir() else []:
        try:
            vertices, faces = load_mesh(path)
        except ValueError:
            continue
        vertices, _ = normalize(vertices, faces)
        out.append(
            (path.name, prepare_sample(vertices, faces, MeshTokenizer(), 1024, np.random.default_rng(0)))
        )
    return out


def estimates(samples: list[tuple[str, dict]]) -> list[str]:
    """Saved bytes of the ``paper`` preset predicted from record counts / from the exact shapes."""
    from mwl.data import collate
    from mwl.model import ModelConfig, memory

    config = ModelConfig.preset("paper")
    rng = np.random.default_rng(0)
    picks = [[i] for i in range(len(samples))] + [
        list(rng.choice(len(samples), 4, replace=False)) for _ in range(30)
    ]
    ratios: dict[int, list[float]] = {1: [], 4: []}
    for pick in picks:
        chosen = [{k: samples[i][1][k] for k in ("tokens", "voxels", "points")} for i in pick]
        exact = memory.batch_shape(collate(chosen), config).sizes()
        rows, voxels = [len(s["tokens"]) for s in chosen], [len(s["voxels"]) for s in chosen]
        estimated = memory.combine(
            [memory.estimated_sample(r, v, config) for r, v in zip(rows, voxels, strict=True)], 1024
        )
        saved = [sum(memory.predicted_saved(z, config, "bf16").values()) for z in (estimated, exact)]
        ratios[len(pick)].append(saved[0] / saved[1])
    rows = [
        (size, len(values), *(f"{v:.2f}" for v in np.percentile(values, [0, 10, 50, 90, 100])))
        for size, values in ratios.items()
    ]
    lines = table_lines("batch | batches | min | 10 % | median | 90 % | max", rows, "rrrrrrr")
    voxels = np.array([len(s["voxels"]) for _, s in samples])
    lines += [
        "",
        f"Voxels at 128^3 of the {len(samples)} meshes: median {np.median(voxels):,.0f}, 95th percentile "
        f"{np.percentile(voxels, 95):,.0f}, largest {voxels.max():,} (`--faces` assumes 160,000).",
    ]
    return lines


def paper_budget() -> list[str]:
    """Predicted peak per GPU of ``configs/paper.yaml`` for one mesh per batch, by size."""
    from dataclasses import replace

    from data_tools.memory import ROWS_PER_FACE, RunConfig
    from mwl.model import memory

    run = RunConfig.from_yaml(str(REPO / "configs" / "paper.yaml"))
    table = []
    for faces in (1000, 4000, 16000):
        rows = int(np.ceil(ROWS_PER_FACE * faces))
        for voxels in (50_000, 160_000, 225_000):
            costs = []
            for ckpt, encoder in ((False, False), (True, False), (True, True)):
                config = replace(run.model, grad_checkpointing=ckpt, encoder_checkpointing=encoder)
                costs.append(
                    memory.estimate_batch_bytes(
                        config, [rows], [voxels], run.precision, None, run.num_points, run.ddp
                    ).total
                    / 2**30
                )
            table.append(
                (
                    faces,
                    rows,
                    f"{voxels:,}",
                    *(f"{cost:.1f}" for cost in costs),
                    "yes" if costs[2] <= 70 else "no",
                )
            )
    header = (
        "faces | rows | voxels | ckpt off GiB | decoder ckpt GiB | + encoder ckpt GiB | fits 70 GiB (config)"
    )
    lines = table_lines(header, table, "rrrrrrl")
    cost = memory.BatchCost(run.model, run.precision, run.num_points, run.ddp)
    rng = np.random.default_rng(0)
    batches = [
        [(int(rng.integers(500, 30000)), int(rng.integers(2000, 200000))) for _ in range(4)]
        for _ in range(2000)
    ]
    start = time.perf_counter()
    for batch in batches:
        cost.bytes(batch)
    per_batch = (time.perf_counter() - start) / len(batches)
    four = [
        memory.estimate_batch_bytes(
            replace(run.model, encoder_checkpointing=encoder),
            [6720] * 4,
            [50_000] * 4,
            run.precision,
            None,
            run.num_points,
            run.ddp,
        ).total
        / 2**30
        for encoder in (False, True)
    ]
    lines += [
        "",
        f"Four 4K-face meshes of 50K voxels would take {four[0]:.1f} GiB with decoder checkpointing and"
        f" {four[1]:.1f} GiB with both; the config",
        "trains one mesh per batch and accumulates 4. The packing cost of the budget: "
        f"{1e6 * per_batch:.0f} µs per candidate batch of 4 (`BatchCost.bytes`, paper preset).",
    ]
    return lines


def compile_cpu(quick: bool) -> list[str]:
    """Eager vs compiled training step of the tiny model on one CPU thread."""
    from benchmarks.memory_calibration import calibration_batches
    from mwl.lit import compile_blocks
    from mwl.model import MeshWeaver, ModelConfig

    batch = calibration_batches((4, 8))[1]
    rows = []
    for compiled in (False, True):
        torch.manual_seed(0)
        model = MeshWeaver(ModelConfig.preset("tiny", partition=(4, 8))).train()
        if compiled:
            compile_blocks(model)
        times, _ = time_calls(lambda m=model: m(batch)["loss"].backward(), 3 if quick else 6)
        rows.append(
            ("compiled" if compiled else "eager", f"{times[0]:.2f}", f"{statistics.median(times[1:]):.3f}")
        )
    lines = table_lines("blocks | first step s | median step s", rows, "lrr")
    lines += [
        "",
        f"One batch of {int(batch.lengths.sum())} rows and {batch.voxel_coords.shape[0]} voxels (partition 4 x 8),",
        "forward + backward. The first compiled step includes compiling (less when inductor's cache in",
        "/tmp already holds the kernels).",
    ]
    return lines


def gpu_check_cpu() -> list[str]:
    """The CPU interface of ``benchmarks/gpu_check.py``: its wall time and its row."""
    with tempfile.TemporaryDirectory() as folder:
        command = [
            sys.executable,
            "-m",
            "benchmarks.gpu_check",
            "--device",
            "cpu",
            "--preset",
            "tiny",
            "--out",
            folder,
        ]
        start = time.perf_counter()
        subprocess.run(command, cwd=REPO, check=True, capture_output=True)
        seconds = time.perf_counter() - start
        (row,) = json.loads((Path(folder) / "gpu.json").read_text())["rows"]
    return [
        f"`python -m benchmarks.gpu_check --device cpu --preset tiny --out DIR`: {seconds:.0f} s wall time (limit 180 s);",
        f"{row['mesh']} ({row['rows']} rows, {row['voxels']} voxels), {row['step_seconds']:.2f} s/step, "
        f"{row['tokens_per_second']:.0f} tokens/s; saved bytes {row['measured_saved_bytes'] / 2**20:.1f} MiB measured, "
        f"{row['predicted_saved_bytes'] / 2**20:.1f} MiB predicted.",
    ]


def main(argv: list[str] | None = None) -> int:
    parser = arguments("bench_memory", __doc__, quick="two held-out cases, fewer timed steps")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    lines = [
        *heading(
            "Memory model of a training step, the paper config's budget, compile on CPU",
            command_line("bench_memory", quick=args.quick),
            machine_note="; one torch thread",
        ),
        "### Predicted vs measured saved bytes (meshes, partitions and batches the fit never saw)",
        "",
        "Measured = distinct storages autograd saves for backward (saved-tensor hooks) plus the inputs",
        "checkpointing keeps; predicted = `mwl.model.memory.predicted_saved` on the batch's exact sizes.",
        "The fit (`python -m benchmarks.memory_calibration`) used small synthetic batches on partitions 4x8",
        "and 8x4 only.",
        "",
        *held_out(args.quick),
    ]
    samples = shared_samples()
    if samples:
        lines += [
            "",
            "### Estimate from record counts vs exact shapes (`paper` preset, bf16 saved bytes)",
            "",
            "The DataModule and `mwl-data memory SHARDS` know a sample only by its token rows and",
            "voxels; the padded window and head-group slots are then estimated with factors measured on the",
            "shared meshes (each a high percentile). Ratio = estimated / exact saved bytes, on every shared",
            "mesh alone and on random batches of 4:",
            "",
            *estimates(samples),
        ]
    lines += [
        "",
        "### `configs/paper.yaml` per GPU (bf16, DDP, one mesh per batch, predicted)",
        "",
        "Parameters, gradients, AdamW moments, DDP buckets and bf16 weight copies (11.9 GiB) plus saved",
        "activations plus the backward bound, for one mesh (`mwl-data memory --config",
        "configs/paper.yaml --faces N --voxels V`). Not measured on a GPU: none was lent to this task;",
        "`benchmarks/gpu_check.py` compares both when run on one.",
        "",
        *paper_budget(),
        "",
        "### `torch.compile` of the blocks on CPU (`tiny`, `--model.compile true`)",
        "",
        *compile_cpu(args.quick),
        "",
        "### `benchmarks/gpu_check.py` on CPU",
        "",
        *gpu_check_cpu(),
    ]
    write_result(RESULTS / "memory.md", "\n".join(lines) + "\n")
    print(json.dumps({"written": str(RESULTS / "memory.md")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
