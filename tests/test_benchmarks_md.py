"""BENCHMARKS.md is composed from ``benchmarks/results/*.md`` (``python -m benchmarks.run_all
--no-run``): a section written into BENCHMARKS.md by hand would be lost by the next ``just bench``,
so the committed file must be exactly what the results compose, less the header's date."""

from __future__ import annotations

import re

from benchmarks import REPO, run_all

STAMP = re.compile(r"^Composed by .*? on [0-9-]+ [0-9:]+ UTC", re.M)


def _undated(text: str) -> str:
    return STAMP.sub("Composed by ...", text).rstrip()


def test_benchmarks_md_is_what_the_results_compose():
    committed = (REPO / "BENCHMARKS.md").read_text()
    composed = run_all.compose({}, "python -m benchmarks.run_all --no-run")
    assert _undated(committed) == _undated(composed), (
        "BENCHMARKS.md differs from benchmarks/results/*.md: put the section in its results file, "
        "then run `python -m benchmarks.run_all --no-run`"
    )


def test_a_hand_edit_of_benchmarks_md_is_seen():
    composed = run_all.compose({}, "python -m benchmarks.run_all --no-run")
    edited = composed + "\n### A section added by hand\n"
    assert _undated(edited) != _undated(composed)
    assert _undated(composed.replace("2026", "2027", 1)) == _undated(composed)  # only the date is free
