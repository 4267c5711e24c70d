"""mwl.voxels: the fast exact voxelizer equals a brute-force triangle-box test; sampling is area-uniform."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from mwl.geometry import normalize, quantize
from mwl.voxels import sample_surface, voxelize_points, voxelize_surface


def _reference_cells(vertices: np.ndarray, faces: np.ndarray, resolution: int) -> set[tuple[int, int, int]]:
    """Brute force: separating-axis test (Akenine-Möller) of every triangle against every cell of its bbox."""
    grid = np.clip((vertices + 0.5) * resolution, 0, np.nextafter(resolution, 0))
    cells = {tuple(c) for c in np.floor(grid[np.unique(faces)]).astype(int)}
    for triangle in grid[faces]:
        lo, hi = np.floor(triangle.min(0)).astype(int), np.floor(triangle.max(0)).astype(int)
        lo = np.maximum(lo - 1, 0)
        for cell in np.stack(np.meshgrid(*[np.arange(a, b + 1) for a, b in zip(lo, hi, strict=True)], indexing="ij"), -1).reshape(-1, 3):
            v = triangle - (cell + 0.5)
            edges = [v[1] - v[0], v[2] - v[1], v[0] - v[2]]
            axes = [np.eye(3)[i] for i in range(3)] + [np.cross(edges[0], edges[1])]
            axes += [np.cross(np.eye(3)[i], e) for i in range(3) for e in edges]
            if all((v @ a).min() <= 0.5 * np.abs(a).sum() and (v @ a).max() >= -0.5 * np.abs(a).sum() for a in axes):
                cells.add(tuple(int(c) for c in cell))
    return cells


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_brute_force_on_random_triangles(seed):
    rng = np.random.default_rng(seed)
    vertices = rng.uniform(-0.5, 0.5, (30, 3))
    faces = rng.integers(0, 30, (12, 3))
    faces = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])]
    cells = voxelize_surface(vertices, faces, 16)
    assert {tuple(int(x) for x in c) for c in cells} == _reference_cells(vertices, faces, 16)


def test_axis_aligned_and_exact_grid_cases():
    box = trimesh.creation.box(extents=(1, 1, 1))  # faces on the cube's boundary planes
    cells = voxelize_surface(np.asarray(box.vertices), box.faces, 8)
    assert {tuple(int(x) for x in c) for c in cells} == _reference_cells(np.asarray(box.vertices), box.faces, 8)
    assert len(cells) == 8**3 - 6**3  # the shell of the cube, one cell thick


def test_output_is_sorted_unique_int16_and_holds_vertex_cells(rng):
    mesh = trimesh.creation.icosphere(subdivisions=3)
    vertices, _ = normalize(mesh.vertices, mesh.faces)
    cells = voxelize_surface(vertices, mesh.faces, 128)
    assert cells.dtype == np.int16
    assert np.array_equal(cells, np.unique(cells, axis=0))
    occupied = {tuple(c) for c in cells.tolist()}
    assert all(tuple(c) in occupied for c in quantize(vertices, 128).tolist())
    integer_cells = voxelize_surface(quantize(vertices, 128), mesh.faces, 128)
    assert all(tuple(c) in {tuple(x) for x in integer_cells.tolist()} for c in quantize(vertices, 128).tolist())


def test_sample_surface_area_uniform_with_unit_face_normals(rng):
    # two faces: a unit square split in two (area 1) and a far triangle of area 0.02
    vertices = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [5, 0, 0], [5.2, 0, 0], [5, 0, 0.2]], float)
    faces = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6]])
    samples = sample_surface(vertices, faces, 20000, rng)
    assert samples.shape == (20000, 6)
    far = samples[:, 0] > 2
    assert abs(far.mean() - 0.02 / 1.02) < 0.005
    assert np.allclose(np.linalg.norm(samples[:, 3:], axis=1), 1)
    assert np.allclose(samples[~far, 5], 1) and np.allclose(samples[far, 4], -1)
    assert (samples[~far, :2] >= 0).all() and (samples[~far, :2] <= 1).all()
    with pytest.raises(ValueError, match="zero area"):
        sample_surface(vertices[:3] * 0, faces[:1], 10, rng)


def test_voxelize_points():
    points = np.array([[-0.5, -0.5, -0.5], [0.49, 0.49, 0.49], [0.5, 0.5, 0.5], [-0.5, -0.5, -0.5]])
    assert voxelize_points(points, 4).tolist() == [[0, 0, 0], [3, 3, 3]]
