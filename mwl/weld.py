"""Weld: stitch a decoded mesh's open seams by merging boundary vertices a grid cell apart.

The learning model writes a mesh as patches that often fail to stitch: where a patch should
reuse a vertex its neighbour already placed, the model writes a new vertex one cell away, so
both patches keep an open edge side by side and the mesh has holes along every seam. The weld
is a decoding aid (ours; the MeshWeaver paper never merges vertices after decoding) that
merges such near-duplicate vertices on the integer grid, before the cells are dequantised.

The rule (:func:`weld_cells`, ``rule="edges"``), exactly:

1. A boundary edge is an undirected edge used by exactly one face; its two vertices are the
   only candidates.
2. Two boundary edges ``(x, y)`` and ``(p, q)`` form a candidate pair when their ends can be
   matched, ``x`` with ``p`` and ``y`` with ``q`` (or ``x`` with ``q`` and ``y`` with ``p``),
   so that each matched pair is one vertex already, or two vertices within ``reach`` cells in
   Chebyshev distance (``max |dq|``; :class:`scipy.spatial.cKDTree` with ``p=inf`` on the
   integer cells) that no face edge joins. A vertex both edges share must match itself. Of
   the two matchings the nearer is taken (sum of squared distances in cells).
3. Pairs are tried greedily, nearest first: by that sum, then by the two edges' order in
   ``np.unique`` of the sorted edges, so the result is deterministic.
4. A pair is stitched, both merges at once (union-find; undone together if the second is
   refused), when at its turn both edges are still boundary edges and distinct, and each
   merge is allowed: the two vertices' current cells lie within ``reach`` (a chain of merges
   may not drift), no edge joins them (merging would collapse faces), both still lie on a
   boundary edge, and (``manifold``) no edge would be used by more than two faces (faces
   dropped as duplicates counted out). A stitched pair makes the two edges one interior edge:
   each stitch closes a piece of a seam, where a merge of two lone vertices would only pinch
   two patches together at a point.
5. The merged vertex keeps the cell of the lower index. ``MeshTokenizer.decode`` numbers
   vertices in the canonical (z, y, x) order of their cells, not in the order they were
   written, so this is a fixed, deterministic choice, not the vertex the model wrote first.
6. Faces that became duplicates (the vertex set of an earlier face) are dropped; the others
   keep their order and winding. The merged-away vertices are removed (every other vertex
   keeps its relative order, used or not), so ``len(cells) - len(welded)`` is the count.

``rule="vertices"`` is the plainer rule measured beside it: candidate pairs are single boundary
vertices within ``reach`` that no edge joins, tried by squared distance then index, each merged
under the same checks. It merges more vertices but closes fewer edges (docs/model.md).

Pure numpy and scipy; the stitch loop runs in Python over the candidate pairs (hundreds for a
1,000-face output of the 32^3 model: milliseconds).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from scipy.spatial import cKDTree

from mwl.topology import edge_uses

_EDGES = ((0, 1), (1, 2), (2, 0))


def _key(a: int, b: int) -> tuple[int, int]:
    return (a, b) if a < b else (b, a)


class _Welder:
    """The live state of one weld: faces, each vertex's faces, each edge's face count, union-find."""

    def __init__(self, cells: np.ndarray, faces: np.ndarray, reach: int, manifold: bool) -> None:
        self.cells, self.reach, self.manifold = cells, reach, manifold
        self.faces = faces.tolist()
        self.alive = [True] * len(faces)
        self.vertex_faces: dict[int, set[int]] = {}
        self.edge_count: dict[tuple[int, int], int] = {}
        for f, row in enumerate(self.faces):
            for v in row:
                self.vertex_faces.setdefault(v, set()).add(f)
            for i, j in _EDGES:
                key = _key(row[i], row[j])
                self.edge_count[key] = self.edge_count.get(key, 0) + 1
        self.parent = list(range(len(cells)))
        self.merged = 0

    def find(self, v: int) -> int:
        while self.parent[v] != v:
            v = self.parent[v]
        return v

    def count(self, a: int, b: int) -> int:
        return self.edge_count.get(_key(a, b), 0)

    def on_boundary(self, v: int) -> bool:
        return any(
            u != v and self.count(u, v) == 1 for f in self.vertex_faces.get(v, ()) for u in self.faces[f]
        )

    def merge(self, a: int, b: int) -> list | None:
        """Merge the groups of ``a`` and ``b`` if allowed; an undo log, or None when refused."""
        keep, gone = sorted((self.find(a), self.find(b)))
        if keep == gone:
            return []
        if not self._may_join(keep, gone):
            return None
        dropped, moved, delta = self._plan(keep, gone)
        if self.manifold and any(self.edge_count.get(k, 0) + d > 2 for k, d in delta.items() if d > 0):
            return None
        log = [("edges", {k: self.edge_count.get(k, 0) for k in delta})]
        for key, d in delta.items():
            value = self.edge_count.get(key, 0) + d
            if value:
                self.edge_count[key] = value
            else:
                self.edge_count.pop(key, None)
        for f in dropped:
            self.alive[f] = False
            for u in self.faces[f]:
                self.vertex_faces[u].discard(f)
        for f, new in moved:
            self.faces[f] = new
            self.vertex_faces.setdefault(keep, set()).add(f)
        log.append(("merge", keep, gone, dropped, moved, self.vertex_faces.pop(gone, set())))
        self.parent[gone] = keep
        self.merged += 1
        return log

    def _may_join(self, keep: int, gone: int) -> bool:
        """Two group roots may merge when within ``reach`` cells, joined by no edge, both on a boundary."""
        if np.abs(self.cells[keep] - self.cells[gone]).max() > self.reach or self.count(keep, gone):
            return False
        return self.on_boundary(keep) and self.on_boundary(gone)

    def _plan(self, keep: int, gone: int) -> tuple[list[int], list[tuple[int, list[int]]], dict]:
        """What merging ``gone`` into ``keep`` does: the faces dropped (they would repeat a face of
        ``keep``), the faces moved with their new rows, and each edge's change of face count."""
        kept = {tuple(sorted(self.faces[f])) for f in self.vertex_faces.get(keep, ())}
        delta: dict[tuple[int, int], int] = {}
        dropped, moved = [], []
        for f in sorted(self.vertex_faces.get(gone, ())):
            row = self.faces[f]
            new = [keep if u == gone else u for u in row]
            for i, j in _EDGES:
                key = _key(row[i], row[j])
                delta[key] = delta.get(key, 0) - 1
            if tuple(sorted(new)) in kept:  # the same vertex set as a face of keep: dropped
                dropped.append(f)
                continue
            moved.append((f, new))
            for i, j in _EDGES:
                key = _key(new[i], new[j])
                delta[key] = delta.get(key, 0) + 1
        return dropped, moved, delta

    def undo(self, log: list) -> None:
        for entry in reversed(log):
            if entry[0] == "edges":
                for key, value in entry[1].items():
                    if value:
                        self.edge_count[key] = value
                    else:
                        self.edge_count.pop(key, None)
                continue
            _, keep, gone, dropped, moved, faces_of_gone = entry
            self.parent[gone] = gone
            self.merged -= 1
            self.vertex_faces[gone] = faces_of_gone
            for f, _ in moved:
                self.faces[f] = [gone if u == keep else u for u in self.faces[f]]
                self.vertex_faces[keep].discard(f)
            for f in dropped:
                self.alive[f] = True
                for u in self.faces[f]:
                    self.vertex_faces[u].add(f)

    def result(self) -> tuple[np.ndarray, np.ndarray, int]:
        faces = np.asarray(self.faces, dtype=np.int64).reshape(-1, 3)[np.asarray(self.alive, dtype=bool)]
        survivors = np.asarray(self.parent) == np.arange(len(self.cells))  # each group's lowest index
        remap = np.cumsum(survivors) - 1
        faces = remap[faces]
        # Safety net (merges never collapse a face and drop duplicates): no repeated vertex,
        # no repeated vertex set, the first copy kept.
        ok = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
        faces = faces[ok]
        _, first = np.unique(np.sort(faces, axis=1), axis=0, return_index=True)
        return self.cells[survivors], faces[np.sort(first)], self.merged


def _near_pairs(cells: np.ndarray, vertices: np.ndarray, edges: np.ndarray, reach: int) -> np.ndarray:
    """Pairs ``[M, 2]`` (lower index first) of ``vertices`` within ``reach`` cells that no edge joins."""
    if len(vertices) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    local = cKDTree(cells[vertices]).query_pairs(reach + 1e-6, p=np.inf, output_type="ndarray")
    pairs = np.sort(vertices[local.reshape(-1, 2)], axis=1)
    n = len(cells)
    return pairs[~np.isin(pairs[:, 0] * n + pairs[:, 1], edges[:, 0] * n + edges[:, 1])]


def _edge_pairs(cells: np.ndarray, boundary: np.ndarray, near: np.ndarray) -> list[tuple]:
    """Candidate boundary-edge pairs, nearest first: ``(cost, k, m, (x, p), (y, q))``."""
    partners: dict[int, set[int]] = {}
    for a, b in near.tolist():
        partners.setdefault(a, {a}).add(b)
        partners.setdefault(b, {b}).add(a)
    incident: dict[int, list[int]] = {}
    rows = boundary.tolist()
    for k, (x, y) in enumerate(rows):
        incident.setdefault(x, []).append(k)
        incident.setdefault(y, []).append(k)

    def d2(a: int, b: int) -> int:
        return int(((cells[a] - cells[b]) ** 2).sum())

    out = []
    for k, (x, y) in enumerate(rows):
        px, py = partners.get(x, {x}), partners.get(y, {y})
        others = {m for v in px for m in incident.get(v, ()) if m > k}
        for m in sorted(others):
            p, q = rows[m]
            best = None
            for (a1, b1), (a2, b2) in (((x, p), (y, q)), ((x, q), (y, p))):
                if (a1 in (p, q) and a1 != b1) or (a2 in (p, q) and a2 != b2):
                    continue  # a shared vertex must match itself
                if b1 in px and b2 in py:  # a1 is x, a2 is y
                    cost = d2(a1, b1) + d2(a2, b2)
                    if best is None or cost < best[0]:
                        best = (cost, k, m, (a1, b1), (a2, b2))
            if best is not None:
                out.append(best)
    out.sort(key=lambda t: t[:3])
    return out


def weld_cells(
    cells: np.ndarray,
    faces: np.ndarray,
    reach: int = 1,
    *,
    rule: Literal["edges", "vertices"] = "edges",
    manifold: bool = True,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Merge boundary vertices within ``reach`` grid cells of each other (the module's rule).

    Args:
        cells: Integer grid cells of the vertices ``[V, 3]`` (``MeshTokenizer.decode``).
        faces: Vertex indices ``[F, 3]``.
        reach: Largest Chebyshev distance in cells of a merged pair (0: no weld).
        rule: ``edges`` (stitch boundary edges pairwise; the default) or ``vertices`` (merge
            single boundary vertices; measured, not used by the writer).
        manifold: Refuse a merge that would make an edge used by more than two faces.

    Returns:
        The welded cells ``[V - n, 3]``, the faces re-indexed ``[F', 3]`` (``F' <= F``), and
        ``n``, how many vertices were merged into another.
    """
    cells = np.asarray(cells, dtype=np.int64).reshape(-1, 3)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if reach < 0:
        raise ValueError(f"reach must be at least 0, got {reach}")
    if rule not in ("edges", "vertices"):
        raise ValueError(f"rule must be 'edges' or 'vertices', got {rule!r}")
    if reach == 0 or len(faces) == 0:
        return cells.copy(), faces.copy(), 0
    unique, counts = edge_uses(faces)
    boundary = unique[counts == 1]  # (B, 2), sorted rows in sorted order
    near = _near_pairs(cells, np.unique(boundary), unique, reach)
    if len(near) == 0:
        return cells.copy(), faces.copy(), 0
    welder = _Welder(cells, faces, reach, manifold)
    if rule == "vertices":
        d2 = ((cells[near[:, 0]] - cells[near[:, 1]]) ** 2).sum(axis=1)
        for a, b in near[np.lexsort((near[:, 1], near[:, 0], d2))].tolist():
            welder.merge(a, b)
        return welder.result()
    for _, _, _, (x, p), (y, q) in _edge_pairs(cells, boundary, near):
        ends = (welder.find(x), welder.find(y)), (welder.find(p), welder.find(q))
        if _key(*ends[0]) == _key(*ends[1]) or welder.count(*ends[0]) != 1 or welder.count(*ends[1]) != 1:
            continue
        first = welder.merge(x, p)
        if first is None:
            continue
        second = welder.merge(y, q)
        if second is None:
            welder.undo(first)
    return welder.result()
