"""Post-training benchmark: DPO on the learning model's own samples, against rejection-sampling
fine-tuning and the vertex weld, measured on held-out solids as the model samples.

``python -m benchmarks.bench_posttrain [--checkpoint CKPT] [--inputs N] [--candidates C]
[--minutes M] [--seeds S ...]`` runs, each stage timed and each resuming where its outputs exist:

1. **corpus**: the learning benchmark's corpus, shards and held-out solids (synth seed 99, never
   trained on, never in the pairs), made as ``bench_learning`` makes them;
2. **pairs**: ``mwl-data pairs`` over ``--inputs`` train records, ``--candidates`` samples each,
   in two parts side by side (one torch thread each);
3. **train**: DPO (``configs/posttrain.yaml``) and rejection-sampling fine-tuning (RFT: the same
   config on the chosen sequences as plain data, ``model.preference=null``) side by side, one
   thread each, the same ``--minutes`` of wall time;
4. **sample**: every variant on the held-out solids with one candidate as the model samples (the
   config's guards, the winding repair, no refinement), for each of ``--seeds``; the weld
   (``writer.weld``) as a variant of each model; then with all decoding aids (best of 4,
   refinement) for the model before and the best after, seed 0;
5. **evaluate**: ``mwl-data evaluate`` of every folder; medians per seed, their mean and range;
   the quantise floor (32^3) and QEM at half the faces beside them, as the learning benchmark
   scores them.

Writes ``OUT/summary.json`` and, without ``--out``, ``benchmarks/results/posttrain.md`` with
``posttrain_sheet.png`` (inputs beside the model's outputs before and after).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from datetime import datetime, timezone
from pathlib import Path

from benchmarks.bench_learning import HELDOUT_SEED, baselines, prepare, ship, synth_corpus

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results"
LEARNING = REPO / "configs" / "learning.yaml"
POSTTRAIN = REPO / "configs" / "posttrain.yaml"
ONE_CANDIDATE = ("candidates=1", "refine=false")  # as the model samples: the config's guards, no aids
ALL_AIDS = ("candidates=4", "refine=true")  # configs/learning.yaml's decoding
COLUMNS = (  # (label, eval key, statistic)
    ("NC", "nc", "median"),
    ("CD", "cd", "median"),
    ("boundary edges", "boundary_edge_ratio", "median"),
    ("watertight", "watertight", "mean"),
    ("v/f", "vertices_per_face", "median"),
    ("completeness", "completeness", "median"),
)


def run(argv: list[str], log: Path, threads: int = 1) -> float:
    """Run a command with ``threads`` torch threads, output to ``log``; its wall time (raises on failure)."""
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    log.parent.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    with open(log, "ab") as handle:
        subprocess.run(argv, check=True, cwd=REPO, env=env, stdout=handle, stderr=subprocess.STDOUT)
    return time.perf_counter() - start


def side_by_side(jobs: list[tuple[list[str], Path] | None]) -> list[float]:
    """Run the commands two at a time (one per core), in order; their wall times (0 for a job
    that is ``None``: nothing left to do)."""
    with ThreadPoolExecutor(2) as pool:
        return list(pool.map(lambda job: 0.0 if job is None else run(*job), jobs))


def add_time(work: Path, stage: str, seconds: float) -> dict[str, float]:
    """Add ``seconds`` of wall time to ``stage`` in ``work/timings.json`` (what each stage cost,
    summed over the runs of the benchmark that did the work: a resumed run adds only what it
    did) and return the ledger."""
    path = work / "timings.json"
    ledger = json.loads(path.read_text()) if path.is_file() else {}
    if seconds > 1.0:  # a stage whose outputs were all there did nothing
        ledger[stage] = ledger.get(stage, 0.0) + seconds
        path.write_text(json.dumps(ledger, indent=1))
    return ledger


def make_pairs(args: argparse.Namespace, shards: Path, pairs: Path, *extra: str) -> dict:
    """``mwl-data pairs`` in two parts side by side (``extra``: more of its options); the parts'
    stats merged."""
    base = [sys.executable, "-m", "data_tools.cli", "pairs", str(shards), str(pairs), *extra]
    base += ["--checkpoint", str(args.checkpoint), "--candidates", str(args.candidates)]
    base += ["--limit", str(args.inputs), "--threads", "1", "--quiet", "--num-shards", "2"]
    start = time.perf_counter()
    side_by_side([([*base, "--shard-index", str(i)], pairs / f"part{i}.log") for i in range(2)])
    parts = [json.loads(p.read_text()) for p in sorted(pairs.glob("stats.part-*.json"))]
    return {
        "seconds": time.perf_counter() - start,
        "sample_seconds": max(p["sample_seconds"] for p in parts),
        "inputs": sum(p["inputs"] for p in parts),
        "pairs": sum(p["pairs"] for p in parts),
        "reward_gap_median": statistics.median(
            max(g["rewards"]) - min(g["rewards"]) for p in parts for g in p["groups"]
        ),
    }


def train(args: argparse.Namespace, pairs: dict[str, Path], shards: Path, runs: Path) -> dict:
    """DPO on the best/worst pairs, RFT on their chosen samples and DPO on the real/worst pairs,
    two at a time for ``--minutes`` each; their last checkpoints and wall times."""
    limit = f"00:00:{int(args.minutes):02d}:{int(round(args.minutes * 60)) % 60:02d}"
    jobs, checkpoints = [], {}
    runs_of = (
        ("dpo", pairs["best"], []),
        ("rft", pairs["best"], ["--model.preference=null", "--data.pairs=false"]),
        ("dpo_real", pairs["record"], []),
    )
    for name, data, extra in runs_of:
        folder = runs / name
        checkpoints[name] = folder / "checkpoints" / "last.ckpt"
        if checkpoints[name].is_file():
            continue
        argv = [sys.executable, "-m", "mwl.cli", "fit", "-c", str(POSTTRAIN), *extra]
        argv += [f"--model.init_weights={args.checkpoint}", f"--data.train={data}", f"--data.val={shards}"]
        argv += [f"--trainer.max_time={limit}", f"--trainer.logger.init_args.save_dir={runs}"]
        argv += [f"--trainer.logger.init_args.name={name}", f"--checkpoint.dirpath={folder / 'checkpoints'}"]
        jobs.append((argv, runs / f"{name}.log"))
    start = time.perf_counter()
    side_by_side(jobs)
    steps = {name: _steps(path) for name, path in checkpoints.items()}
    val = {name: _last_val_loss(runs / name) for name in checkpoints}
    return {
        "seconds": time.perf_counter() - start,
        "checkpoints": checkpoints,
        "steps": steps,
        "val_loss": val,
    }


def _last_val_loss(run: Path) -> float | None:
    """The teacher-forced validation loss of a run's last validation (on the pre-training val split)."""
    rows = [row for path in sorted(run.glob("version_*/metrics.csv")) for row in csv.DictReader(path.open())]
    losses = [float(row["val/loss"]) for row in rows if row.get("val/loss")]
    return losses[-1] if losses else None


def _steps(checkpoint: Path) -> int:
    import torch

    return int(torch.load(checkpoint, map_location="cpu", weights_only=True).get("global_step", 0))


def sample_job(checkpoint: Path, heldout: Path, folder: Path, seed: int, writer: tuple[str, ...]):
    """The ``mwl predict`` of one variant and seed (resumes: finished outputs are skipped;
    ``None`` when every input of the listing ``heldout`` has its output)."""
    names = [Path(line).stem for line in heldout.read_text().split()]
    if all((folder / f"{name}.json").is_file() for name in names):
        return None
    argv = [sys.executable, "-m", "mwl.cli", "predict", "-c", str(LEARNING), "--ckpt_path", str(checkpoint)]
    argv += [f"--data.predict={heldout}", f"--writer.output_dir={folder}", f"--writer.sampling.seed={seed}"]
    argv += ["--writer.metrics=false", "--writer.save_tokens=true"]
    from mwl.predict.sampling import writer_flag

    argv += [writer_flag(option) for option in writer]
    return argv, folder.parent / f"{folder.name}.log"


def evaluate(folder: Path, heldout_dir: Path) -> dict:
    """``mwl-data evaluate`` of one folder (cached in ``folder.json``) plus its EOS rate."""
    report_path = folder.parent / f"{folder.name}.eval.json"
    if not report_path.is_file():
        argv = [sys.executable, "-m", "data_tools.cli", "evaluate", str(folder), str(heldout_dir)]
        run([*argv, "--json", str(report_path), "--workers", "2"], folder.parent / "evaluate.log")
    report = json.loads(report_path.read_text())
    records = [json.loads(p.read_text()) for p in sorted(folder.glob("*.json"))]
    row = {label: report[stat][key] for label, key, stat in COLUMNS}
    row["EOS"] = sum(bool(r["eos"]) for r in records) / max(len(records), 1)
    row["success"] = report["success_rate"]
    row["seconds"] = sum(r["seconds"] / max(r["batch_size"], 1) for r in records)
    return row


def over_seeds(rows: list[dict]) -> dict:
    """Mean of each figure over the seeds, with its range."""
    out = {}
    for key in rows[0]:
        values = [r[key] for r in rows if r[key] is not None and math.isfinite(r[key])]
        mean = sum(values) / len(values) if values else float("nan")
        out[key] = {"mean": mean, "min": min(values, default=math.nan), "max": max(values, default=math.nan)}
    return out


def _fmt(value: float | None) -> str:
    return "—" if value is None else f"{value:.3f}"


def validation_loss(checkpoint: Path, shards: Path, log: Path, val: Path | None = None) -> float | None:
    """``mwl validate`` of a checkpoint on the validation split beside ``shards`` (or on the shards
    ``val``): its teacher-forced loss. The log ``log`` is written anew."""
    argv = [sys.executable, "-m", "mwl.cli", "validate", "-c", str(LEARNING), "--ckpt_path", str(checkpoint)]
    argv += [f"--data.train={shards}", "--trainer.logger=false"] + ([f"--data.val={val}"] if val else [])
    log.unlink(missing_ok=True)
    run(argv, log)
    rows = [line.strip("│ ").split("│") for line in log.read_text().splitlines() if "│" in line]  # rich table
    losses = [float(row[-1]) for row in rows if len(row) == 2 and row[0].strip() == "val/loss"]
    return losses[-1] if losses else None


def markdown(summary: dict, command: str) -> str:
    from benchmarks.run_all import machine

    def cell(figure: dict, digits: int = 3) -> str:
        if not math.isfinite(figure["mean"]):
            return "—"
        spread = (
            f" ({figure['min']:.{digits}f}–{figure['max']:.{digits}f})"
            if figure["min"] != figure["max"]
            else ""
        )
        return f"{figure['mean']:.{digits}f}{spread}"

    labels = [label for label, _, _ in COLUMNS] + ["EOS"]
    times = summary["timings"]
    steps, val = summary["train"]["steps"], summary["train"]["val_loss"]
    runs = ", ".join(f"{name} {steps[name]} steps (validation loss {_fmt(val[name])})" for name in steps)
    lines = [
        "## Post-training: DPO on the model's own samples",
        "",
        f"`{command}` — {summary['date']}, {machine()}.",
        "",
        f"Pairs: {summary['pairs']['pairs']} best/worst pairs from {summary['pairs']['inputs']} train inputs,"
        f" {summary['candidates']} candidates each (median reward gap {summary['pairs']['reward_gap_median']:.2f}),"
        f" and {summary['pairs_record']['pairs']} pairs of each input's real sequence against its worst sample."
        f" Training, {summary['minutes']:g} min each from the pre-trained model (`{summary['checkpoint']}`): {runs}; its"
        f" teacher-forced validation loss is {_fmt(summary['val_loss_before'])}.",
        "",
        "Wall time on the two cores, each stage two processes side by side: "
        + ", ".join(f"{stage} {seconds / 60:.1f} min" for stage, seconds in times.items())
        + f"; {sum(times.values()) / 60:.0f} min in all.",
        "",
        f"Held out: {summary['heldout']}. One candidate as the model samples (temperature 0.85, the"
        f" orientation and surface guards, the winding repair, no refinement), seeds"
        f" {', '.join(map(str, summary['seeds']))}: the mean of the per-seed medians, their range in brackets.",
        "",
        "| variant | " + " | ".join(labels) + " |",
        "| --- | " + " | ".join("---:" for _ in labels) + " |",
    ]
    for name, figures in summary["variants"].items():
        lines.append(f"| {name} | " + " | ".join(cell(figures[label]) for label in labels) + " |")
    lines += ["", "![inputs beside the model's outputs before and after](posttrain_sheet.png)", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.bench_posttrain", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--checkpoint", type=Path, default=REPO / "checkpoints" / "learning_pretrained.ckpt")
    parser.add_argument("--work", type=Path, default=REPO / "work" / "posttrain", help="pairs, runs, samples")
    parser.add_argument("--learning", type=Path, default=REPO / "work" / "learning", help="corpus and shards")
    parser.add_argument("--out", type=Path, default=None, help="results folder (default: --work)")
    parser.add_argument("--inputs", type=int, default=160, help="train records sampled for pairs")
    parser.add_argument("--candidates", type=int, default=4, help="samples per input")
    parser.add_argument("--minutes", type=float, default=15.0, help="training wall time of each run")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="sampling seeds")
    parser.add_argument(
        "--ship",
        type=Path,
        default=None,
        help="also write the best post-trained model here, slim (the demo's)",
    )
    parser.add_argument(
        "--quick", action="store_true", help="16 inputs, 2 candidates, 2 minutes, seed 0 (smoke test)"
    )
    args = parser.parse_args(argv)
    if args.quick:
        args.inputs, args.candidates, args.minutes, args.seeds = 16, 2, min(args.minutes, 2.0), [0]
        args.work = args.work.with_name(args.work.name + "_quick")
    args.checkpoint = args.checkpoint.resolve()
    work, learning = args.work.resolve(), args.learning.resolve()
    out = (args.out or work).resolve()
    out.mkdir(parents=True, exist_ok=True)
    begin = time.perf_counter()

    sources = synth_corpus(learning / "corpus", 1200, (1, 2))
    heldout = synth_corpus(learning / "heldout", 32, (HELDOUT_SEED,))
    heldout_dir = learning / "heldout" / f"seed{HELDOUT_SEED}"
    shards = prepare(learning, sources)
    listing = work / "heldout.txt"
    listing.write_text("".join(f"{p}\n" for p in heldout))
    pairs = make_pairs(args, shards, work / "pairs")
    add_time(work, "pairs: sampling", pairs["sample_seconds"])
    # the same samples again, each record's real sequence chosen against its worst sample
    real = make_pairs(
        args,
        shards,
        work / "pairs_record",
        "--chosen",
        "record",
        "--samples",
        str(work / "pairs" / "samples"),
    )
    trained = train(args, {"best": work / "pairs", "record": work / "pairs_record"}, shards, work / "runs")
    add_time(work, "training", trained["seconds"])
    models = {"before": args.checkpoint, **trained["checkpoints"]}
    val_loss_before = validation_loss(args.checkpoint, shards, work / "validate_before.log")

    variants = {}  # name -> (model, writer options, seeds)
    for model in models:
        variants[model] = (model, ONE_CANDIDATE, args.seeds)
        variants[f"{model} + weld"] = (model, (*ONE_CANDIDATE, "weld=true"), args.seeds)
    start = time.perf_counter()
    samples = work / "samples"
    jobs = [
        sample_job(models[model], listing, samples / f"{name.replace(' + ', '_')}_seed{seed}", seed, writer)
        for name, (model, writer, seeds) in variants.items()
        for seed in seeds
    ]
    side_by_side(jobs)
    rows = {
        name: [evaluate(samples / f"{name.replace(' + ', '_')}_seed{s}", heldout_dir) for s in seeds]
        for name, (_, _, seeds) in variants.items()
    }
    best = max(trained["checkpoints"], key=lambda m: over_seeds(rows[f"{m} + weld"])["NC"]["mean"])
    aided = {
        f"{model}, all aids + weld": (model, (*ALL_AIDS, "weld=true"), [0]) for model in ("before", best)
    }
    side_by_side(
        [
            sample_job(models[m], listing, samples / f"{n.split(',')[0]}_aids_seed0", 0, w)
            for n, (m, w, _) in aided.items()
        ]
    )
    add_time(work, "sampling and evaluation", time.perf_counter() - start)
    start = time.perf_counter()
    for name in aided:
        rows[name] = [evaluate(samples / f"{name.split(',')[0]}_aids_seed0", heldout_dir)]
    timings = add_time(work, "sampling and evaluation", time.perf_counter() - start)
    for name, result in baselines(heldout_dir, work).items():  # the quantise floor and QEM, not timed
        figures = {label: result[stat][key] for label, key, stat in COLUMNS}
        rows[{"quantize_32": "quantise floor 32^3", "qem_50": "QEM 50 %"}[name]] = [figures | {"EOS": None}]

    summary = {
        "date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "checkpoint": str(
            args.checkpoint.relative_to(REPO) if args.checkpoint.is_relative_to(REPO) else args.checkpoint
        ),
        "heldout": f"{len(heldout)} synth solids (seed {HELDOUT_SEED})",
        "candidates": args.candidates,
        "minutes": args.minutes,
        "seeds": args.seeds,
        "pairs": pairs,
        "pairs_record": real,
        "train": {**trained, "checkpoints": {k: str(v) for k, v in trained["checkpoints"].items()}},
        "best": best,
        "val_loss_before": val_loss_before,
        "timings": timings,
        "per_seed": rows,
        "variants": {name: over_seeds(r) for name, r in rows.items()},
        "seconds": time.perf_counter() - begin,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    sheet = out / "sheet.png"
    shown = [p for p in heldout][:6]
    meshes = [
        str(samples / f"{m}_seed0" / f"{p.stem}.obj") for p in shown for m in ("before_weld", f"{best}_weld")
    ]
    references = [str(p) for p in shown for _ in range(2)]
    run(
        [
            sys.executable,
            "-m",
            "data_tools.cli",
            "render",
            *meshes,
            "--reference",
            *references,
            "--out",
            str(sheet),
            "--title",
            f"inputs | before (weld) ; inputs | {best} (weld), seed 0",
            "--cell-size",
            "200",
        ],
        out / "render.log",
    )
    if args.ship is not None:
        ship(trained["checkpoints"][best], args.ship.resolve(), cleared=("preference",))
    if args.out is None:
        RESULTS.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(sheet, RESULTS / "posttrain_sheet.png")
        command = "python -m benchmarks.bench_posttrain" + (" --quick" if args.quick else "")
        (RESULTS / "posttrain.md").write_text(markdown(summary, command))
    print(
        json.dumps(
            {
                name: {k: v["mean"] for k, v in figures.items()}
                for name, figures in summary["variants"].items()
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
