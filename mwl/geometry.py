"""Geometry conventions shared by every part of mwl (docs/data.md).

One module owns normalisation, quantisation, cleaning and the canonical order so
that tokenizer, preprocessing, prediction and evaluation agree bit for bit.
Pure numpy: preprocessing workers never import torch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DEFAULT_RESOLUTION = 128


@dataclass(frozen=True)
class Normalization:
    """The similarity that maps a mesh into the cube [-0.5, 0.5]^3.

    ``normalized = (original - center) / scale``; ``invert`` maps back, so
    outputs can be written in the input's own frame.
    """

    center: tuple[float, float, float]
    scale: float

    def apply(self, vertices: np.ndarray) -> np.ndarray:
        return (np.asarray(vertices, dtype=np.float64) - np.asarray(self.center)) / self.scale

    def invert(self, vertices: np.ndarray) -> np.ndarray:
        return np.asarray(vertices, dtype=np.float64) * self.scale + np.asarray(self.center)


def validate_mesh(
    vertices: np.ndarray, faces: np.ndarray, name: str = "mesh"
) -> tuple[np.ndarray, np.ndarray]:
    """Check array shapes, finiteness and face indices; return (vertices, int64 faces).

    Raises ``ValueError`` naming ``name`` and what is wrong, so batch tools can
    report the file and the reason.
    """
    vertices = np.asarray(vertices)
    faces = np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"{name}: vertices must have shape (V, 3), got {vertices.shape}")
    if faces.size == 0 and faces.ndim < 2:
        faces = faces.reshape(0, 3)
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"{name}: faces must have shape (F, 3), got {faces.shape}")
    if not (np.issubdtype(vertices.dtype, np.integer) or np.issubdtype(vertices.dtype, np.floating)):
        raise ValueError(f"{name}: vertices must be numeric, got dtype {vertices.dtype}")
    if np.issubdtype(vertices.dtype, np.floating) and not np.isfinite(vertices).all():
        bad = int((~np.isfinite(vertices)).any(axis=1).sum())
        raise ValueError(f"{name}: {bad} vertices have NaN or infinite coordinates")
    if np.issubdtype(faces.dtype, np.floating):
        if not np.isfinite(faces).all() or not np.array_equal(faces, np.round(faces)):
            raise ValueError(f"{name}: face indices must be integers")
    elif not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(f"{name}: face indices must be integers, got dtype {faces.dtype}")
    faces = faces.astype(np.int64)
    if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise ValueError(
            f"{name}: face indices must lie in [0, {len(vertices)}), got range [{faces.min()}, {faces.max()}]"
        )
    return vertices, faces


def normalization_of(vertices: np.ndarray, faces: np.ndarray | None = None) -> Normalization:
    """Bounding-box center to 0 and longest side to 1, over referenced vertices only."""
    vertices = np.asarray(vertices, dtype=np.float64)
    used = vertices if faces is None or len(faces) == 0 else vertices[_referenced(faces, len(vertices))]
    if len(used) == 0:
        raise ValueError("cannot normalise a mesh without vertices")
    lo, hi = used.min(axis=0), used.max(axis=0)
    with np.errstate(over="ignore"):
        extent = float((hi - lo).max())
    if not np.isfinite(extent):
        largest = float(np.abs(used).max())
        raise ValueError(
            f"coordinates too large: the bounding box overflows float64 (|coordinate| up to {largest:.3g})"
        )
    if extent <= 0:
        raise ValueError("cannot normalise a mesh whose bounding box has zero extent")
    center = (lo + hi) / 2
    return Normalization(center=tuple(float(c) for c in center), scale=extent)


def normalize(vertices: np.ndarray, faces: np.ndarray | None = None) -> tuple[np.ndarray, Normalization]:
    """Map a mesh into [-0.5, 0.5]^3 (docs/data.md); return the vertices and the transform."""
    transform = normalization_of(vertices, faces)
    return transform.apply(vertices), transform


def quantize(vertices: np.ndarray, resolution: int = DEFAULT_RESOLUTION) -> np.ndarray:
    """Cell index per coordinate: ``clip(floor((x + 0.5) R), 0, R - 1)`` as int64."""
    cells = np.floor((np.asarray(vertices, dtype=np.float64) + 0.5) * resolution)
    return np.clip(cells, 0, resolution - 1).astype(np.int64)


def dequantize(cells: np.ndarray, resolution: int = DEFAULT_RESOLUTION) -> np.ndarray:
    """Cell centers in [-0.5, 0.5]: ``(q + 0.5) / R - 0.5``."""
    return (np.asarray(cells, dtype=np.float64) + 0.5) / resolution - 0.5


def clean(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge equal vertices, drop collapsed and duplicate faces, drop unreferenced vertices.

    Two faces are duplicates when they use the same vertex set (a flipped copy
    included); the first one is kept. Face order and winding are otherwise kept.
    """
    vertices, faces = validate_mesh(vertices, faces)
    if len(faces) == 0:
        return vertices[:0], faces
    unique_vertices, inverse = _unique_rows(vertices)
    faces = inverse[faces]
    collapsed = (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 0] == faces[:, 2])
    faces = faces[~collapsed]
    if len(faces):
        faces = faces[np.sort(_first_of_each(_sorted_rows(faces), len(unique_vertices)))]
    used = _referenced(faces, len(unique_vertices))  # np.unique(faces, return_inverse=True), without a sort
    return unique_vertices[used], (np.cumsum(used, dtype=np.int64) - 1)[faces]


def _referenced(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """Mask ``bool [n_vertices]`` of the vertices ``faces`` uses (``np.unique(faces)`` as a mask)."""
    used = np.zeros(n_vertices, dtype=bool)
    used[faces] = True
    return used


def _sorted_rows(faces: np.ndarray) -> np.ndarray:
    """``np.sort(faces, axis=1)`` of int ``[F, 3]`` rows, by min/max (a row-wise sort is a call per row)."""
    a, b, c = faces[:, 0], faces[:, 1], faces[:, 2]
    low, high = np.minimum(np.minimum(a, b), c), np.maximum(np.maximum(a, b), c)
    return np.stack([low, a + b + c - low - high, high], axis=1)


def _face_keys(faces: np.ndarray, n_vertices: int) -> np.ndarray | None:
    """Linearised int64 key per face row, ordered like the rows (lexicographically); None on overflow.

    Sorting one int64 key is several times faster than ``np.unique(axis=0)``
    or a three-key ``np.lexsort`` on large meshes.
    """
    n = np.int64(max(n_vertices, 1))
    if float(n) ** 3 >= 2.0**62:
        return None
    return (faces[:, 0] * n + faces[:, 1]) * n + faces[:, 2]


def sort_with_order(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``keys[order]`` and ``order = np.argsort(keys, kind="stable")`` of int ``keys``.

    Where ``key * 2^b + index`` (``2^b >= n``) fits int64 (keys >= 0), one plain ``np.sort``
    of those distinct values gives the same order (equal keys by index, as the stable sort
    keeps them), and numpy's vectorised sort is several times faster than its stable one.
    """
    keys = np.asarray(keys)
    n = len(keys)
    if n and np.issubdtype(keys.dtype, np.integer):
        low, high, bits = int(keys.min()), int(keys.max()), n.bit_length()
        if low >= 0 and (high + 1) << bits <= 2**63:
            composite = np.left_shift(keys, bits, dtype=np.int64)
            composite |= np.arange(n, dtype=np.int64)
            composite.sort()
            return composite >> bits, composite & ((1 << bits) - 1)
    order = np.argsort(keys, kind="stable")
    return keys[order], order


def unique_with_inverse(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``np.unique(keys, return_index=True, return_inverse=True)`` of 1-D int ``keys`` (first occurrences)."""
    sorted_keys, order = sort_with_order(keys)
    new = np.empty(len(keys), dtype=bool)
    new[:1] = True
    np.not_equal(sorted_keys[1:], sorted_keys[:-1], out=new[1:])
    starts = np.flatnonzero(new)
    inverse = np.empty(len(keys), dtype=np.intp)
    inverse[order] = np.cumsum(new) - 1
    return sorted_keys[starts], order[starts], inverse


def _first_of_each(rows: np.ndarray, n_vertices: int) -> np.ndarray:
    """Index of the first occurrence of every distinct row of int ``rows`` (entries in ``[0, n_vertices)``)."""
    keys = _face_keys(rows, n_vertices)
    if keys is None:
        return np.unique(rows, axis=0, return_index=True)[1]
    return unique_with_inverse(keys)[1]


def _unique_rows(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(vertices, axis=0, return_inverse=True)``, via 1-D keys for integer grids.

    Row-wise unique is the hot spot of quantised cleaning; linearised int64 keys
    sort in the same (x, y, z) lexicographic order several times faster.
    """
    if np.issubdtype(vertices.dtype, np.integer) and len(vertices):
        low = vertices.min(axis=0)
        span = vertices.max(axis=0).astype(np.int64) - low + 1
        if float(np.prod(span.astype(np.float64))) < 2.0**62:
            shifted = vertices.astype(np.int64) - low
            keys = (shifted[:, 0] * span[1] + shifted[:, 1]) * span[2] + shifted[:, 2]
            _, first, inverse = unique_with_inverse(keys)
            return vertices[first], inverse
    unique_vertices, inverse = np.unique(vertices, axis=0, return_inverse=True)
    return unique_vertices, inverse.reshape(-1)


def canonical_order(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sort vertices by (z, y, x), rotate faces to start at their lowest index, sort faces.

    Winding is kept. Assumes a cleaned mesh (no unreferenced vertices needed,
    but allowed).
    """
    vertices = np.asarray(vertices)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    order = _zyx_order(vertices)
    rank = np.empty(len(order), dtype=np.int64)
    rank[order] = np.arange(len(order))
    return vertices[order], canonical_faces(rank[faces], len(order))


def canonical_faces(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """The face half of :func:`canonical_order`, for vertices already in canonical order:
    each face rotated to start at its lowest index (winding kept), rows sorted."""
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    rotated = faces.reshape(-1)[np.arange(0, faces.size, 3)[:, None] + _ROTATIONS[faces.argmin(axis=1)]]
    keys = _face_keys(rotated, n_vertices)
    if keys is None:
        return rotated[np.lexsort((rotated[:, 2], rotated[:, 1], rotated[:, 0]))]
    return rotated[sort_with_order(keys)[1]]  # stable, like lexsort


_ROTATIONS = np.array([[0, 1, 2], [1, 2, 0], [2, 0, 1]])


def _zyx_order(vertices: np.ndarray) -> np.ndarray:
    """``np.lexsort((x, y, z))``; one stable argsort of a linearised key for integer grids."""
    if np.issubdtype(vertices.dtype, np.integer) and len(vertices):
        low = vertices.min(axis=0).astype(np.int64)
        span = vertices.max(axis=0).astype(np.int64) - low + 1
        if float(np.prod(span.astype(np.float64))) < 2.0**62:
            shifted = vertices.astype(np.int64) - low
            return sort_with_order((shifted[:, 2] * span[1] + shifted[:, 1]) * span[0] + shifted[:, 0])[1]
    return np.lexsort((vertices[:, 0], vertices[:, 1], vertices[:, 2]))


def quantize_mesh(
    vertices: np.ndarray,
    faces: np.ndarray,
    resolution: int = DEFAULT_RESOLUTION,
    normalized: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Normalise (unless ``normalized``), quantise, clean and order a mesh.

    Returns int64 grid coordinates ``[V, 3]`` in ``[0, resolution)`` and faces
    ``[F, 3]`` in the canonical order: the exact mesh every tokenizer encodes.
    """
    vertices, faces = validate_mesh(vertices, faces)
    if np.issubdtype(vertices.dtype, np.integer):
        cells = vertices.astype(np.int64)
        if cells.size and (cells.min() < 0 or cells.max() >= resolution):
            raise ValueError(
                f"integer vertices must lie in [0, {resolution}), got [{cells.min()}, {cells.max()}]"
            )
    if len(faces) == 0:
        return np.zeros((0, 3), dtype=np.int64), faces
    if not np.issubdtype(vertices.dtype, np.integer):
        if not normalized:
            vertices, _ = normalize(vertices, faces)
        cells = quantize(vertices, resolution)
    return _clean_canonical(cells, faces)


def _clean_canonical(cells: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``canonical_order(*clean(cells, faces))`` for int64 cells ``[V, 3]`` and valid faces, with one
    vertex sort instead of two.

    The distinct cells are numbered in (z, y, x) order at once (``clean`` numbers them in
    (x, y, z) order and ``canonical_order`` renumbers them); collapsed and duplicate faces go
    as in ``clean`` (the first of each vertex set is kept, and which one is first does not
    depend on the numbering), and the canonical sort fixes the face order, so the kept faces'
    order in between does not matter. Falls back to the two steps where the keys could overflow.
    """
    low = cells.min(axis=0)
    span = cells.max(axis=0) - low + 1
    if float(np.prod(span.astype(np.float64))) >= 2.0**62:
        return canonical_order(*clean(cells, faces))
    shifted = cells - low
    keys, _, inverse = unique_with_inverse(
        (shifted[:, 2] * span[1] + shifted[:, 1]) * span[0] + shifted[:, 0]
    )
    faces = inverse[faces]
    collapsed = (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 0] == faces[:, 2])
    faces = faces[~collapsed]
    if len(faces):
        faces = faces[_first_of_each(_sorted_rows(faces), len(keys))]
    used = _referenced(faces, len(keys))
    keys = keys[used]
    x, rest = keys % span[0], keys // span[0]
    unique = np.stack([x, rest % span[1], rest // span[1]], axis=1) + low
    return unique, canonical_faces((np.cumsum(used, dtype=np.int64) - 1)[faces], len(unique))


ORIENT_NEIGHBOURS = 8  # condition points whose mean normal is the surface normal at a point


def surface_normals(tree, normals: np.ndarray, query: np.ndarray, k: int = ORIENT_NEIGHBOURS) -> np.ndarray:
    """The input surface's normal ``[N, 3]`` at each query point ``[N, 3]``: the mean of the unit
    normals ``[P, 3]`` of the ``k`` condition points nearest to it (``tree``: a scipy
    ``cKDTree`` of those points). Not renormalised: only its direction's sign is used, and
    the mean of opposed normals (a thin part's two sides) rightly comes out short. Its torch
    twin for generation on an accelerator, ``mwl.model.guards.nearest_normals``, is the same
    rule to the last bit (tested)."""
    k = min(k, len(normals))
    nearest = tree.query(np.asarray(query, dtype=np.float64), k=k)[1].reshape(len(query), k)  # (N, k)
    return np.asarray(normals)[nearest].mean(axis=1)


def rewind_faces(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, int]:
    """``faces`` with each face whose normal opposes the input surface's normal at its centroid
    flipped (two of its corners swapped), and how many were flipped.

    ``vertices`` ``[V, 3]`` and ``points`` ``[P, 6]`` (xyz and unit normals, the condition's
    points) in one frame; a face ``(a, b, c)`` faces along ``(b - a) x (c - a)``. Degenerate
    faces, and faces where the surface normal vanishes, are kept as they are. The winding a
    model chooses is only as good as its last row: faces closed implicitly or where no allowed
    cell faced right come out flipped, and a renderer culls or shades them as holes."""
    from scipy.spatial import cKDTree

    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(faces) == 0 or len(points) == 0:
        return faces, 0
    corners = np.asarray(vertices, dtype=np.float64)[faces]  # (F, 3, 3)
    normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])  # (F, 3)
    surface = surface_normals(cKDTree(points[:, :3]), points[:, 3:], corners.mean(axis=1))  # (F, 3)
    flip = (normal * surface).sum(axis=1) < 0
    rewound = faces.copy()
    rewound[flip] = faces[flip][:, [0, 2, 1]]
    return rewound, int(flip.sum())


def snap_to_surface(vertices: np.ndarray, surface: np.ndarray, reach: float) -> tuple[np.ndarray, int]:
    """``vertices`` ``[V, 3]`` with each one that lies within ``reach`` of a surface sample moved
    onto the nearest one (``surface``: ``[N, 3]`` dense samples of the input surface, or a point
    cloud's own points, in the vertices' frame), and how many moved.

    A generated vertex is a grid cell's center, up to half a cell's diagonal off the surface it
    stands for, which tilts the faces around it; moving it onto the input surface removes that
    quantisation error while keeping the connectivity the model chose."""
    from scipy.spatial import cKDTree

    vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    if len(vertices) == 0 or len(surface) == 0:
        return vertices, 0
    distance, nearest = cKDTree(surface).query(vertices, k=1)  # (V,), (V,)
    move = distance <= reach
    snapped = vertices.copy()
    snapped[move] = np.asarray(surface, dtype=np.float64)[nearest[move]]
    return snapped, int(move.sum())
