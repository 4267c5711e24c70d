"""The C patch loop (``_traverse.c``) and the Python reference give the same sequence; the
tokenizers pass their ``backend`` down to the traversal."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from test_roundtrip import RESOLUTION, meshes

from mwl.geometry import normalize, quantize_mesh
from mwl.io import load_mesh
from mwl.tokenizer import BptTokenizer, MeshTokenizer, get_scheme, traversal
from mwl.tokenizer.traversal import PATCH, resolve_backend, traverse

native = pytest.mark.skipif(traversal._native is None, reason="the C traversal is not built")


def assert_backends_agree(faces: np.ndarray, n_vertices: int) -> None:
    for improved in (True, False):
        reference = traverse(faces, n_vertices, improved, backend="python")
        assert traverse(faces, n_vertices, improved, backend="native") == reference


def test_native_backend_is_built_and_the_default():
    """A plain `pip install` builds the C loop; without a C compiler this test fails, and encode
    falls back to the Python loop (same output, about a twentieth of the speed)."""
    assert traversal._native is not None, "mwl/tokenizer/_traverse.c was not compiled: install a C compiler"
    assert resolve_backend(None) == "native"
    assert MeshTokenizer().backend == BptTokenizer().backend == "native"


@native
@settings(max_examples=5 * settings().max_examples, suppress_health_check=[HealthCheck.too_slow])  # cheap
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
    with pytest.raises(ValueError, match="backend 'fast'"):
        MeshTokenizer(backend="fast")
    with pytest.raises(ValueError, match="backend 'fast'"):
        get_scheme("naive", backend="fast")


@native
def test_tokenizers_pass_their_backend_down(monkeypatch):
    """The backend reaches ``traverse``, and it is no part of the config: same tokens, equal tokenizers."""
    calls = []
    run = traversal._PatchLoop.run
    monkeypatch.setattr(traversal._PatchLoop, "run", lambda loop: calls.append(loop) or run(loop))
    vertices = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1]]) / 2 - 0.25
    faces = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 1]])
    for scheme in ("meshweaver", "meshweaver_paper", "bpt"):
        native_tokens = get_scheme(scheme, backend="native").encode(vertices, faces)
        assert not calls
        python = get_scheme(scheme, backend="python")
        assert np.array_equal(python.encode(vertices, faces), native_tokens)
        assert len(calls) == 1
        calls.clear()
        assert python.config() == get_scheme(scheme, backend="native").config()
    assert MeshTokenizer(backend="python") == MeshTokenizer(backend="native")
    assert "backend" not in MeshTokenizer(backend="python").config()
