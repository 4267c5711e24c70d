"""Tokenizer benchmark: MeshWeaver's vertex-level tokens against BPT and the naive scheme, side by side.

``python -m benchmarks.bench_tokenizer [--quick] [--repeats N]`` measures every scheme of
``mwl.tokenizer.SCHEMES`` on the real mesh collection (``benchmarks.shared_meshes_dir``;
the synth corpus when absent) with ``data_tools.bench_tokenizer.benchmark`` and writes
``benchmarks/results/tokenizer.md`` (summary, targets of issue 2, largest mesh),
``tokenizer_ratios.png`` (ratio per mesh per scheme) and ``tokenizer.json`` (the
``mwl-data bench-tokenizer --json`` document). Where the C patch loop is built,
meshweaver is timed once more with the Python loop (``backend="python"``). ``--quick``: every fourth
mesh, one run.
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path
from typing import Any

from benchmarks import RESULTS, shared_meshes_dir
from benchmarks.common import arguments, command_line, heading, table_lines, write_result
from data_tools.bench_tokenizer import benchmark, mesh_paths, plot_ratios
from mwl.tokenizer import SCHEMES

# (scheme, key, bound, "<=" | ">=", what the issue asks)
TARGETS = (
    ("meshweaver", "compression_ratio", 0.18, "<=", "ratio <= 0.18"),
    ("meshweaver", "compression_ratio", 0.175, "<=", "aim: ratio <= 0.175"),
    ("center_vocab", "compression_ratio", 0.155, "<=", "ratio <= 0.155"),
    ("center_vocab", "compression_ratio", 0.15, "<=", "aim: ratio <= 0.15"),
    ("meshweaver", "encode_faces_per_s", 200_000, ">=", "encode >= 200K faces/s, one core"),
    ("meshweaver", "decode_faces_per_s", 500_000, ">=", "decode >= 500K faces/s, one core"),
)
SUMMARY_HEADER = "scheme | meshes | faces | tokens | ratio | mean ratio | exact round trips | encode faces/s | decode faces/s | failed"


def corpus(workdir: Path) -> tuple[list[Path], str]:
    """The shared meshes, or a freshly generated synth corpus when they are absent."""
    folder = shared_meshes_dir()
    if folder.is_dir() and any(folder.glob("*.obj")):
        return sorted(folder.glob("*.obj")), f"`{folder.name}/` ({folder})"
    from data_tools.cli import main as data_cli

    data_cli(["synth", str(workdir), "--count", "24", "--seed", "0", "--quiet"])
    return mesh_paths(workdir), "synth corpus (`mwl-data synth --count 24 --seed 0`)"


def _summary_row(name: str, r: dict[str, Any]) -> list:
    """One scheme's row of the summary table (:data:`SUMMARY_HEADER`)."""
    ratios = [f"{r['compression_ratio']:.4f}", f"{r['mean_ratio']:.4f}"]
    exact = f"{r['roundtrip_exact']}/{r['roundtrip_total']}"
    speeds = [f"{r['encode_faces_per_s']:,.0f}", f"{r['decode_faces_per_s']:,.0f}"]
    return [name, r["meshes"], r["faces"], r["tokens"], *ratios, exact, *speeds, len(r["failed"])]


def report(
    results: dict[str, dict[str, Any]], command: str, source: str, fallback: dict[str, Any] | None = None
) -> str:
    """The markdown page: heading, command, machine, date, then the tables; ``fallback``: meshweaver
    timed with the Python patch loop."""
    summary = [_summary_row(name, r) for name, r in results.items()]
    lines = [
        *heading(
            "Tokenizer: compression, exact round trips, speed",
            command,
            [f"Meshes: {source}; each normalised, then quantised to 7 bit by the scheme."],
        ),
        "Ratio = sum L / (9 sum N), N = faces after quantisation and cleaning; mean = per-mesh mean.",
        "Round trip exact = decoded cells and faces equal `quantize_mesh`'s output array for array.",
        "Speed = faces / CPU seconds of one process (median of the repeats per mesh), quantisation included.",
        f"Patch loop: {next(iter(results.values()))['traversal_backend']} "
        "(the tokenizers' `backend`; bpt uses it too).",
        "",
        *table_lines(SUMMARY_HEADER, summary, "lrrrrrrrrr"),
    ]
    targets = []
    for scheme, key, bound, op, what in TARGETS:
        value = results[scheme][key] if scheme in results else None
        met = value is not None and (value <= bound if op == "<=" else value >= bound)
        shown = "-" if value is None else (f"{value:.4f}" if value < 10 else f"{value:,.0f}")
        targets.append((f"{scheme}: {what}", shown, "yes" if met else "no"))
    exact = all(r["roundtrip_exact"] == r["roundtrip_total"] for r in results.values())
    targets.append(
        ("every scheme: 100 % exact round trips", "all" if exact else "not all", "yes" if exact else "no")
    )
    lines += ["", "Targets of issue 2:", "", *table_lines("target | measured | met", targets, "lrc")]
    if fallback is not None:
        lines += [
            "",
            "The Python patch loop (the reference, and the fallback where no C compiler was available):",
            f"meshweaver encode {fallback['encode_faces_per_s']:,.0f} faces/s, same tokens "
            f"({fallback['tokens']} in all, {fallback['roundtrip_exact']}/{fallback['roundtrip_total']} exact).",
        ]
    largest = []
    for name, r in results.items():
        if r["per_mesh"]:
            big = max(r["per_mesh"], key=lambda row: row["faces"])
            seconds = [f"{big['encode_s']:.4f}", f"{big['decode_s']:.4f}"]
            largest.append([name, Path(big["file"]).name, big["faces"], *seconds])
    lines += ["", "Largest mesh (seconds, CPU):", ""]
    lines += table_lines("scheme | file | faces | encode s | decode s", largest, "llrrr")
    failures = {f"{file}: {reason}" for r in results.values() for file, reason in r["failed"].items()}
    if failures:
        lines += ["", "Skipped:", ""] + [f"- {line}" for line in sorted(failures)]
    lines += ["", "![compression ratio per mesh and scheme](tokenizer_ratios.png)", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = arguments("bench_tokenizer", __doc__, quick="every fourth mesh, one timed run")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per mesh and scheme (median)")
    args = parser.parse_args(argv)
    command = command_line("bench_tokenizer", quick=args.quick)
    with tempfile.TemporaryDirectory() as workdir:
        paths, source = corpus(Path(workdir))
        if args.quick:
            paths = paths[::4]
        results = benchmark(paths, SCHEMES, repeats=1 if args.quick else args.repeats)
        fallback = None
        if results["meshweaver"]["traversal_backend"] == "native":
            fallback = benchmark(
                paths, ["meshweaver"], repeats=1 if args.quick else args.repeats, backend="python"
            )["meshweaver"]
            if fallback["tokens"] != results["meshweaver"]["tokens"]:
                raise RuntimeError("the Python and C patch loops gave different token counts")
    write_result(RESULTS / "tokenizer.md", report(results, command, source, fallback))
    write_result(RESULTS / "tokenizer.json", json.dumps(results, indent=1))
    plot_ratios(results, RESULTS / "tokenizer_ratios.png")
    print((RESULTS / "tokenizer.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
