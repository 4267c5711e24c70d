"""Real collections through ``mwl-data prepare``: duplicates across formats, growing a prepared
output by one source, the main process's start-up, drop rates and disk per sample.

    python -m benchmarks.bench_collections [--out DIR] [--sources 1000] [--quick]

1. **Duplicates**: the first 30 synth meshes as OBJ (float64 text), binary STL (float32) and
   PLY, each in shuffled vertex and face order, prepared with ``--val-fraction 0.5``: how
   many shapes are kept, and how many lie in both splits (the target is 0).
2. **Growth**: ``--sources`` synth meshes (1K-16K faces, the paper's range) prepared
   (``--workers 2``), then one more added and the same command run again (three times, one
   new source each): the median wall time against the full run's. Most of the second run is fixed: the interpreter, and about a
   second of imports (trimesh and scipy) in each worker.
3. **Start-up**: a one-mesh prepare in a fresh interpreter, and whether its main process
   imported torch.
4. **The 107 real meshes** (``MWL_SHARED_MESHES``, skipped when absent) at the paper's settings
   (the defaults, ``--store-mesh`` as ``configs/paper.yaml`` wants): drop rates and bytes per sample.

Writes ``benchmarks/results/collections.md``.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks import RESULTS, shared_meshes_dir
from benchmarks.common import arguments, command_line, machine, markdown_table, utc_stamp, write_result


def _mwl_data(*argv) -> float:
    """Run ``mwl-data ARGV`` in a fresh interpreter; its wall seconds."""
    began = time.perf_counter()
    subprocess.run([sys.executable, "-m", "data_tools", *map(str, argv)], check=True, capture_output=True)
    return time.perf_counter() - began


def shard_metas(out: Path) -> list[dict]:
    """The ``meta.json`` of every record in the shards of ``out``, shard by shard."""
    metas = []
    for shard in sorted(out.glob("*.tar")):
        with tarfile.open(shard) as tar:
            metas += [json.load(tar.extractfile(m)) for m in tar if m.name.endswith(".meta.json")]
    return metas


def duplicates(work: Path) -> dict:
    import trimesh

    corpus = work / "synth"
    formats = work / "formats"
    formats.mkdir(exist_ok=True)
    rng = np.random.default_rng(0)
    meshes = sorted(corpus.glob("*.obj"))[:30]
    for number, path in enumerate(meshes):
        mesh = trimesh.load(path, process=False)
        for suffix in ("obj", "stl", "ply"):
            order = rng.permutation(len(mesh.vertices))
            rank = np.empty_like(order)
            rank[order] = np.arange(len(order))
            faces = rank[mesh.faces][rng.permutation(len(mesh.faces))]
            data = trimesh.Trimesh(mesh.vertices[order], faces, process=False).export(file_type=suffix)
            target = formats / f"shape{number:02d}.{suffix}"
            target.write_bytes(data.encode() if isinstance(data, str) else data)
    out = work / "formats_out"
    shutil.rmtree(out, ignore_errors=True)
    _mwl_data("prepare", formats, out, "--val-fraction", "0.5", "--workers", "2", "--quiet")
    splits: dict[str, set] = {}
    for meta in shard_metas(out):
        splits.setdefault(Path(meta["source"]).stem, set()).add(meta["split"])
    stats = json.loads((out / "stats.json").read_text())
    return {
        "files": 3 * len(meshes),
        "shapes": len(meshes),
        "kept": stats["sources"]["kept"],
        "dropped as duplicates": stats["sources"]["dropped_by_reason"].get("duplicate", 0),
        "shapes in both splits": sum(len(s) > 1 for s in splits.values()),
        "train / val samples": f"{stats['samples']['train']} / {stats['samples']['val']}",
    }


GROWTH_REPEATS = 3  # sources added one at a time after the full run


def growth(work: Path, sources: int) -> dict:
    corpus = work / "synth"
    folder = work / "growing"
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir()
    meshes = sorted(corpus.glob("*.obj"))
    for path in meshes[:sources]:
        shutil.copy(path, folder / path.name)
    out = work / "growing_out"
    shutil.rmtree(out, ignore_errors=True)
    command = ("prepare", folder, out, "--workers", "2", "--quiet")
    full = _mwl_data(*command)
    grown, processed = [], []
    for extra in meshes[sources : sources + GROWTH_REPEATS]:  # one new source per run
        shutil.copy(extra, folder / extra.name)
        grown.append(_mwl_data(*command))
        processed.append(json.loads((out / ".prepare" / "timings.json").read_text())["sources_processed"])
    median = float(np.median(grown))
    return {
        "sources": sources,
        "full run s": round(full, 1),
        f"adding 1 source s (median of {len(grown)} runs)": round(median, 2),
        "share of the full run": f"{median / full:.1%}",
        "sources processed by each later run": ", ".join(map(str, processed)),
    }


def startup(work: Path) -> dict:
    one = work / "one"
    shutil.rmtree(one, ignore_errors=True)
    one.mkdir()
    shutil.copy(sorted((work / "synth").glob("*.obj"))[0], one / "a.obj")
    argv = ["prepare", str(one), str(work / "one_out"), "--quiet", "--min-faces", "1", "--workers", "1"]
    script = (  # what `mwl-data prepare` runs, in a fresh interpreter
        "import sys, time\n"
        "began = time.perf_counter()\n"
        "from data_tools.cli import main\n"
        f"main({argv!r})\n"
        "print(time.perf_counter() - began, 'torch' in sys.modules)\n"
    )
    shutil.rmtree(work / "one_out", ignore_errors=True)
    result = subprocess.run([sys.executable, "-c", script], check=True, capture_output=True, text=True)
    seconds, torch = result.stdout.split()[-2:]
    return {"one-mesh prepare s": round(float(seconds), 2), "torch imported": torch}


def real_meshes(work: Path) -> dict | None:
    shared = shared_meshes_dir()
    meshes = sorted(shared.glob("*.obj")) if shared.is_dir() else []
    if not meshes:
        return None
    listing = work / "shared.txt"
    listing.write_text("\n".join(map(str, meshes)) + "\n")
    out = work / "shared_out"
    shutil.rmtree(out, ignore_errors=True)
    _mwl_data("prepare", listing, out, "--store-mesh", "--workers", "2", "--quiet")
    stats = json.loads((out / "stats.json").read_text())
    shard_bytes = sum(p.stat().st_size for p in out.glob("*.tar"))
    samples = stats["samples"]["total"]
    quality = stats["quality"]
    return {
        "sources": stats["sources"]["total"],
        "kept": stats["sources"]["kept"],
        "dropped": ", ".join(f"{k} {v}" for k, v in stats["sources"]["dropped_by_reason"].items()) or "none",
        "drop rate": f"{stats['sources']['dropped'] / stats['sources']['total']:.1%}",
        "shard KiB per sample (with --store-mesh)": round(shard_bytes / max(samples, 1) / 1024, 1),
        "samples with winding disagreement": quality.get("with_winding_disagreement", 0),
        "samples with zero-area faces": quality.get("with_zero_area_faces", 0),
        "inside-out closed parts turned": quality.get("flipped_parts", 0),
    }


def _table(title: str, rows: dict) -> str:
    return f"### {title}\n\n" + markdown_table("figure | value", rows.items(), "lr") + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = arguments("bench_collections", __doc__, quick="100 sources instead of --sources")
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="work folder for corpora and outputs (default: a temporary one)",
    )
    parser.add_argument("--sources", type=int, default=1000, help="size of the output grown by one")
    args = parser.parse_args(argv)
    if args.quick:
        args.sources = 100
    if args.out is None:
        args.out = Path(tempfile.mkdtemp(prefix="mwl-collections-"))
    args.out.mkdir(parents=True, exist_ok=True)
    corpus = args.out / "synth"
    if len(list(corpus.glob("*.obj"))) < args.sources + GROWTH_REPEATS:
        _mwl_data("synth", corpus, "--count", args.sources + GROWTH_REPEATS, "--quiet")
    sections = {
        "Duplicates across formats, orders and float widths": duplicates(args.out),
        f"Growing a {args.sources}-source output by one source": growth(args.out, args.sources),
        "Start-up of the main process": startup(args.out),
    }
    shared = real_meshes(args.out)
    if shared is not None:
        sections["The 107 real meshes at the paper's settings"] = shared
    command = command_line("bench_collections", "--out DIR", f"--sources {args.sources}")
    text = (
        "## Real collections (mwl-data prepare)\n\n"
        f"Command: `{command}`  \n"
        f"Machine: {machine()}; date {utc_stamp()}\n\n"
        + "\n".join(_table(title, rows) for title, rows in sections.items())
    )
    write_result(RESULTS / "collections.md", text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
