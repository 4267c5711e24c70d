"""Shared fixtures: the real meshes in ../shared/meshes (skipped when absent), global-state resets."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from benchmarks import shared_meshes_dir

REPO = Path(__file__).resolve().parents[1]
SHARED_MESHES = shared_meshes_dir()


def shared_mesh_paths() -> list[Path]:
    """The artist meshes beside the repository, sorted; empty when ../shared is absent."""
    return sorted(SHARED_MESHES.glob("*.obj")) if SHARED_MESHES.is_dir() else []


@pytest.fixture
def shared_meshes() -> list[Path]:
    paths = shared_mesh_paths()
    if not paths:
        pytest.skip(f"no shared meshes at {SHARED_MESHES}")
    return paths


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
