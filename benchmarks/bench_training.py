"""Training benchmark: `tiny` tokens/s on this CPU with subvolume pruning on vs off, DDP on 2 CPU
processes vs 1, the wall time of `just demo`, and (when a GPU is present) the `paper` preset's
tokens/s and peak memory on a ~16K-face sample.

``python -m benchmarks.bench_training [--quick]`` writes ``benchmarks/results/training.md``.
Training samples come from ../shared/meshes (meshes with <= 2,000 faces, partition 4x8 as in
``configs/tiny.yaml``), else from the synth corpus. Tokens are token rows with a target
(``MeshBatch.num_tokens``), counted over forward + backward + AdamW step, after warm-up steps.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import lightning as L
import numpy as np
import torch

from benchmarks import REPO, RESULTS, shared_meshes_dir
from benchmarks.common import arguments, command_line, heading, publish, table_lines, time_calls

WORK = REPO / "work" / "bench"
PARTITION = (4, 8)


class Throughput(L.Callback):
    """Counts trained tokens (all ranks) and wall time after ``warmup`` steps; rank 0 writes ``out``."""

    def __init__(self, out: str, warmup: int = 2) -> None:
        self.out, self.warmup = Path(out), warmup
        self.tokens, self.start = 0, None

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        if trainer.global_step == self.warmup:
            self.start = time.perf_counter()

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if self.start is not None:
            self.tokens += batch.num_tokens()

    def on_train_end(self, trainer, pl_module) -> None:
        seconds = time.perf_counter() - self.start
        tokens = trainer.strategy.reduce(torch.tensor(float(self.tokens)), reduce_op="sum")
        if trainer.is_global_zero:
            self.out.write_text(
                json.dumps({"tokens": float(tokens), "seconds": seconds, "world": trainer.world_size})
            )


def corpus(count: int, max_faces: int = 2000) -> tuple[str, list[tuple[np.ndarray, np.ndarray]]]:
    """(source description, normalised meshes): the smallest shared meshes, else synth meshes."""
    from mwl.geometry import normalize
    from mwl.io import load_mesh

    meshes = []
    folder = shared_meshes_dir()
    for path in sorted(folder.glob("*.obj")) if folder.is_dir() else []:
        try:
            vertices, faces = load_mesh(path)
        except ValueError:
            continue
        if 200 <= len(faces) <= max_faces:
            meshes.append((normalize(vertices, faces)[0], faces))
        if len(meshes) == count:
            return f"{count} meshes of ../shared/meshes with 200-{max_faces} faces", meshes
    from data_tools.demo import synth

    paths = synth(WORK, count, 0)
    meshes = [load_mesh(p) for p in paths]
    return f"{count} synth meshes (150-600 faces)", [(normalize(v, f)[0], f) for v, f in meshes]


def make_batches(meshes, max_tokens: int):
    from mwl.data import collate, pack_batches
    from mwl.preprocess import prepare_sample
    from mwl.tokenizer import MeshTokenizer

    tokenizer = MeshTokenizer(partition=PARTITION)
    rng = np.random.default_rng(0)
    samples = []
    for vertices, faces in meshes:
        sample = prepare_sample(vertices, faces, tokenizer, 1024, rng)
        samples.append({k: sample[k] for k in ("tokens", "voxels", "points")})
    lengths = np.array([len(s["tokens"]) for s in samples])
    plan = pack_batches(
        lengths, max_tokens=max_tokens, max_batch_size=4, bucket_size=256, shuffle=True, seed=0, epoch=0
    )
    return [collate([samples[i] for i in rows]) for rows in plan]


def train_tokens_per_second(batches, prune: int | None, warmup: int, steps: int) -> float:
    """Tokens/s of forward + backward + clip + AdamW over ``steps`` batches after ``warmup``."""
    from mwl.lit import MeshWeaverModule
    from mwl.model import ModelConfig

    torch.manual_seed(0)
    module = MeshWeaverModule(ModelConfig.preset("tiny", partition=PARTITION, prune_subvolumes=prune))
    optimizer = module.configure_optimizers()["optimizer"]
    module.train()
    tokens, start = 0, None
    for i in range(warmup + steps):
        if i == warmup:
            start = time.perf_counter()
        batch = batches[i % len(batches)]
        loss = module.model(batch)["loss"]
        loss.backward()
        torch.nn.utils.clip_grad_norm_(module.parameters(), 1.0)
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        if i >= warmup:
            tokens += batch.num_tokens()
    return tokens / (time.perf_counter() - start)


def ddp_throughput(shards: Path, devices: int, steps: int) -> dict:
    """Global tokens/s of `mwl fit -c configs/tiny.yaml` on ``devices`` CPU processes (2 cores shared)."""
    with tempfile.TemporaryDirectory() as folder:
        out = Path(folder) / "throughput.json"
        threads = 1
        # run in the temporary folder, so the config LightningCLI saves stays out of the repository
        env = dict(os.environ, OMP_NUM_THREADS=str(threads), PYTHONPATH=str(REPO))
        command = [
            sys.executable,
            "-m",
            "mwl.cli",
            "fit",
            "-c",
            str(REPO / "configs" / "tiny.yaml"),
            f"--data.train={shards}",
            "--data.num_workers=0",
            f"--trainer.max_steps={steps}",
            "--trainer.limit_val_batches=0",
            "--trainer.enable_progress_bar=false",
            "--checkpoint.save_top_k=0",
            "--checkpoint.save_last=false",
            "--trainer.logger=false",
            "--trainer.accelerator=cpu",
            f"--trainer.devices={devices}",
            f"--trainer.strategy={'ddp' if devices > 1 else 'auto'}",
            "--trainer.callbacks+=benchmarks.bench_training.Throughput",
            f"--trainer.callbacks.out={out}",
        ]
        subprocess.run(command, cwd=folder, env=env, check=True, capture_output=True, timeout=1800)
        result = json.loads(out.read_text())
    return {**result, "threads": threads, "tokens_per_s": result["tokens"] / result["seconds"]}


def demo_seconds() -> float:
    start = time.perf_counter()
    subprocess.run(
        [sys.executable, "-m", "data_tools.demo", "--work", str(WORK / "demo"), "--fresh"],
        cwd=REPO,
        check=True,
        capture_output=True,
        timeout=3600,
    )
    return time.perf_counter() - start


def gpu_paper(steps: int) -> dict | None:
    """The paper preset on one ~16K-face sample, bf16 autocast: tokens/s and peak GPU memory."""
    if not torch.cuda.is_available():
        return None
    from data_tools.pipeline import IN_PROCESS, MWL_DATA
    from mwl.data import collate
    from mwl.geometry import normalize
    from mwl.io import load_mesh
    from mwl.lit import MeshWeaverModule
    from mwl.model import ModelConfig
    from mwl.preprocess import prepare_sample
    from mwl.tokenizer import MeshTokenizer

    big = WORK / "big"
    if not list(big.glob("synth-*.obj")):
        IN_PROCESS(
            MWL_DATA, "synth", str(big), "--count", "1", "--min-faces", "15000", "--max-faces", "16000"
        )
    vertices, faces = load_mesh(sorted(big.glob("synth-*.obj"))[0])
    vertices = normalize(vertices, faces)[0]
    sample = prepare_sample(vertices, faces, MeshTokenizer(), 8192, np.random.default_rng(0))
    batch = collate([{k: sample[k] for k in ("tokens", "voxels", "points")}]).to("cuda")
    module = MeshWeaverModule(ModelConfig.preset("paper")).cuda()
    optimizer = module.configure_optimizers()["optimizer"]
    torch.cuda.reset_peak_memory_stats()

    def step() -> None:
        with torch.autocast("cuda", dtype=torch.bfloat16):
            loss = module.model(batch)["loss"]
        loss.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        torch.cuda.synchronize()  # the step is timed until the GPU has finished it

    torch.cuda.synchronize()
    times, _ = time_calls(step, steps, warmup=1)
    return {
        "faces": len(sample["faces"]),
        "tokens": batch.num_tokens(),
        "voxels": len(sample["voxels"]),
        "tokens_per_s": batch.num_tokens() / statistics.median(times),
        "peak_gib": torch.cuda.max_memory_allocated() / 2**30,
        "device": torch.cuda.get_device_name(0),
    }


def main(argv: list[str] | None = None) -> int:
    args = arguments("bench_training", __doc__, quick="fewer steps and repeats, no demo run").parse_args(argv)
    repeats, steps = (1, 4) if args.quick else (3, 8)
    source, meshes = corpus(8 if args.quick else 16)
    batches = make_batches(meshes, max_tokens=3000)
    torch.set_num_threads(1)  # the runner is shared: one thread gives stable, comparable numbers
    rates = {
        prune: [train_tokens_per_second(batches, prune, 2, steps) for _ in range(repeats)]
        for prune in (None, 8, 2)
    }

    from data_tools.demo import prepare, synth

    shards = prepare(WORK, synth(WORK, 24, 0))
    ddp_steps = 6 if args.quick else 16
    single = ddp_throughput(shards, 1, ddp_steps)
    double = ddp_throughput(shards, 2, ddp_steps)
    demo = None if args.quick else demo_seconds()
    gpu = gpu_paper(3 if args.quick else 10)

    median = {prune: statistics.median(r) for prune, r in rates.items()}
    pruning = [
        (
            "off (every row)" if prune is None else f"on, K = {prune} parent cells per sample",
            f"{rate:,.0f}",
            f"{rate / median[None]:.2f}x",
        )
        for prune, rate in median.items()
    ]
    scaling = f"{double['tokens_per_s'] / single['tokens_per_s']:.2f}"
    ddp = [
        (1, single["threads"], f"{single['tokens_per_s']:,.0f}", "1.00"),
        ("2 (ddp)", double["threads"], f"{double['tokens_per_s']:,.0f}", scaling),
    ]
    lines = [
        *heading(
            "Training throughput (`tiny` on CPU, DDP, demo)",
            command_line("bench_training", quick=args.quick),
            [f"Load average at the end (other jobs on the machine): {os.getloadavg()[0]:.1f}"],
        ),
        f"### `tiny` training tokens/s ({source}; partition 4x8, batches of <= 3,000 padded rows, "
        f"{len(batches)} batches; median of {repeats} runs of {steps} steps after 2 warm-up steps; "
        f"{torch.get_num_threads()} intra-op thread(s))",
        "",
        *table_lines("subvolume pruning | tokens/s | vs. off", pruning, "lrr"),
        "",
        f"### DDP on CPU: `mwl fit -c configs/tiny.yaml` ({ddp_steps} steps, synth demo shards, gloo)",
        "",
        *table_lines("processes | threads each | global tokens/s | ratio", ddp, "rrrr"),
        "",
        "One intra-op thread per process, so 2 processes use 2 cores where 1 uses one: the ratio is the "
        "DDP scaling on this machine (ideal 2.00) including gloo all-reduce and loader overhead.",
        "",
        "### `just demo` wall time",
        "",
        "not measured (`--quick`)" if demo is None else f"`python -m data_tools.demo --fresh`: {demo:.0f} s",
        "",
        "### `paper` preset on GPU (~16K-face sample, bf16 autocast, batch 1)",
        "",
    ]
    if gpu is None:
        lines.append("not measured: no CUDA device on this machine.")
    else:
        row = (gpu["device"], f"{gpu['faces']:,}", f"{gpu['tokens']:,}", f"{gpu['voxels']:,}")
        row += (f"{gpu['tokens_per_s']:,.0f}", f"{gpu['peak_gib']:.1f} GiB")
        lines += table_lines("device | faces | token rows | voxels | tokens/s | peak memory", [row], "lrrrrr")
    publish(RESULTS / "training.md", lines)
    return 0


if __name__ == "__main__":
    sys.exit(main())
