"""Exact round trips of every scheme over generated meshes and the shared artist meshes."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mwl.geometry import normalize, quantize_mesh
from mwl.io import load_mesh
from mwl.tokenizer import SCHEMES, get_scheme

RESOLUTION = 128


def grid(rng: np.random.Generator, n: int, m: int, hole_rate: float) -> tuple[np.ndarray, np.ndarray]:
    """An (n x m)-vertex wavy grid with random diagonals and faces removed (holes)."""
    i, j = np.meshgrid(np.arange(n), np.arange(m), indexing="ij")
    height = rng.integers(-2, 3, size=(n, m))
    vertices = np.stack([i, j, height], axis=-1).reshape(-1, 3).astype(np.float64)
    v = np.arange(n * m).reshape(n, m)
    a, b, c, d = (x.reshape(-1) for x in (v[:-1, :-1], v[1:, :-1], v[1:, 1:], v[:-1, 1:]))
    flip = rng.random(len(a)) < 0.5
    first = np.where(flip[:, None], np.stack([a, b, d], 1), np.stack([a, b, c], 1))
    second = np.where(flip[:, None], np.stack([b, c, d], 1), np.stack([a, c, d], 1))
    faces = np.concatenate([first, second])
    return vertices, faces[rng.random(len(faces)) >= hole_rate]


@st.composite
def meshes(draw) -> tuple[np.ndarray, np.ndarray]:
    """Grids with holes, several components, non-manifold edges and vertices, flipped and
    duplicate faces, isolated vertices, triangle soup, vertices exactly on cell borders."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    parts_v, parts_f, count = [], [], 0
    for _ in range(draw(st.integers(1, 3))):
        v, f = grid(
            rng, draw(st.integers(2, 9)), draw(st.integers(2, 9)), draw(st.sampled_from([0, 0.1, 0.4]))
        )
        v = v + rng.integers(-3, 4, size=3) * draw(st.sampled_from([0, 1, 7]))  # overlapping or apart
        parts_v.append(v)
        parts_f.append(f + count)
        count += len(v)
    vertices, faces = np.concatenate(parts_v), np.concatenate(parts_f)
    if len(faces) and draw(st.booleans()):  # non-manifold edges: more faces on existing edges
        edges = faces[rng.integers(0, len(faces), 3)][:, :2]
        apex = count + np.arange(3)
        vertices = np.concatenate([vertices, rng.integers(-4, 12, size=(3, 3)).astype(float)])
        faces = np.concatenate([faces, np.column_stack([edges, apex])])
        count += 3
    if len(faces) and draw(st.booleans()):  # flipped faces (inconsistent winding)
        pick = rng.random(len(faces)) < 0.2
        faces[pick] = faces[pick][:, ::-1]
    if len(faces) and draw(st.booleans()):  # duplicate faces, rotated or flipped
        dup = faces[rng.integers(0, len(faces), 4)]
        faces = np.concatenate([faces, np.roll(dup, 1, axis=1), dup[:, ::-1]])
    if draw(st.booleans()):  # triangle soup over a few vertices: arbitrary non-manifold links
        soup = rng.integers(0, min(count, 12), size=(draw(st.integers(1, 20)), 3))
        faces = np.concatenate([faces, soup])
    if draw(st.booleans()):  # isolated vertices
        vertices = np.concatenate([vertices, rng.normal(size=(5, 3)) * 4])
    # into the normalised cube; scale so that integer coordinates land exactly on cell borders
    # (k / R - 0.5) or in cell centers, as the draw decides
    lo = vertices.min(axis=0)
    step = draw(st.sampled_from([1.0, 1.5, 0.5, 3.0])) / RESOLUTION
    vertices = (vertices - lo) * step - 0.5
    return np.clip(vertices, -0.5, 0.5), faces


def assert_round_trip(tokenizer, vertices: np.ndarray, faces: np.ndarray, expected=None) -> int:
    """Check decode(encode(mesh)) against quantize_mesh; return the token count."""
    if expected is None:
        expected = quantize_mesh(vertices, faces, tokenizer.resolution, normalized=True)
    tokens = tokenizer.encode(vertices, faces)
    cells, decoded = tokenizer.decode(tokens)
    np.testing.assert_array_equal(cells, expected[0])
    np.testing.assert_array_equal(decoded, expected[1])
    return len(tokens)


@pytest.mark.parametrize("scheme", SCHEMES)
@settings(suppress_health_check=[HealthCheck.too_slow])
@given(mesh=meshes())
def test_generated_meshes_round_trip_exactly(scheme, mesh):
    assert_round_trip(get_scheme(scheme), *mesh)


@pytest.mark.slow
def test_shared_meshes_round_trip_exactly_and_compress_as_targeted(shared_meshes):
    """Every shared mesh round-trips exactly (the reference schemes: every third mesh), and
    sum L / 9 sum N stays within the issue's targets."""
    tokens = {scheme: 0 for scheme in SCHEMES}
    faces_seen = {scheme: 0 for scheme in SCHEMES}
    for index, path in enumerate(shared_meshes):
        vertices, faces = load_mesh(path)
        vertices, _ = normalize(vertices, faces)
        expected = quantize_mesh(vertices, faces, RESOLUTION, normalized=True)
        for scheme in SCHEMES if index % 3 == 0 else ("meshweaver", "center_vocab", "meshweaver_paper"):
            tokens[scheme] += assert_round_trip(get_scheme(scheme), vertices, faces, expected)
            faces_seen[scheme] += len(expected[1])
    ratio = {scheme: tokens[scheme] / (9 * faces_seen[scheme]) for scheme in SCHEMES}
    assert ratio["meshweaver"] <= 0.174  # measured 0.1730
    assert ratio["center_vocab"] <= 0.150  # measured 0.1494
    assert ratio["meshweaver"] + 0.01 <= ratio["meshweaver_paper"] <= 0.19  # measured 0.1881 (paper: 0.18)
    assert 0.2 <= ratio["bpt"] <= 0.26
    assert ratio["naive"] == 1.0
