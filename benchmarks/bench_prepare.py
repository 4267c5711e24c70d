"""Benchmark `mwl-data prepare` end to end: faces/s per core, scaling with --workers, memory, time per stage.

Runs ``prepare`` with ``--augment 1`` on ../shared/meshes (``MWL_SHARED_MESHES``),
or on a synth corpus when they are absent, with ``--workers 1`` and ``2``, and
writes ``benchmarks/results/prepare.md``. Because the benchmark machine may be
shared, it reports CPU seconds (this process + its workers) next to wall time:
faces per CPU-second is the per-core throughput, independent of other load.

    python -m benchmarks.bench_prepare [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

from benchmarks import RESULTS, shared_meshes_dir
from benchmarks.common import arguments, command_line, cpu_model, publish, table_lines, utc_stamp

STAGES = ("load", "quantize", "tokenize", "voxelize", "sample")
RUNS_HEADER = "workers | wall s | CPU s | faces/s wall | faces/CPU-s (per core) | meshes/s wall | peak RSS per worker MiB"


def _corpus(quick: bool, scratch: Path) -> tuple[Path, str]:
    shared = shared_meshes_dir()
    meshes = sorted(shared.glob("*.obj")) if shared.is_dir() else []
    if meshes:
        chosen = meshes[::4] if quick else meshes
        listing = scratch / "meshes.txt"
        listing.write_text("\n".join(str(p) for p in chosen) + "\n")
        return listing, f"{len(chosen)} meshes of {shared}"
    from data_tools import synth

    parser = argparse.ArgumentParser()
    synth.add_arguments(parser)
    synth.main(parser.parse_args([str(scratch / "synth"), "--count", "12" if quick else "48", "--quiet"]))
    return scratch / "synth", "synth corpus (../shared/meshes absent)"


def _run(source: Path, out: Path, workers: int) -> dict:
    """One prepare run in-process; wall and CPU seconds (self + children) and its timings file."""
    from data_tools import prepare

    shutil.rmtree(out, ignore_errors=True)
    parser = argparse.ArgumentParser()
    prepare.add_arguments(parser)
    args = parser.parse_args([str(source), str(out), "--augment", "1", "--workers", str(workers), "--quiet"])
    cpu = [resource.getrusage(who) for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)]
    start = time.perf_counter()
    code = prepare.main(args)
    wall = time.perf_counter() - start
    after = [resource.getrusage(who) for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)]
    cpu_seconds = sum(
        a.ru_utime + a.ru_stime - b.ru_utime - b.ru_stime for a, b in zip(after, cpu, strict=True)
    )
    timings = json.loads((out / ".prepare" / "timings.json").read_text())
    stats = json.loads((out / "stats.json").read_text())
    return {"code": code, "wall": wall, "cpu": cpu_seconds, "timings": timings, "stats": stats}


def _warm_up(source: Path, scratch: Path) -> None:
    """Prepare one mesh untimed, so library imports and first-call costs do not land in the first run."""
    first = source.read_text().splitlines()[0] if source.is_file() else str(sorted(source.glob("*.obj"))[0])
    listing = scratch / "warm.txt"
    listing.write_text(first + "\n")
    _run(listing, scratch / "warm", 1)


def main(argv: list[str] | None = None) -> int:
    parser = arguments("bench_prepare", __doc__, quick="a quarter of the meshes, one repeat")
    parser.add_argument("--repeats", type=int, default=None, help="runs per setting (default 2, --quick 1)")
    options = parser.parse_args(argv)
    repeats = options.repeats or (1 if options.quick else 2)
    scratch = Path(tempfile.mkdtemp(prefix="bench_prepare_"))
    try:
        source, description = _corpus(options.quick, scratch)
        _warm_up(source, scratch)
        runs: dict[int, list[dict]] = {1: [], 2: []}
        load_before = os.getloadavg()[0]
        for _ in range(repeats):  # interleaved, so both settings see the same background load
            for workers in runs:
                runs[workers].append(_run(source, scratch / f"out{workers}", workers))
        load_after = os.getloadavg()[0]
    finally:
        shutil.rmtree(scratch, ignore_errors=True)

    first = runs[1][0]
    faces = first["timings"]["faces"]
    kept = first["stats"]["samples"]["total"]
    sources = first["stats"]["sources"]["total"]
    table = []
    for workers, results in runs.items():
        wall = statistics.median(r["wall"] for r in results)
        cpu = statistics.median(r["cpu"] for r in results)
        rss = max(r["timings"]["peak_rss_mib"] for r in results)
        cells = [workers, f"{wall:.1f}", f"{cpu:.1f}", f"{faces / wall:,.0f}", f"{faces / cpu:,.0f}"]
        table.append([*cells, f"{sources / wall:.2f}", f"{rss:.0f}"])
    model = cpu_model() or platform.processor() or "unknown"
    lines = [
        "## prepare (mwl-data prepare)",
        "",
        f"Command: `{command_line('bench_prepare', quick=options.quick)}` — runs "
        "`mwl-data prepare IN OUT --augment 1 --workers W` (defaults otherwise: 7-bit, partition (16, 8), "
        "8192 points, 1K–16K faces).",
        "",
        f"Machine: {model}, {os.cpu_count()} cores; date {utc_stamp()}; "
        f"1-minute load average {load_before:.1f} before, {load_after:.1f} after (wall-time scaling needs idle cores).",
        f"Input: {description}; {first['stats']['sources']['total']} sources, {kept} samples kept, "
        f"{faces:,} faces written. Medians over {repeats} run(s).",
        "",
        "faces/CPU-s is the per-core throughput (CPU seconds of the process and its workers, so it does",
        "not depend on other load on a shared machine); faces/s wall is what a user waits for.",
        "",
        *table_lines(RUNS_HEADER, table),
    ]
    stage_runs = runs[1]
    totals = {s: statistics.median(r["timings"]["stages"].get(s, 0.0) for r in stage_runs) for s in STAGES}
    # the rest of the run's CPU: records and journal in the worker, shard writing in the main
    # process, the worker's start-up (imports on its first file land in load)
    totals["outside the stages"] = max(
        statistics.median(r["cpu"] for r in stage_runs) - sum(totals.values()), 0.0
    )
    cpu_total = sum(totals.values())
    lines += [
        "",
        "Time split by stage (`--workers 1`, CPU seconds summed over all meshes; load: reading, sha1, parsing,",
        "checks, normalising, orienting closed parts, and the worker's imports on its first file; quantize:",
        "the geometry and shape hashes and prepare_sample's quantising; outside the stages: the rest of",
        "the run's CPU seconds, records and journal in the worker and shard writing in the main process):",
        "",
        *table_lines(
            "stage | seconds | share",
            [(s, f"{t:.2f}", f"{t / cpu_total:.0%}") for s, t in totals.items()],
        ),
    ]
    publish(RESULTS / "prepare.md", lines)
    return 0


if __name__ == "__main__":
    sys.exit(main())
