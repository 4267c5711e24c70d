"""Learning benchmark: does a model trained on a CPU budget generate meshes it has never seen?

``python -m benchmarks.bench_learning [--minutes M] [--heldout DIR] [--out OUT]`` (what
``just bench-learning`` runs):

1. builds a procedural corpus (``mwl-data synth``, ``--sources`` meshes of 150-600 faces, two
   seeds in parallel) and prepares it at partition 4x8 (a 32^3 grid) into shards;
2. trains ``configs/learning.yaml`` for about ``--minutes`` of wall time (``mwl fit``);
3. generates a mesh for every held-out mesh (``mwl predict``; by default a disjoint synth set,
   seed 99, never trained on) and scores them with ``mwl-data evaluate`` beside the quantise
   floor and QEM decimation at the same 32^3 resolution;
4. writes ``OUT/eval.json`` (exactly ``mwl-data evaluate --json``), ``OUT/summary.json``
   (``eos_rate``, ``steps``, ``train_seconds``, per-level validation accuracy, face ratio,
   watertight share, the baselines) and ``OUT/sheet.png`` (inputs beside outputs).

Without ``--out`` the results go to ``work/learning/`` and the report to
``benchmarks/results/learning.md`` (+ ``learning_sheet.png``). ``--arch JSON`` sets fields of
``model.arch`` on top of the config's (ablations); ``--threads`` sets torch's threads.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import shutil
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

from benchmarks import REPO, RESULTS
from benchmarks.learning_diagnostics import along_sequences, markdown, teacher_forced
from data_tools.pipeline import (
    FRESH_PROCESS,
    LEARNING_CONFIG,
    MWL,
    MWL_DATA,
    PARTITION,
    predicted,
    prepare_shards,
    render_sheet,
    start,
    synth_args,
    synth_meshes,
    synthesised,
    write_listing,
)

CONFIG = LEARNING_CONFIG
RESOLUTION = 32
HELDOUT_SEED = 99
SHOWN_SAMPLING = ("temperature", "top_p", "top_k", "scaffold", "orient", "surface", "coverage", "candidates")


def _shown(path: Path) -> str:
    """``path`` relative to the repository when it lies inside it (reports stay machine-independent)."""
    try:
        return str(path.resolve().relative_to(REPO))
    except ValueError:
        return str(path)


def synth_corpus(folder: Path, count: int, seeds: tuple[int, ...]) -> list[Path]:
    """``count`` synth meshes split over ``seeds``, each seed in its own process (in parallel)."""
    jobs = []
    for i, seed in enumerate(seeds):
        out = folder / f"seed{seed}"
        share = count // len(seeds) + (1 if i < count % len(seeds) else 0)
        if not synthesised(out, share):
            jobs.append(start(MWL_DATA, *synth_args(out, share, seed), "--quiet"))
    if any(job.wait() for job in jobs):
        raise RuntimeError("mwl-data synth failed")
    return sorted(p for seed in seeds for p in synth_meshes(folder / f"seed{seed}"))


def prepare(work: Path, sources: list[Path], extra: tuple[str, ...] = (), name: str = "shards") -> Path:
    """``mwl-data prepare`` of ``sources`` into ``work/name`` (resumes; ``extra``: more options)."""
    options = ["--min-faces", "50", "--max-faces", "800", "--points", "4096", "--val-fraction", "0.04"]
    options += ["--samples-per-shard", "64", "--workers", "2", "--quiet", *extra]
    return prepare_shards(FRESH_PROCESS, sources, work / "train.txt", work / name, PARTITION, *options)


def max_time(minutes: float) -> str:
    """Lightning's ``trainer.max_time`` (``DD:HH:MM:SS``) for ``minutes`` of wall time."""
    seconds = int(round(minutes * 60))
    return f"00:{seconds // 3600:02d}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"


def train(work: Path, shards: Path, minutes: float, threads: int, arch: str | None, run: bool = True) -> dict:
    """``mwl fit`` for ``minutes`` of wall time from scratch (``run=False``: read the last run's logs);
    returns steps, seconds, last val metrics."""
    runs = work / "runs"
    if not run:
        return _training_record(runs, float("nan"))
    shutil.rmtree(runs, ignore_errors=True)
    limit = max_time(minutes)
    argv = ["fit", "-c", str(CONFIG), f"--data.train={shards}", f"--trainer.max_time={limit}"]
    argv += [f"--trainer.logger.init_args.save_dir={runs}", f"--checkpoint.dirpath={runs / 'checkpoints'}"]
    if arch:
        argv.append(f"--model.arch={arch}")
    begin = time.perf_counter()
    FRESH_PROCESS(MWL, *argv, threads=threads)
    return _training_record(runs, time.perf_counter() - begin)


def _training_record(runs: Path, seconds: float, upto: int | None = None) -> dict:
    """Steps, seconds and validation curve of the run logged under ``runs`` (every version folder,
    so a resumed run counts whole; ``upto``: only its first ``upto`` steps, those of a checkpoint
    taken during the run). Without logs there: no steps, no curve, ``runs`` None."""
    # a resumed run logs to a new version folder: read them all, in order
    rows = [
        row for path in sorted(runs.glob("*/version_*/metrics.csv")) for row in csv.DictReader(path.open())
    ]
    if upto is not None:
        rows = [r for r in rows if int(r["step"]) < upto]
    if not rows:  # a checkpoint scored without its training logs (the shipped one)
        return {"train_seconds": seconds, "steps": None, "val": {}, "val_curve": [], "runs": None}
    val = [r for r in rows if r.get("val/loss")]
    steps = max(int(r["step"]) for r in rows) + 1
    last_val = {k: float(v) for k, v in val[-1].items() if k.startswith("val/") and v} if val else {}
    curve = [
        {"step": int(r["step"]), **{k: float(v) for k, v in r.items() if k.startswith("val/") and v}}
        for r in val
    ]
    return {"train_seconds": seconds, "steps": steps, "val": last_val, "val_curve": curve, "runs": str(runs)}


def checkpoint_steps(path: Path) -> tuple[int, int]:
    """(its own run's steps, all steps) behind a checkpoint; all steps count those of the
    ``init_weights`` it started from (``mwl.pretrained``)."""
    import torch

    from mwl.pretrained import read_pretrained

    own = int(torch.load(path, map_location="cpu", weights_only=True).get("global_step", 0))
    return own, read_pretrained(path).steps


def predict(
    checkpoint: Path,
    shards: Path,
    heldout: list[Path],
    out: Path,
    threads: int,
    temperature: float | None = None,
    writer: tuple[str, ...] = (),
) -> Path:
    listing = write_listing(out / "heldout.txt", heldout)
    predictions = out / "predictions"
    shutil.rmtree(predictions, ignore_errors=True)
    argv = ["predict", "-c", str(CONFIG), "--ckpt_path", str(checkpoint)]
    argv += [f"--data.train={shards}", f"--data.predict={listing}", f"--writer.output_dir={predictions}"]
    argv += ["--writer.metrics=false", "--writer.save_tokens=true"]
    if temperature is not None:
        argv.append(f"--writer.sampling.temperature={temperature}")
    from mwl.predict.sampling import writer_flag

    argv += [writer_flag(option) for option in writer]
    FRESH_PROCESS(MWL, *argv, threads=threads)
    return predictions


def evaluate(pred: Path, ref: Path, json_path: Path) -> dict:
    FRESH_PROCESS(MWL_DATA, "evaluate", str(pred), str(ref), "--json", str(json_path))
    return json.loads(json_path.read_text())


def baselines(heldout_dir: Path, out: Path) -> dict:
    """The quantise floor at 32^3 and QEM at half the faces, scored like the predictions.

    Their ``median`` and ``mean`` are ``mwl-data evaluate``'s: the surface metrics, completeness
    and the mesh-quality figures (``mwl.topology``; the mean of ``watertight`` is the share)."""
    results = {}
    for name, argv in (
        ("quantize_32", ["--method", "quantize", "--resolution", str(RESOLUTION)]),
        ("qem_50", ["--method", "qem", "--faces-ratio", "0.5"]),
    ):
        folder = out / "baselines" / name
        FRESH_PROCESS(MWL_DATA, "baseline", str(heldout_dir), str(folder), *argv)
        report = evaluate(folder, heldout_dir, out / "baselines" / f"{name}.json")
        results[name] = {
            "median": report["median"],
            "mean": report["mean"],
            "success_rate": report["success_rate"],
        }
    return results


def output_stats(predictions: Path, report: dict) -> dict:
    """EOS rate and output/input face ratio from the predict records; the mesh quality from the
    eval report (``mwl.topology`` via ``mwl-data evaluate``): median boundary-edge ratio, vertices
    per face, sliver share and components, and the watertight share (the mean of ``watertight``),
    all over the successfully scored outputs."""
    records = [json.loads(p.read_text()) for p in sorted(predictions.glob("*.json"))]
    ratios = []
    ref_faces = {row["name"]: row["ref_faces"] for row in report["per_mesh"]}
    for record in records:
        if record["faces"] and ref_faces.get(record["name"]):
            ratios.append(record["faces"] / ref_faces[record["name"]])
    n = max(len(records), 1)
    ratios.sort()
    median, mean = report.get("median", {}), report.get("mean", {})
    quality = ("boundary_edge_ratio", "vertices_per_face", "sliver_share", "components")
    return {
        "count": len(records),
        "eos_rate": sum(bool(r["eos"]) for r in records) / n,
        "face_ratio_median": ratios[len(ratios) // 2] if ratios else float("nan"),
        "watertight_share": mean.get("watertight", float("nan")),
        **{f"{key}_median": median.get(key, float("nan")) for key in quality},
        "steps_median": sorted(r["steps"] for r in records)[len(records) // 2] if records else 0,
        "generation_seconds": sum(r["seconds"] / max(r["batch_size"], 1) for r in records),
        "sampling": records[0]["sampling"] if records else None,
        "after_decoding": {key: records[0].get(key) for key in ("rewind", "refine")} if records else None,
        "rewound_median": sorted(r.get("rewound", 0) / max(r["faces"], 1) for r in records)[n // 2]
        if records
        else 0,
    }


def ship(checkpoint: Path, target: Path, cleared: tuple[str, ...] = ()) -> Path:
    """A slim copy of a Lightning checkpoint for the repository: weights in float16, the
    hyper-parameters (those named in ``cleared`` set to None, e.g. a post-training run's
    ``preference``, which a model that only samples does not need) and the resolved configs; no
    optimizer state (a few MB). Loads with ``weights_only=True`` and as ``mwl predict --ckpt_path``."""
    import torch

    full = torch.load(checkpoint, map_location="cpu", weights_only=True)
    keep = (
        "epoch",
        "global_step",
        "pytorch-lightning_version",
        "hyper_parameters",
        "model_config",
        "tokenizer",
        "init_weights_steps",
    )
    slim = {key: full[key] for key in keep if key in full}
    slim["hyper_parameters"] = {**slim.get("hyper_parameters", {}), **dict.fromkeys(cleared)}
    slim["state_dict"] = {k: v.half() if v.is_floating_point() else v for k, v in full["state_dict"].items()}
    target.parent.mkdir(parents=True, exist_ok=True)
    partial = target.with_suffix(".tmp")
    torch.save(slim, partial)
    partial.replace(target)
    return target


def report_markdown(summary: dict, command: str) -> str:
    from benchmarks.run_all import machine

    def fmt(x, digits=3):
        return "—" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.{digits}f}"

    ev, base, out = summary["eval"], summary["baselines"], summary["outputs"]
    val = summary["training"]["val"]
    seconds = summary["training"]["train_seconds"]
    trained = f"{summary['training']['steps']} steps"
    trained += (
        f" in {seconds / 60:.1f} min of wall time"
        if math.isfinite(seconds)
        else f" (checkpoint `{summary['checkpoint']}`, steps counted through its init_weights)"
    )
    if summary["training"].get("steps_from") == "checkpoint":
        trained += "; the steps come from the checkpoint (no training logs beside it, so no validation curve)"
    lines = [
        "## Learning: generation on unseen shapes",
        "",
        f"`{command}` — {summary['date']}, {machine()}.",
        "",
        f"Corpus: {summary['corpus']}. Held out: {summary['heldout']}. Config `configs/learning.yaml`"
        f" ({summary['parameters'] / 1e6:.2f}M parameters), {trained}, {summary['threads']} torch thread(s).",
        "",
        "| method | median CD | median HD | median NC | median abs NC | median boundary edges |"
        " watertight share | median v/f | median completeness | success |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for name, row in (
        ("mwl (this run)", ev),
        ("quantise floor 32^3", base["quantize_32"]),
        ("QEM 50 %", base["qem_50"]),
    ):
        m, share = row["median"], row["mean"].get("watertight")  # older summaries lack the quality keys
        lines.append(
            f"| {name} | {fmt(m['cd'], 4)} | {fmt(m['hd'], 4)} | {fmt(m['nc'])} | {fmt(m['abs_nc'])} | "
            f"{fmt(m.get('boundary_edge_ratio'))} | {fmt(share, 2)} | {fmt(m.get('vertices_per_face'), 2)} | "
            f"{fmt(m.get('completeness'))} | {fmt(row['success_rate'], 2)} |"
        )
    floor = base["quantize_32"]["median"]["cd"]
    lines += [
        "",
        f"Targets: median NC >= 0.80 (measured {fmt(ev['median']['nc'])}); median CD <= 3x the floor"
        f" = {fmt(3 * floor, 4)} (measured {fmt(ev['median']['cd'], 4)}); EOS rate >= 90 %"
        f" (measured {100 * out['eos_rate']:.0f} %).",
        "",
        f"Validation (teacher forcing, last epoch): loss {fmt(val.get('val/loss'))}, "
        + ", ".join(
            f"level {lv} accuracy {fmt(val.get(f'val/acc_l{lv}'))} (scaffold-masked {fmt(val.get(f'val/sacc_l{lv}'))})"
            for lv in range(2)
        )
        + ".",
        f"Outputs: EOS rate {fmt(out['eos_rate'], 2)}, median output/input faces {fmt(out['face_ratio_median'], 2)},"
        f" watertight {fmt(out['watertight_share'], 2)} (of the scored outputs), median sliver share"
        f" {fmt(out.get('sliver_share_median'))}, median components {fmt(out.get('components_median'), 1)},"
        f" median decoded rows {out['steps_median']},"
        f" generation {out['generation_seconds']:.0f} s in all.",
        "Sampling: "
        + ", ".join(f"{k} {v}" for k, v in (out.get("sampling") or {}).items() if k in SHOWN_SAMPLING)
        + " (orient, surface, coverage: the guards of docs/model.md); after decoding: "
        + ", ".join(f"{k} {v}" for k, v in (out.get("after_decoding") or {}).items())
        + f" (median share of faces rewound {fmt(out.get('rewound_median', 0), 3)}).",
        "",
        "![inputs (grey) beside outputs (blue)](learning_sheet.png)",
        "",
    ]
    if summary.get("diagnostics"):
        lines += [markdown({"checkpoint": summary["checkpoint"], **summary["diagnostics"]}), ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.bench_learning", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--minutes", type=float, default=40.0, help="training wall time (default 40)")
    parser.add_argument("--heldout", type=Path, default=None, help="held-out meshes (default: synth seed 99)")
    parser.add_argument("--out", type=Path, default=None, help="results folder (default work/learning)")
    parser.add_argument("--work", type=Path, default=REPO / "work" / "learning", help="corpus, shards, runs")
    parser.add_argument("--sources", type=int, default=1200, help="training sources to synthesise (>= 1000)")
    parser.add_argument("--heldout-count", type=int, default=32, help="synth held-out meshes (no --heldout)")
    parser.add_argument("--threads", type=int, default=max(1, (os.cpu_count() or 1)), help="torch threads")
    parser.add_argument("--arch", default=None, help="JSON of model.arch fields, on top of the config's")
    parser.add_argument("--sheet-rows", type=int, default=8, help="meshes on the render sheet")
    parser.add_argument("--quick", action="store_true", help="3 minutes, 200 sources (smoke test)")
    parser.add_argument(
        "--temperature", type=float, default=None, help="sampling temperature (default: the config's)"
    )
    parser.add_argument(
        "--writer",
        nargs="*",
        default=[],
        help="more writer settings for mwl predict, e.g. orient=true top_p=0.9 (--writer.sampling.KEY=VALUE for a"
        " sampling field, else --writer.KEY=VALUE)",
    )
    parser.add_argument("--no-train", action="store_true", help="reuse the last run's checkpoint in --work")
    parser.add_argument(
        "--checkpoint",
        type=Path,
        default=None,
        help="score this checkpoint instead of training (its logs, where present: two folders up, e.g. a"
        " run's dirpath/..; without them, e.g. the shipped one, the steps come from the checkpoint);"
        " steps count those of its init_weights",
    )
    parser.add_argument(
        "--ship", type=Path, default=None, help="also write a slim checkpoint here (the demo's)"
    )
    args = parser.parse_args(argv)
    if args.quick:
        args.minutes, args.sources, args.heldout_count = min(args.minutes, 3.0), 200, 8
    work: Path = args.work.resolve()
    out: Path = (args.out or work).resolve()
    work.mkdir(parents=True, exist_ok=True)
    out.mkdir(parents=True, exist_ok=True)
    begin = time.perf_counter()

    sources = synth_corpus(work / "corpus", args.sources, (1, 2))
    if args.heldout is None:
        heldout_dir = work / "heldout"
        heldout = synth_corpus(heldout_dir, args.heldout_count, (HELDOUT_SEED,))
        heldout_dir = heldout_dir / f"seed{HELDOUT_SEED}"
    else:
        from mwl.io import MESH_SUFFIXES

        heldout_dir = args.heldout.resolve()
        heldout = sorted(p for p in heldout_dir.iterdir() if p.suffix.lower() in MESH_SUFFIXES)
    if not heldout:
        raise SystemExit(f"no held-out meshes in {heldout_dir}")
    shards = prepare(work, sources)
    if args.checkpoint is not None:
        checkpoint = args.checkpoint.resolve()
        own, total = checkpoint_steps(checkpoint)
        training = _training_record(checkpoint.parent.parent, float("nan"), upto=own)
        training["steps"], training["run_steps"] = total, own
        training["steps_from"] = "checkpoint" if training["runs"] is None else "training logs"
    else:
        checkpoint = work / "runs" / "checkpoints" / "last.ckpt"
        training = train(work, shards, args.minutes, args.threads, args.arch, run=not args.no_train)
    predictions = predict(
        checkpoint, shards, heldout, out, args.threads, args.temperature, tuple(args.writer)
    )
    diagnostics = {
        **teacher_forced(checkpoint, str(shards), args.threads),
        "sequences": along_sequences(predictions, heldout_dir, off=1.5),
    }
    report = evaluate(predictions, heldout_dir, out / "eval.json")
    outputs = output_stats(predictions, report)
    base = baselines(heldout_dir, out)
    sheet = out / "sheet.png"
    shown = predicted(predictions, heldout)[: args.sheet_rows]
    render_sheet(FRESH_PROCESS, predictions, shown, sheet, f"bench_learning: {training['steps']} steps", 200)

    import torch

    weights = torch.load(checkpoint, map_location="cpu", weights_only=True)["state_dict"]
    summary = {
        "date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "corpus": f"{len(sources)} synth meshes (seeds 1, 2; 150-600 faces), partition {PARTITION}",
        "heldout": f"{len(heldout)} meshes from {_shown(heldout_dir)}",
        "threads": args.threads,
        "temperature": args.temperature,
        "writer": args.writer,
        "arch": args.arch,
        "checkpoint": _shown(checkpoint),
        "parameters": sum(v.numel() for v in weights.values()),
        "eos_rate": outputs["eos_rate"],
        "steps": training["steps"],
        "train_seconds": training["train_seconds"],
        "training": training,
        "outputs": outputs,
        "eval": {k: report[k] for k in ("protocol", "n", "n_ok", "success_rate", "mean", "median")},
        "baselines": base,
        "diagnostics": diagnostics,
        "sheet": str(sheet),
        "seconds": time.perf_counter() - begin,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    if args.ship is not None:
        ship(checkpoint, args.ship.resolve())
    if args.out is None:
        command = "python -m benchmarks.bench_learning" + (" --quick" if args.quick else "")
        if args.minutes != 40.0 and not args.quick and args.checkpoint is None:
            command += f" --minutes {args.minutes:g}"
        if args.checkpoint is not None:
            command += f" --checkpoint {_shown(checkpoint)}"
        if args.writer:
            command += " --writer " + " ".join(args.writer)
        RESULTS.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(sheet, RESULTS / "learning_sheet.png")
        (RESULTS / "learning.md").write_text(report_markdown(summary, command))
    print(
        json.dumps(
            {k: summary[k] for k in ("eos_rate", "steps", "train_seconds")}
            | {"eval": summary["eval"]["median"]}
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
