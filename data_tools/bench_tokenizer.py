"""Compare tokenization schemes on a mesh collection: length, compression ratio, exact round trips, speed.

``mwl-data bench-tokenizer DIR [--scheme meshweaver|center_vocab|meshweaver_paper|bpt|naive|all]
[--json FILE] [--plot PNG] [--repeats N] [--limit N] [--traversal native|python]``. DIR is a folder (searched
recursively for obj/ply/stl/off/glb/gltf), one mesh file, or a text file listing
one path per line. Every mesh is normalised to the unit cube, then each scheme
encodes it (quantising at its own resolution, 7 bit by default) and decodes the
tokens; a round trip is exact when the decoded cells and faces equal
``mwl.geometry.quantize_mesh``'s output array for array (faces in canonical
order). Times are CPU seconds of this process (one core), the median over
``--repeats`` runs per mesh; ``--traversal python`` times the Python patch loop
instead of the C one. A file that fails to load or encode is reported under
``failed`` and skipped, never fatal.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

SCHEME_CHOICES = ("meshweaver", "center_vocab", "meshweaver_paper", "bpt", "naive", "all")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("input", type=Path, help="folder of meshes, one mesh file, or a text file of paths")
    parser.add_argument(
        "--scheme", choices=SCHEME_CHOICES, default="all", help="scheme to measure (default: all)"
    )
    parser.add_argument("--json", type=Path, default=None, help="write the results as JSON here")
    parser.add_argument(
        "--plot", type=Path, default=None, help="write a PNG of the ratio per mesh per scheme"
    )
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per mesh and scheme (median)")
    parser.add_argument(
        "--limit", type=int, default=None, help="use only the first N meshes (sorted by path)"
    )
    parser.add_argument(
        "--traversal",
        choices=("native", "python"),
        default=None,
        help="patch loop: the C one (default where built) or the Python reference",
    )


def mesh_paths(source: Path) -> list[Path]:
    """Mesh files under a folder (recursive, sorted), the file itself, or the paths a list file names."""
    from mwl.io import MESH_SUFFIXES

    if source.is_dir():
        return sorted(p for p in source.rglob("*") if p.is_file() and p.suffix.lower() in MESH_SUFFIXES)
    if source.suffix.lower() in MESH_SUFFIXES:
        return [source]
    if source.is_file():
        lines = [line.strip() for line in source.read_text().splitlines()]
        return [Path(line) if Path(line).is_absolute() else source.parent / line for line in lines if line]
    raise ValueError(f"{source}: no such folder or file")


def _median_cpu(function: Callable[[], Any], repeats: int) -> tuple[Any, float]:
    """Result of ``function`` and the median CPU time of ``repeats`` calls."""
    times = []
    for _ in range(max(1, repeats)):
        start = time.process_time()
        result = function()
        times.append(time.process_time() - start)
    return result, statistics.median(times)


def benchmark(
    paths: Sequence[Path],
    schemes: Sequence[str],
    repeats: int = 3,
    progress: bool = True,
    backend: str | None = None,
) -> dict[str, dict[str, Any]]:
    """Per scheme: totals, ratios, round trips, throughput, failures and one row per mesh.

    ``backend``: the traversal's patch loop (``native``, ``python``, None: native where built).
    Returns ``{scheme: {compression_ratio, mean_ratio, meshes, faces, tokens,
    roundtrip_exact, roundtrip_total, encode_faces_per_s, decode_faces_per_s,
    failed, per_mesh, config, traversal_backend}}``; see docs/tokenizer.md.
    """
    from rich.progress import Progress

    from mwl.geometry import normalize, quantize_mesh
    from mwl.io import load_mesh
    from mwl.tokenizer import get_scheme
    from mwl.tokenizer.traversal import resolve_backend

    backend = resolve_backend(backend)
    tokenizers = {name: get_scheme(name, backend) for name in schemes}
    rows: dict[str, list[dict[str, Any]]] = {name: [] for name in schemes}
    failed: dict[str, dict[str, str]] = {name: {} for name in schemes}
    with Progress(disable=not progress, transient=True) as bar:
        task = bar.add_task("tokenizing", total=len(paths))
        for path in paths:
            bar.update(task, advance=1, description=f"tokenizing {path.name}")
            try:
                vertices, faces = load_mesh(path)
                vertices, _ = normalize(vertices, faces)
            except ValueError as error:
                for name in schemes:
                    failed[name][str(path)] = str(error)
                continue
            for name, tokenizer in tokenizers.items():
                try:
                    cells, clean = quantize_mesh(vertices, faces, tokenizer.resolution, normalized=True)
                    if len(clean) == 0:
                        raise ValueError(f"{path}: no faces left after quantisation")
                    tokens, encode_s = _median_cpu(
                        lambda t=tokenizer, v=vertices, f=faces: t.encode(v, f), repeats
                    )
                    (dec_cells, dec_faces), decode_s = _median_cpu(
                        lambda t=tokenizer, x=tokens: t.decode(x), repeats
                    )
                except ValueError as error:
                    failed[name][str(path)] = str(error)
                    continue
                exact = bool(np.array_equal(dec_cells, cells) and np.array_equal(dec_faces, clean))
                rows[name].append(
                    {
                        "file": str(path),
                        "faces": int(len(clean)),
                        "tokens": int(len(tokens)),
                        "ratio": len(tokens) / (9 * len(clean)),
                        "roundtrip": exact,
                        "encode_s": encode_s,
                        "decode_s": decode_s,
                    }
                )
    return {name: _summary(rows[name], failed[name], tokenizers[name].config(), backend) for name in schemes}


def _summary(
    rows: list[dict[str, Any]], failed: dict[str, str], config: dict[str, Any], backend: str
) -> dict[str, Any]:
    faces = sum(r["faces"] for r in rows)
    tokens = sum(r["tokens"] for r in rows)
    encode_s = sum(r["encode_s"] for r in rows)
    decode_s = sum(r["decode_s"] for r in rows)
    return {
        "compression_ratio": tokens / (9 * faces) if faces else None,
        "mean_ratio": float(np.mean([r["ratio"] for r in rows])) if rows else None,
        "meshes": len(rows),
        "faces": faces,
        "tokens": tokens,
        "roundtrip_exact": sum(r["roundtrip"] for r in rows),
        "roundtrip_total": len(rows),
        "encode_faces_per_s": faces / encode_s if encode_s > 0 else None,
        "decode_faces_per_s": faces / decode_s if decode_s > 0 else None,
        "failed": failed,
        "per_mesh": rows,
        "config": config,
        "traversal_backend": backend,
    }


def _fmt(value: float | None, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def print_table(results: dict[str, dict[str, Any]]) -> None:
    """The rich summary table, one row per scheme."""
    from rich.console import Console
    from rich.table import Table

    backend = next(iter(results.values()))["traversal_backend"] if results else "-"
    table = Table(title=f"tokenizer benchmark (ratio = tokens / 9 faces; {backend} patch loop)")
    for column in (
        "scheme",
        "meshes",
        "faces",
        "tokens",
        "ratio",
        "mean",
        "exact",
        "enc f/s",
        "dec f/s",
        "failed",
    ):
        table.add_column(column, justify="left" if column == "scheme" else "right", no_wrap=True)
    for name, r in results.items():
        table.add_row(
            name,
            str(r["meshes"]),
            str(r["faces"]),
            str(r["tokens"]),
            _fmt(r["compression_ratio"], ".4f"),
            _fmt(r["mean_ratio"], ".4f"),
            f"{r['roundtrip_exact']}/{r['roundtrip_total']}",
            _fmt(r["encode_faces_per_s"], ",.0f"),
            _fmt(r["decode_faces_per_s"], ",.0f"),
            str(len(r["failed"])),
        )
    console = Console()
    console.width = max(console.width, 112)  # pipes and CI logs default to 80 columns
    console.print(table)


def plot_ratios(results: dict[str, dict[str, Any]], path: Path) -> None:
    """PNG: compression ratio per mesh (sorted by the first scheme's ratio), one series per scheme."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    first = next(iter(results.values()))["per_mesh"]
    order = [r["file"] for r in sorted(first, key=lambda r: r["ratio"])]
    fig, ax = plt.subplots(figsize=(10, 4.5))
    for name, r in results.items():
        ratio = {row["file"]: row["ratio"] for row in r["per_mesh"]}
        ax.plot([ratio.get(f, np.nan) for f in order], marker=".", linestyle="-", linewidth=0.8, label=name)
    ax.set_xlabel(f"mesh (sorted by {next(iter(results))} ratio)")
    ax.set_ylabel("compression ratio L / 9N")
    ax.set_yscale("log")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(args: argparse.Namespace) -> int:
    from mwl.tokenizer import SCHEMES
    from mwl.tokenizer.traversal import resolve_backend

    try:
        backend = resolve_backend(args.traversal)  # ValueError: native asked for but not built
        paths = mesh_paths(args.input)
    except ValueError as error:
        print(f"error: {error}")
        return 2
    if args.limit is not None:
        paths = paths[: args.limit]
    if not paths:
        print(f"error: no mesh files in {args.input}")
        return 2
    schemes = list(SCHEMES) if args.scheme == "all" else [args.scheme]
    results = benchmark(paths, schemes, repeats=args.repeats, backend=backend)
    print_table(results)
    skipped: dict[tuple[str, str], list[str]] = {}
    for name, r in results.items():
        for file, reason in r["failed"].items():
            skipped.setdefault((file, reason), []).append(name)
    for (file, reason), names in skipped.items():
        print(f"skipped {file} ({', '.join(names)}): {reason}")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=1))
    if args.plot is not None:
        plot_ratios(results, args.plot)
    return 0
