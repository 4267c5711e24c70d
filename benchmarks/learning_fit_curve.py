"""The fit curve: how closed the model's own samples are as its teacher-forced fit improves.

``python -m benchmarks.learning_fit_curve [--checkpoint CKPT] [--count 16] [--steps 240] [--every 15]
[--sample 0,15,...] [--seeds 0] [--work DIR]``

Issue 22's closure targets (boundary edges <= 0.15, watertight >= 25 %) were missed by every
lever tried on the learning model, whose teacher-forced fit on unseen solids is poor (a whole
ring row right about a quarter of the time). This asks what fit those targets need, with the
same model and the same sampler, by making the fit good the only way two cores can: on few
shapes.

1. ``--count`` synth solids (``mwl-data synth --seed 7``, the learning corpus's 150-600 faces,
   none in its training corpus) prepared as train shards only;
2. ``CKPT`` (default the shipped model) fine-tuned on them alone, ``--steps`` steps at a fixed
   learning rate, a checkpoint every ``--every`` steps (two threads);
3. for each step of ``--sample`` (0 is ``CKPT`` itself): the teacher-forced loss (``mwl
   validate``) and whole-row accuracy per token kind
   (:func:`benchmarks.learning_diagnostics.teacher_forced`) on those same shards, then the
   solids sampled as the model samples (one candidate, the config's guards, no refinement, no
   weld; one process per core) and scored (``mwl-data evaluate``);
4. at the last sampled step, the decodings of :data:`VARIANTS` (greedy, guards off) through ``mwl
   predict``, and greedy guard-free generation from each solid's own training condition (the
   shard's stored points and voxels) beside the condition ``mwl predict`` builds (fresh points of
   the same surface); with each solid's face recall (the share of its reference's faces, as
   quantised cells, that the sample writes);
5. how many reference rows the guards refuse on these solids
   (:func:`benchmarks.learning_diagnostics.guarded_references`);
6. writes ``benchmarks/results/learning_fit_curve.md``, ``WORK/fit_curve.json`` and a render sheet
   of the first four solids at the first, a middle and the last sampled step.

It resumes: finished checkpoints, samples and scores are kept.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from benchmarks import REPO, RESULTS
from benchmarks.bench_learning import _shown, prepare
from benchmarks.bench_posttrain import evaluate, over_seeds, run, sample_job, side_by_side, validation_loss
from benchmarks.common import arguments, command_line, heading, publish, table_lines
from benchmarks.learning_diagnostics import guarded_references, teacher_forced
from data_tools.pipeline import (
    FRESH_PROCESS,
    LEARNING_CONFIG,
    MWL_DATA,
    render_sheet,
    synth_args,
    synth_meshes,
    synthesised,
    write_listing,
)

if TYPE_CHECKING:
    from mwl.tokenizer import MeshTokenizer

SHARD = "train-000000.tar"  # the one shard the 16 solids prepare into (--val-fraction 0)
WATERTIGHT_TARGET = 0.25  # the watertight share issue 22 asks of one candidate as sampled
SYNTH_SEED = 7  # the learning corpus uses seeds 1 and 2, the held-out solids 99
AS_SAMPLED = ("candidates=1", "refine=false", "weld=false")
COLUMNS = ("NC", "CD", "boundary edges", "watertight", "v/f", "completeness", "EOS")
TEACHER_KINDS = ("center", "ring", "reuse")  # whole-row accuracy shown for these kinds (learning_diagnostics)
VARIANTS = {  # name: writer options on top of AS_SAMPLED, at the last sampled step
    "as sampled (temperature 0.85, guards)": (),
    "temperature 0.85, no guards": ("orient=false", "surface=false"),
    "greedy, guards": ("temperature=0",),
    "greedy, no guards": ("temperature=0", "orient=false", "surface=false"),
}


def solids(work: Path, count: int) -> tuple[list[Path], Path]:
    """``count`` synth solids in ``work/solids`` and their train-only shards in ``work/shards``."""
    folder = work / "solids"
    if not synthesised(folder, count):
        FRESH_PROCESS(MWL_DATA, *synth_args(folder, count, SYNTH_SEED), "--quiet")
    meshes = synth_meshes(folder)
    shards = work / "shards"
    if not (shards / SHARD).is_file():
        prepare(work, meshes, ("--val-fraction", "0"))
    return meshes, shards


def fit(args: argparse.Namespace, shards: Path, runs: Path) -> float:
    """Fine-tune ``args.checkpoint`` on ``shards`` alone, a checkpoint every ``args.every`` steps;
    its wall time (0 when the last checkpoint is there)."""
    folder = runs / "checkpoints"
    if (folder / "last.ckpt").is_file():
        return 0.0
    shard = shards / SHARD
    argv = [sys.executable, "-m", "mwl.cli", "fit", "-c", str(LEARNING_CONFIG)]
    argv += [f"--model.init_weights={args.checkpoint}", f"--data.train={shards}", f"--data.val={shard}"]
    argv += [f"--model.lr={args.lr}", f"--model.min_lr={args.lr}", "--model.warmup_steps=10"]
    argv += [f"--trainer.max_steps={args.steps}", "--trainer.max_time=null", "--trainer.limit_val_batches=0"]
    argv += [f"--checkpoint.every_n_train_steps={args.every}", "--checkpoint.save_top_k=-1"]
    argv += ["--checkpoint.save_last=true", f"--checkpoint.dirpath={folder}"]
    argv += [f"--trainer.logger.init_args.save_dir={runs}", "--trainer.logger.init_args.name=fit"]
    return run(argv, runs / "fit.log", threads=2)


def checkpoint_of(args: argparse.Namespace, folder: Path, step: int) -> Path:
    """The checkpoint after ``step`` steps (0: the starting checkpoint)."""
    if step == 0:
        return args.checkpoint
    found = sorted(folder.glob(f"*-step={step}.ckpt"))
    if not found:
        raise FileNotFoundError(f"{folder}: no checkpoint of step {step} (checkpoints every --every steps)")
    return found[0]


def point(
    args: argparse.Namespace, *, step: int, checkpoint: Path, shards: Path, listing: Path, meshes_dir: Path
) -> dict:
    """Every figure of one step: teacher-forced loss and accuracy, then as sampled over the seeds."""
    folder = args.work / "steps" / f"step{step:05d}"
    folder.mkdir(parents=True, exist_ok=True)
    cached = folder / "teacher.json"
    if not cached.is_file():
        teacher = {
            "loss": validation_loss(checkpoint, shards, folder / "validate.log", val=shards / SHARD),
            **teacher_forced(checkpoint, str(shards), 2, val=str(shards / SHARD)),
        }
        cached.write_text(json.dumps(teacher, indent=1))
    teacher = json.loads(cached.read_text())
    samples = [folder / f"seed{seed}" for seed in args.seeds]
    start = time.perf_counter()
    side_by_side(
        [
            sample_job(checkpoint, listing, out, seed, AS_SAMPLED)
            for out, seed in zip(samples, args.seeds, strict=True)
        ]
    )
    seconds = time.perf_counter() - start
    sampled = over_seeds([evaluate(out, meshes_dir) for out in samples])
    return {"step": step, "teacher": teacher, "sampled": sampled, "sample_seconds": seconds}


def face_recall(tokenizer: MeshTokenizer, tokens: np.ndarray, reference: np.ndarray) -> float:
    """Share of the reference sequence's faces (as quantised cells, any order) the sequence writes."""

    def faces_of(sequence) -> set:
        cells, faces = tokenizer.decode(np.asarray(sequence))
        return {tuple(sorted(map(tuple, cells[f].tolist()))) for f in faces}

    wanted = faces_of(reference)
    return len(faces_of(tokens) & wanted) / max(len(wanted), 1)


def variants(
    args: argparse.Namespace, *, step: int, checkpoint: Path, listing: Path, meshes_dir: Path
) -> dict:
    """The decodings of :data:`VARIANTS` at ``step``, seed 0, two side by side; with face recall."""

    from mwl.geometry import normalize
    from mwl.io import load_mesh
    from mwl.tokenizer import MeshTokenizer

    folder = args.work / "steps" / f"step{step:05d}" / "variants"
    outs = {name: folder / f"v{i}" for i, name in enumerate(VARIANTS)}
    side_by_side([sample_job(checkpoint, listing, outs[n], 0, AS_SAMPLED + VARIANTS[n]) for n in VARIANTS])
    table = {}
    for name, out in outs.items():
        row = {k: v["mean"] for k, v in over_seeds([evaluate(out, meshes_dir)]).items()}
        recalls = []
        for record_path in sorted(out.glob("*.json")):
            record = json.loads(record_path.read_text())
            tokenizer = MeshTokenizer.from_config(record["tokenizer"])
            vertices, faces = load_mesh(meshes_dir / f"{record['name']}.obj")
            reference = tokenizer.encode(normalize(vertices, faces)[0], faces)
            recalls.append(
                face_recall(
                    tokenizer, np.load(out / f"{record['name']}.tokens.npy", allow_pickle=False), reference
                )
            )
        row["face recall"] = float(np.median(recalls))
        table[name] = row
    return table


def own_condition(checkpoint: Path, shards: Path) -> dict:
    """Greedy, guard-free generation of every solid of ``shards`` (one batch, one thread) from its
    training condition (the stored voxels and the first 2,048 stored points) and from the condition
    ``mwl predict`` builds from its mesh file (seed 0): median boundary-edge ratio, watertight share,
    median face recall, the share of samples that are their reference sequence token for token
    (``exact``) and how many samples that are not are watertight all the same."""
    import torch

    from mwl.data.streaming import stream_records
    from mwl.geometry import dequantize
    from mwl.io import load_mesh
    from mwl.lit import MeshWeaverModule
    from mwl.model.generate import SamplingConfig
    from mwl.predict.inputs import PredictItem, collate_predictions
    from mwl.predict.sampling import input_seed
    from mwl.preprocess import condition_from_mesh
    from mwl.schema import FIELDS
    from mwl.topology import topology_metrics

    torch.set_num_threads(1)
    module = MeshWeaverModule.load_from_checkpoint(checkpoint, map_location="cpu", weights_only=True)
    model, tokenizer = module.model.float().eval(), module.tokenizer
    items: dict[str, list] = {"training condition": [], "condition of mwl predict": []}
    references = []
    for _, record in sorted(stream_records(str(shards / SHARD), FIELDS), key=lambda item: item[0]):
        source = Path(record["meta"]["source"])
        references.append(record["tokens"].astype(np.int64))
        points = record["points"].astype(np.float32)[:2048]
        items["training condition"].append(
            PredictItem(0, source.stem, "", voxels=record["voxels"], points=points)
        )
        vertices, faces = load_mesh(source)
        rng = np.random.default_rng(input_seed(0, source.stem))
        fresh = condition_from_mesh(vertices, faces, tokenizer.resolution, 2048, rng)
        items["condition of mwl predict"].append(
            PredictItem(0, source.stem, "", voxels=fresh.voxels, points=fresh.points)
        )
    greedy = SamplingConfig(temperature=0.0, orient=False, surface=False, max_faces=1000)
    out = {}
    for name, conditions in items.items():
        batch = collate_predictions(conditions)
        with torch.no_grad():
            sequences = model.generate(batch.voxel_coords, batch.points, greedy)
        boundary, watertight, recall, exact = [], [], [], []
        for tokens, reference in zip(sequences, references, strict=True):
            tokens = np.asarray(tokens)
            cells, faces = tokenizer.decode(tokens)
            metrics = topology_metrics(dequantize(cells, tokenizer.resolution), faces)
            boundary.append(metrics["boundary_edge_ratio"])
            watertight.append(bool(metrics["watertight"]))
            recall.append(face_recall(tokenizer, tokens, reference))
            exact.append(tokens.shape == reference.shape and bool((tokens == reference).all()))
        watertight, exact = np.array(watertight), np.array(exact)
        out[name] = {
            "boundary edges": float(np.nanmedian(boundary)),
            "watertight": float(watertight.mean()),
            "face recall": float(np.median(recall)),
            "exact": float(exact.mean()),
            "watertight, not exact": int((watertight & ~exact).sum()),
        }
    return out


def accuracy_for_exact(rows: np.ndarray, share: float) -> float:
    """The per-row accuracy ``a`` at which sequences of ``rows`` rows come out exact with mean
    probability ``share`` (``mean(a ** rows) == share``), were every row right with probability
    ``a`` on its own: what a model that never recovers from a wrong row needs for that share."""
    from scipy.optimize import brentq

    return float(brentq(lambda a: np.mean(a ** rows.astype(float)) - share, 1e-9, 1.0))


def closure_budget(shards: Path, share: float = WATERTIGHT_TARGET) -> dict:
    """The solids' reference rows (median, range) and :func:`accuracy_for_exact` for ``share``."""
    from mwl.data.shards import ShardIndex

    rows = ShardIndex.build([shards / SHARD]).lengths
    return {
        "share": share,
        "rows": [int(rows.min()), float(np.median(rows)), int(rows.max())],
        "accuracy": accuracy_for_exact(rows, share),
    }


def markdown(
    rows: list[dict], args: argparse.Namespace, *, fit_seconds: float, sheet: Path | None, last: dict
) -> list[str]:
    """The report: the curve, the decodings and conditions at the last step, the guards' refusals."""
    argv = [f"--count {args.count}", f"--steps {args.steps}", f"--every {args.every}"]
    argv += [f"--sample {','.join(map(str, args.sample))}", f"--seeds {','.join(map(str, args.seeds))}"]
    lines = heading(
        "Learning: the fit curve (sampled structure against teacher-forced fit)",
        command_line("learning_fit_curve", *argv),
    )
    seeds = len(args.seeds)
    lines += [
        f"The shipped model (`{_shown(args.checkpoint)}`) fine-tuned on {args.count} synth solids alone "
        f"(`mwl-data synth --seed {SYNTH_SEED}`, 150-600 faces, none in its training corpus), "
        f"lr {args.lr:g}, {args.steps} steps ({fit_seconds / 60:.0f} min on two threads), and sampled on those "
        f"same solids at each step as the model samples (one candidate, temperature and guards of "
        f"`configs/learning.yaml`, no refinement, no weld), {seeds} seed(s); figures are medians over the "
        "solids (watertight, EOS: shares), the mean over the seeds. Step 0 is the shipped model: on "
        "these unseen solids it stands where it stands on the held-out ones. *Loss*: teacher-forced "
        "loss on the same solids (nats a row, levels summed); *rows right*: whole-row accuracy "
        "(every level right, scaffold-masked) of centers (a patch's first vertex), ring rows that "
        "write a new vertex and ring rows that reuse one; *every row right*: solids whose every row is "
        "right under teacher forcing.",
        "",
    ]
    header = ["step", "loss", *[f"rows right: {k}" for k in TEACHER_KINDS], "every row right", *COLUMNS]
    body = []
    for row in rows:
        kinds = row["teacher"]["kinds"]
        whole = row["teacher"]["whole_sequences"]
        sampled = row["sampled"]
        body.append(
            [
                row["step"],
                f"{row['teacher']['loss']:.3f}",
                *[f"{kinds[k]['row_accuracy']:.3f}" for k in TEACHER_KINDS],
                f"{whole['right']} of {whole['count']}",
                *[f"{sampled[c]['mean']:.3f}" for c in COLUMNS],
            ]
        )
    lines += table_lines(header, body, align="r" * len(header))
    step = rows[-1]["step"]
    shown = ("NC", "CD", "boundary edges", "watertight", "v/f", "EOS", "face recall")
    lines += [
        "",
        f"At step {step}, seed 0: decodings through `mwl predict` (*face recall*: the median share of a "
        "solid's reference faces, as quantised cells, that its sample writes):",
        "",
        *table_lines(
            ["decoding", *shown],
            [[name, *[f"{row[c]:.3f}" for c in shown]] for name, row in last["variants"].items()],
            align="l" + "r" * len(shown),
        ),
        "",
        f"At step {step}, greedy and no guards, one batch in Python: each solid's training condition "
        "(the shard's stored voxels and points) against the condition `mwl predict` builds from its file "
        "(fresh points of the same surface):",
        "",
        *table_lines(
            ["condition", "boundary edges", "watertight", "face recall", "exact", "watertight, not exact"],
            [
                [
                    name,
                    *[f"{row[c]:.3f}" for c in ("boundary edges", "watertight", "face recall", "exact")],
                    str(row["watertight, not exact"]),
                ]
                for name, row in last["own_condition"].items()
            ],
            align="lrrrrr",
        ),
    ]
    budget = last["budget"]
    low, median, high = budget["rows"]
    lines += [
        "",
        f"The solids' reference sequences hold {low}-{high} rows (median {median:g}). If only exact "
        f"sequences close, a share of {budget['share']:.0%} watertight needs every row right with "
        f"probability {budget['accuracy']:.4f} on its own (`mean(a ** rows) = {budget['share']}`).",
    ]
    guarded = last["guards"]
    quartiles = guarded["orientation"]["refused_cosine_quartiles"]
    lines += [
        "",
        f"Reference rows the guards refuse on these solids (`benchmarks/learning_diagnostics.py`, item 6): "
        f"orientation {guarded['orientation']['refused']} of {guarded['orientation']['rows']} "
        f"({guarded['orientation']['share']:.4f}), surface {guarded['surface']['refused']}; the refused "
        "faces' normals against the surface normal at their centroids, cosine quartiles "
        + ("—" if quartiles is None else ", ".join(f"{q:.2f}" for q in quartiles))
        + ".",
    ]
    if sheet is not None:
        lines += [
            "",
            f"![the first four solids (grey) beside their samples (blue): as sampled at three steps, then greedy without guards]({sheet.name})",
        ]
    return lines


def sheet_of(args: argparse.Namespace, rows: list[dict], meshes: list[Path]) -> Path:
    """The first four solids beside their seed-0 samples at the first, a middle and the last step,
    then at the last step decoded greedily without guards (the last of :data:`VARIANTS`)."""
    last = rows[-1]["step"]
    panels = [
        (rows[0]["step"], f"seed{args.seeds[0]}"),
        (rows[len(rows) // 2]["step"], f"seed{args.seeds[0]}"),
    ]
    panels += [(last, f"seed{args.seeds[0]}"), (last, f"variants/v{len(VARIANTS) - 1}")]
    sheets = []
    for step, sub in panels:
        folder = args.work / "steps" / f"step{step:05d}" / sub
        title = f"step {step}" + (", greedy, no guards" if sub.startswith("variants") else ", as sampled")
        sheet = args.work / f"sheet_step{step}_{sub.replace('/', '_')}.png"
        sheets.append(
            render_sheet(
                FRESH_PROCESS, predictions=folder, meshes=meshes[:4], sheet=sheet, title=title, cell_size=160
            )
        )
    return _side_by_side_png(sheets, RESULTS / "learning_fit_curve.png")


def _side_by_side_png(sheets: list[Path], out: Path) -> Path:
    """The sheets two to a row in one PNG."""
    from PIL import Image

    images = [np.asarray(Image.open(p).convert("RGB")) for p in sheets]
    height, width = max(i.shape[0] for i in images), max(i.shape[1] for i in images)
    padded = [
        np.pad(i, ((0, height - i.shape[0] + 8), (0, width - i.shape[1] + 8), (0, 0)), constant_values=255)
        for i in images
    ]
    padded += [np.full_like(padded[0], 255)] * (len(padded) % 2)
    rows = [np.concatenate(padded[k : k + 2], axis=1) for k in range(0, len(padded), 2)]
    Image.fromarray(np.concatenate(rows, axis=0)).save(out)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = arguments("learning_fit_curve", __doc__)
    parser.add_argument("--checkpoint", type=Path, default=REPO / "checkpoints" / "learning.ckpt")
    parser.add_argument("--count", type=int, default=16, help="synth solids to fit")
    parser.add_argument("--steps", type=int, default=240)
    parser.add_argument("--every", type=int, default=15, help="a checkpoint every this many steps")
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument(
        "--sample", type=lambda s: [int(x) for x in s.split(",")], default=[0, 15, 30, 45, 60, 90, 120, 240]
    )
    parser.add_argument("--seeds", type=lambda s: [int(x) for x in s.split(",")], default=[0, 1])
    parser.add_argument("--work", type=Path, default=REPO / "work" / "fit_curve")
    parser.add_argument("--fresh", action="store_true", help="remove WORK first")
    args = parser.parse_args(argv)
    if args.fresh:
        shutil.rmtree(args.work, ignore_errors=True)
    args.work.mkdir(parents=True, exist_ok=True)
    meshes, shards = solids(args.work, args.count)
    listing = write_listing(args.work / "solids.txt", meshes)
    fit_seconds = fit(args, shards, args.work / "runs")
    timings_path = args.work / "fit_seconds.json"
    if fit_seconds:
        timings_path.write_text(json.dumps(fit_seconds))
    fit_seconds = json.loads(timings_path.read_text()) if timings_path.is_file() else float("nan")
    rows = []
    for step in args.sample:
        checkpoint = checkpoint_of(args, args.work / "runs" / "checkpoints", step)
        rows.append(
            point(
                args,
                step=step,
                checkpoint=checkpoint,
                shards=shards,
                listing=listing,
                meshes_dir=meshes[0].parent,
            )
        )
        print(f"step {step}: {json.dumps(rows[-1]['sampled']['boundary edges'])}", flush=True)
    last_checkpoint = checkpoint_of(args, args.work / "runs" / "checkpoints", args.sample[-1])
    last = {
        "variants": variants(
            args,
            step=args.sample[-1],
            checkpoint=last_checkpoint,
            listing=listing,
            meshes_dir=meshes[0].parent,
        ),
        "own_condition": own_condition(last_checkpoint, shards),
        "budget": closure_budget(shards),
        "guards": guarded_references(meshes[0].parent, args.checkpoint),
    }
    (args.work / "fit_curve.json").write_text(json.dumps({"steps": rows, "last": last}, indent=1))
    sheet = sheet_of(args, rows, meshes)
    publish(
        RESULTS / "learning_fit_curve.md",
        markdown(rows, args, fit_seconds=fit_seconds, sheet=sheet, last=last),
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
