"""mwl.voxels: the fast exact voxelizer equals a brute-force triangle-box test; sampling is area-uniform."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from mwl.geometry import normalize, quantize
from mwl.voxels import sample_surface, voxelize_points, voxelize_surface


def _reference_cells(vertices: np.ndarray, faces: np.ndarray, resolution: int) -> set[tuple[int, int, int]]:
    """Brute force: separating-axis test (Akenine-Möller) of every triangle against every cell of the grid."""
    grid = np.clip((vertices + 0.5) * resolution, 0, np.nextafter(resolution, 0))
    cells = {tuple(c) for c in np.floor(grid[np.unique(faces)]).astype(int).tolist()}
    all_cells = np.stack(np.meshgrid(*[np.arange(resolution)] * 3, indexing="ij"), -1).reshape(-1, 3)
    for triangle in grid[faces]:
        v = triangle[None] - (all_cells + 0.5)[:, None, :]  # (N, 3 vertices, 3)
        edges = triangle[[1, 2, 0]] - triangle
        axes = [*np.eye(3), np.cross(edges[0], edges[1])] + [np.cross(u, e) for u in np.eye(3) for e in edges]
        touching = np.ones(len(all_cells), dtype=bool)
        for axis in axes:
            projection, radius = v @ axis, 0.5 * np.abs(axis).sum()
            touching &= (projection.min(axis=1) <= radius) & (projection.max(axis=1) >= -radius)
        cells |= {tuple(c) for c in all_cells[touching].tolist()}
    return cells


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_brute_force_on_random_triangles(seed):
    rng = np.random.default_rng(seed)
    vertices = rng.uniform(-0.5, 0.5, (30, 3))
    faces = rng.integers(0, 30, (12, 3))
    faces = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])]
    cells = voxelize_surface(vertices, faces, 16)
    assert {tuple(int(x) for x in c) for c in cells} == _reference_cells(vertices, faces, 16)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_matches_brute_force_with_vertices_on_grid_planes(seed):
    """Vertices exactly on cell boundaries (edges along grid lines, faces in grid planes) hit every tie."""
    rng = np.random.default_rng(seed)
    vertices = rng.integers(0, 8, (24, 3)) / 8 - 0.5  # (not 8/8: clipping into the last cell rounds ties)
    vertices[:8, 2] = vertices[0, 2]  # some triangles lie in one grid plane
    faces = rng.integers(0, 24, (14, 3))
    faces[:4] = rng.integers(0, 8, (4, 3))
    faces = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])]
    cells = voxelize_surface(vertices, faces, 8)
    assert {tuple(int(x) for x in c) for c in cells} == _reference_cells(vertices, faces, 8)


def test_axis_aligned_and_exact_grid_cases():
    box = trimesh.creation.box(extents=(1, 1, 1))  # faces on the cube's boundary planes
    cells = voxelize_surface(np.asarray(box.vertices), box.faces, 8)
    assert {tuple(int(x) for x in c) for c in cells} == _reference_cells(
        np.asarray(box.vertices), box.faces, 8
    )
    assert len(cells) == 8**3 - 6**3  # the shell of the cube, one cell thick


def test_output_is_sorted_unique_int16_and_holds_vertex_cells(rng):
    mesh = trimesh.creation.icosphere(subdivisions=3)
    vertices, _ = normalize(mesh.vertices, mesh.faces)
    cells = voxelize_surface(vertices, mesh.faces, 128)
    assert cells.dtype == np.int16
    assert np.array_equal(cells, np.unique(cells, axis=0))
    occupied = {tuple(c) for c in cells.tolist()}
    assert all(tuple(c) in occupied for c in quantize(vertices, 128).tolist())
    integer_occupied = {tuple(c) for c in voxelize_surface(quantize(vertices, 128), mesh.faces, 128).tolist()}
    assert all(tuple(c) in integer_occupied for c in quantize(vertices, 128).tolist())


def test_sample_surface_area_uniform_with_unit_face_normals(rng):
    # two faces: a unit square split in two (area 1) and a far triangle of area 0.02
    vertices = np.array(
        [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [5, 0, 0], [5.2, 0, 0], [5, 0, 0.2]], float
    )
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


def test_triangles_that_reach_no_grid_plane_of_their_cell_columns():
    """z-dominant triangles lying strictly between two y-planes (no y-crossing at all) once crashed."""
    vertices = np.array([[-0.3, 0.01, 0.0], [0.3, 0.02, 0.0], [0.0, 0.03, 0.001]])  # flat in z, y in one row
    faces = np.array([[0, 1, 2]])
    cells = voxelize_surface(vertices, faces, 8)
    assert {tuple(int(x) for x in c) for c in cells} == _reference_cells(vertices, faces, 8)
