"""Mesh quality without a reference: boundary, manifoldness, watertightness, slivers, components.

Chamfer and normal figures say how close a generated surface lies to its reference,
not whether it is a usable mesh: a cloud of disconnected triangles near the surface
can score well while having open edges everywhere and three times the vertices a
connected mesh needs. The figures here read only the predicted mesh itself, so they
also apply where no reference exists (a point-cloud input, a text prompt).

Every figure is computed after :func:`merge_coincident`, because mesh files often
store a vertex once per face (STL always does); without the merge every edge would
look like a boundary. Definitions (docs/evaluation.md, "Mesh quality without a
reference"):

- ``boundary_edge_ratio``: undirected edges used by exactly one face / distinct undirected edges;
- ``non_manifold_edge_ratio``: edges used by more than two faces / distinct undirected edges;
- ``watertight``: 1.0 when every edge is used by exactly two faces (trimesh's ``is_watertight``);
- ``vertices_per_face``: distinct vertices the faces use / faces (about 0.5 for a closed
  mesh of genus 0, 3 for a triangle soup);
- ``sliver_share``: share of faces that are degenerate (a repeated vertex or zero area) or
  have an interior angle below :data:`SLIVER_DEGREES`;
- ``components``: connected components of the faces, two faces joined when they share an edge.

Faces with a repeated vertex (after merging) span no surface and have no proper three
edges: they are left out of the edge counts and the components, and counted as slivers.

Pure numpy + scipy (no torch) and vectorised, like :mod:`mwl.metrics`.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from mwl.geometry import unique_with_inverse

SLIVER_DEGREES = 5.0  # a face with an interior angle below this counts as a sliver
MERGE_TOLERANCE = 1e-9  # coordinates are rounded to this fraction of the bounding-box diagonal
TOPOLOGY_KEYS: tuple[str, ...] = (
    "boundary_edge_ratio",
    "non_manifold_edge_ratio",
    "watertight",
    "vertices_per_face",
    "sliver_share",
    "components",
    "completeness",  # needs the reference: computed by mwl.metrics.point_metrics
)
MESH_KEYS: tuple[str, ...] = TOPOLOGY_KEYS[:-1]  # what topology_metrics returns


def _as_mesh(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Float64 vertices ``[V, 3]`` and int64 faces ``[F, 3]``; ``ValueError`` for bad shapes or indices."""
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces)
    if faces.size == 0:
        faces = faces.reshape(0, 3)
    faces = faces.astype(np.int64)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"vertices must have shape (V, 3), got {vertices.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must have shape (F, 3), got {faces.shape}")
    if not np.isfinite(vertices).all():
        raise ValueError("vertices must be finite")
    if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise ValueError(f"face indices must lie in [0, {len(vertices)})")
    return vertices, faces


def merge_coincident(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One vertex per position: merge vertices whose coordinates are equal after rounding.

    Coordinates are rounded to a grid of ``MERGE_TOLERANCE`` (1e-9) times the diagonal
    of the bounding box of the vertices the faces use, so the rule does not depend on
    the mesh's scale and absorbs the last-digit noise of a text file round trip;
    vertices that are merely close stay apart. Returns ``(vertices [U, 3], faces
    [F, 3])``: only the vertices the faces use, in the order of their rounded
    coordinates (the first original of each group), and *all* faces re-indexed,
    including those that became degenerate (a repeated index), so that the caller
    decides what to do with them (:func:`topology_metrics` counts them as slivers).
    """
    vertices, faces = _as_mesh(vertices, faces)
    if len(faces) == 0:
        return vertices[:0], faces
    used, local = np.unique(faces.reshape(-1), return_inverse=True)  # (U0,), (3F,)
    points = vertices[used]  # (U0, 3)
    lo, hi = points.min(axis=0), points.max(axis=0)
    step = MERGE_TOLERANCE * float(np.linalg.norm(hi - lo))
    if step == 0.0:  # all used vertices at one position
        keys = np.zeros((len(points), 3), dtype=np.int64)
    else:
        keys = np.round((points - lo) / step).astype(np.int64)  # (U0, 3), each in [0, 1e9]
    # np.unique(keys, axis=0) in two passes of one int64 key each (every column < 2^30): the
    # rank of (x, y), then (rank, z); the same lexicographic order, several times faster
    _, _, pair = unique_with_inverse(keys[:, 0] * np.int64(1 << 30) + keys[:, 1])  # (U0,)
    _, first, group = unique_with_inverse(pair.astype(np.int64) * np.int64(1 << 30) + keys[:, 2])
    return points[first], group[local.reshape(-1)].reshape(-1, 3)


def _nan_metrics() -> dict[str, float | int]:
    nan = float("nan")
    return {
        "boundary_edge_ratio": nan,
        "non_manifold_edge_ratio": nan,
        "watertight": 0.0,
        "vertices_per_face": nan,
        "sliver_share": nan,
        "components": 0,
    }


def min_angles(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """The smallest interior angle of each face in degrees ``[F]`` (0 for a face with a zero-length edge).

    Each corner's angle is ``atan2(|a x b|, a . b)`` of its two edge vectors, which
    stays accurate for angles near 0 and 180 degrees, where ``arccos`` of the
    normalised dot product loses its digits.
    """
    corners = vertices[faces]  # (F, 3, 3)
    angles = []
    for i in range(3):  # the three corners, not the faces
        a = corners[:, (i + 1) % 3] - corners[:, i]  # (F, 3)
        b = corners[:, (i + 2) % 3] - corners[:, i]
        cross = np.linalg.norm(np.cross(a, b), axis=1)
        angles.append(np.arctan2(cross, np.einsum("ij,ij->i", a, b)))
    return np.degrees(np.min(angles, axis=0))  # (F,)


def topology_metrics(vertices: np.ndarray, faces: np.ndarray) -> dict[str, float | int]:
    """The reference-free quality figures of a triangle mesh (keys :data:`MESH_KEYS`).

    Coincident vertices are merged first (:func:`merge_coincident`). Faces with a
    repeated vertex index after the merge are left out of the edge counts and the
    components and counted in ``sliver_share``. Ratios are Python floats,
    ``components`` an int, so the dict is JSON-ready. A mesh without faces gives
    NaN ratios, ``watertight`` 0.0 and ``components`` 0; a mesh whose faces are all
    degenerate has no edges: NaN edge ratios, ``watertight`` 0.0, ``components`` 0.
    Raises ``ValueError`` for arrays of the wrong shape, non-finite vertices or
    out-of-range indices.
    """
    vertices, faces = merge_coincident(vertices, faces)
    n_faces = len(faces)
    if n_faces == 0:
        return _nan_metrics()
    degenerate = (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 2] == faces[:, 0])
    slivers = degenerate.copy()
    proper = faces[~degenerate]  # (M, 3)
    slivers[~degenerate] = ~(min_angles(vertices, proper) >= SLIVER_DEGREES)  # NaN angles count too
    result = _nan_metrics()
    result["vertices_per_face"] = float(len(np.unique(faces)) / n_faces)
    result["sliver_share"] = float(slivers.mean())
    if len(proper) == 0:
        return result
    edge_of, uses, _ = _half_edges(proper, len(vertices))  # (3M,), (E,)
    n_edges = len(uses)
    result["boundary_edge_ratio"] = float(np.count_nonzero(uses == 1) / n_edges)
    result["non_manifold_edge_ratio"] = float(np.count_nonzero(uses > 2) / n_edges)
    result["watertight"] = 1.0 if bool((uses == 2).all()) else 0.0
    result["components"] = int(_edge_components(edge_of, n_edges).max()) + 1
    return result


def _edge_table(faces: np.ndarray, n_vertices: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The half-edges of faces ``[M, 3]`` (directed, face-major ``[3M, 2]``), the first half-edge
    of each undirected edge ``[E]`` (edges in order of (lower, higher) vertex index) and the
    undirected edge of each half-edge ``[3M]``."""
    ends = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)  # (3M, 2) directed
    low, high = ends.min(axis=1), ends.max(axis=1)
    _, first, edge_of = unique_with_inverse(low * np.int64(n_vertices) + high)
    return ends, first, edge_of


def edge_uses(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The undirected edges ``[E, 2]`` of faces ``[F, 3]`` (lower index first, rows sorted) and how
    many faces use each ``[E]`` (1: a boundary edge); what the weld and the boundary diagnostic read."""
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(faces) == 0:
        return np.zeros((0, 2), dtype=np.int64), np.zeros(0, dtype=np.int64)
    ends, first, edge_of = _edge_table(faces, int(faces.max()) + 1)
    return np.sort(ends[first], axis=1), np.bincount(edge_of)


def _half_edges(faces: np.ndarray, n_vertices: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For proper faces ``[M, 3]``: the undirected edge of each half-edge ``[3M]`` (face-major),
    each undirected edge's use count ``[E]``, and each half-edge's direction ``[3M]`` (+1 when it
    runs from the lower vertex index to the higher, -1 otherwise)."""
    ends, _, edge_of = _edge_table(faces, n_vertices)
    uses = np.bincount(edge_of)
    direction = np.where(ends[:, 0] < ends[:, 1], 1, -1)
    return edge_of, uses, direction


def _edge_components(edge_of: np.ndarray, n_edges: int) -> np.ndarray:
    """Component label per face ``[M]`` of the faces behind ``edge_of`` (``_half_edges``), two
    faces joined when they share an edge. Faces and edges are the nodes of one graph, each
    face joined to its three edges: every edge node touches a face, so its components are
    exactly the edge-connected face sets."""
    m = len(edge_of) // 3
    face_of = np.repeat(np.arange(m, dtype=np.int64), 3)
    graph = coo_matrix((np.ones(3 * m, dtype=np.int8), (face_of, m + edge_of)), shape=(m + n_edges,) * 2)
    return connected_components(graph, directed=False)[1][:m]


def _proper(faces: np.ndarray) -> np.ndarray:
    """Mask ``[F]`` of faces with three distinct vertex indices."""
    return (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 2] != faces[:, 0])


def surface_report(vertices: np.ndarray, faces: np.ndarray) -> dict[str, float | int]:
    """The state of repair of a mesh's surface, from one edge table (what ``prepare`` records per sample).

    - ``boundary_edges``: edges used by one face (open boundary), ``non_manifold_edges``: by
      three or more, counted over the faces with three distinct vertices;
    - ``winding_disagreement``: share of faces that have a neighbour across a two-face edge
      traversing that edge in the same direction (an orientable surface wound consistently
      has none; a part glued on reversed shows its seam);
    - ``zero_area_faces``: faces with a repeated vertex or a zero cross product (exact for
      integer grid cells, such as a quantised mesh's collinear faces).

    Vertices are taken as given (no merge): call it on a welded mesh such as a quantised one.
    """
    vertices, faces = _as_mesh(vertices, faces)
    proper = _proper(faces)
    corners = vertices[faces]  # (F, 3, 3)
    cross = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])  # (F, 3)
    zero_area = ~proper | ~(np.abs(cross).max(axis=1) > 0)
    kept = faces[proper]  # (M, 3)
    report = {"boundary_edges": 0, "non_manifold_edges": 0, "winding_disagreement": 0.0}
    report["zero_area_faces"] = int(zero_area.sum())
    if len(kept) == 0:
        return report
    edge_of, uses, direction = _half_edges(kept, len(vertices))
    net = np.bincount(edge_of, weights=direction, minlength=len(uses))  # (E,) 0 when opposed
    clash = (uses[edge_of] == 2) & (net[edge_of] != 0)  # (3M,)
    disagreeing = clash.reshape(-1, 3).any(axis=1)
    report["boundary_edges"] = int(np.count_nonzero(uses == 1))
    report["non_manifold_edges"] = int(np.count_nonzero(uses > 2))
    report["winding_disagreement"] = float(disagreeing.sum() / len(faces))
    return report


def orient_closed_parts(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, int]:
    """Faces with every closed part that is wound inside out turned the right way, and how many were.

    A part is a set of faces connected across edges (after :func:`merge_coincident`); it is
    *closed* when each of its edges is used by exactly two of its faces in opposite
    directions, so it bounds a volume and its winding has one meaning: outward when its
    signed volume is positive. Parts whose volume is negative are reversed (two corners
    swapped); open, non-manifold and inconsistently wound parts are left as they are,
    since for them inside and outside are undefined. Returns new int64 faces ``[F, 3]``
    in the input's order and indexing.
    """
    vertices, faces = _as_mesh(vertices, faces)
    if len(faces) == 0:
        return faces.copy(), 0
    merged_vertices, merged = merge_coincident(vertices, faces)
    proper = np.flatnonzero(_proper(merged))
    kept = merged[proper]  # (M, 3)
    if len(kept) == 0:
        return faces.copy(), 0
    edge_of, uses, direction = _half_edges(kept, len(merged_vertices))
    n_edges = len(uses)
    part = _edge_components(edge_of, n_edges)  # (M,)
    net = np.bincount(edge_of, weights=direction, minlength=n_edges)
    bad_edge = (uses != 2) | (net != 0)  # (E,)
    n_parts = int(part.max()) + 1
    open_part = np.bincount(np.repeat(part, 3), weights=bad_edge[edge_of], minlength=n_parts) > 0
    corners = merged_vertices[kept]  # (M, 3, 3)
    corners = corners - merged_vertices.mean(axis=0)  # fewer cancelled digits in the volume
    volume = np.einsum("ij,ij->i", corners[:, 0], np.cross(corners[:, 1], corners[:, 2]))  # 6x signed
    part_volume = np.bincount(part, weights=volume, minlength=n_parts)
    inverted = ~open_part & (part_volume < 0)
    out = faces.copy()
    flip = proper[inverted[part]]
    out[flip] = out[flip][:, [0, 2, 1]]
    return out, int(inverted.sum())
