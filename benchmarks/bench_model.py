"""Model benchmark: generation speed with and without the KV caches, training-step time and
memory with and without subvolume pruning (paper-scale memory: ``benchmarks/bench_memory.py``).

``python -m benchmarks.bench_model [--quick]`` writes ``benchmarks/results/model.md``.
Conditions come from a real ~4K-face mesh in ../shared/meshes, else from an icosphere.
Everything runs on one CPU thread (the runner is shared), fp32, random weights; EOS is
suppressed during generation benchmarks so every run reaches its step count.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import resource
import statistics
import sys
import time

import numpy as np

from benchmarks import RESULTS, shared_meshes_dir
from benchmarks.common import arguments, command_line, heading, median_seconds, publish, table_lines

TRAIN_MESH = "igl__truck.obj"  # 4,155 faces after 7-bit quantisation
WINDOWS = ((1, 250), (250, 500), (500, 1000), (1000, 2000))


def load_sample() -> tuple[str, dict]:
    """(description, prepared sample) of the 4K-face training mesh (an icosphere without it)."""
    import trimesh

    from mwl.geometry import normalize
    from mwl.io import load_mesh
    from mwl.preprocess import prepare_sample
    from mwl.tokenizer import MeshTokenizer

    folder = shared_meshes_dir()
    name, mesh = None, None
    if (folder / TRAIN_MESH).exists():
        name, mesh = TRAIN_MESH, load_mesh(folder / TRAIN_MESH)
    if mesh is None:
        sphere = trimesh.creation.icosphere(subdivisions=4)
        name, mesh = f"icosphere ({len(sphere.faces)} faces)", (sphere.vertices, sphere.faces)
    vertices, faces = mesh
    vertices, _ = normalize(vertices, faces)
    sample = prepare_sample(vertices, faces, MeshTokenizer(), 8192, np.random.default_rng(0))
    return name, sample


def as_batch(sample: dict, rows: int | None = None):
    import torch

    from mwl.batch import MeshBatch

    tokens = torch.from_numpy(sample["tokens"].astype(np.int64))[None]
    if rows is not None:
        tokens = tokens[:, :rows]
    voxels = torch.from_numpy(sample["voxels"].astype(np.int64))
    coords = torch.cat([torch.zeros(len(voxels), 1, dtype=torch.long), voxels], dim=1)
    points = torch.from_numpy(sample["points"].astype(np.float32))[None]
    return MeshBatch(tokens, torch.tensor([tokens.shape[1]]), coords, points)


def _rss_now() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def _rss_peak() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def saved_activation_bytes(module, fn):
    """Run ``fn()`` (returns a scalar loss) and backward; bytes of the distinct tensor storages
    autograd saved for the backward pass, parameters excluded (exact, device independent)."""
    import torch

    params = {p.untyped_storage().data_ptr() for p in module.parameters()}
    seen: dict[int, int] = {}

    def pack(t):
        storage = t.untyped_storage()
        if storage.data_ptr() not in params:
            seen[storage.data_ptr()] = storage.nbytes()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        loss = fn()
    loss.backward()
    return sum(seen.values())


# ---------------------------------------------------------------- generation
def generation(
    preset: str, sample: dict, steps: int, modes: dict[str, int], repeats: int
) -> dict[str, list[float]]:
    """Per-step wall times (element-wise median over runs) per mode (mode -> step budget).

    Modes are interleaved run by run so that load from other processes hits them alike;
    the no-cache mode (slow) runs once."""
    import torch

    from mwl.model import MeshWeaver, ModelConfig, SamplingConfig
    from mwl.model.generate import sample as generate

    torch.manual_seed(0)
    model = MeshWeaver(ModelConfig.preset(preset)).eval()
    eos = model.grid.eos
    stamps: list[float] = []

    def no_eos(module, args, logits):
        logits[..., eos] -= 1e4
        return logits

    def stamp(module, args, logits):
        stamps.append(time.perf_counter())

    model.decoder.heads[0].register_forward_hook(no_eos)
    model.decoder.heads[-1].register_forward_hook(stamp)
    batch = as_batch(sample)
    runs: dict[str, list[list[float]]] = {mode: [] for mode in modes}
    for mode, budget in [(m, b) for r in range(repeats) for m, b in modes.items() if r == 0 or m != "none"]:
        use_cache, use_cross = {"none": (False, False), "self": (True, False), "both": (True, True)}[mode]
        stamps.clear()
        generator = torch.Generator().manual_seed(0)
        start = time.perf_counter()
        result = generate(
            model,
            batch.voxel_coords,
            batch.points,
            SamplingConfig(max_steps=min(steps, budget), temperature=1.0, orient=False),  # as the paper
            generator=generator,
            use_cache=use_cache,
            use_cross_cache=use_cross,
        )
        assert int(result.lengths[0]) == min(steps, budget)
        runs[mode].append([stamps[0] - start] + list(np.diff(stamps)))
    return {mode: list(np.median(np.array(times), axis=0)) for mode, times in runs.items()}


def window_rate(times: list[float], lo: int, hi: int) -> float | None:
    part = times[lo:hi]
    return 1.0 / statistics.median(part) if len(part) == hi - lo else None


def extrapolated_total(times: list[float], steps: int) -> float:
    """Total seconds for ``steps`` steps from a linear fit of per-step time against position."""
    x = np.arange(len(times))
    slope, intercept = np.polyfit(x[1:], np.asarray(times[1:]), 1)
    return float(times[0] + sum(intercept + slope * i for i in range(1, steps)))


# ---------------------------------------------------------------- training and memory (subprocesses)
def _train_worker(args: tuple[str, int | None, dict, int]) -> dict:
    import torch

    torch.set_num_threads(1)
    from mwl.model import MeshWeaver, ModelConfig

    preset, prune, sample, repeats = args
    torch.manual_seed(0)
    model = MeshWeaver(ModelConfig.preset(preset, prune_subvolumes=prune)).train()
    batch = as_batch(sample)
    base = _rss_now()
    saved = saved_activation_bytes(model, lambda: model(batch)["loss"])
    model.zero_grad(set_to_none=True)

    def step() -> None:
        model(batch)["loss"].backward()
        model.zero_grad(set_to_none=True)

    seconds = median_seconds(step, repeats)
    return {"seconds": seconds, "peak_bytes": _rss_peak() - base, "saved_bytes": saved}


def in_subprocess(fn, args):
    with mp.get_context("spawn").Pool(1) as pool:
        return pool.apply(fn, (args,))


# ---------------------------------------------------------------- report
CACHE_MODES = (("none", "none"), ("self", "self-attention"), ("both", "self + cross-attention"))


def generation_rows(
    preset: str, runs: dict[str, list[float]], steps: int
) -> tuple[list[list[str]], list[str]]:
    """The generation table's rows of ``preset`` (one per cache mode: steps/s per window of positions
    and in all, extrapolated where a run stopped at its budget) and its row of the speed-up table."""
    rows, totals = [], {}
    for mode, label in CACHE_MODES:
        times = runs[mode]
        cells = []
        for lo, hi in WINDOWS:
            rate = window_rate(times, lo, min(hi, steps))
            cells.append(f"{rate:.1f}" if rate is not None else "–")
        if len(times) >= steps:
            totals[mode] = steps / sum(times)
            total = f"{totals[mode]:.1f}"
        else:
            totals[mode] = steps / extrapolated_total(times, steps)
            total = f"{totals[mode]:.2f}*"
        rows.append([preset, label, *cells, total])
    cross = totals["both"] / totals["self"]
    ratio = [preset, f"{totals['self'] / totals['none']:.1f}x", f"{cross:.3f}x ({100 * (cross - 1):+.1f} %)"]
    return rows, [*ratio, f"{totals['both'] / totals['none']:.1f}x"]


def main(argv: list[str] | None = None) -> int:
    args = arguments("bench_model", __doc__, quick="fewer steps and repeats (smoke run)").parse_args(argv)
    import torch

    torch.set_num_threads(1)
    steps = 300 if args.quick else 2000
    nocache_budget = {"tiny": 300 if args.quick else 1000, "small": 150 if args.quick else 300}
    repeats = {"tiny": 1 if args.quick else 3, "small": 1}
    gen_repeats = {"tiny": 1 if args.quick else 3, "small": 1 if args.quick else 2}
    name4k, sample4k = load_sample()
    head = heading(
        "Model (generation caches, subvolume pruning, memory)",
        command_line("bench_model", quick=args.quick),
        [
            f"Condition: `{name4k}` ({len(sample4k['faces'])} faces, {len(sample4k['tokens'])} token rows, "
            f"{len(sample4k['voxels'])} voxels at 128^3, 8192 points); partition (16, 8), BOS form."
        ],
        machine_note="; one torch thread, fp32, random weights",
    )
    generated, ratios = [], []
    for preset in ("tiny", "small"):
        print(f"generation {preset}", flush=True)
        budgets = {"none": nocache_budget[preset], "self": steps, "both": steps}
        rows, ratio = generation_rows(
            preset, generation(preset, sample4k, steps, budgets, gen_repeats[preset]), steps
        )
        generated += rows
        ratios.append(ratio)
    trained = []
    for preset in ("tiny", "small"):
        for prune in (None, 8):
            print(f"training {preset} prune={prune}", flush=True)
            r = in_subprocess(_train_worker, (preset, prune, sample4k, repeats[preset]))
            memory = [f"{r['saved_bytes'] / 2**20:.0f}", f"{r['peak_bytes'] / 2**20:.0f}"]
            trained.append([preset, "off" if prune is None else prune, f"{r['seconds']:.2f}", *memory])
    print("memory components", flush=True)
    windows = [f"steps {lo}-{hi}" for lo, hi in WINDOWS]
    lines = [
        *head,
        f"### Generation of {steps} steps (batch 1, scaffold on, EOS suppressed)",
        "",
        "steps/s = 1 / median step time in each window of positions; `total` = steps / wall time;",
        f"cached modes: element-wise median of {gen_repeats['tiny']} (tiny) / {gen_repeats['small']} (small) "
        "interleaved runs, no cache: one run.",
        "No-cache runs beyond their budget are extrapolated from a linear fit of step time vs. position",
        "(marked *).",
        "",
        *table_lines(
            ("preset", "caches", *windows, "total steps/s"), generated, "ll" + "r" * len(windows) + "r"
        ),
        "",
        *table_lines(
            "preset | self cache vs none | cross cache on top (paper: +14.5 %) | both vs none",
            ratios,
            "lrrr",
        ),
        "",
        "With the self-attention cache the per-step rate stays flat as the sequence grows (linear",
        "total cost); without it every step re-runs the whole sequence (quadratic total cost).",
        "",
        f"### Training step on `{name4k}` (batch 1, forward + backward; median of {repeats['tiny']} (tiny) / {repeats['small']} (small) after the accounting step)",
        "",
        "Saved activations = bytes of the tensors autograd keeps for backward (exact). Peak RSS =",
        "increase of the process's peak resident memory during the steps (activations, gradients,",
        "allocator slack), each configuration in a fresh process.",
        "",
        *table_lines(
            "preset | prune_subvolumes | seconds / step | saved activations (MiB) | peak RSS (MiB)",
            trained,
            "llrrr",
        ),
        "",
        "Training memory of larger models and GPUs: the memory model, `benchmarks/results/memory.md`.",
    ]
    publish(RESULTS / "model.md", lines)
    print(json.dumps({"written": str(RESULTS / "model.md")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
