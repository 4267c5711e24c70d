"""mwl.voxels: the fast exact voxelizer equals a brute-force triangle-box test, its C backend
(``_voxels.c``) gives the numpy reference's cells array for array; sampling is area-uniform."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from mwl import voxels
from mwl.geometry import normalize, quantize
from mwl.io import load_mesh
from mwl.voxels import resolve_backend, surface_samples, voxelize_points, voxelize_surface

native = pytest.mark.skipif(voxels._native is None, reason="the C voxelizer is not built")


@pytest.fixture(params=["native", "numpy"])
def backend(request) -> str:
    if request.param == "native" and voxels._native is None:
        pytest.skip("the C voxelizer is not built")
    return request.param


def assert_backends_agree(vertices: np.ndarray, faces: np.ndarray, resolution: int) -> np.ndarray:
    """Both backends give the same array (dtype, shape, order); the native one without falling back."""
    reference = voxelize_surface(vertices, faces, resolution, backend="numpy")
    cells = voxelize_surface(vertices, faces, resolution, backend="native")
    assert cells.dtype == reference.dtype == np.int16
    assert np.array_equal(cells, reference)
    return cells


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
def test_matches_brute_force_on_random_triangles(seed, backend):
    rng = np.random.default_rng(seed)
    vertices = rng.uniform(-0.5, 0.5, (30, 3))
    faces = rng.integers(0, 30, (12, 3))
    faces = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])]
    cells = voxelize_surface(vertices, faces, 16, backend=backend)
    assert {tuple(int(x) for x in c) for c in cells} == _reference_cells(vertices, faces, 16)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_matches_brute_force_with_vertices_on_grid_planes(seed, backend):
    """Vertices exactly on cell boundaries (edges along grid lines, faces in grid planes) hit every tie."""
    rng = np.random.default_rng(seed)
    vertices = rng.integers(0, 8, (24, 3)) / 8 - 0.5  # (not 8/8: clipping into the last cell rounds ties)
    vertices[:8, 2] = vertices[0, 2]  # some triangles lie in one grid plane
    faces = rng.integers(0, 24, (14, 3))
    faces[:4] = rng.integers(0, 8, (4, 3))
    faces = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])]
    cells = voxelize_surface(vertices, faces, 8, backend=backend)
    assert {tuple(int(x) for x in c) for c in cells} == _reference_cells(vertices, faces, 8)


def test_axis_aligned_and_exact_grid_cases(backend):
    box = trimesh.creation.box(extents=(1, 1, 1))  # faces on the cube's boundary planes
    cells = voxelize_surface(np.asarray(box.vertices), box.faces, 8, backend=backend)
    assert {tuple(int(x) for x in c) for c in cells} == _reference_cells(
        np.asarray(box.vertices), box.faces, 8
    )
    assert len(cells) == 8**3 - 6**3  # the shell of the cube, one cell thick


def test_output_is_sorted_unique_int16_and_holds_vertex_cells(rng, backend):
    mesh = trimesh.creation.icosphere(subdivisions=3)
    vertices, _ = normalize(mesh.vertices, mesh.faces)
    cells = voxelize_surface(vertices, mesh.faces, 128, backend=backend)
    assert cells.dtype == np.int16
    assert np.array_equal(cells, np.unique(cells, axis=0))
    occupied = {tuple(c) for c in cells.tolist()}
    assert all(tuple(c) in occupied for c in quantize(vertices, 128).tolist())
    integer_occupied = {
        tuple(c) for c in voxelize_surface(quantize(vertices, 128), mesh.faces, 128, backend=backend).tolist()
    }
    assert all(tuple(c) in integer_occupied for c in quantize(vertices, 128).tolist())


def test_surface_samples_are_area_uniform_with_unit_face_normals(rng):
    # two faces: a unit square split in two (area 1) and a far triangle of area 0.02
    vertices = np.array(
        [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [5, 0, 0], [5.2, 0, 0], [5, 0, 0.2]], float
    )
    faces = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6]])
    samples = surface_samples(vertices, faces, 20000, rng)
    assert samples.shape == (20000, 6)
    far = samples[:, 0] > 2
    assert abs(far.mean() - 0.02 / 1.02) < 0.005
    assert np.allclose(np.linalg.norm(samples[:, 3:], axis=1), 1)
    assert np.allclose(samples[~far, 5], 1) and np.allclose(samples[far, 4], -1)
    assert (samples[~far, :2] >= 0).all() and (samples[~far, :2] <= 1).all()
    with pytest.raises(ValueError, match="zero area"):
        surface_samples(vertices[:3] * 0, faces[:1], 10, rng)


def test_voxelize_points():
    points = np.array([[-0.5, -0.5, -0.5], [0.49, 0.49, 0.49], [0.5, 0.5, 0.5], [-0.5, -0.5, -0.5]])
    assert voxelize_points(points, 4).tolist() == [[0, 0, 0], [3, 3, 3]]


def test_triangles_that_reach_no_grid_plane_of_their_cell_columns(backend):
    """z-dominant triangles lying strictly between two y-planes (no y-crossing at all) once crashed."""
    vertices = np.array([[-0.3, 0.01, 0.0], [0.3, 0.02, 0.0], [0.0, 0.03, 0.001]])  # flat in z, y in one row
    faces = np.array([[0, 1, 2]])
    cells = voxelize_surface(vertices, faces, 8, backend=backend)
    assert {tuple(int(x) for x in c) for c in cells} == _reference_cells(vertices, faces, 8)


def test_native_backend_is_built_and_the_default():
    """A plain `pip install` builds _voxels.c; without a C compiler this test fails, and
    voxelize_surface falls back to numpy (the same cells, about a tenth of the speed)."""
    assert voxels._native is not None, "mwl/_voxels.c was not compiled: install a C compiler"
    assert resolve_backend(None) == "native"
    with pytest.raises(ValueError, match="not 'native' or 'numpy'"):
        resolve_backend("cuda")


def _random_mesh(rng: np.random.Generator, kind: int, resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """Small soups that hit the voxelizer's ties: vertices on grid planes and on the cube's far
    faces, triangles in grid planes, slivers, collapsed faces."""
    n = int(rng.integers(3, 30))
    if kind == 0:
        vertices = rng.uniform(-0.5, 0.5, (n, 3))
    elif kind == 1:  # on grid planes, the far faces included
        vertices = rng.integers(0, resolution + 1, (n, 3)) / resolution - 0.5
    elif kind == 2:  # half-cell grid, half of them in one axis-aligned plane
        vertices = rng.integers(0, 2 * resolution + 1, (n, 3)) / (2 * resolution) - 0.5
        vertices[: n // 2, int(rng.integers(3))] = vertices[0, 0]
    elif kind == 3:  # many on the clipped faces of the cube
        vertices = np.clip(rng.normal(0, 0.35, (n, 3)), -0.5, 0.5)
        vertices[rng.random((n, 3)) < 0.3] = 0.5
    else:  # slivers: pairs of almost equal vertices
        vertices = rng.uniform(-0.5, 0.5, (n, 3))
        vertices[n // 2 :] = vertices[: n - n // 2] + rng.normal(0, 1e-9, (n - n // 2, 3))
    faces = rng.integers(0, n, (int(rng.integers(1, 40)), 3))
    faces[: len(faces) // 5, 2] = faces[: len(faces) // 5, 1]  # collapsed
    return vertices, faces


@native
@pytest.mark.parametrize("seed", range(3))
def test_backends_agree_on_random_meshes(seed):
    rng = np.random.default_rng(seed)
    for trial in range(300):
        resolution = int(rng.choice([1, 2, 3, 5, 8, 16, 33, 128]))
        vertices, faces = _random_mesh(rng, trial % 5, resolution)
        assert_backends_agree(vertices, faces, resolution)
        assert_backends_agree(quantize(vertices, resolution), faces, resolution)  # integer cells


def _wraps(vertices: np.ndarray, faces: np.ndarray, resolution: int) -> bool:
    """Whether some candidate point of the numpy path rounds onto x or y = R (its column key wraps)."""
    triangles = voxels._to_grid(vertices, resolution)[faces]
    normal = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
    dominant = np.abs(normal).argmax(axis=1)
    for axis in range(3):
        group = triangles[dominant == axis][:, :, [(axis + 1) % 3, (axis + 2) % 3, axis]]
        _, x_points = voxels._plane_crossings(group, 0)
        y_ids, y_points = voxels._plane_crossings(group, 1)
        _, lattice = voxels._lattice_points(y_ids, y_points)
        if any(len(p) and (np.floor(p[:, :2]) >= resolution).any() for p in (x_points, y_points, lattice)):
            return True
    return False


@native
def test_backends_agree_where_the_numpy_column_keys_wrap():
    """A crossing next to a vertex at nextafter(R, 0) can round to x = R: numpy's key
    (triangle * R + x) * R + y then names a column of the next triangle, and the C does the same."""
    rng = np.random.default_rng(7)
    wrapped = 0
    for _ in range(400):
        resolution = int(rng.choice([2, 3, 8, 128]))
        vertices, faces = _random_mesh(rng, 3, resolution)
        assert_backends_agree(vertices, faces, resolution)
        wrapped += _wraps(vertices, faces, resolution)
    assert wrapped >= 10  # the case is covered, not only possible


@native
def test_native_leaves_odd_input_to_numpy():
    """Input numpy treats in its own way (negative face indices wrap, NaN) goes to the numpy path."""
    vertices = np.array([[-0.4, -0.4, 0.0], [0.4, -0.3, 0.1], [0.0, 0.4, -0.2], [0.1, 0.1, 0.1]])
    grid = np.ascontiguousarray(voxels._to_grid(vertices, 8))
    assert voxels._native.voxelize(grid, np.array([[0, 1, -1]]), 8) is None
    assert voxels._native.voxelize(grid, np.array([[0, 1, 4]]), 8) is None
    assert_backends_agree(vertices, np.array([[0, 1, -1]]), 8)
    with_nan = np.concatenate([vertices, [[np.nan, 0, 0]]])
    assert (
        voxels._native.voxelize(np.ascontiguousarray(voxels._to_grid(with_nan, 8)), np.array([[0, 1, 2]]), 8)
        is None
    )
    assert_backends_agree(with_nan, np.array([[0, 1, 2]]), 8)  # the NaN vertex is unreferenced
    empty = voxelize_surface(vertices, np.zeros((0, 3), dtype=np.int64), 8, backend="native")
    assert empty.shape == (0, 3) and empty.dtype == np.int16


@native
@pytest.mark.slow
def test_backends_agree_on_shared_meshes(shared_meshes):
    for path in shared_meshes:
        vertices, faces = load_mesh(path)
        vertices, _ = normalize(vertices, faces)
        for resolution in (64, 128):
            assert_backends_agree(vertices, faces, resolution)


def test_numpy_is_the_default_where_the_c_is_not_built(monkeypatch):
    vertices = np.array([[-0.4, -0.4, 0.0], [0.4, -0.3, 0.1], [0.0, 0.4, -0.2]])
    expected = voxelize_surface(vertices, np.array([[0, 1, 2]]), 8, backend="numpy")
    monkeypatch.setattr(voxels, "_native", None)
    assert resolve_backend(None) == "numpy"
    with pytest.raises(ValueError, match="not built"):
        resolve_backend("native")
    assert np.array_equal(voxelize_surface(vertices, np.array([[0, 1, 2]]), 8), expected)
