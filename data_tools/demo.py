"""`just demo`: synth meshes -> generate meshes for them with a trained model -> render sheet + table.

Every stage is the command a user would run, in this process (``data_tools.pipeline``):

1. ``mwl-data synth``   procedural CAD-like meshes (150-600 faces) in ``WORK/meshes``;
2. with ``--train`` only: ``mwl-data prepare`` all but the last ``--holdout`` meshes into
   ``WORK/shards`` (partition 4x8) and ``mwl fit -c configs/tiny.yaml --ckpt_path last``
   (checkpoints in ``WORK/runs/tiny/checkpoints``): training from scratch, minutes on a CPU;
3. ``mwl predict`` on the last ``--holdout`` meshes, best of ``--candidates`` sequences each (4),
   into ``WORK/predictions`` (one ``.obj`` + ``.json`` each, metrics against the input). Without ``--train`` the model is the checkpoint
   the learning benchmark trained and the repository ships (``checkpoints/learning.ckpt``,
   ``configs/learning.yaml``; it never saw these meshes), else the one just trained;
4. ``mwl-data render``: ``WORK/sheet.png``, each input (grey) beside its output (blue).

Re-running is cheap: finished stages are skipped (synth corpus present, prepare's
own resume, fit resumes from ``last.ckpt`` and stops at once, predict skips
finished outputs). ``--fresh`` deletes the work folder first. Writes
``WORK/summary.json`` and prints the table. Usage: ``python -m data_tools.demo``.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import shutil
import sys
import time
from pathlib import Path

from data_tools.pipeline import (
    IN_PROCESS,
    LEARNING_CONFIG,
    MWL,
    MWL_DATA,
    PARTITION,
    REPO,
    predicted,
    prepare_shards,
    render_sheet,
    synth_args,
    synth_meshes,
    synthesised,
    write_listing,
)

TINY = REPO / "configs" / "tiny.yaml"
LEARNING = LEARNING_CONFIG
SHIPPED = REPO / "checkpoints" / "learning.ckpt"  # written by `python -m benchmarks.bench_learning --ship`


def synth(work: Path, count: int, seed: int) -> list[Path]:
    meshes = work / "meshes"
    if not synthesised(meshes, count):
        IN_PROCESS(MWL_DATA, *synth_args(meshes, count, seed))
    return synth_meshes(meshes)


def prepare(work: Path, train_meshes: list[Path]) -> Path:
    options = ["--min-faces", "100", "--max-faces", "800", "--augment", "2", "--points", "2048"]
    options += ["--val-fraction", "0.1", "--samples-per-shard", "16", "--quiet"]
    return prepare_shards(IN_PROCESS, train_meshes, work / "train.txt", work / "shards", PARTITION, *options)


def fit(work: Path, max_steps: int | None) -> dict:
    args = ["fit", "-c", str(TINY), "--ckpt_path", "last", *_paths(work)]
    if max_steps is not None:
        args.append(f"--trainer.max_steps={max_steps}")
    trainer = IN_PROCESS(MWL, *args).trainer
    metrics = {k: float(v) for k, v in trainer.callback_metrics.items() if k.startswith(("train/", "val/"))}
    return {"steps": trainer.global_step, "metrics": metrics}


def predict(
    work: Path,
    held_back: list[Path],
    checkpoint: Path | None,
    max_rows: int | None = None,
    candidates: int | None = None,
) -> list[dict]:
    """``mwl predict`` on ``held_back`` with ``checkpoint`` (``configs/learning.yaml``), or with the
    tiny model trained in ``work`` when ``checkpoint`` is None; ``max_rows`` bounds the decoding,
    ``candidates`` the writer's best of n (``None``: the config's)."""
    listing = write_listing(work / "heldout.txt", held_back)
    # predict skips finished outputs; the demo shows what this code and model make, so none are kept
    shutil.rmtree(work / "predictions", ignore_errors=True)
    if checkpoint is None:
        args = ["-c", str(TINY), "--ckpt_path", "last", *_paths(work)]
    else:
        args = [
            "-c",
            str(LEARNING),
            "--ckpt_path",
            str(checkpoint),
            f"--writer.output_dir={work / 'predictions'}",
        ]
        args.append("--trainer.logger=false")
    if max_rows is not None:
        args.append(f"--writer.sampling.max_steps={max_rows}")
    if candidates is not None:
        args.append(f"--writer.sampling.candidates={candidates}")
    IN_PROCESS(MWL, "predict", *args, f"--data.predict={listing}")
    records = []
    for path in held_back:
        record_path = work / "predictions" / f"{path.stem}.json"
        records.append(json.loads(record_path.read_text()) if record_path.is_file() else {"name": path.stem})
    return records


def _paths(work: Path) -> list[str]:
    """Point the tiny config at this work folder (its defaults are work/demo/...)."""
    return [
        f"--data.train={work / 'shards'}",
        f"--trainer.logger.init_args.save_dir={work / 'runs'}",
        f"--checkpoint.dirpath={work / 'runs' / 'tiny' / 'checkpoints'}",
        f"--writer.output_dir={work / 'predictions'}",
    ]


def render(work: Path, held_back: list[Path], title: str) -> Path | None:
    """``mwl-data render`` of the outputs beside their inputs: ``WORK/sheet.png`` (None: no outputs)."""
    shown = predicted(work / "predictions", held_back)
    if not shown:
        return None
    return render_sheet(IN_PROCESS, work / "predictions", shown, work / "sheet.png", title, 220)


def _faces_of(path: Path) -> int:
    from mwl.io import load_mesh

    return len(load_mesh(path)[1])


def summary_table(records: list[dict], held_back: list[Path], model: str):
    from rich.table import Table

    table = Table(title=f"mwl demo: held-back meshes -> {model} (CD/HD on [-0.95, 0.95], 100K samples)")
    for column in (
        "input",
        "input faces",
        "output faces",
        "steps",
        "EOS",
        "seconds",
        "CD",
        "HD",
        "NC",
        "|NC|",
    ):
        table.add_column(column, justify="left" if column == "input" else "right")

    def number(value, digits: int = 4) -> str:
        return (
            "—"
            if value is None or (isinstance(value, float) and math.isnan(value))
            else f"{value:.{digits}f}"
        )

    for record, path in zip(records, held_back, strict=True):
        metrics = record.get("metrics") or {}
        table.add_row(
            path.name,
            str(_faces_of(path)),
            str(record.get("faces", "—")),
            str(record.get("steps", "—")),
            "yes" if record.get("eos") else "no",
            number(record.get("seconds"), 1),
            number(metrics.get("cd")),
            number(metrics.get("hd")),
            number(metrics.get("nc"), 3),
            number(metrics.get("abs_nc"), 3),
        )
    return table


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m data_tools.demo", description=__doc__.splitlines()[0])
    parser.add_argument(
        "--work", type=Path, default=Path("work/demo"), help="work folder (default work/demo)"
    )
    parser.add_argument("--count", type=int, default=24, help="synthetic meshes (default 24)")
    parser.add_argument("--holdout", type=int, default=4, help="meshes kept out of training for prediction")
    parser.add_argument("--seed", type=int, default=0, help="synth corpus seed")
    parser.add_argument(
        "--train",
        action="store_true",
        help="train configs/tiny.yaml from scratch on the other meshes instead of using the shipped checkpoint",
    )
    parser.add_argument(
        "--checkpoint",
        type=Path,
        default=SHIPPED,
        help=f"model for prediction without --train (default {SHIPPED})",
    )
    parser.add_argument(
        "--max-steps", type=int, default=None, help="with --train: steps (default: the config's)"
    )
    parser.add_argument(
        "--max-rows", type=int, default=None, help="decoding rows per mesh (default: the writer's)"
    )
    parser.add_argument(
        "--candidates",
        type=int,
        default=None,
        help="best of n: sequences sampled per mesh, the one nearest its input kept (default: the config's, "
        "4 in configs/learning.yaml; docs/model.md)",
    )
    parser.add_argument("--fresh", action="store_true", help="delete the work folder first")
    parser.add_argument(
        "--threads",
        type=int,
        default=max(1, (os.cpu_count() or 1) - 1),
        help="torch threads for training and generation (default: cores - 1, one core is left to the data "
        "loader worker; oversubscribed cores slow small CPU models down many times)",
    )
    args = parser.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    from rich.console import Console

    console = Console(width=None if sys.stdout.isatty() else 120)
    work = args.work
    if args.fresh and work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True, exist_ok=True)
    seconds: dict[str, float] = {}
    start = time.perf_counter()

    def stage(name: str, function, *stage_args):
        console.rule(f"[bold]{name}")
        begin = time.perf_counter()
        result = function(*stage_args)
        seconds[name] = round(time.perf_counter() - begin, 1)
        return result

    meshes = stage("synth", synth, work, args.count, args.seed)
    if len(meshes) <= args.holdout:
        raise SystemExit(f"need more than --holdout={args.holdout} meshes, synth wrote {len(meshes)}")
    train_meshes, held_back = meshes[: -args.holdout], meshes[-args.holdout :]
    training, checkpoint = None, None
    if args.train:
        stage("prepare", prepare, work, train_meshes)
        for name in (
            "lightning.pytorch",
            "lightning.fabric",
        ):  # prepare set up root logging: do not print twice
            logging.getLogger(name).propagate = False
        training = stage("fit", fit, work, args.max_steps)
    else:
        checkpoint = args.checkpoint
        if not checkpoint.is_file():
            raise SystemExit(
                f"no checkpoint at {checkpoint}: pass --checkpoint PATH, or --train to train one"
            )
    records = stage("predict", predict, work, held_back, checkpoint, args.max_rows, args.candidates)
    model = "tiny, trained here" if args.train else f"{checkpoint.name} (learning benchmark)"
    sheet = stage(
        "render", render, work, held_back, f"mwl demo: inputs (grey) beside outputs (blue), {model}"
    )
    seconds["total"] = round(time.perf_counter() - start, 1)

    console.print(summary_table(records, held_back, model))
    if training is not None:
        loss = training["metrics"].get("train/loss")
        console.print(
            f"trained {training['steps']} steps"
            + (f", last train loss {loss:.3f}" if loss is not None else " (resumed: already done)")
        )
    console.print(f"stage seconds {seconds}")
    console.print(f"meshes:      {work / 'meshes'}")
    if args.train:
        console.print(f"shards:      {work / 'shards'}")
        console.print(
            f"checkpoints: {work / 'runs' / 'tiny' / 'checkpoints'} (last.ckpt)\nlogs:        {work / 'runs' / 'tiny'}"
        )
    else:
        console.print(f"checkpoint:  {checkpoint}")
    console.print(f"predictions: {work / 'predictions'} (<name>.obj + <name>.json)")
    console.print(f"render:      {sheet}")
    summary = {
        "seconds": seconds,
        "model": model,
        "checkpoint": str(checkpoint) if checkpoint else None,
        "training": training,
        "predictions": records,
        "sheet": str(sheet) if sheet else None,
    }
    (work / "summary.json").write_text(json.dumps(summary, indent=2, allow_nan=True))
    console.print(f"summary:     {work / 'summary.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
