"""The C patch loop (``_traverse.c``) and the Python reference give the same sequence."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from test_roundtrip import RESOLUTION, meshes

from mwl.geometry import normalize, quantize_mesh
from mwl.io import load_mesh
from mwl.tokenizer import traversal
from mwl.tokenizer.traversal import PATCH, traverse

native = pytest.mark.skipif(traversal._native is None, reason="the C traversal is not built")


def assert_backends_agree(faces: np.ndarray, n_vertices: int) -> None:
    for improved in (True, False):
        reference = traverse(faces, n_vertices, improved, backend="python")
        assert traverse(faces, n_vertices, improved, backend="native") == reference


def test_native_backend_is_built_and_the_default():
    """A plain `pip install` builds the C loop; without a C compiler this test fails, and encode
    falls back to the Python loop (same output, about a twentieth of the speed)."""
    assert traversal._native is not None, "mwl/tokenizer/_traverse.c was not compiled: install a C compiler"
    assert traversal.BACKEND == "native"


@native
@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mesh=meshes())
def test_backends_agree_on_generated_meshes(mesh):
    cells, faces = quantize_mesh(*mesh, RESOLUTION, normalized=True)
    assert_backends_agree(faces, len(cells))


@native
def test_backends_agree_on_small_cases():
    assert_backends_agree(np.zeros((0, 3), dtype=np.int64), 0)
    assert_backends_agree(np.array([[0, 1, 2]]), 5)  # unreferenced vertices
    # a bowtie (two open fans at vertex 0) and a closed fan beside an open one (rule 7)
    assert_backends_agree(np.array([[0, 1, 2], [0, 3, 4]]), 5)
    wheel = np.array([[0, k, k % 6 + 1] for k in range(1, 7)])
    assert_backends_agree(np.concatenate([wheel, [[0, 7, 8]]]), 9)
    assert traverse(wheel, 7, backend="native") == [PATCH, 0, 6, 1, 2, 3, 4, 5]


@native
@pytest.mark.slow
def test_backends_agree_on_shared_meshes(shared_meshes):
    for path in shared_meshes:
        vertices, faces = load_mesh(path)
        vertices, _ = normalize(vertices, faces)
        cells, faces = quantize_mesh(vertices, faces, RESOLUTION, normalized=True)
        assert_backends_agree(faces, len(cells))


def test_unknown_backend_is_a_value_error():
    with pytest.raises(ValueError, match="backend 'fast'"):
        traverse(np.array([[0, 1, 2]]), 3, backend="fast")


def test_environment_forces_the_python_loop():
    code = "from mwl.tokenizer import traversal; print(traversal.BACKEND)"
    env = dict(os.environ, MWL_TRAVERSAL_BACKEND="python")
    result = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "python"
