"""Surface voxelization and surface sampling: the sparse-voxel and point conditions.

``voxelize_surface`` returns exactly the cells of the ``R^3`` grid whose closed
box the surface touches (not point sampling), plus the cell of every vertex, so
the generation scaffold can never mask out a true vertex.

Method (exact, cost proportional to the number of cells): each triangle is
viewed along its dominant normal axis (call it z), so it is a graph over its
projection and its z-range over one (x, y) column spans at most 3 cells. The
z-range of ``triangle ∩ column`` is attained at a vertex of that convex polygon,
and every such vertex is one of: a triangle vertex, a crossing of a triangle
edge with an integer x- or y-plane, or an integer lattice point (x, y) inside
the triangle (found along the triangle's cuts by integer y-planes). All those
candidate points are generated vectorised, assigned to the closed columns they
lie in, reduced to a z-range per (triangle, column) and expanded to cells. The
test suite checks it against a brute-force separating-axis triangle–box test.

It runs in one of two backends with the same output (the tests check both on
random, grid-aligned and real meshes): ``"native"``, the C of ``_voxels.c``
(built at install; the same candidate points with the same floating-point
operations, one triangle at a time, into an occupancy bitset; about 13 times
faster on the shared meshes), or ``"numpy"``, :func:`_voxelize_numpy` (the reference, and the
fallback where no compiler was available or for inputs the C leaves to it).

Coordinates: vertices in the normalised cube ``[-0.5, 0.5]^3`` (floats) or integer
grid cells (taken as the cell centers, like ``geometry.dequantize``).
"""

from __future__ import annotations

import numpy as np

from mwl.geometry import dequantize, quantize
from mwl.native import choose_backend, load_native

_native = load_native("mwl._voxels")  # None where not built: the fallback gives the same results


def resolve_backend(backend: str | None) -> str:
    """``backend`` checked, or for None the default: ``"native"`` where ``_voxels.c`` is built, else ``"numpy"``.

    Both backends give the same cells, so the choice is about speed only.
    ``ValueError`` for an unknown name, or for ``"native"`` where it is not built.
    """
    return choose_backend(backend, native=_native, fallback="numpy", what="voxelizer", source="mwl/_voxels.c")


def _to_grid(vertices: np.ndarray, resolution: int) -> np.ndarray:
    """Vertex positions in grid units (cell i spans [i, i + 1]), float64 ``[V, 3]``."""
    vertices = np.asarray(vertices)
    if np.issubdtype(vertices.dtype, np.integer):
        vertices = dequantize(vertices, resolution)
    grid = (np.asarray(vertices, dtype=np.float64) + 0.5) * resolution
    # Points on the far faces of the cube belong to the last cell, as in geometry.quantize.
    return np.clip(grid, 0.0, np.nextafter(resolution, 0))


def _ragged_arange(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For ``counts [n]``: the owner of each of ``sum(counts)`` items and its 0-based offset in the owner."""
    owner = np.repeat(np.arange(len(counts)), counts)
    starts = np.cumsum(counts) - counts
    return owner, np.arange(owner.size) - starts[owner]


def _group_starts(sorted_keys: np.ndarray) -> np.ndarray:
    """Index of the first element of each run of equal keys (empty for no keys)."""
    if len(sorted_keys) == 0:
        return np.zeros(0, dtype=np.int64)
    return np.flatnonzero(np.r_[True, sorted_keys[1:] != sorted_keys[:-1]])


def _plane_crossings(triangles: np.ndarray, axis: int) -> tuple[np.ndarray, np.ndarray]:
    """Where triangle edges meet the integer planes ``coord[axis] = c``: (triangle id ``[N]``, points ``[N, 3]``)."""
    p, q = triangles, triangles[:, [1, 2, 0]]  # edge k runs from vertex k to k+1, (T, 3, 3)
    a, b = p[..., axis], q[..., axis]  # (T, 3)
    first = np.ceil(np.minimum(a, b))
    counts = (np.floor(np.maximum(a, b)) - first + 1).astype(np.int64).clip(min=0).ravel()  # (3T,)
    edge, offset = _ragged_arange(counts)
    plane = first.ravel()[edge] + offset
    start, stop = p.reshape(-1, 3)[edge], q.reshape(-1, 3)[edge]
    delta = stop[:, axis] - start[:, axis]
    t = np.divide(plane - start[:, axis], delta, out=np.zeros_like(delta), where=delta != 0)
    points = start + t[:, None] * (stop - start)
    points[:, axis] = plane  # exactly on the plane, whatever the rounding
    in_plane = delta == 0  # an edge lying in the plane: its far end is a crossing too
    return np.concatenate([edge // 3, edge[in_plane] // 3]), np.concatenate([points, stop[in_plane]])


def _lattice_points(ids: np.ndarray, crossings: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Integer (x, y) points inside each triangle, from its cuts by the y-planes (``_plane_crossings(.., 1)``)."""
    if len(ids) == 0:  # no triangle reaches a y-plane (all lie between two): no lattice points
        return ids, crossings
    key = ids * (1 << 20) + crossings[:, 1].astype(np.int64)  # one cut per (triangle, plane)
    order = np.lexsort((crossings[:, 0], key))
    key = key[order]
    first = _group_starts(key)
    last = np.r_[first[1:], len(key)] - 1
    left, right = crossings[order[first]], crossings[order[last]]  # cut endpoints, x ascending
    x0 = np.ceil(left[:, 0])
    counts = (np.floor(right[:, 0]) - x0 + 1).astype(np.int64).clip(min=0)
    cut, offset = _ragged_arange(counts)
    x = x0[cut] + offset
    width = right[cut, 0] - left[cut, 0]
    t = np.divide(x - left[cut, 0], width, out=np.zeros_like(width), where=width != 0)
    points = left[cut] + t[:, None] * (right[cut] - left[cut])
    points[:, 0] = x
    return ids[order[first]][cut], points


def _z_dominant_cells(triangles: np.ndarray, resolution: int) -> np.ndarray:
    """Cells ``int64 [N, 3]`` touched by triangles ``[T, 3, 3]`` whose normal is dominated by z."""
    x_ids, x_points = _plane_crossings(triangles, 0)
    y_ids, y_points = _plane_crossings(triangles, 1)
    lattice_ids, lattice = _lattice_points(y_ids, y_points)
    ids = np.concatenate([np.repeat(np.arange(len(triangles)), 3), x_ids, y_ids, lattice_ids])
    points = np.concatenate([triangles.reshape(-1, 3), x_points, y_points, lattice])  # (N, 3)
    # a point on a column boundary belongs to the closed columns on both sides
    fx, fy = np.floor(points[:, 0]).astype(np.int64), np.floor(points[:, 1]).astype(np.int64)
    on_x, on_y = (points[:, 0] == fx) & (fx > 0), (points[:, 1] == fy) & (fy > 0)
    keys, heights = [], []
    for dx, dy, mask in ((0, 0, None), (1, 0, on_x), (0, 1, on_y), (1, 1, on_x & on_y)):
        chosen = slice(None) if mask is None else mask
        keys.append((ids[chosen] * resolution + fx[chosen] - dx) * resolution + fy[chosen] - dy)
        heights.append(points[chosen, 2])
    keys, heights = np.concatenate(keys), np.concatenate(heights)
    order = np.argsort(keys, kind="stable")
    keys, heights = keys[order], heights[order]
    first = _group_starts(keys)
    z_low, z_high = np.minimum.reduceat(heights, first), np.maximum.reduceat(heights, first)
    column = keys[first] % (resolution * resolution)
    k_low = np.floor(z_low).astype(np.int64)
    k_low -= (k_low == z_low) & (k_low > 0)  # closed cells: touching the cell below counts
    k_high = np.floor(z_high).astype(np.int64)
    owner, offset = _ragged_arange(k_high - k_low + 1)
    return np.stack([column[owner] // resolution, column[owner] % resolution, k_low[owner] + offset], axis=1)


def unique_cells(cells: np.ndarray, resolution: int) -> np.ndarray:
    """Distinct cells ``int16 [M, 3]`` of int cells ``[N, 3]`` in ``[0, R)``, in ``np.unique(axis=0)`` order.

    An occupancy grid of ``R^3`` flags is much faster than sorting or hashing
    the hundreds of thousands of candidate cells a mesh yields.
    """
    cells = np.asarray(cells, dtype=np.int64)
    occupied = np.zeros(resolution**3, dtype=bool)
    occupied[(cells[:, 0] * resolution + cells[:, 1]) * resolution + cells[:, 2]] = True
    index = np.flatnonzero(occupied)
    return np.stack(
        [index // resolution**2, (index // resolution) % resolution, index % resolution], 1
    ).astype(np.int16)


def voxelize_surface(
    vertices: np.ndarray, faces: np.ndarray, resolution: int, backend: str | None = None
) -> np.ndarray:
    """Cells ``int16 [M, 3]`` whose closed box the surface touches, unique and sorted like ``np.unique(axis=0)``.

    Every referenced vertex's cell is included, so the occupancy is a superset
    of the quantised vertex set (unreferenced vertices add nothing). ``backend``:
    ``"native"`` (the C of ``_voxels.c``), ``"numpy"`` (the reference) or None for
    :func:`resolve_backend`'s default; the same cells either way.
    """
    backend = resolve_backend(backend)
    grid = _to_grid(vertices, resolution)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if backend == "native" and len(faces):
        cells = _native.voxelize(np.ascontiguousarray(grid), np.ascontiguousarray(faces), int(resolution))
        if cells is not None:  # None: an input the numpy path decides (bad indices, NaN, off-grid)
            return np.frombuffer(cells, dtype=np.int16).reshape(-1, 3)
    return _voxelize_numpy(grid, faces, resolution)


def _voxelize_numpy(grid: np.ndarray, faces: np.ndarray, resolution: int) -> np.ndarray:
    """:func:`voxelize_surface` in numpy, from grid coordinates ``[V, 3]`` and int64 faces ``[F, 3]``."""
    triangles = grid[faces]  # (F, 3, 3)
    normal = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
    dominant = np.abs(normal).argmax(axis=1)
    referenced = np.zeros(len(grid), dtype=bool)
    referenced[faces.ravel()] = True
    found = [np.floor(grid[referenced]).astype(np.int64)]
    for axis in range(3):
        if not (dominant == axis).any():
            continue
        permutation = [(axis + 1) % 3, (axis + 2) % 3, axis]  # dominant axis last
        cells = _z_dominant_cells(triangles[dominant == axis][:, :, permutation], resolution)
        found.append(cells[:, np.argsort(permutation)])
    return unique_cells(np.concatenate(found).clip(0, resolution - 1), resolution)


def voxelize_points(points: np.ndarray, resolution: int) -> np.ndarray:
    """Cells ``int16 [M, 3]`` holding at least one point (xyz in the normalised cube), unique and sorted."""
    return unique_cells(quantize(np.asarray(points)[:, :3], resolution), resolution)


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals ``[F, 3]`` (zero for degenerate faces) and areas ``[F]`` of a triangle mesh."""
    triangles = np.asarray(vertices, dtype=np.float64)[np.asarray(faces, dtype=np.int64)]  # (F, 3, 3)
    cross = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])  # (F, 3)
    norm = np.linalg.norm(cross, axis=1)
    normals = np.divide(cross, norm[:, None], out=np.zeros_like(cross), where=norm[:, None] > 0)
    return normals, norm / 2


def surface_samples(vertices: np.ndarray, faces: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` area-uniform surface samples ``float64 [n, 6]``: xyz and the unit normal of their face.

    Raises ``ValueError`` when the surface has zero area (nothing to sample).
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    # face_normals, with the unit normals of the chosen faces only
    triangles = vertices[faces]  # (F, 3, 3)
    cross = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])  # (F, 3)
    norm = np.linalg.norm(cross, axis=1)
    areas = norm / 2
    total = areas.sum()
    if not np.isfinite(total) or total <= 0:
        raise ValueError("cannot sample a surface with zero area")
    cumulative = np.cumsum(areas)
    queries = rng.random(n) * cumulative[-1]
    order = np.argsort(queries)  # answered in increasing order: the same faces, found ~3x faster
    chosen = np.empty(n, dtype=np.intp)
    chosen[order] = np.searchsorted(cumulative, queries[order], side="right")
    np.minimum(chosen, len(faces) - 1, out=chosen)
    r1, r2 = np.sqrt(rng.random(n)), rng.random(n)
    weights = np.stack([1 - r1, r1 * (1 - r2), r1 * r2], axis=1)  # (n, 3) barycentric
    xyz = np.einsum("nk,nkd->nd", weights, triangles[chosen])
    cross, norm = cross[chosen], norm[chosen, None]
    normals = np.divide(cross, norm, out=np.zeros_like(cross), where=norm > 0)
    return np.concatenate([xyz, normals], axis=1)
