"""Run every benchmark of the project and compose BENCHMARKS.md from their results.

``python -m benchmarks.run_all [--quick] [--only NAME ...] [--no-run]`` (what
``just bench`` runs) starts each ``benchmarks/bench_*.py`` as its own process,
``python -m benchmarks.bench_NAME [--quick]``, so one crash or leaked global
cannot spoil the others, then writes BENCHMARKS.md at the repository root: a
header (how it was made, machine, date, which benchmarks ran and how long) and
every ``benchmarks/results/*.md`` in a fixed order, their images linked from
the root.
"""

from __future__ import annotations

import re
import subprocess
import sys
import time
from pathlib import Path

from benchmarks import REPO, RESULTS
from benchmarks.common import arguments, table_lines, utc_stamp, write_result
from benchmarks.common import machine as machine  # re-exported: bench_learning and bench_posttrain use it

BENCHMARKS = REPO / "benchmarks"
# Pipeline order: data first, then the model, then what comes out of it; anything else follows by name.
ORDER = (
    "tokenizer",
    "data",
    "prepare",
    "collections",
    "sparse",
    "model",
    "memory",
    "train",
    "gpu",
    "paper_rehearsal",
    "generat",
    "predict",
    "metrics",
)
IMAGE_SUFFIXES = (".png", ".svg", ".jpg", ".jpeg", ".gif")
LINK = re.compile(r"(!?\[[^\]]*\]\()([^)\s]+)(\))")


def rank(name: str) -> tuple[int, str]:
    """Sort key: position in ORDER (first prefix the name starts with), then name."""
    for index, prefix in enumerate(ORDER):
        if name.startswith(prefix):
            return index, name
    return len(ORDER), name


def benchmark_names() -> list[str]:
    names = [path.stem.removeprefix("bench_") for path in BENCHMARKS.glob("bench_*.py")]
    return sorted(names, key=rank)


def run(name: str, quick: bool) -> tuple[int, float]:
    """Run one benchmark module in its own process; (exit code, seconds)."""
    command = [sys.executable, "-m", f"benchmarks.bench_{name}"] + (["--quick"] if quick else [])
    print(f"== {' '.join(command[1:])}", flush=True)
    start = time.perf_counter()
    code = subprocess.call(command, cwd=REPO)
    return code, time.perf_counter() - start


def relink(markdown: str) -> str:
    """Make relative links of a results file (written for benchmarks/results/) work from the repo root."""

    def fix(match: re.Match) -> str:
        target = match.group(2)
        if re.match(r"^([a-z]+:|/|#)", target):
            return match.group(0)
        return f"{match.group(1)}{(RESULTS / target).resolve().relative_to(REPO).as_posix()}{match.group(3)}"

    return LINK.sub(fix, markdown)


def compose(statuses: dict[str, tuple[int, float]], command: str) -> str:
    """BENCHMARKS.md: header, then every results file (ordered like the benchmarks), then stray images."""
    files = sorted(RESULTS.glob("*.md"), key=lambda p: rank(p.stem))
    # each section's "Machine: MODEL, N cores, ..." line: name every processor they were measured on
    machines = sorted(
        {m for path in files for m in re.findall(r"^Machine: ([^,;\n]+)", path.read_text(), re.M)}
    )
    lines = [
        "# Benchmarks",
        "",
        f"Composed by `{command}` on {utc_stamp()} from the results in"
        " `benchmarks/results/` (every benchmark it runs runs in its own process).",
        f"The sections were measured on different dates and {len(machines)} machine(s) ({'; '.join(machines)}):"
        " each names its own command, machine and date. Tables report medians over repeated runs.",
        "",
    ]
    if statuses:
        rows = [
            (f"`bench_{name}`", "ok" if code == 0 else f"failed (exit {code})", f"{seconds:.0f}")
            for name, (code, seconds) in statuses.items()
        ]
        lines += [*table_lines("benchmark | status | seconds", rows, "llr"), ""]
    linked: set[str] = set()
    for path in files:
        text = relink(path.read_text().strip())
        linked.update(match.group(2) for match in LINK.finditer(text))
        lines += [text, ""]
    strays = [p for p in sorted(RESULTS.iterdir()) if p.suffix.lower() in IMAGE_SUFFIXES]
    strays = [p for p in strays if p.relative_to(REPO).as_posix() not in linked]
    if strays:
        lines += (
            ["## Figures", ""] + [f"![{p.stem}]({p.relative_to(REPO).as_posix()})" for p in strays] + [""]
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = arguments("run_all", __doc__, quick="pass --quick to every benchmark")
    parser.add_argument(
        "--only", nargs="+", default=None, metavar="NAME", help="run only these (e.g. metrics tokenizer)"
    )
    parser.add_argument(
        "--no-run", action="store_true", help="only recompose BENCHMARKS.md from existing results"
    )
    parser.add_argument("--out", type=Path, default=REPO / "BENCHMARKS.md", help="where to write the summary")
    args = parser.parse_args(argv)
    names = benchmark_names()
    if args.only:
        unknown = sorted(set(args.only) - set(names))
        if unknown:
            print(f"unknown benchmarks {', '.join(unknown)}; have {', '.join(names)}", file=sys.stderr)
            return 2
        names = [name for name in names if name in args.only]
    statuses = {} if args.no_run else {name: run(name, args.quick) for name in names}
    RESULTS.mkdir(parents=True, exist_ok=True)
    flags = (
        " --quick" * args.quick
        + (f" --only {' '.join(names)}" if args.only else "")
        + " --no-run" * args.no_run
    )
    command = f"python -m benchmarks.run_all{flags}" if flags else "just bench"
    write_result(args.out, compose(statuses, command))
    failed = [name for name, (code, _) in statuses.items() if code]
    print(f"wrote {args.out}" + (f"; failed: {', '.join(failed)}" if failed else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
