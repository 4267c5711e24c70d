"""Patch traversal of a triangle mesh (paper §3.2, after BPT), shared by every patch scheme.

The traversal turns a cleaned, canonically ordered face list into one flat list
of vertex ids: ``PATCH`` (-1) opens a patch, the next id is its centre, the ids
after it are its ring. Consecutive ring vertices ``a, b`` around centre ``c``
stand for the face ``(c, a, b)`` in the mesh's winding; a pair that contains
``c`` itself stands for no face. Rules, in order:

1. Faces are visited in canonical order (``mwl.geometry.canonical_order``);
   the first unvisited face opens the next patch.
2. Its centre is one of that face's corners. Plain (BPT) rule: the corner with
   the most unvisited incident faces, ties to the lowest vertex id. ``improved``
   rule: the corner whose patch costs the fewest rows per face,
   ``(rows - faces) / (faces + 1)``, ties to more faces, then the lowest id.
3. The patch takes *every* unvisited face around the centre. Walking around
   the centre in winding order splits them into arcs (open chains: the fan
   ends at a boundary or an already visited face) or one full cycle (a closed
   fan).
4. A chain starts at its open end, so one chain costs one ring vertex more
   than it has faces; a cycle repeats its first vertex at the end (plain rule).
5. ``improved``: consecutive arcs are joined when the gap between them is one
   or two already visited faces: the ring walks through the gap, which
   re-emits those faces and the decoder drops them as duplicates; a gap of one
   face costs nothing, a gap of two one row. Arcs that cannot be joined are
   separated by the centre itself inside the ring (its pairs are degenerate,
   so they stand for no face): one row, against two for a new patch. Around
   a closed fan with gaps the ring starts after the widest gap.
6. Plain rule: every arc or cycle is a patch of its own, with the same centre.
7. Non-manifold centres (an edge with more than two faces, faces of opposite
   winding, several fans touching at the centre) are split greedily into
   directed trails; every face is still emitted, so the encoding stays
   lossless, only less compact.
8. ``improved``, implicit closing: the decoder closes the last segment
   ``s_1..s_k`` of a ring (after the last centre inside it, ``k >= 3``) with
   the face ``(c, s_k, s_1)`` when ``s_1`` is the segment's highest vertex in
   canonical (z, y, x) order. A closed fan is written starting at its highest
   vertex without the repeat (one row less) and placed last in its patch; an
   open last segment that happens to start at its highest vertex gets a
   trailing centre, unless the closing face is an already emitted face (the
   decoder then drops it as a duplicate).

The loop is pure Python over lists: per corner (a face's vertex) its face,
its opposite edge ``a -> b`` and the next and previous corner around the same
vertex; per vertex its unvisited face count. Everything around it is numpy.
"""

from __future__ import annotations

import numpy as np

PATCH = -1
_NON_MANIFOLD = -2  # a corner whose neighbour around its vertex is ambiguous


def _neighbour(keys: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """Index of ``queries`` in ``keys`` (-1 if absent, ``_NON_MANIFOLD`` if ambiguous)."""
    order = np.argsort(keys, kind="stable")
    sorted_keys = keys[order]
    lo = np.searchsorted(sorted_keys, queries, side="left")
    hi = np.searchsorted(sorted_keys, queries, side="right")
    found = order[np.minimum(lo, len(keys) - 1)]
    return np.where(hi - lo == 1, found, np.where(hi == lo, -1, _NON_MANIFOLD))


class _Corners:
    """Corner tables of a mesh: corner ``k = 3 f + j`` is vertex ``faces[f, j]`` of face ``f``.

    For the corner of ``c`` in face ``(c, a, b)`` (winding order), ``a[k] -> b[k]``
    is the opposite edge; ``next[k]`` is the corner of ``c`` in the face that
    follows around ``c`` (the one whose opposite edge starts at ``b[k]``),
    ``prev[k]`` the one before. ``start``/``ends``: corners per vertex (CSR).
    """

    def __init__(self, faces: np.ndarray, n_vertices: int) -> None:
        flat = faces.reshape(-1)
        a = np.roll(faces, -1, axis=1).reshape(-1)
        b = np.roll(faces, -2, axis=1).reshape(-1)
        n = np.int64(n_vertices)
        key_a, key_b = flat * n + a, flat * n + b
        if len(flat):
            self.next = _neighbour(key_a, key_b).tolist()
            self.prev = _neighbour(key_b, key_a).tolist()
        else:
            self.next = self.prev = []
        by_vertex = np.argsort(flat, kind="stable")
        offsets = np.zeros(n_vertices + 1, dtype=np.int64)
        np.cumsum(np.bincount(flat, minlength=n_vertices), out=offsets[1:])
        self.offsets = offsets.tolist()
        self.by_vertex = by_vertex.tolist()
        self.a = a.tolist()
        self.b = b.tolist()


def _trails(edges: list[tuple[int, int]]) -> list[list[int]]:
    """Cover a directed multigraph's edges with trails (rule 7).

    Walks start at vertices with more outgoing than incoming edges while there
    are any, then anywhere; each edge is used exactly once.
    """
    out: dict[int, list[int]] = {}
    surplus: dict[int, int] = {}
    for a, b in edges:
        out.setdefault(a, []).append(b)
        out.setdefault(b, [])
        surplus[a] = surplus.get(a, 0) + 1
        surplus[b] = surplus.get(b, 0) - 1
    starts = [v for v, s in surplus.items() for _ in range(max(s, 0))]
    trails = []
    for start in starts + [v for v in out for _ in out[v]]:
        if out[start]:
            trail = [start]
            x = start
            while out[x]:
                x = out[x].pop()
                trail.append(x)
            trails.append(trail)
    return trails


def traverse(faces: np.ndarray, n_vertices: int, improved: bool = True) -> list[int]:
    """Patch sequence of a cleaned, canonically ordered mesh as vertex ids with ``PATCH`` markers.

    ``faces``: int64 ``[F, 3]``, every vertex id in ``[0, n_vertices)``, no
    degenerate or duplicate faces. Returns ``[PATCH, centre, ring..., PATCH, ...]``.
    """
    faces = np.ascontiguousarray(faces, dtype=np.int64).reshape(-1, 3)
    corners = _Corners(faces, n_vertices)
    nxt, prv, ca, cb = corners.next, corners.prev, corners.a, corners.b
    offsets, by_vertex = corners.offsets, corners.by_vertex
    degree = np.bincount(faces.reshape(-1), minlength=n_vertices).tolist()
    unvisited = list(degree)
    flat = faces.reshape(-1).tolist()
    visited = bytearray(len(faces))

    def fan(k0: int) -> list[int] | None:
        """All corners around the vertex of corner ``k0`` in winding order; None if not one fan.

        The list starts at the fan's first corner (after a boundary), or at
        ``k0`` when the fan is closed; a closed fan is marked by a trailing -1.
        """
        k = k0
        closed = False
        while True:
            p = prv[k]
            if p == -1:
                break
            if p < 0:
                return None
            k = p
            if k == k0:
                closed = True
                break
        ring = [k]
        x = nxt[k]
        while x >= 0 and x != k:
            ring.append(x)
            x = nxt[x]
        if x == _NON_MANIFOLD or len(ring) != degree[flat[k0]]:
            return None
        if closed:
            ring.append(-1)
        return ring

    def general(centre: int) -> tuple[list[int], list[int]]:
        """Ring rows and faces of a non-manifold centre (rules 7 and 8)."""
        edges, taken, emitted = [], [], set()
        for i in range(offsets[centre], offsets[centre + 1]):
            k = by_vertex[i]
            if visited[k // 3]:
                emitted.add((ca[k], cb[k]))
            else:
                edges.append((ca[k], cb[k]))
                taken.append(k // 3)
        chains = _trails(edges)
        if not improved:
            return chains, taken
        closed = [c for c in chains if c[0] == c[-1]]
        if closed:
            chains.remove(closed[0])
            chains.append(closed[0])
        ring: list[int] = []
        for chain in chains[:-1]:
            ring += chain
            ring.append(centre)
        last = chains[-1]
        if last[0] == last[-1]:
            top = last.index(max(last))
            ring += last[top:-1] + last[:top]
        else:
            ring += last
            s, e = last[0], last[-1]
            if len(last) >= 3 and s == max(last) and (e, s) not in emitted and (s, e) not in emitted:
                ring.append(centre)
        return ring, taken

    def patch(centre: int, k0: int) -> tuple[list[int] | list[list[int]], list[int]]:
        """Ring rows (improved) or chains (plain) and the faces of the patch around ``centre``."""
        around = fan(k0)
        if around is None:
            return general(centre)
        closed = around[-1] == -1
        if closed:
            around.pop()
        # arcs of unvisited corners and the visited gaps between them, in winding order
        arcs: list[list[int]] = []
        gaps: list[int] = []
        run: list[int] = []
        gap = 0
        for k in around:
            if visited[k // 3]:
                if run:
                    arcs.append(run)
                    run = []
                gap += 1
            else:
                if not run:
                    gaps.append(gap)
                    gap = 0
                run.append(k)
        if run:
            arcs.append(run)
        taken = [k // 3 for arc in arcs for k in arc]
        if closed and gaps:
            if len(arcs) > 1 or gaps[0] or gap:
                # a cyclic fan: the gap before the first arc continues the trailing one
                gaps[0] += gap
                cut = max(range(len(arcs)), key=lambda i: gaps[i])
                arcs = arcs[cut:] + arcs[:cut]
                gaps = gaps[cut:] + gaps[:cut]
            else:  # every face around the centre is unvisited: a closed fan
                k = arcs[0][0]
                cycle = [ca[k]] + [cb[k] for k in arcs[0]]
                if not improved:
                    return [cycle], taken
                top = cycle.index(max(cycle))
                return cycle[top:-1] + cycle[:top], taken
        chains = [[ca[arc[0]]] + [cb[k] for k in arc] for arc in arcs]
        if not improved:
            return chains, taken
        ring = chains[0]
        segment = 0  # where the last segment starts in ring
        for i in range(1, len(chains)):
            g = gaps[i]
            if g <= 2:
                if g == 2:
                    ring.append(cb[nxt[arcs[i - 1][-1]]])
            else:
                ring.append(centre)
                segment = len(ring)
            ring += chains[i]
        last = ring[segment:]
        s = last[0]
        if len(last) >= 3 and s == max(last):
            after = nxt[arcs[-1][-1]]
            if after < 0 or not visited[after // 3] or cb[after] != s:
                ring.append(centre)
        return ring, taken

    out: list[int] = []
    for first in range(len(faces)):
        if visited[first]:
            continue
        k = 3 * first
        if improved:
            best = None
            for j in range(3):
                ring, taken = patch(flat[k + j], k + j)
                n = len(taken)
                score = ((len(ring) + 2 - n) / (n + 1), -n)
                if best is None or score < best[0]:
                    best = (score, flat[k + j], ring, taken)
            _, centre, ring, taken = best
            out.append(PATCH)
            out.append(centre)
            out += ring
        else:
            j = max(range(3), key=lambda j: (unvisited[flat[k + j]], -j))
            centre = flat[k + j]
            chains, taken = patch(centre, k + j)
            for chain in chains:
                out.append(PATCH)
                out.append(centre)
                out += chain
        for f in taken:
            visited[f] = 1
            unvisited[flat[3 * f]] -= 1
            unvisited[flat[3 * f + 1]] -= 1
            unvisited[flat[3 * f + 2]] -= 1
    return out
