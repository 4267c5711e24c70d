"""The paper path rehearsed at full size on the CPU, before the first GPU: ``configs/paper.yaml``'s model.

``python -m benchmarks.paper_rehearsal --out DIR`` builds the model of ``configs/paper.yaml``
(about 601M parameters), prepares one real mesh of about 1K faces at 128^3 the way the config's
shards hold it (its tokenizer, its point count), and then:

1. runs one optimizer step under bf16 autocast (forward, backward, gradient clipping at the
   config's value, AdamW with the config's weight-decay groups), counting its host syncs
   (:class:`benchmarks.counters.SyncCounter`) and FLOPs (torch's ``FlopCounterMode``);
2. generates 16 and then 64 rows with both caches under the config's sampling (the paper
   protocol; EOS suppressed so each run decodes all its rows), counting the same: the difference
   of the two runs over 48 rows is the cost of a row, without the encoders' one-off cost;
3. counts what the defects of the GPU path would have cost: the bf16 error of the positional
   features, the decay groups as the optimizer sees them under DDP and under FSDP-style flat
   parameters;
4. compares the FLOPs with an analytic count of this config (:func:`ideal_flops`: the matmul
   FLOPs of every layer a token or row must pass, attention included, with nothing recomputed,
   padded or repeated).

It writes ``DIR/rehearsal.json`` and, with ``--markdown FILE``, a BENCHMARKS section. It takes
about 10-15 minutes and 15-20 GiB on two cores. ``--config``, ``--mesh``, ``--threads`` change
what it runs on.
"""

from __future__ import annotations

import json
import math
import resource
import sys
import time
from pathlib import Path
from unittest.mock import patch

import numpy as np
import torch

from benchmarks import REPO, shared_meshes_dir
from benchmarks.common import arguments, command_line, heading, table_lines, write_result
from benchmarks.counters import count_both
from benchmarks.gpu_check import suppress_eos
from benchmarks.wrapping import flatten_like_fsdp
from mwl.model.grid import Grid

TARGETS = {  # the targets, checked in the report
    "syncs_per_train_step": 16,
    "syncs_per_generated_row": 2,
    "train_flops_ratio": 1.5,
    "gen_flops_ratio": 1.5,
    "fourier_max_error": 1e-3,
}
FACES = 1000  # the face count of the mesh to rehearse on


def pick_mesh(path: Path | None) -> tuple[str, np.ndarray, np.ndarray]:
    """``path``, else the real mesh nearest ``FACES`` faces, else a synth solid of about that size."""
    from mwl.io import load_mesh

    if path is not None:
        return path.name, *load_mesh(path)
    folder = shared_meshes_dir()
    if folder.is_dir():
        sizes = [
            (sum(1 for line in p.open() if line.startswith("f ")), p) for p in sorted(folder.glob("*.obj"))
        ]
        _, best = min(sizes, key=lambda item: abs(item[0] - FACES))
        return best.name, *load_mesh(best)
    from data_tools.synth import generate

    vertices, faces, _ = generate(0, 0, 800, 1500)
    return "synth-0000-00000 (no real meshes here)", vertices, faces


def prepare(config, vertices: np.ndarray, faces: np.ndarray, n_points: int):
    """The mesh as one training batch of ``config`` (normalised, quantised, tokenized, voxelized)."""
    from mwl.data import collate
    from mwl.geometry import normalize
    from mwl.preprocess import prepare_sample

    normalized, _ = normalize(vertices, faces)
    sample = prepare_sample(normalized, faces, config.tokenizer(), n_points, np.random.default_rng(0))
    return collate([{k: sample[k] for k in ("tokens", "voxels", "points")}]), len(sample["faces"])


# ---------------------------------------------------------------------------------- the ideal count


def window_pairs(cells: np.ndarray, window: int, shifted: bool) -> int:
    """Query-key pairs of the window attention over occupied ``cells`` ``[M, 3]``: the sum over
    windows of (voxels in it)^2, windows of ``window`` cells, shifted by half a window or not."""
    shift = window // 2 if shifted else 0
    _, counts = np.unique((cells + shift) // window, axis=0, return_counts=True)
    return int((counts.astype(np.int64) ** 2).sum())


def ideal_flops(config, batch, prune: float | None) -> dict[str, float]:
    """Analytic FLOPs of one training step's forward (``train_forward``) and of one generated row
    (``gen_row``) of ``config`` on the one-mesh ``batch``: 2 x (multiply-adds) of every matmul a
    token, row, voxel or point must pass, attention as its exact score and value products (causal
    in the decoder, the occupied cells of each window or group elsewhere), nothing recomputed,
    padded or repeated. The training step is then 3 x the forward (backward = 2 x forward)."""
    d, c, h = config.dim, config.encoder_dim, config.mlp_hidden(config.dim)
    hc = config.mlp_hidden(c)
    g, f = config.cond_tokens, config.fourier_freqs
    tokens = batch.tokens[0].numpy()
    rows = int(batch.lengths[0])
    positions = g + rows  # prefix, start row, rows 0..L-2 as inputs
    cells = batch.voxel_coords[:, 1:].numpy()
    points = batch.points.shape[1]
    grid = Grid(config.tokenizer())
    vocab = grid.vocab_sizes
    block = 2 * (4 * d * d + 3 * d * h)  # per position: q, k, v, out, SwiGLU gate+up and down
    decoder_layers = sum(config.layers)
    causal_attention = 2 * d * positions * (positions + 1) / 2 * 2  # QK^T and AV over earlier positions
    train = {}
    train["decoder blocks"] = decoder_layers * (positions * block + causal_attention)
    train["level inputs"] = (len(vocab) - 1) * positions * 2 * (2 * d * d)
    train["vertex embedding"] = rows * 2 * (len(vocab) * c * d)
    # the heads: level 0 on every row, level l > 0 on the vertex rows (a share of them when pruned)
    coarse = [np.unique(cells // math.prod(config.partition[lv + 1 :]), axis=0) for lv in range(len(vocab))]
    vertex_rows = int((tokens[:, 1] >= 0).sum()) if len(vocab) > 1 else 0
    kept = vertex_rows * (prune if prune is not None and prune < 1 else 1.0)
    heads = 0.0
    mean_slots = {0: len(coarse[0]) + 1}  # cross-attention slots of a row per level, for generation
    for lv, v in enumerate(vocab):
        n = rows if lv == 0 else kept
        heads += n * 2 * d * v  # the output layer
        if config.cross_attention:
            heads += n * 2 * (2 * d * d) + len(coarse[lv]) * 2 * (2 * c * d)  # q, out; keys and values once
            if lv == 0:
                slots = len(coarse[0]) + 1  # every level-0 cell of the mesh and the null slot
                heads += n * 2 * 2 * d * slots
            else:  # the occupied children of each row's parent cell, and the null slot
                children = _children_per_parent(coarse[lv], config.partition[lv])
                parents = _row_parents(tokens, grid, lv)
                slots = np.array([children.get(tuple(p), 0) + 1 for p in parents], dtype=np.float64)
                heads += 2 * 2 * d * slots.sum() * (kept / max(vertex_rows, 1))
                mean_slots[lv] = float(slots.mean()) if len(slots) else 1.0
        if config.pointer_head:
            heads += n * 2 * d * d + len(coarse[lv]) * 2 * c * d
    train["level heads"] = heads
    # the sparse-voxel encoder: per stage R, R/2, ..., D_0 its voxels pass the positional layer and
    # encoder_depth window blocks; between stages a 2x2x2 down-sampling
    encoder = 0.0
    r, stage_cells = config.resolution, cells
    stage = 0
    while r >= config.partition[0]:
        m = len(stage_cells)
        encoder += m * 2 * (6 * f * c)
        for i in range(config.encoder_depth):
            pairs = window_pairs(stage_cells, config.window, i % 2 == 1)
            encoder += m * 2 * (4 * c * c + 3 * c * hc) + 2 * 2 * c * pairs
        if stage > 0:
            encoder += m * 2 * (8 * c * c)
        stage_cells = np.unique(stage_cells // 2, axis=0)
        r //= 2
        stage += 1
    pn = config.pointnet_dim
    inside = points if config.voxel_neighbours == 0 else len(cells) * config.voxel_neighbours
    encoder += inside * 2 * (6 * pn + pn * pn) + len(cells) * 2 * pn * c
    train["voxel encoder"] = encoder
    point_encoder = points * 2 * ((6 * f + 3) * d + 2 * d * d)  # embedding, keys and values
    point_encoder += g * 2 * (2 * d * d) + 2 * 2 * d * g * points  # latent queries, out; attention
    point_encoder += config.cond_layers * (g * block + 2 * 2 * d * g * g)  # non-causal blocks
    train["point encoder"] = point_encoder
    # a generated row with both caches: its position through every block against the cache (about
    # G + 40 positions in rows 16-64), its embedding, the level inputs and the heads (keys cached)
    context = g + 40
    gen = decoder_layers * (block + 2 * 2 * d * context)
    gen += (len(vocab) - 1) * 2 * (2 * d * d) + 2 * (len(vocab) * c * d)
    for lv, v in enumerate(vocab):
        gen += 2 * d * v
        slots = mean_slots.get(lv, 1.0)  # the mesh's own rows' mean (the sampled ones look alike)
        if config.cross_attention:
            gen += 2 * (2 * d * d) + 2 * 2 * d * slots
        if config.pointer_head:
            gen += 2 * d * d + 2 * d * (slots - 1)
    return {
        "train_forward": sum(train.values()),
        "train_parts": train,
        "gen_row": gen,
        "positions": positions,
        "voxels_per_level": [len(x) for x in coarse],
    }


def _children_per_parent(children: np.ndarray, d: int) -> dict[tuple, int]:
    """Occupied level-l ``children`` cells inside each occupied level-(l-1) cell (``children // d``)."""
    keys, counts = np.unique(children // d, axis=0, return_counts=True)
    return {tuple(k): int(n) for k, n in zip(keys, counts, strict=True)}


def _row_parents(tokens: np.ndarray, grid, level: int) -> np.ndarray:
    """The level-(l-1) cell of every vertex row of ``tokens`` (the parent its level-l head searches)."""
    vertex = tokens[:, level] >= 0
    return grid.cells(torch.from_numpy(tokens[vertex]), upto=level)[level - 1].numpy()


# ---------------------------------------------------------------------------------- the runs


def decay_counts(model) -> dict[str, list[int]]:
    """Parameters with and without weight decay as the optimizer sees them: the model as DDP holds
    it, and a meta-device twin whose parameters are flat and 1-D as FSDP makes them."""
    from mwl.lit import decay_groups
    from mwl.model import MeshWeaver

    def counts(module) -> list[int]:
        decay, no_decay = decay_groups(module)
        return [sum(p.numel() for p in decay), sum(p.numel() for p in no_decay)]

    with torch.device("meta"):
        twin = MeshWeaver(model.config)
    return {"ddp": counts(model), "fsdp": counts(flatten_like_fsdp(twin))}


def train_step(model, batch, run) -> dict:
    """One optimizer step under bf16 autocast, counted; returns loss, grad norm, syncs, FLOPs, time."""
    from mwl.lit import decay_groups

    decay, no_decay = decay_groups(model)
    optimizer = torch.optim.AdamW(
        [{"params": decay, "weight_decay": run["weight_decay"]}, {"params": no_decay, "weight_decay": 0.0}],
        lr=run["lr"],
        betas=run["betas"],
        fused=True,  # as configure_optimizers on a GPU: one kernel, no per-parameter step sync
    )
    model.train()

    def step() -> tuple[torch.Tensor, torch.Tensor]:
        with torch.autocast("cpu", dtype=torch.bfloat16):
            loss = model(batch)["loss"]
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), run["clip"])
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        return loss.detach(), grad_norm

    start = time.perf_counter()
    (loss, grad_norm), syncs, flops = count_both(step)
    return {
        "loss": float(loss),
        "grad_norm": float(grad_norm),
        "syncs": syncs.total,
        "syncs_by_op": dict(syncs.by_op),
        "flops": flops,
        "seconds": time.perf_counter() - start,
    }


def generate_rows(model, batch, sampling, rows: int) -> dict:
    """``rows`` rows of generation with both caches under bf16 autocast, EOS suppressed; counted."""
    from dataclasses import replace

    from mwl.model.generate import sample

    hook = suppress_eos(model)
    model.eval()
    # the orientation guard as on an accelerator: on the CPU it asks scipy's k-d trees instead,
    # which reads the anchors into numpy every row (faster there, but not what a GPU runs)
    on_device = patch("mwl.model.guards._use_trees", lambda device: False)

    def run() -> torch.Tensor:
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
            generator = torch.Generator().manual_seed(0)
            return sample(
                model,
                batch.voxel_coords,
                batch.points,
                replace(sampling, max_steps=rows),
                generator=generator,
            )

    start = time.perf_counter()
    try:
        with on_device:
            out, syncs, flops = count_both(run)
    finally:
        hook.remove()
    return {
        "rows": int(out.lengths.max()),
        "syncs": syncs.total,
        "syncs_by_op": dict(syncs.by_op),
        "flops": flops,
        "seconds": time.perf_counter() - start,
    }


def rehearse(config_path: Path, mesh: Path | None, rows: int) -> dict:
    import yaml

    from data_tools.memory import RunConfig
    from mwl.model import MeshWeaver
    from mwl.model.layers import positional_feature_error
    from mwl.predict import MeshPredictionWriter, SamplingConfig

    raw = yaml.safe_load(config_path.read_text())
    run = RunConfig.from_yaml(str(config_path))
    config = run.model
    name, vertices, faces = pick_mesh(mesh)
    batch, n_faces = prepare(config, vertices, faces, run.num_points)
    writer_args = dict(raw.get("writer") or {})
    writer_args["sampling"] = SamplingConfig(**(writer_args.get("sampling") or {}))
    writer = MeshPredictionWriter(**writer_args)
    model_args = raw.get("model") or {}
    settings = {
        "lr": float(model_args.get("lr", 1e-4)),
        "weight_decay": float(model_args.get("weight_decay", 0.1)),
        "betas": tuple(model_args.get("betas", (0.9, 0.95))),
        "clip": float((raw.get("trainer") or {}).get("gradient_clip_val") or 1.0),
    }
    torch.manual_seed(0)
    begin = time.perf_counter()
    model = MeshWeaver(config)
    built = time.perf_counter() - begin
    record = {
        "config": str(config_path.relative_to(REPO) if config_path.is_relative_to(REPO) else config_path),
        "mesh": name,
        "parameters": sum(p.numel() for p in model.parameters()),
        "faces": n_faces,
        "rows": int(batch.lengths[0]),
        "voxels": int(batch.voxel_coords.shape[0]),
        "points": int(batch.points.shape[1]),
        "build_seconds": built,
        "fourier_max_error": positional_feature_error(config.resolution, config.fourier_freqs),
        "decay_groups": decay_counts(model),
    }
    step = train_step(model, batch, settings)
    ideal = ideal_flops(config, batch, config.prune_subvolumes)
    record |= {
        "loss": step["loss"],
        "grad_norm": step["grad_norm"],
        "syncs_per_train_step": step["syncs"],
        "train_syncs_by_op": step["syncs_by_op"],
        "train_flops_per_token": step["flops"] / record["rows"],
        "ideal_train_flops_per_token": 3 * ideal["train_forward"] / record["rows"],
        "ideal_train_parts_per_token": {k: 3 * v / record["rows"] for k, v in ideal["train_parts"].items()},
        "step_seconds": step["seconds"],
    }
    short = generate_rows(model, batch, writer.sampling, rows // 4)
    long = generate_rows(model, batch, writer.sampling, rows)
    extra = long["rows"] - short["rows"]
    record |= {
        "generated_rows": long["rows"],
        "syncs_per_generated_row": (long["syncs"] - short["syncs"]) / extra,
        "gen_syncs_by_op": {
            k: (v - short["syncs_by_op"].get(k, 0)) / extra for k, v in long["syncs_by_op"].items()
        },
        "gen_flops_per_row": (long["flops"] - short["flops"]) / extra,
        "ideal_gen_flops_per_row": ideal["gen_row"],
        "rows_per_second": extra / max(long["seconds"] - short["seconds"], 1e-9),
        "generation_seconds": long["seconds"],
        "sampling": writer.protocol,
    }
    record["peak_rss_bytes"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    record["voxels_per_level"] = ideal["voxels_per_level"]
    return record


def checks(record: dict) -> list[tuple[str, float, float, bool]]:
    """(what, measured, target, met) for each of the issue's targets."""
    train_ratio = record["train_flops_per_token"] / record["ideal_train_flops_per_token"]
    gen_ratio = record["gen_flops_per_row"] / record["ideal_gen_flops_per_row"]
    rows = [
        ("syncs per training step", record["syncs_per_train_step"], TARGETS["syncs_per_train_step"]),
        ("syncs per generated row", record["syncs_per_generated_row"], TARGETS["syncs_per_generated_row"]),
        ("training FLOPs / ideal", train_ratio, TARGETS["train_flops_ratio"]),
        ("generated-row FLOPs / ideal", gen_ratio, TARGETS["gen_flops_ratio"]),
        ("bf16 positional feature error", record["fourier_max_error"], TARGETS["fourier_max_error"]),
    ]
    out = [(what, float(value), float(target), value <= target) for what, value, target in rows]
    decay = record["decay_groups"]
    out.append(
        (
            "decay parameters, DDP / FSDP-flat",
            decay["ddp"][0],
            decay["fsdp"][0],
            min(decay["ddp"][0], decay["fsdp"][0]) > 0,
        )
    )
    return out


def report(record: dict, command: str) -> str:
    targets = [
        (what, f"{value:,.4g}", f"{target:,.4g}", "yes" if met else "no")
        for what, value, target, met in checks(record)
    ]
    lines = [
        *heading(
            f"Paper rehearsal: `{record['config']}` at full size on the CPU",
            command,
            machine_note=f"; torch {torch.__version__}, {torch.get_num_threads()} thread(s)",
        ),
        f"Model: {record['parameters']:,} parameters ({record['config']}). Mesh: `{record['mesh']}`,"
        f" {record['faces']:,} faces after quantising at 128^3, {record['rows']:,} rows,"
        f" {record['voxels']:,} voxels (per level {record['voxels_per_level']}), {record['points']:,} points.",
        "",
        f"One optimizer step under bf16 autocast: loss {record['loss']:.4f}, gradient norm"
        f" {record['grad_norm']:.4f}, {record['step_seconds']:.0f} s (counters on). Generation"
        f" ({record['sampling']} protocol, both caches): {record['rows_per_second']:.2f} rows/s."
        f" Peak RSS {record['peak_rss_bytes'] / 2**30:.1f} GiB.",
        "",
        *table_lines("target | measured | limit | met", targets, "lrrl"),
    ]
    lines += [
        "",
        f"FLOPs: training {record['train_flops_per_token'] / 1e9:.2f} GFLOP per token (ideal"
        f" {record['ideal_train_flops_per_token'] / 1e9:.2f}: forward and backward, nothing recomputed;"
        " the config's checkpointing recomputes the decoder and encoder blocks once more), a generated"
        f" row {record['gen_flops_per_row'] / 1e9:.2f} GFLOP (ideal {record['ideal_gen_flops_per_row'] / 1e9:.2f}).",
        "Ideal training FLOPs per token by part: "
        + ", ".join(f"{k} {v / 1e9:.2f} G" for k, v in record["ideal_train_parts_per_token"].items())
        + ".",
        f"Syncs of the training step by op: {record['train_syncs_by_op']}; of a generated row:"
        f" { {k: round(v, 2) for k, v in record['gen_syncs_by_op'].items()} }.",
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = arguments("paper_rehearsal", __doc__)
    parser.add_argument("--out", type=Path, required=True, help="folder for rehearsal.json")
    parser.add_argument(
        "--config", type=Path, default=REPO / "configs" / "paper.yaml", help="the config to rehearse"
    )
    parser.add_argument(
        "--mesh", type=Path, default=None, help="mesh to train on (default: the real one nearest 1K faces)"
    )
    parser.add_argument("--rows", type=int, default=64, help="rows to generate (default 64)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--markdown", type=Path, default=None, help="also write the report here")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    begin = time.perf_counter()
    record = rehearse(args.config.resolve(), args.mesh, args.rows)
    record["seconds"] = time.perf_counter() - begin
    write_result(args.out / "rehearsal.json", json.dumps(record, indent=2))
    command = command_line("paper_rehearsal", *(sys.argv[1:] if argv is None else argv))
    text = report(record, command) + f"\nThe whole rehearsal took {record['seconds'] / 60:.1f} minutes.\n"
    print(text)
    if args.markdown:
        write_result(args.markdown, text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
