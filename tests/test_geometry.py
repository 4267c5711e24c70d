"""mwl.geometry: normalisation, quantisation, cleaning and canonical order (docs/data.md)."""

from __future__ import annotations

import numpy as np
import pytest

from mwl.geometry import (
    Normalization,
    canonical_order,
    clean,
    dequantize,
    normalize,
    quantize,
    quantize_mesh,
    rewind_faces,
    snap_to_surface,
    validate_mesh,
)


def test_normalize_centers_and_scales_referenced_vertices(rng):
    vertices = rng.normal(size=(50, 3)) * [3, 1, 0.5] + [10, -4, 2]
    vertices[0] = [1e6, 1e6, 1e6]  # unreferenced: ignored
    faces = rng.integers(1, 50, size=(40, 3))
    out, transform = normalize(vertices, faces)
    used = out[np.unique(faces)]
    lo, hi = used.min(axis=0), used.max(axis=0)
    np.testing.assert_allclose((lo + hi) / 2, 0, atol=1e-12)
    assert np.isclose((hi - lo).max(), 1.0)
    np.testing.assert_allclose(transform.invert(out), vertices)
    assert isinstance(transform, Normalization)
    with pytest.raises(ValueError, match="zero extent"):
        normalize(np.ones((3, 3)), np.array([[0, 1, 2]]))


@pytest.mark.parametrize("resolution", [128, 256, 512])
def test_quantize_formula_clip_and_dequantize(resolution, rng):
    x = rng.uniform(-0.5, 0.5, size=(1000, 3))
    q = quantize(x, resolution)
    np.testing.assert_array_equal(q, np.clip(np.floor((x + 0.5) * resolution), 0, resolution - 1))
    assert q.dtype == np.int64
    assert quantize(np.array([[-0.5, 0.5, 2.0]]), resolution).tolist() == [
        [0, resolution - 1, resolution - 1]
    ]
    # a cell border k / R - 0.5 belongs to cell k
    k = np.arange(resolution)
    np.testing.assert_array_equal(
        quantize(np.repeat((k / resolution - 0.5)[:, None], 3, 1), resolution)[:, 0], k
    )
    centers = dequantize(q, resolution)
    assert np.abs(centers - x).max() <= 0.5 / resolution + 1e-12
    np.testing.assert_array_equal(quantize(centers, resolution), q)


def test_clean_merges_and_drops():
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 0, 0], [5, 5, 5], [0, 0, 1]])
    faces = np.array(
        [
            [0, 1, 2],  # kept
            [0, 3, 2],  # duplicate of the first after merging vertex 3 into 1
            [2, 1, 0],  # flipped duplicate
            [0, 1, 3],  # collapses (1 and 3 merge)
            [0, 2, 5],  # kept
        ]
    )
    cells, out = clean(vertices, faces)
    assert len(cells) == 4  # vertex 4 unreferenced, 3 merged
    assert len(out) == 2
    tri = {tuple(map(tuple, cells[f])) for f in out}
    assert tri == {((0, 0, 0), (1, 0, 0), (0, 1, 0)), ((0, 0, 0), (0, 1, 0), (0, 0, 1))}
    assert clean(vertices, np.zeros((0, 3), dtype=int))[1].shape == (0, 3)


def test_canonical_order_sorts_vertices_zyx_and_rotates_faces(rng):
    vertices = rng.integers(0, 8, size=(30, 3))
    vertices = np.unique(vertices, axis=0)
    faces = np.array([rng.choice(len(vertices), 3, replace=False) for _ in range(40)])
    v, f = canonical_order(vertices, faces)
    keys = [(z, y, x) for x, y, z in v.tolist()]
    assert keys == sorted(keys)
    assert (f[:, 0] < f[:, 1]).all() and (f[:, 0] < f[:, 2]).all()
    assert f.tolist() == sorted(f.tolist())

    # same triangles with the same winding (cyclic rotation only)
    def cyc(tris):
        return {min(tuple(t[i:] + t[:i]) for i in range(3)) for t in tris}

    original = [list(map(tuple, vertices[face])) for face in faces]
    result = [list(map(tuple, v[face])) for face in f]
    assert cyc(original) == cyc(result)


def test_quantize_mesh_is_deterministic_and_canonical(rng):
    vertices = rng.uniform(-3, 3, size=(60, 3))
    faces = rng.integers(0, 60, size=(80, 3))
    cells, out = quantize_mesh(vertices, faces, 128)
    perm = rng.permutation(60)
    inverse = np.argsort(perm)
    cells2, out2 = quantize_mesh(vertices[perm], inverse[faces][rng.permutation(80)], 128)
    np.testing.assert_array_equal(cells, cells2)
    np.testing.assert_array_equal(out, out2)
    assert cells.min() >= 0 and cells.max() < 128 and len(np.unique(cells, axis=0)) == len(cells)
    np.testing.assert_array_equal(quantize_mesh(cells, out, 128)[1], out)  # integer cells pass through
    with pytest.raises(ValueError, match=r"integer vertices must lie in \[0, 128\)"):
        quantize_mesh(cells + 200, out, 128)
    assert quantize_mesh(vertices, np.zeros((0, 3), dtype=int))[0].shape == (0, 3)


@pytest.mark.parametrize(
    ("vertices", "faces", "match"),
    [
        (np.zeros((3, 2)), np.array([[0, 1, 2]]), "vertices must have shape"),
        (np.zeros((3, 3)), np.array([[0, 1, 2, 0]]), "faces must have shape"),
        (np.array([[0.0, np.nan, 0], [0, 0, 0], [1, 0, 0]]), np.array([[0, 1, 2]]), "1 vertices have NaN"),
        (np.zeros((3, 3)), np.array([[0.0, 1.0, 2.5]]), "integers"),
        (np.zeros((3, 3)), np.array([["a", "b", "c"]]), "integers"),
        (np.zeros((3, 3)), np.array([[0, 1, 3]]), r"\[0, 3\)"),
        (np.array([["x"] * 3] * 3), np.array([[0, 1, 2]]), "numeric"),
    ],
)
def test_validate_mesh_names_the_problem(vertices, faces, match):
    with pytest.raises(ValueError, match=match) as error:
        validate_mesh(vertices, faces, name="thing.obj")
    assert "thing.obj" in str(error.value)


def test_rewind_faces_flips_exactly_the_faces_wound_against_the_surface(rng):
    import trimesh

    box = trimesh.creation.box(extents=(0.8, 0.5, 0.3))
    points, index = trimesh.sample.sample_surface(box, 2000, seed=0)
    condition = np.hstack([points, box.face_normals[index]])  # (P, 6) xyz + outward normals
    faces = box.faces.copy()
    wrong = rng.random(len(faces)) < 0.5
    faces[wrong] = faces[wrong][:, ::-1]
    degenerate = np.array([[0, 0, 1]])  # a collapsed face has no winding to repair
    rewound, flipped = rewind_faces(box.vertices, np.vstack([faces, degenerate]), condition)
    assert flipped == wrong.sum() > 0
    assert np.array_equal(rewound[:-1][~wrong], faces[~wrong])  # right faces untouched
    assert np.array_equal(rewound[-1], degenerate[0])
    repaired = trimesh.Trimesh(box.vertices, rewound[:-1], process=False)
    assert np.allclose(repaired.face_normals, box.face_normals)  # every face outward again
    assert sorted(map(sorted, rewound[:-1].tolist())) == sorted(map(sorted, box.faces.tolist()))
    # a surface pointing the other way flips the rest instead
    inward = np.hstack([points, -box.face_normals[index]])
    assert rewind_faces(box.vertices, faces, inward)[1] == (~wrong).sum()
    assert rewind_faces(box.vertices, np.zeros((0, 3), np.int64), condition)[1] == 0


def test_snap_to_surface_moves_only_vertices_within_reach_onto_their_nearest_sample(rng):
    surface = np.column_stack([rng.uniform(-0.5, 0.5, (500, 2)), np.zeros(500)])  # the plane z = 0
    vertices = np.column_stack([rng.uniform(-0.4, 0.4, (20, 2)), rng.uniform(-0.1, 0.1, 20)])
    vertices[0, 2] = 0.5  # too far to move
    snapped, moved = snap_to_surface(vertices, surface, reach=0.12)
    assert moved == 19
    np.testing.assert_array_equal(snapped[0], vertices[0])
    np.testing.assert_allclose(snapped[1:, 2], 0.0)  # on the surface now
    for before, after in zip(vertices[1:], snapped[1:], strict=True):  # the nearest sample, no other
        assert np.linalg.norm(surface - before, axis=1).min() == pytest.approx(np.linalg.norm(after - before))
    assert snap_to_surface(np.zeros((0, 3)), surface, 1.0)[1] == 0
