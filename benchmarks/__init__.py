"""Benchmarks of mwl (``just bench``); results in ``benchmarks/results/`` and BENCHMARKS.md.

Where they run and write is here (``REPO``, ``RESULTS``, :func:`shared_meshes_dir`); what their
reports share (the machine line, the heading, Markdown tables, timing, result files) is in
:mod:`benchmarks.common`."""

from __future__ import annotations

import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results"  # every benchmark's Markdown section (and its figures)


def shared_meshes_dir() -> Path:
    """The folder of real meshes benchmarks and tests use: ``$MWL_SHARED_MESHES``, else the
    ``shared/meshes`` folder beside the repository (absent on most machines: callers fall back
    or skip)."""
    return Path(os.environ.get("MWL_SHARED_MESHES", REPO.parent / "shared" / "meshes"))
