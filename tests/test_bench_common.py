"""benchmarks/common.py: the pieces every benchmark's report is made of (tables, heading, command
line, timing, result files), on made-up data."""

from __future__ import annotations

import itertools
from pathlib import Path

import pytest

from benchmarks import common


def test_a_table_has_its_header_separator_and_rows():
    lines = common.table_lines("mesh | faces | ms", [("a.obj", "1,012", 2.5), ("b", 3, None)], "lr")
    assert lines == [
        "| mesh | faces | ms |",
        "| --- | ---: | --- |",
        "| a.obj | 1,012 | 2.5 |",
        "| b | 3 | |",  # None: a blank cell
    ]
    assert common.markdown_table(("a", "b"), [("", "x")], "cc") == "| a | b |\n| :---: | :---: |\n|  | x |"


def test_a_header_string_keeps_an_escaped_bar_inside_a_name():
    assert common.table_lines("NC | \\|NC\\|", [], "rr")[0] == "| NC | \\|NC\\| |"


@pytest.mark.parametrize("align", ["lrl", "x"])
def test_an_alignment_that_does_not_fit_the_columns_is_refused(align):
    with pytest.raises(ValueError, match="align"):
        common.table_lines("a | b", [], align)


def test_the_heading_breaks_every_line_of_its_paragraph_but_the_last(monkeypatch):
    monkeypatch.setattr(common, "machine", lambda: "CPU, 2 cores")
    monkeypatch.setattr(common, "utc_stamp", lambda: "2026-01-02 03:04 UTC")
    assert common.heading("T", "python -m benchmarks.x", machine_note="; one thread") == [
        "## T",
        "",
        "Command: `python -m benchmarks.x`  ",
        "Machine: CPU, 2 cores; one thread  ",
        "Date: 2026-01-02 03:04 UTC",
        "",
    ]
    lines = common.heading("T", "c", ["Meshes: 3."], command_note=" (3 trials)", dated=False)
    assert lines == ["## T", "", "Command: `c` (3 trials)  ", "Machine: CPU, 2 cores  ", "Meshes: 3.", ""]


def test_the_command_line_names_the_module_and_its_flags():
    assert common.command_line("bench_x") == "python -m benchmarks.bench_x"
    assert (
        common.command_line("bench_x", "--out DIR", quick=True)
        == "python -m benchmarks.bench_x --out DIR --quick"
    )
    parser = common.arguments("bench_x", "First line.\n\nMore.", quick="fewer repeats")
    assert parser.prog == "python -m benchmarks.bench_x" and parser.description == "First line."
    assert parser.parse_args(["--quick"]).quick and not parser.parse_args([]).quick


def test_timed_calls_leave_the_warm_up_out_and_return_the_last_result():
    ticks = itertools.count()
    calls = itertools.count(1)
    seconds, last = common.time_calls(lambda: next(calls), 3, warmup=2, clock=lambda: next(ticks))
    assert last == 5  # two untimed calls, three timed ones
    assert seconds == [1, 1, 1]  # the clock is read once before and once after each timed call
    assert common.median_seconds(lambda: None, 3, clock=iter([0, 1, 10, 14, 20, 22]).__next__) == 2


def test_a_result_is_written_whole_and_leaves_no_temporary(tmp_path: Path):
    path = common.write_result(tmp_path / "results" / "x.md", "old\n")
    assert path.read_text() == "old\n"
    common.publish(path, ["## new", "", "| a |"])
    assert path.read_text() == "## new\n\n| a |\n"
    assert sorted(p.name for p in path.parent.iterdir()) == ["x.md"]
