"""One prepared GPU check (``just gpu-check``): training-step time, tokens/s and peak memory
against the memory model's prediction, with and without decoder checkpointing and
``torch.compile``, the padded attention layout against the packed one (the CUDA default), and
generation tokens/s without cache, with the self-attention cache and
with both caches.

``python -m benchmarks.gpu_check [--device cuda|cpu] [--preset small,paper] [--faces 1000,4000,16000]
[--out DIR]`` writes ``DIR/gpu.json`` (one row per measurement; every training row holds
``preset``, ``faces``, ``step_seconds``, ``tokens_per_second``, ``peak_bytes`` and
``predicted_bytes``) and ``DIR/gpu.md``; on CUDA ``DIR`` defaults to ``benchmarks/results``.

- CUDA (the default when one is present): bf16 autocast, AdamW (fused), batch 1 of a real
  shared mesh near each face count (sizes with no mesh within 30 % are skipped). ``peak_bytes``
  is ``torch.cuda.max_memory_allocated`` over the timed steps, ``predicted_bytes`` the memory
  model's peak (``mwl.model.memory``, which counts the padded attention layout) for that batch's
  exact sizes. Variants per preset: eager (packed attention rows), eager with padded attention
  (``ModelConfig.attention``), decoder ``grad_checkpointing``, compiled blocks, both. Then ``paper`` generation (random
  weights, EOS suppressed so every run decodes its steps). Budget: 8 minutes on one H100, kept
  by a deadline (``--budget``): each part is skipped, and says so, once its share has run out.
- CPU (``--device cpu``, the interface other tools call): fp32, eager, the ``tiny`` preset on
  the ~1K-face mesh; ``peak_bytes`` is the bytes autograd saved (counted by saved-tensor hooks)
  plus parameters, gradients and AdamW moments, i.e. what the memory model predicts except the
  backward transient; under 3 minutes on 2 cores.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np
import torch

from benchmarks import RESULTS, shared_meshes_dir
from benchmarks.common import arguments, command_line, heading, machine, table_lines, write_result
from benchmarks.counters import count_both

FACE_TOLERANCE = 0.3  # a mesh stands for a size when its face count is within 30 % of it
H100_BF16_FLOPS = 989e12  # dense bf16 tensor-core peak of an H100 SXM (for the MFU column)


@dataclass
class Deadline:
    """A wall-clock budget shared by the parts of the check."""

    end: float

    def left(self) -> float:
        return self.end - time.perf_counter()


def pick_meshes(sizes: list[int]) -> dict[int, tuple[str, dict]]:
    """Per face count, the shared mesh closest to it (within ``FACE_TOLERANCE``), prepared as a
    training record of the default partition; an icosphere stands in for ~1K faces when the
    shared meshes are absent."""
    from mwl.geometry import normalize
    from mwl.io import load_mesh
    from mwl.preprocess import prepare_sample
    from mwl.tokenizer import MeshTokenizer

    folder = shared_meshes_dir()
    candidates: list[tuple[int, Path]] = []
    if folder.is_dir():
        for path in sorted(folder.glob("*.obj")):
            faces = sum(1 for line in path.open() if line.startswith("f "))
            candidates.append((faces, path))
    out = {}
    for size in sizes:
        near = [(abs(f - size), f, p) for f, p in candidates if abs(f - size) <= FACE_TOLERANCE * size]
        if near:
            _, _, path = min(near)
            vertices, faces = load_mesh(path)
            name = path.name
        elif size <= 1500:
            import trimesh

            sphere = trimesh.creation.icosphere(subdivisions=3)
            vertices, faces, name = sphere.vertices, sphere.faces, "icosphere (1280 faces)"
        else:
            continue
        vertices, _ = normalize(vertices, faces)
        out[size] = (name, prepare_sample(vertices, faces, MeshTokenizer(), 8192, np.random.default_rng(0)))
    return out


def as_batch(sample: dict, device: str):
    from mwl.data import collate

    return collate([{k: sample[k] for k in ("tokens", "voxels", "points")}]).to(device)


def build(preset: str, device: str, checkpointing: bool, compiled: bool, attention: str = "auto"):
    """A ``MeshWeaver`` of ``preset`` on ``device`` with random weights (blocks compiled or not,
    attention layout ``attention``)."""
    from mwl.lit import compile_blocks
    from mwl.model import MeshWeaver, ModelConfig

    torch.manual_seed(0)
    config = ModelConfig.preset(preset, grad_checkpointing=checkpointing, attention=attention)
    model = MeshWeaver(config).to(device).train()
    if compiled:
        compile_blocks(model)
    return model


def train_row(model, batch, device: str, steps: int) -> dict:
    """Time ``steps`` training steps (forward, backward, AdamW) after one warm-up step; peak memory."""
    from benchmarks.memory_calibration import measure_saved
    from mwl.model import memory

    config = model.config
    cuda = device == "cuda"
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-5, fused=cuda)
    sizes = memory.batch_shape(batch.to("cpu"), config).sizes()
    precision = "bf16" if cuda else "fp32"
    predicted = memory.estimate_bytes(sizes, config, precision)
    saved = None
    if cuda:
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats()
    times = []
    for step in range(steps + 1):
        if cuda:
            torch.cuda.synchronize()
        start = time.perf_counter()
        if not cuda and step == 0:  # the warm-up step counts the saved bytes
            saved = sum(measure_saved(model, batch, "fp32")[0].values())
        else:
            with torch.autocast(device, dtype=torch.bfloat16, enabled=cuda):
                loss = model(batch)["loss"]
            loss.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        if cuda:
            torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    seconds = float(np.median(times[1:]))

    def counted_step() -> None:
        with torch.autocast(device, dtype=torch.bfloat16, enabled=cuda):
            loss = model(batch)["loss"]
        loss.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)

    _, syncs, flops = count_both(counted_step)  # one more step, with the counters on
    params = sum(p.numel() for p in model.parameters())
    peak = torch.cuda.max_memory_allocated() if cuda else saved + 16 * params
    row = {
        "rows": int(batch.lengths.sum()),
        "voxels": int(batch.voxel_coords.shape[0]),
        "precision": precision,
        "first_step_seconds": times[0],
        "step_seconds": seconds,
        "tokens_per_second": batch.num_tokens() / seconds,
        "peak_bytes": int(peak),
        "predicted_bytes": int(predicted.total),
        "predicted_saved_bytes": int(sum(v for k, v in predicted.parts.items() if k in memory.GROUPS)),
        "syncs_per_step": syncs.total,
        "syncs_by_op": dict(syncs.by_op),
        "flops_per_token": flops / batch.num_tokens(),
    }
    if saved is not None:
        row["measured_saved_bytes"] = int(saved)
    if cuda:  # model FLOPs utilisation, counting 6 x parameters x decoder positions per step
        positions = config.cond_tokens + int(batch.lengths.max())
        row["mfu"] = 6 * params * positions / seconds / H100_BF16_FLOPS
        row["mfu_counted"] = flops / seconds / H100_BF16_FLOPS  # the FLOPs the step's ops really ran
    return row


ROW_SECONDS = 20  # time a row must have left to start; the first row of a compiled model needs more
COMPILE_SECONDS = 120
MEASURED = ("step_seconds", "tokens_per_second", "peak_bytes", "predicted_bytes")


def training(presets, meshes, device: str, deadline: Deadline, steps: int, variants) -> list[dict]:
    """Every (preset, variant, size) that fits the deadline, which the presets share equally (the
    last first, so ``paper`` is never starved by ``small``). A variant is ``(checkpointing,
    compiled)`` or ``(checkpointing, compiled, attention layout)``. Rows that ran out of memory or
    time are rows too, their measured fields None."""
    from mwl.sparse import use_packed

    rows = []
    for done, preset in enumerate(reversed(presets)):
        share = Deadline(time.perf_counter() + deadline.left() / (len(presets) - done))
        for checkpointing, compiled, *layout in variants:
            attention = layout[0] if layout else "auto"
            model = build(preset, device, checkpointing, compiled, attention)
            warm = not compiled
            for faces, (name, sample) in meshes.items():
                base = {"kind": "train", "preset": preset, "faces": faces, "mesh": name}
                base |= {"checkpointing": checkpointing, "compile": compiled} | dict.fromkeys(MEASURED)
                base["attention"] = "packed" if use_packed(attention, torch.device(device)) else "padded"
                if share.left() < (ROW_SECONDS if warm else COMPILE_SECONDS):
                    rows.append(base | {"skipped": "out of time"})
                    continue
                try:
                    row = train_row(model, as_batch(sample, device), device, steps)
                except torch.OutOfMemoryError as error:
                    rows.append(base | {"skipped": f"out of memory ({str(error).splitlines()[0][:80]})"})
                    model.zero_grad(set_to_none=True)
                    torch.cuda.empty_cache()
                    continue
                warm = True
                rows.append(base | row)
                print(json.dumps(rows[-1]), flush=True)
            del model
            if device == "cuda":
                torch.cuda.empty_cache()
    return rows


def suppress_eos(model):
    """Make ``model`` never sample EOS (a hook on the level-0 head), so a generation decodes all its
    rows; returns the hook's handle (``.remove()`` undoes it)."""
    eos = model.grid.eos

    def no_eos(module, args, logits):
        logits[..., eos] -= 1e4
        return logits

    return model.decoder.heads[0].register_forward_hook(no_eos)


def _generate_once(model, coords, points, sampling, caches: tuple[bool, bool]):
    """One seeded generation of ``model`` (caches: self-attention, cross-attention)."""
    from mwl.model.generate import sample

    generator = torch.Generator(device=coords.device).manual_seed(0)
    return sample(
        model, coords, points, sampling, generator=generator, use_cache=caches[0], use_cross_cache=caches[1]
    )


def generation(
    condition: dict,
    device: str,
    deadline: Deadline,
    steps: dict[str, int],
    preset: str = "paper",
    batches: tuple[int, ...] = (8, 32),
) -> list[dict]:
    """Generation tokens/s per cache mode at batch 1, then with both caches at ``batches``
    (the same condition repeated), random weights, EOS suppressed so every run decodes its steps."""
    from mwl.model import MeshWeaver, ModelConfig, SamplingConfig

    torch.manual_seed(0)
    model = MeshWeaver(ModelConfig.preset(preset)).to(device).eval()
    suppress_eos(model)
    modes = {"none": (False, False), "self": (True, False), "self+cross": (True, True)}
    plan = [(mode, 1) for mode in modes] + [("self+cross", b) for b in batches]
    one = as_batch(condition, "cpu")
    rows = []
    for mode, batch_size in plan:
        base = {"kind": "generate", "preset": preset, "caches": mode, "batch": batch_size}
        if deadline.left() < 30:
            rows.append(base | {"skipped": "out of time"})
            continue
        coords = torch.cat([one.voxel_coords + torch.tensor([i, 0, 0, 0]) for i in range(batch_size)])
        points = one.points.expand(batch_size, -1, -1).contiguous()  # (B, P, 6)
        use_cache, use_cross = modes[mode]
        sampling = SamplingConfig(max_steps=steps[mode], temperature=1.0, orient=False)

        run_once = partial(
            _generate_once, model, coords.to(device), points.to(device), sampling, (use_cache, use_cross)
        )
        with torch.autocast(device, dtype=torch.bfloat16, enabled=device == "cuda"):
            if device == "cuda":
                torch.cuda.synchronize()
            start = time.perf_counter()
            out = run_once()
            if device == "cuda":
                torch.cuda.synchronize()
            seconds = time.perf_counter() - start
            counted = {}
            if batch_size == 1:  # the same generation again with the counters on, per row
                _, syncs, flops = count_both(run_once)
                n = int(out.lengths.max())
                counted = {"syncs_per_row": syncs.total / n, "flops_per_row": flops / n}
        rows.append(
            base
            | {
                "steps": int(out.lengths.max()),
                "seconds": seconds,
                "tokens_per_second": float(out.lengths.max()) / seconds,  # per sequence
                "batch_tokens_per_second": float(out.lengths.sum()) / seconds,
            }
            | counted
        )
        print(json.dumps(rows[-1]), flush=True)
    return rows


TRAIN_HEADER = (
    "preset | faces | mesh | rows | voxels | ckpt | compile | attention | first step s | s/step | tokens/s"
    " | peak GiB | predicted GiB | peak / predicted | MFU | MFU counted | syncs/step"
)
GENERATION_HEADER = (
    "caches | batch | steps | s | tokens/s per sequence | tokens/s batch | syncs/row | GFLOP/row"
)


def train_cells(r: dict) -> list:
    """A training row of gpu.md (:data:`TRAIN_HEADER`); a skipped one says why, its measures blank."""
    flags = ["on" if r["checkpointing"] else "off", "on" if r["compile"] else "off", r.get("attention", "")]
    if "skipped" in r:
        return [r["preset"], r["faces"], r["mesh"], None, None, *flags, r["skipped"], *[None] * 8]
    gib = 2**30
    times = [f"{r['first_step_seconds']:.1f}", f"{r['step_seconds']:.3f}"]
    measured = [*times, f"{r['tokens_per_second']:,.0f}", f"{r['peak_bytes'] / gib:.2f}"]
    measured += [f"{r['predicted_bytes'] / gib:.2f}", f"{r['peak_bytes'] / r['predicted_bytes']:.2f}"]
    mfu = f"{100 * r['mfu']:.0f} %" if "mfu" in r else ""
    counted = f"{100 * r['mfu_counted']:.0f} %" if "mfu_counted" in r else ""
    head = [r["preset"], r["faces"], r["mesh"], r["rows"], r["voxels"]]
    return [*head, *flags, *measured, mfu, counted, r["syncs_per_step"]]


def generation_cells(r: dict) -> list:
    """A generation row of gpu.md (:data:`GENERATION_HEADER`); counters only where they ran (batch 1)."""
    if "skipped" in r:
        return [r["caches"], r["batch"], r["skipped"], *[None] * 5]
    counted = [None, None]
    if "syncs_per_row" in r:
        counted = [f"{r['syncs_per_row']:.2f}", f"{r['flops_per_row'] / 1e9:.2f}"]
    speed = [f"{r['seconds']:.1f}", f"{r['tokens_per_second']:.1f}", f"{r['batch_tokens_per_second']:.1f}"]
    return [r["caches"], r["batch"], r["steps"], *speed, *counted]


def report(rows: list[dict], generated: list[dict], device: str, command: str, seconds: float) -> str:
    """gpu.md: the training table (measured vs predicted peak) and the generation table."""
    peak = (
        "`torch.cuda.max_memory_allocated`" if device == "cuda" else "saved tensors + parameters/grads/AdamW"
    )
    about = [
        f"Random weights, batch 1 of one real mesh per size; peak = {peak}; predicted = `mwl.model.memory`",
        "for the batch's exact sizes; first step = warm-up (compilation included); MFU counts",
        "6 x parameters x decoder positions per step against 989 TFLOP/s (H100 bf16 dense); MFU counted",
        "the FLOPs the step's ops ran (`benchmarks/counters.py`, one more step with the counters on), which",
        "also counts the recomputation of checkpointing; syncs = host syncs of that step.",
    ]
    lines = [
        *heading(
            "GPU check (training step memory and speed, generation with caches)",
            command,
            about,
            machine_note=f"; device {device}",
            date_note=f"; wall time {seconds:.0f} s",
        ),
        *table_lines(TRAIN_HEADER, map(train_cells, rows), "lrlrrlll" + "r" * 9),
    ]
    if generated:
        lines += [
            "",
            f"Generation, `{generated[0]['preset']}` (EOS suppressed, temperature 1): tokens/s per sequence"
            " and for the whole batch.",
            "",
            *table_lines(GENERATION_HEADER, map(generation_cells, generated), "lrrrrrrr"),
        ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = arguments("gpu_check", __doc__)
    parser.add_argument(
        "--device", choices=("cuda", "cpu"), default="cuda" if torch.cuda.is_available() else "cpu"
    )
    parser.add_argument(
        "--preset", help="comma-separated presets (default: small,paper on CUDA, tiny on CPU)"
    )
    parser.add_argument(
        "--faces", help="comma-separated face counts (default: 1000,4000,16000 on CUDA, 1000 on CPU)"
    )
    parser.add_argument("--out", type=Path, help="output folder (default: benchmarks/results on CUDA)")
    parser.add_argument(
        "--budget", type=float, help="seconds for the whole check (default 450 CUDA, 150 CPU)"
    )
    parser.add_argument("--steps", type=int, default=3, help="timed training steps per row")
    args = parser.parse_args(argv)
    cuda = args.device == "cuda"
    if cuda and not torch.cuda.is_available():
        parser.error("--device cuda: no CUDA device here")
    if args.out is None and not cuda:
        parser.error("--out is required with --device cpu (benchmarks/results holds GPU figures)")
    out = args.out or RESULTS
    presets = (args.preset or ("small,paper" if cuda else "tiny")).split(",")
    sizes = [int(f) for f in (args.faces or ("1000,4000,16000" if cuda else "1000")).split(",")]
    start = time.perf_counter()
    deadline = Deadline(start + (args.budget or (450 if cuda else 150)))
    if not cuda:
        torch.set_num_threads(1)
    meshes = pick_meshes(sizes)
    variants = [(False, False), (False, False, "padded"), (True, False), (False, True), (True, True)]
    variants = variants if cuda else [(False, False)]
    generation_share = 90 if cuda else 0  # seconds kept back for generation
    train_deadline = Deadline(deadline.end - generation_share)
    rows = training(presets, meshes, args.device, train_deadline, args.steps, variants)
    generated = []
    if cuda and meshes:  # the condition of the largest mesh up to 4K faces
        condition = meshes[max([s for s in meshes if s <= 4000] or [min(meshes)])][1]
        generated = generation(condition, args.device, deadline, {"none": 64, "self": 256, "self+cross": 256})
    seconds = time.perf_counter() - start
    out.mkdir(parents=True, exist_ok=True)
    result = {
        "device": args.device,
        "machine": machine(),
        "seconds": seconds,
        "rows": rows,
        "generation": generated,
    }
    write_result(out / "gpu.json", json.dumps(result, indent=1))
    command = command_line("gpu_check", *(sys.argv[1:] if argv is None else argv))
    write_result(out / "gpu.md", report(rows, generated, args.device, command, seconds))
    print(f"wrote {out / 'gpu.json'} and {out / 'gpu.md'} in {seconds:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
