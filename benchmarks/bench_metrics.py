"""Metrics benchmark: cost of one evaluation and the protocol's reference figures, reproduced.

``python -m benchmarks.bench_metrics [--quick]`` writes ``benchmarks/results/metrics.md``:
seconds per pair on one core (100K uncached, 10K with a cached reference), then
the sampling floor (a mesh against itself, other stream), the 7-bit quantisation
floor and QEM decimation to 50 % / 25 % on ../shared/meshes (or the synth corpus
when absent), as means and medians over meshes, per mesh group.
"""

from __future__ import annotations

import os
import statistics
import sys
import time
from collections.abc import Callable
from functools import partial

import numpy as np

from benchmarks import REPO, RESULTS, shared_meshes_dir
from benchmarks.common import arguments, command_line, heading, table_lines, time_calls, write_result
from data_tools.baseline import qem, quantization_floor
from mwl.io import load_mesh
from mwl.metrics import evaluate_meshes, protocol_name, reference_samples

METRICS = ("cd", "hd", "nc", "abs_nc")

VARIANTS: dict[str, Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]] = {
    "same mesh, other seed (sampling floor)": lambda v, f: (v, f),
    "7-bit quantised reference (quantisation floor)": quantization_floor,
    "quadric decimation to 50 % of the faces": lambda v, f: qem(v, f, 0.5),
    "quadric decimation to 25 %": lambda v, f: qem(v, f, 0.25),
}
# The documented means the protocol (docs/evaluation.md) was calibrated with
# (10 classic test meshes | 31 low-poly artist meshes): CD x10, HD, NC, |NC|.
DOCUMENTED = {
    "same mesh, other seed (sampling floor)": ((0.072, 0.015, 0.989, 0.992), (0.087, 0.018, 0.951, 0.972)),
    "7-bit quantised reference (quantisation floor)": (
        (0.106, 0.017, 0.937, 0.941),
        (0.120, 0.020, 0.915, 0.946),
    ),
    "quadric decimation to 50 % of the faces": ((0.079, 0.026, 0.982, 0.985), (0.117, 0.045, 0.919, 0.950)),
    "quadric decimation to 25 %": ((0.100, 0.029, 0.969, 0.972), (0.204, 0.071, 0.842, 0.903)),
}
# Shared-mesh file prefixes: scanned / CAD test models vs. low-poly game-art assets.
CLASSIC = ("c3dtm", "igl", "trimesh")


def corpus(quick: bool) -> tuple[list[tuple[str, str, np.ndarray, np.ndarray]], str]:
    """(group, name, vertices, faces) per mesh and a description of the source."""
    folder = shared_meshes_dir()
    paths = sorted(folder.glob("*.obj")) if folder.is_dir() else []
    meshes = []
    if paths:
        if quick:
            classic = [p for p in paths if p.name.startswith(CLASSIC)][:3]
            paths = classic + [p for p in paths if not p.name.startswith(CLASSIC)][:3]
        for path in paths:
            try:
                vertices, faces = load_mesh(path)
            except ValueError as error:
                print(f"skipped {error}", file=sys.stderr)
                continue
            group = "classic test models" if path.name.startswith(CLASSIC) else "low-poly artist meshes"
            meshes.append((group, path.stem, vertices, faces))
        return meshes, f"{len(meshes)} meshes of {os.path.relpath(folder, REPO)}"
    from data_tools.synth import generate

    count = 4 if quick else 24
    for index in range(count):
        vertices, faces, _ = generate(0, index, 1000, 16000)
        meshes.append(("synth corpus", f"synth-{index:05d}", vertices, faces))
    return meshes, f"{count} synth meshes (seed 0; ../shared/meshes absent)"


def timings(meshes, repeats: int) -> list[tuple[str, float, float]]:
    """(case, median seconds, pairs timed) on one core."""
    pairs = [(v, f, *qem(v, f, 0.5)) for _, _, v, f in meshes[:5]]
    cases = []
    runs = []
    for _ in range(repeats):
        for ref_v, ref_f, pred_v, pred_f in pairs:
            start = time.perf_counter()
            evaluate_meshes(pred_v, pred_f, ref_v, ref_f)
            runs.append(time.perf_counter() - start)
    cases.append(
        ("100K samples (`default`), reference sampled each time", statistics.median(runs), len(runs))
    )
    runs = []
    for ref_v, ref_f, pred_v, pred_f in pairs:
        cached = reference_samples(ref_v, ref_f, "10k")
        runs += time_calls(partial(evaluate_meshes, pred_v, pred_f, reference=cached), 5 * repeats)[0]
    cases.append(("10K samples (`10k`), reference cached", statistics.median(runs), len(runs)))
    start = time.perf_counter()
    for ref_v, ref_f, _, _ in pairs:
        reference_samples(ref_v, ref_f)
    cases.append(
        (
            "100K reference sampling + k-d tree (what the cache saves)",
            (time.perf_counter() - start) / len(pairs),
            len(pairs),
        )
    )
    return cases


def figures(meshes) -> dict[str, dict[str, list[dict]]]:
    """Per variant, per group: the metric rows of every mesh (default protocol, seed 0)."""
    from rich.progress import track

    out: dict[str, dict[str, list[dict]]] = {name: {} for name in VARIANTS}
    for group, _, vertices, faces in track(meshes, description="reference figures", transient=True):
        reference = reference_samples(vertices, faces)
        for name, make in VARIANTS.items():
            pred_vertices, pred_faces = make(vertices, faces)
            result = evaluate_meshes(pred_vertices, pred_faces, reference=reference)
            out[name].setdefault(group, []).append(result)
    return out


def fmt(values: list[float], cd: bool) -> str:
    scale = 10 if cd else 1
    return f"{scale * np.mean(values):.3f} / {scale * np.median(values):.3f}"


def report(meshes, source: str, cases, load: float, results, command: str) -> str:
    groups = sorted({group for group, *_ in meshes})
    protocol = f"protocol `{protocol_name('default', 'each', 0)}`"
    lines = [
        *heading(
            "Metrics (mwl-eval-v1)",
            command,
            [f"Meshes: {source}; {protocol} (100,000 samples, each mesh normalised to [-0.95, 0.95])."],
            machine_note="; timed on one core (process pinned)",
        ),
        "### Cost of one evaluation (one core)",
        "",
        f"Load average of the machine while timing: {load:.1f} (shared machines make these slower).",
        "",
        *table_lines("case | median seconds | runs", [(c, f"{t:.3f}", n) for c, t, n in cases], "lrr"),
        "",
        "### Reference figures (mean / median over meshes; CD shown ×10)",
        "",
        "Deterministic (seeded), so repeated runs give identical numbers; the",
        '"EVALUATION.md" column is the documented mean for the nearest comparable set',
        "(classic → its 10 classic test meshes, artist → its 31 low-poly artist meshes).",
        "",
    ]
    table = []
    for name in VARIANTS:
        for group in groups:
            rows = results[name].get(group, [])
            ok = [row for row in rows if row["ok"]]
            if not ok:
                table.append((name, group, f"0/{len(rows)}", "—", "—", "—", "—", None))
                continue
            cells = [fmt([row[key] for row in ok], key == "cd") for key in METRICS]
            documented = ""
            if group != "synth corpus":
                doc = DOCUMENTED[name][0 if group.startswith("classic") else 1]
                documented = " / ".join(f"{x:.3f}" for x in doc)
            table.append((name, group, f"{len(ok)}/{len(rows)}", *cells, documented))
    header = "variant | meshes | ok | CD×10 | HD | NC | \\|NC\\| | EVALUATION.md (means)"
    lines += [*table_lines(header, table, "llrrrrrl"), ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = arguments("bench_metrics", __doc__, quick="6 meshes (3 per group), fewer timing repeats")
    args = parser.parse_args(argv)
    if hasattr(os, "sched_setaffinity"):  # the protocol's cost is quoted for one core
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    meshes, source = corpus(args.quick)
    if not meshes:
        print("no meshes to benchmark", file=sys.stderr)
        return 1
    cases = timings(meshes, repeats=1 if args.quick else 3)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    results = figures(meshes)
    command = command_line("bench_metrics", quick=args.quick)
    write_result(RESULTS / "metrics.md", report(meshes, source, cases, load, results, command))
    print(f"wrote {RESULTS / 'metrics.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
