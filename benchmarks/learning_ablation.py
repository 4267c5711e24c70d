"""Ablations on the learning benchmark's corpus: one change per run, same budget, teacher-forced metrics.

``python -m benchmarks.learning_ablation [--minutes 10] [--only NAME ...]`` builds (or reuses) the
corpus and shards of ``benchmarks.bench_learning`` in ``work/learning``, then trains
``configs/learning.yaml`` once per variant below for ``--minutes`` of wall time, two runs at a time
with one torch thread each (the 2-core machine's budget), and reports the validation metrics at
the first validation (end of epoch 0, the same step for every run: comparable per step) and at the
end (comparable per wall-clock minute). Writes ``benchmarks/results/learning_ablation.md``
(with ``--only``: ``work/learning/ablation/report.md``).

``sacc`` is the scaffold-masked teacher-forced accuracy (what scaffold sampling sees); losses of
runs trained with ``scaffold_loss`` are over the occupied candidates only, so compare losses only
between runs with the same ``scaffold_loss``.
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

from benchmarks import REPO, RESULTS
from benchmarks.bench_learning import CONFIG, max_time, prepare, synth_corpus
from benchmarks.common import arguments, command_line, publish, table_lines

BASE = {
    "partition": [4, 8],
    "dim": 128,
    "heads": 4,
    "layers": [4, 2],
    "encoder_dim": 64,
    "cond_tokens": 16,
    "prune_subvolumes": None,
}
FULL = {**BASE, "pointer_head": True, "scaffold_loss": True, "voxel_neighbours": 8, "fourier_freqs": 6}
VARIANTS: dict[str, dict] = {
    "as found (linear heads, points inside voxels, 4 frequencies)": {
        **BASE,
        "pointer_head": False,
        "scaffold_loss": False,
        "voxel_neighbours": 0,
        "fourier_freqs": 4,
    },
    "+ pointer head + scaffold loss": {
        **BASE,
        "pointer_head": True,
        "scaffold_loss": True,
        "voxel_neighbours": 0,
    },
    "+ 8 nearest points per voxel": {
        **BASE,
        "pointer_head": True,
        "scaffold_loss": True,
        "voxel_neighbours": 8,
    },
    "+ 6 Fourier frequencies (= configs/learning.yaml)": FULL,
    "full, pruning a share of 0.5": {**FULL, "prune_subvolumes": 0.5},
    "full without VF (vocab embeddings)": {**FULL, "vertex_repr": "vocab"},
    "full without CA (no cross-attention)": {**FULL, "cross_attention": False},
    "full, the paper's traversal": {**FULL, "traversal": "paper"},
    "full + online augmentation (up axis, scale 0.75-1.25)": FULL,
}
# Variants that need other shards or data options: (extra prepare options, extra fit options).
DATA = {
    "full, the paper's traversal": (("--traversal", "paper"), ()),
    "full + online augmentation (up axis, scale 0.75-1.25)": (
        ("--store-mesh",),
        ("--data.augment_rotation=up", "--data.augment_scale=[0.75,1.25]"),
    ),
}


HEADER = "variant | step | val loss | sacc l0 | sacc l1 | last step | val loss | sacc l0 | sacc l1"


def _slug(name: str) -> str:
    """The run folder of a variant: its name with every non-alphanumeric character as ``_``."""
    return "".join(c if c.isalnum() else "_" for c in name)[:40]


def launch(
    name: str, overrides: dict, shards: Path, runs: Path, minutes: float, extra: tuple[str, ...] = ()
) -> subprocess.Popen:
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    slug = _slug(name)
    limit = max_time(minutes)
    argv = [sys.executable, "-m", "mwl.cli", "fit", "-c", str(CONFIG), f"--data.train={shards}"]
    argv += [
        f"--trainer.max_time={limit}",
        "--data.num_workers=0",
        f"--model.arch={json.dumps(overrides)}",
    ]
    argv += [f"--trainer.logger.init_args.save_dir={runs}", f"--trainer.logger.init_args.name={slug}"]
    argv += [f"--checkpoint.dirpath={runs / slug / 'checkpoints'}", *extra]
    log = (runs / f"{slug}.log").open("w")
    return subprocess.Popen(argv, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT)


def val_rows(runs: Path, name: str) -> list[dict]:
    slug = _slug(name)
    path = sorted((runs / slug).glob("version_*/metrics.csv"))[-1]
    return [
        {"step": int(r["step"]), **{k: float(v) for k, v in r.items() if k.startswith("val/") and v}}
        for r in csv.DictReader(path.open())
        if r.get("val/loss")
    ]


def main(argv: list[str] | None = None) -> int:
    parser = arguments("learning_ablation", __doc__)
    parser.add_argument("--minutes", type=float, default=10.0, help="wall time per run (default 10)")
    parser.add_argument("--only", nargs="*", default=None, help="variants whose name contains one of these")
    parser.add_argument("--work", type=Path, default=REPO / "work" / "learning")
    args = parser.parse_args(argv)
    work = args.work.resolve()
    runs = work / "ablation"
    runs.mkdir(parents=True, exist_ok=True)
    sources = synth_corpus(work / "corpus", 1200, (1, 2))
    names = [n for n in VARIANTS if not args.only or any(o in n for o in args.only)]
    shards, fit_options = {}, {}
    for name in names:
        prepare_options, fit_options[name] = DATA.get(name, ((), ()))
        folder = "-".join(["shards", *(o.strip("-") for o in prepare_options)])  # e.g. shards-store-mesh
        shards[name] = prepare(work, sources, prepare_options, folder)
    for i in range(0, len(names), 2):
        jobs = [
            launch(n, VARIANTS[n], shards[n], runs, args.minutes, fit_options[n]) for n in names[i : i + 2]
        ]
        if any(job.wait() for job in jobs):
            raise RuntimeError("an ablation run failed; see its log in " + str(runs))
    table = []
    for name in names:
        rows = val_rows(runs, name)
        cells = [
            [r["step"], *(f"{r[key]:.3f}" for key in ("val/loss", "val/sacc_l0", "val/sacc_l1"))]
            for r in (rows[0], rows[-1])  # the first and the last validation
        ]
        table.append([name, *cells[0], *cells[1]])
    command = command_line("learning_ablation", f"--minutes {args.minutes:g}")
    lines = [
        "## Learning ablations (teacher forcing)",
        "",
        f"`{command}`: every run {args.minutes:g} min of wall",
        "time, one torch thread, two runs at a time. First / last validation of each run.",
        "",
        *table_lines(HEADER, table, "l" + "r" * 8),
    ]
    # a subset (--only) is reported beside the runs; only the whole table replaces the committed one
    publish(runs / "report.md" if args.only else RESULTS / "learning_ablation.md", lines)
    return 0


if __name__ == "__main__":
    sys.exit(main())
