"""The optional ``--repair`` step of ``mwl-data prepare`` (the counts that show a corpus's state
of repair in ``stats.json`` are ``mwl.topology.surface_report``'s). ``repair`` uses manifold3d where it provably helps: assets made
of several overlapping closed parts (a very common modelling habit) are unioned
into one watertight solid, removing the hidden interior faces that would waste
tokens; parts that are not closed manifolds are kept as they are.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components


def _components(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """Connected-component label per face (faces sharing a vertex are connected)."""
    # components of the bipartite face-vertex incidence graph, read off at the face nodes
    size = len(faces) + n_vertices
    rows = np.repeat(np.arange(len(faces)), 3)
    graph = coo_matrix((np.ones(len(rows)), (rows, len(faces) + faces.reshape(-1))), shape=(size, size))
    _, labels = connected_components(graph.tocsr(), directed=False)
    return np.unique(labels[: len(faces)], return_inverse=True)[1]


def _solid(mesh):
    """``mesh`` (a manifold3d ``Mesh``) as a solid, or None when it is not one (open, non-manifold).

    manifold3d 3.x returns a solid whose ``status()`` names the error; 4.x raises
    ``ManifoldError`` instead. Both mean: keep this part as it is.
    """
    import manifold3d

    raised_by_4x = getattr(manifold3d, "ManifoldError", ())  # an empty tuple catches nothing (3.x)
    try:
        solid = manifold3d.Manifold(mesh)
    except raised_by_4x:
        return None
    return solid if solid.status().name == "NoError" else None


def repair(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
    """Union overlapping closed parts with manifold3d; return (vertices, faces, changed).

    Vertices must already be merged (``geometry.clean``) so closed parts are
    recognised. A mesh with a single part, or fewer than two closed parts, is
    returned unchanged.
    """
    from manifold3d import Manifold, Mesh, OpType

    labels = _components(faces, len(vertices))
    if labels.max(initial=0) == 0:
        return vertices, faces, False
    solids, others = [], []
    for label in range(labels.max() + 1):
        part = faces[labels == label]
        used, local = np.unique(part, return_inverse=True)
        mesh = Mesh(
            vert_properties=vertices[used].astype(np.float32),
            tri_verts=local.reshape(-1, 3).astype(np.uint32),
        )
        solid = _solid(mesh)
        if solid is not None and not solid.is_empty() and solid.volume() > 0:
            solids.append(solid)
        else:
            others.append(part)
    if len(solids) < 2:
        return vertices, faces, False
    union = Manifold.batch_boolean(solids, OpType.Add).to_mesh()
    union_vertices = np.asarray(union.vert_properties, dtype=np.float64)[:, :3]
    pieces_v, pieces_f = [union_vertices], [np.asarray(union.tri_verts, dtype=np.int64)]
    offset = len(union_vertices)
    for part in others:
        used, local = np.unique(part, return_inverse=True)
        pieces_v.append(vertices[used])
        pieces_f.append(local.reshape(-1, 3) + offset)
        offset += len(used)
    return np.concatenate(pieces_v), np.concatenate(pieces_f), True
