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
   fan). A vertex where several open fans meet (a "bowtie") is walked fan by
   fan; arcs of different fans are never joined (rule 5).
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
7. Centres on a non-manifold edge (three or more faces, or two of opposite
   winding), or with a closed fan beside other fans, have their link (the
   directed opposite edges) split greedily into trails, cycles last; every
   face is still emitted, so the encoding stays lossless, only less compact.
8. ``improved``, implicit closing: the decoder closes the last segment
   ``s_1..s_k`` of a ring (after the last centre inside it, ``k >= 3``) with
   the face ``(c, s_k, s_1)`` when ``s_1`` is the segment's highest vertex in
   canonical (z, y, x) order. A closed fan is written starting at its highest
   vertex without the repeat (one row less) and placed last in its patch; an
   open last segment that happens to start at its highest vertex gets a
   trailing centre, unless the closing face is an already emitted face (the
   decoder then drops it as a duplicate).

The loop is pure Python over lists: per vertex its corners (a face's vertex)
in fan order with their face and opposite edge ``a -> b`` (found with numpy:
half-edge twins by one sort, fan order by list ranking), its unvisited face
count; per face a visited flag.
"""

from __future__ import annotations

import numpy as np

PATCH = -1
NON_MANIFOLD = -2  # the twin of a half-edge on a non-manifold edge


def _twins(tail: np.ndarray, head: np.ndarray, n_vertices: int) -> np.ndarray:
    """Twin of every half-edge ``tail -> head``; -1 on a boundary, ``NON_MANIFOLD`` otherwise.

    An edge is manifold when exactly two half-edges use it, in opposite
    directions; one sort of the undirected edge keys finds them. Three or more
    faces on an edge, or two of opposite winding, make it non-manifold.
    """
    key = np.minimum(tail, head) * np.int64(n_vertices) + np.maximum(tail, head)
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    new = np.ones(len(key), dtype=bool)
    new[1:] = sorted_key[1:] != sorted_key[:-1]
    group = np.cumsum(new) - 1
    count = np.bincount(group)[group]  # half-edges on this edge, per sorted position
    first = np.flatnonzero(new & (count == 2))
    h0, h1 = order[first], order[first + 1]
    opposite = tail[h0] != tail[h1]
    result = np.empty(len(key), dtype=np.int64)
    result[order] = np.where(count == 1, -1, NON_MANIFOLD)
    result[h0[opposite]] = h1[opposite]
    result[h1[opposite]] = h0[opposite]
    return result


def _fan_order(vertex: np.ndarray, end: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """``np.lexsort((-dist, end, vertex))``: corners by vertex, fan (its end corner), then fan order.

    One stable argsort of a linearised int64 key gives the same permutation
    several times faster; the three-key lexsort stays for keys that would overflow.
    """
    n_corners = np.int64(len(vertex))
    top = np.int64(dist.max(initial=0))
    if float(vertex.max(initial=0) + 1) * float(n_corners) * float(top + 1) >= 2.0**62:
        return np.lexsort((-dist, end, vertex))
    return np.argsort((vertex * n_corners + end) * (top + 1) + (top - dist), kind="stable")


class _Fans:
    """Corners (a face's vertex) grouped by vertex, fan by fan, in winding order around it.

    Corner ``k = 3 f + j`` is vertex ``faces[f, j]``; for the corner of ``c`` in
    face ``(c, a, b)`` the opposite edge is ``a -> b`` and the next face around
    ``c`` is the one across the manifold edge ``c - b``. Per vertex ``v``, the
    positions ``offsets[v]:offsets[v + 1]`` hold its corners' face, ``a`` and
    ``b``: one closed fan (``closed[v]``), or one or more open fans, each from
    its first face after a boundary to its last (``fans[v]``: where each starts,
    for vertices with more than one). ``manifold[v]`` is False when the corners
    form no such structure (a closed fan beside others; rule 7). Built with
    vectorised list ranking (pointer doubling), so Python never walks a fan.
    """

    def __init__(self, faces: np.ndarray, n_vertices: int) -> None:
        vertex = faces.reshape(-1)
        n_corners = len(vertex)
        corner = np.arange(n_corners)
        a = np.roll(faces, -1, axis=1).reshape(-1)
        b = np.roll(faces, -2, axis=1).reshape(-1)
        degree = np.bincount(vertex, minlength=n_vertices)
        # half-edge h = 3 f + j runs faces[f, j] -> faces[f, j + 1]; its twin runs back
        twin = _twins(vertex, a, n_vertices)
        # next face around c: across c's incoming edge b -> c (half-edge 3 f + j + 2); the twin
        # starts at c. Previous face: across c's outgoing edge; c is the twin's second corner.
        succ = twin[corner - corner % 3 + (corner + 2) % 3]
        prv = np.where(twin >= 0, twin - twin % 3 + (twin + 1) % 3, twin)
        bad = np.zeros(n_vertices, dtype=bool)
        bad[vertex[(succ == NON_MANIFOLD) | (prv == NON_MANIFOLD)]] = True  # rule 7
        succ[succ < 0] = -1
        opens = prv < 0
        starts = np.bincount(vertex[opens], minlength=n_vertices)
        closed = (starts == 0) & (degree > 0)
        head = np.full(n_vertices, n_corners, dtype=np.int64)
        head[vertex[::-1]] = corner[::-1]  # the lowest corner of each vertex (last write wins)
        succ[closed[vertex] & (succ == head[vertex])] = -1  # open each closed fan at its lowest corner
        # list ranking: hops to the last corner of the fan (dist) and that corner (end)
        dist = (succ >= 0).astype(np.int64)
        end = np.where(succ >= 0, succ, corner)
        ptr = succ.copy()
        for _ in range(int(degree.max(initial=0)).bit_length() + 1):
            live = np.flatnonzero(ptr >= 0)
            if not len(live):
                break
            step = ptr[live]
            dist[live] += dist[step]
            end[live] = end[step]
            ptr[live] = ptr[step]
        bad[vertex[ptr >= 0]] = True  # a cycle beside other fans never reaches an end
        order = _fan_order(vertex, end, dist)
        offsets = np.zeros(n_vertices + 1, dtype=np.int64)
        np.cumsum(degree, out=offsets[1:])
        self.offsets = offsets.tolist()
        self.face = (order // 3).tolist()
        self.a = a[order].tolist()
        self.b = b[order].tolist()
        self.manifold = (~bad).tolist()
        self.closed = (closed & ~bad).tolist()
        position = np.flatnonzero(opens[order] & (starts > 1)[vertex[order]])
        self.fans: dict[int, list[int]] = {}
        owner = vertex[order][position]
        for v, p in zip(owner.tolist(), (position - offsets[owner]).tolist(), strict=True):
            self.fans.setdefault(v, []).append(p)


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
    fans = _Fans(faces, n_vertices)
    offsets, fan_face, fan_a, fan_b = fans.offsets, fans.face, fans.a, fans.b
    manifold, closed_fan, fans_of = fans.manifold, fans.closed, fans.fans
    degree = np.bincount(faces.reshape(-1), minlength=n_vertices).tolist()
    unvisited = list(degree)
    flat = faces.reshape(-1).tolist()
    visited = bytearray(len(faces))

    def general(centre: int) -> tuple[list, list[int]]:
        """Ring rows (improved) or chains (plain) and faces of a non-manifold centre (rules 7, 8)."""
        edges, taken, emitted = [], [], set()
        for p in range(offsets[centre], offsets[centre + 1]):
            if visited[fan_face[p]]:
                emitted.add((fan_a[p], fan_b[p]))
            else:
                edges.append((fan_a[p], fan_b[p]))
                taken.append(fan_face[p])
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

    def patch(centre: int) -> tuple[list, list[int]]:
        """Ring rows (improved) or chains (plain) and the faces of the patch around ``centre``."""
        if not manifold[centre]:
            return general(centre)
        lo, hi = offsets[centre], offsets[centre + 1]
        ff = fan_face[lo:hi]
        flags = bytes(map(visited.__getitem__, ff))
        fa, fb = fan_a[lo:hi], fan_b[lo:hi]
        closed = closed_fan[centre]
        if closed:
            cut = flags.find(1) + 1  # start after a visited face
            if not cut:  # every face around the centre is unvisited: a closed fan
                if not improved:
                    return [fb[-1:] + fb], ff
                top = fb.index(max(fb))
                return fb[top:] + fb[:top], ff
            ff, fa, fb, flags = (
                ff[cut:] + ff[:cut],
                fa[cut:] + fa[:cut],
                fb[cut:] + fb[:cut],
                flags[cut:] + flags[:cut],
            )
        # arcs [i, j) of unvisited faces and the visited gap before each, in winding order;
        # an arc that opens another fan of the centre cannot be joined to the one before
        arcs: list[tuple[int, int]] = []
        gaps: list[int] = []
        taken: list[int] = []
        d = len(flags)
        if centre in fans_of:
            bounds = fans_of[centre] + [d]
            for n in range(len(bounds) - 1):
                j, stop = bounds[n], bounds[n + 1]
                gap = j if n == 0 else 3  # > 2: a separator
                while True:
                    i = flags.find(0, j, stop)
                    if i < 0:
                        break
                    gaps.append(gap + i - j)
                    gap = 0
                    j = flags.find(1, i, stop)
                    if j < 0:
                        j = stop
                    arcs.append((i, j))
                    taken += ff[i:j]
                    fan_end = stop  # the end of the fan the last arc lies in
        else:  # one fan, the common case: the same walk without the fan bounds
            j = 0
            i = flags.find(0)
            while i >= 0:
                gaps.append(i - j)
                j = flags.find(1, i)
                if j < 0:
                    j = d
                arcs.append((i, j))
                taken += ff[i:j]
                i = flags.find(0, j)
            fan_end = d
        if closed:  # cyclic: the trailing gap continues the first; open the ring at the widest gap
            gaps[0] += d - arcs[-1][1]
            cut = gaps.index(max(gaps))
            arcs = arcs[cut:] + arcs[:cut]
            gaps = gaps[cut:] + gaps[:cut]
        if not improved:
            return [[fa[i]] + fb[i:j] for i, j in arcs], taken
        i, j = arcs[0]
        ring = [fa[i]] + fb[i:j]
        segment = 0  # where the last segment starts in ring
        for n in range(1, len(arcs)):
            i, j = arcs[n]
            g = gaps[n]
            if g == 2:
                ring.append(fa[i - 1])
            elif g > 2:
                ring.append(centre)
                segment = len(ring)
            ring.append(fa[i])
            ring += fb[i:j]
        s = ring[segment]
        if len(ring) - segment >= 3 and s == max(ring[segment:]):
            after = arcs[-1][1] % d if closed else arcs[-1][1]
            if after == fan_end or not flags[after] or fb[after] != s:  # not the visited face after
                ring.append(centre)
        return ring, taken

    out: list[int] = []
    for first in range(len(faces)):
        if visited[first]:
            continue
        corners = flat[3 * first : 3 * first + 3]
        if improved:
            best = None
            for centre in sorted(corners, key=unvisited.__getitem__, reverse=True):
                n = unvisited[centre]
                if best is not None:
                    # the cheapest patch possible here: a closed fan (2 extra rows), else one chain (3)
                    least = 2 if n == degree[centre] and closed_fan[centre] else 3
                    if (least / (n + 1), -n) > best[0]:
                        continue
                ring, taken = patch(centre)
                score = ((len(ring) + 2 - n) / (n + 1), -n)
                if best is None or score < best[0]:
                    best = (score, centre, ring, taken)
            _, centre, ring, taken = best
            out.append(PATCH)
            out.append(centre)
            out += ring
        else:
            centre = max(corners, key=unvisited.__getitem__)
            chains, taken = patch(centre)
            for chain in chains:
                out.append(PATCH)
                out.append(centre)
                out += chain
        for f in taken:
            visited[f] = 1
            k = 3 * f
            unvisited[flat[k]] -= 1
            unvisited[flat[k + 1]] -= 1
            unvisited[flat[k + 2]] -= 1
    return out
