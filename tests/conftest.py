"""Shared fixtures: the real meshes in ../shared/meshes (skipped when absent, counted at the end
of the run), global-state resets, and the Hypothesis profiles."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import settings

from benchmarks import shared_meshes_dir

REPO = Path(__file__).resolve().parents[1]
SHARED_MESHES = shared_meshes_dir()
NO_SHARED_MESHES = (
    f"no mesh collection at {SHARED_MESHES} (point $MWL_SHARED_MESHES at a folder of .obj meshes)"
)

# Property tests take their example counts from the profile (a test may ask for a multiple of
# ``settings().max_examples``). ``ci``, the default, is derandomised: every run draws the same
# examples, so a red check is the code's doing, never the draw's; no deadline, since a loaded
# machine is slow, not wrong. ``HYPOTHESIS_PROFILE=explore`` draws fresh random examples, ten
# times as many, to look for new failures.
settings.register_profile("ci", settings.get_profile("ci"), max_examples=60, derandomize=True, deadline=None)
settings.register_profile(
    "explore", settings.get_profile("default"), max_examples=600, derandomize=False, deadline=None
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


def shared_mesh_paths() -> list[Path]:
    """The artist meshes beside the repository, sorted; empty when ../shared is absent."""
    return sorted(SHARED_MESHES.glob("*.obj")) if SHARED_MESHES.is_dir() else []


@pytest.fixture
def shared_meshes() -> list[Path]:
    """The real mesh collection; the test skips, saying where it looked and how to point
    elsewhere, when there is none."""
    paths = shared_mesh_paths()
    if not paths:
        pytest.skip(NO_SHARED_MESHES)
    return paths


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter) -> None:
    """One closing line with the number of tests skipped for want of the mesh collection, so a
    run without it is not mistaken for a full one."""
    skipped = [
        report
        for report in terminalreporter.stats.get("skipped", [])
        if isinstance(report.longrepr, tuple) and NO_SHARED_MESHES in report.longrepr[2]
    ]
    if skipped:
        tests = "test" if len(skipped) == 1 else "tests"
        terminalreporter.write_line(f"{len(skipped)} {tests} skipped: {NO_SHARED_MESHES}", yellow=True)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)


@pytest.fixture(autouse=True)
def _reset_torch_state():
    """Tests must not leak default dtype, grad mode or process groups into each other."""
    try:
        import torch
    except ImportError:  # numpy-only environments
        yield
        return
    dtype = torch.get_default_dtype()
    grad = torch.is_grad_enabled()
    yield
    torch.set_default_dtype(dtype)
    torch.set_grad_enabled(grad)
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        torch.distributed.destroy_process_group()
