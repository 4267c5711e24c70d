"""What every benchmark's report shares: its command line, the machine line, the heading, Markdown
tables, timing a callable, and writing the result file.

A report begins with :func:`heading` (title, command, machine, date), holds tables made by
:func:`markdown_table` / :func:`table_lines`, and is written with :func:`write_result`, atomically,
so a benchmark that dies mid-write leaves the previous result whole."""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")
ALIGN = {"l": "---", "r": "---:", "c": ":---:"}  # a column's alignment letter, as its separator cell


# ----------------------------------------------------------------------------- the command line


def arguments(module: str, doc: str | None, quick: str | None = None) -> argparse.ArgumentParser:
    """The parser of ``python -m benchmarks.MODULE``: its description the first line of ``doc``
    (the module's docstring), with a ``--quick`` switch (help ``quick``) when ``quick`` is given."""
    description = doc.splitlines()[0] if doc else None
    parser = argparse.ArgumentParser(prog=f"python -m benchmarks.{module}", description=description)
    if quick is not None:
        parser.add_argument("--quick", action="store_true", help=quick)
    return parser


def command_line(module: str, *args: str, quick: bool = False) -> str:
    """The command a report names: ``python -m benchmarks.MODULE ARGS`` (and ``--quick``)."""
    return " ".join([f"python -m benchmarks.{module}", *args]) + " --quick" * quick


# ----------------------------------------------------------------------------- machine and date


def cpu_model() -> str | None:
    """The CPU's model name from ``/proc/cpuinfo`` (None where there is none)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return None


def machine() -> str:
    """CPU model, core count, GPU (when torch sees one), OS and Python: the line every report carries."""
    model = cpu_model() or platform.processor() or platform.machine()
    gpu = ""
    try:
        import torch

        if torch.cuda.is_available():
            gpu = f", GPU {torch.cuda.get_device_name(0)} x{torch.cuda.device_count()}"
    except ImportError:
        pass
    return f"{model}, {os.cpu_count()} cores{gpu}, {platform.system()} {platform.release()}, Python {platform.python_version()}"


def utc_stamp() -> str:
    """Now, as reports date themselves: ``YYYY-MM-DD HH:MM UTC``."""
    return time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())


def heading(
    title: str,
    command: str,
    more: Sequence[str] = (),
    *,
    command_note: str = "",
    machine_note: str = "",
    date_note: str = "",
    dated: bool = True,
) -> list[str]:
    """A report's first lines: ``## title``, then one paragraph of ``Command: `command```, ``Machine:
    ...`` and (``dated``) ``Date: ... UTC`` (each followed by its note), then the lines ``more``
    as they are, then a blank line. A line of the three is ended by a Markdown line break (two
    spaces) when another line of the paragraph follows it."""
    paragraph = [f"Command: `{command}`{command_note}", f"Machine: {machine()}{machine_note}"]
    if dated:
        paragraph.append(f"Date: {utc_stamp()}{date_note}")
    breaks = [line + "  " for line in paragraph[:-1]] + [paragraph[-1] + ("  " if more else "")]
    return [f"## {title}", "", *breaks, *more, ""]


# ----------------------------------------------------------------------------- tables


def table_row(cells: Iterable[object]) -> str:
    """One Markdown table row: ``| a | b |``. A cell is written as ``str`` writes it; ``None`` is a
    blank cell written ``| |`` (an empty string keeps its two spaces: ``|  |``)."""
    return "|" + "".join(" |" if cell is None else f" {cell} |" for cell in cells)


def table_lines(header: str | Sequence[str], rows: Iterable[Iterable[object]], align: str = "") -> list[str]:
    """A Markdown table's lines: the header, its separator, then one line per row (:func:`table_row`).
    ``header`` is the column names, or one string of them as the header row shows them, ``" | "``
    between two. ``align`` has one letter per column, ``l`` (the default for missing ones), ``r``
    or ``c``."""
    names = header.split(" | ") if isinstance(header, str) else list(header)
    if len(align) > len(names) or set(align) - set(ALIGN):
        raise ValueError(f"align {align!r} for {len(names)} columns: one of l, r, c per column")
    separator = [ALIGN[letter] for letter in align.ljust(len(names), "l")]
    return [table_row(names), table_row(separator), *map(table_row, rows)]


def markdown_table(header: str | Sequence[str], rows: Iterable[Iterable[object]], align: str = "") -> str:
    """:func:`table_lines` as one string, lines joined by newlines (none after the last)."""
    return "\n".join(table_lines(header, rows, align))


# ----------------------------------------------------------------------------- timing and files


def time_calls(
    fn: Callable[[], T], repeats: int, warmup: int = 0, clock: Callable[[], float] | None = None
) -> tuple[list[float], T | None]:
    """Call ``fn`` ``warmup`` times untimed, then ``repeats`` times timed by ``clock`` (default
    ``time.perf_counter``): the seconds of each timed call and the last call's result."""
    clock = clock or time.perf_counter
    result = None
    for _ in range(warmup):
        result = fn()
    seconds = []
    for _ in range(repeats):
        start = clock()
        result = fn()
        seconds.append(clock() - start)
    return seconds, result


def median_seconds(
    fn: Callable[[], Any], repeats: int, warmup: int = 0, clock: Callable[[], float] | None = None
) -> float:
    """The median seconds of ``repeats`` timed calls of ``fn`` after ``warmup`` untimed ones."""
    return statistics.median(time_calls(fn, repeats, warmup, clock)[0])


def write_result(path: Path, text: str) -> Path:
    """Write ``text`` to ``path`` (its folder made) atomically: a temporary file beside it, renamed
    over it, so a reader never sees half a report. Returns ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        temporary.write_text(text)
        os.replace(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)
    return path


def publish(path: Path, lines: Sequence[str]) -> str:
    """The report ``lines`` written to ``path`` (:func:`write_result`, a newline after each line)
    and printed; returns what was written."""
    text = "\n".join(lines) + "\n"
    write_result(path, text)
    print(text, end="")
    return text
