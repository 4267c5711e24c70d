"""Patch traversal of a triangle mesh (paper §3.2, after BPT), shared by every patch scheme.

The traversal turns a cleaned, canonically ordered face list into one flat list
of vertex ids: ``PATCH`` (-1) opens a patch, the next id is its center, the ids
after it are its ring. Consecutive ring vertices ``a, b`` around center ``c``
stand for the face ``(c, a, b)`` in the mesh's winding; a pair that contains
``c`` itself stands for no face. Rules, in order:

1. Faces are visited in canonical order (``mwl.geometry.canonical_order``);
   the first unvisited face opens the next patch.
2. Its center is one of that face's corners. Plain (BPT) rule: the corner with
   the most unvisited incident faces, ties to the first corner (the face's
   lowest vertex id, then in winding order). ``improved`` rule: the corner
   whose patch, together with the cheapest patch the next unvisited face
   could then open, costs the fewest extra rows per face,
   ``(extra_1 + extra_2) / (faces_1 + 1 + faces_2 + 1)``, ties to more faces
   (of its own patch), then the first corner. A patch's extra rows are
   ``ring + 2 - faces + fragmentation``, where ``fragmentation`` is how many
   runs of unvisited faces the patch adds around its ring vertices (a closed
   fan none of whose faces is visited counts as no run; the number may be
   negative): every new run costs a row when those faces are taken later.
   On the shared meshes: 0.1771 (own patch, no fragmentation) -> 0.1737
   (fragmentation) -> 0.1730 (and the next patch).
3. The patch takes *every* unvisited face around the center. Walking around
   the center in winding order splits them into arcs (open chains: the fan
   ends at a boundary or an already visited face) or one full cycle (a closed
   fan). A vertex where several open fans meet (a "bowtie") is walked fan by
   fan; arcs of different fans are never joined (rule 5).
4. A chain starts at its open end, so one chain costs one ring vertex more
   than it has faces; a cycle repeats its first vertex at the end (plain rule).
5. ``improved``: consecutive arcs are joined when the gap between them is one
   or two already visited faces: the ring walks through the gap, which
   re-emits those faces and the decoder drops them as duplicates; a gap of one
   face costs nothing, a gap of two one row. Arcs that cannot be joined are
   separated by the center itself inside the ring (its pairs are degenerate,
   so they stand for no face): one row, against two for a new patch. Around
   a closed fan with gaps the ring starts after the widest gap.
6. Plain rule: every arc or cycle is a patch of its own, with the same center.
7. Centers on a non-manifold edge (three or more faces, or two of opposite
   winding), or with a closed fan beside other fans, have their link (the
   directed opposite edges) split greedily into trails, cycles last; every
   face is still emitted, so the encoding stays lossless, only less compact.
8. ``improved``, implicit closing: the decoder closes the last segment
   ``s_1..s_k`` of a ring (after the last center inside it, ``k >= 3``) with
   the face ``(c, s_k, s_1)`` when ``s_1`` is the segment's highest vertex in
   canonical (z, y, x) order. A closed fan is written starting at its highest
   vertex without the repeat (one row less) and placed last in its patch; an
   open last segment that happens to start at its highest vertex gets a
   trailing center, unless the closing face is an already emitted face (the
   decoder then drops it as a duplicate).

The fan structure is built with numpy: per vertex its corners (a face's
vertex) in fan order with their opposite edge ``a -> b`` (half-edge twins by
one sort, fan order by list ranking). The greedy loop over it runs in C
(``_traverse.c``, built at install, several times faster) or, where no
compiler was available, in the Python of this module: the reference, with
the same output (the tests check both on every mesh they generate). Its state
is one visited flag per fan position, set at all three corners of a face.
"""

from __future__ import annotations

import os
from bisect import bisect_left
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np

try:
    from mwl.tokenizer import _traverse as _native
except ImportError:  # not built (no C compiler at install): the Python loop gives the same output
    _native = None

BACKENDS = ("native", "python")
# the default backend of ``traverse``; MWL_TRAVERSAL_BACKEND=python forces the reference loop
BACKEND = os.environ.get("MWL_TRAVERSAL_BACKEND") or ("python" if _native is None else "native")


def _check_backend(backend: str) -> None:
    if backend not in BACKENDS:
        raise ValueError(f"traversal backend {backend!r} is not 'native' or 'python'")
    if backend == "native" and _native is None:
        raise ValueError(
            "the native traversal backend is not built (mwl/tokenizer/_traverse.c); use 'python'"
        )


@contextmanager
def use_backend(backend: str) -> Iterator[None]:
    """Make ``backend`` the default of :func:`traverse` (and so of every tokenizer) inside the block."""
    global BACKEND
    _check_backend(backend)
    previous, BACKEND = BACKEND, backend
    try:
        yield
    finally:
        BACKEND = previous


PATCH = -1
NON_MANIFOLD = -2  # the twin of a half-edge on a non-manifold edge


def _twins(tail: np.ndarray, head: np.ndarray, n_vertices: int) -> np.ndarray:
    """Twin of every half-edge ``tail -> head``; -1 on a boundary, ``NON_MANIFOLD`` otherwise.

    An edge is manifold when exactly two half-edges use it, in opposite
    directions; one sort of the undirected edge keys finds them. Three or more
    faces on an edge, or two of opposite winding, make it non-manifold.
    """
    key = np.minimum(tail, head) * np.int64(n_vertices) + np.maximum(tail, head)
    order = np.argsort(key)  # the order within one edge's half-edges does not matter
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
    ``c`` is the one across the manifold edge ``c - b``, so within a fan each
    corner's ``b`` is the next corner's ``a``. Per vertex ``v``, the fan
    positions ``offsets[v]:offsets[v + 1]`` hold its corners' ``a`` and ``b``:
    one closed fan (``closed[v]``), or one or more open fans, each from its
    first face after a boundary to its last (more than one where
    ``several[v]``: ``fan_starts``, sorted, has the fan position where each of
    ``v``'s fans starts). ``manifold[v]`` is False when the corners
    form no such structure (a closed fan beside others; rule 7). ``pos_a`` and
    ``pos_b``: the fan position of the same face's corner at ``a`` and ``b``;
    ``first_corner``: the fan position of each face's corner 0. Built with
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
        in_face = corner - corner % 3
        succ = twin[in_face + (corner + 2) % 3]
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
        order = _fan_order(vertex, end, dist)  # fan position -> corner
        position = np.empty(n_corners, dtype=np.int64)
        position[order] = corner  # corner -> fan position
        offsets = np.zeros(n_vertices + 1, dtype=np.int64)
        np.cumsum(degree, out=offsets[1:])
        in_face_position = position.reshape(-1, 3)
        several = starts > 1
        self.offsets = offsets
        self.a = a[order]
        self.b = b[order]
        self.pos_a = np.roll(in_face_position, -1, axis=1).reshape(-1)[order]
        self.pos_b = np.roll(in_face_position, -2, axis=1).reshape(-1)[order]
        self.first_corner = np.ascontiguousarray(in_face_position[:, 0])
        self.fan_starts = np.flatnonzero(opens[order] & several[vertex[order]])
        self.manifold = ~bad
        self.closed = closed & ~bad
        self.several = several


def _trails(edges: list[tuple[int, int]]) -> list[list[int]]:
    """Cover a directed multigraph's edges with trails (rule 7).

    Walks start at vertices with more outgoing than incoming edges while there
    are any, then anywhere; each edge is used exactly once.
    """
    out: dict[int, list[int]] = {}
    surplus: dict[int, int] = {}
    for a, b in edges:
        if a in out:
            out[a].append(b)
            surplus[a] += 1
        else:
            out[a] = [b]
            surplus[a] = 1
        if b in out:
            surplus[b] -= 1
        else:
            out[b] = []
            surplus[b] = -1
    trails: list[list[int]] = []

    def walk(start: int) -> None:
        trail = [start]
        while out[trail[-1]]:
            trail.append(out[trail[-1]].pop())
        trails.append(trail)

    for start, extra in surplus.items():
        for _ in range(extra):
            if not out[start]:
                break
            walk(start)
    for start, rest in out.items():
        while rest:
            walk(start)
    return trails


def traverse(
    faces: np.ndarray, n_vertices: int, improved: bool = True, backend: str | None = None
) -> list[int]:
    """Patch sequence of a cleaned, canonically ordered mesh as vertex ids with ``PATCH`` markers.

    ``faces``: int64 ``[F, 3]``, every vertex id in ``[0, n_vertices)``, no
    degenerate or duplicate faces. Returns ``[PATCH, center, ring..., PATCH, ...]``.
    ``backend``: ``"native"`` (the C loop of ``_traverse.c``), ``"python"``
    (this module's loop, the reference) or None for :data:`BACKEND` (native
    where it is built); both give the same sequence.
    """
    faces = np.ascontiguousarray(faces, dtype=np.int64).reshape(-1, 3)
    if backend is None:
        backend = BACKEND
    _check_backend(backend)
    fans = _Fans(faces, n_vertices)
    if backend == "native":
        return _native.traverse(
            faces.reshape(-1),
            fans.offsets,
            fans.a,
            fans.b,
            fans.pos_a,
            fans.pos_b,
            fans.first_corner,
            fans.fan_starts,
            fans.manifold,
            fans.closed,
            fans.several,
            improved,
        )
    return _traverse_python(faces, fans, improved)


def _traverse_python(faces: np.ndarray, fans: _Fans, improved: bool) -> list[int]:
    """The patch loop in Python over lists: the reference for ``_traverse.c``."""
    offsets, fan_a, fan_b = fans.offsets.tolist(), fans.a.tolist(), fans.b.tolist()
    pos_a, pos_b, first_corner = fans.pos_a.tolist(), fans.pos_b.tolist(), fans.first_corner.tolist()
    manifold, closed_fan, several = fans.manifold.tolist(), fans.closed.tolist(), fans.several.tolist()
    fan_starts = fans.fan_starts.tolist()
    degree = np.diff(fans.offsets).tolist()
    flat = faces.reshape(-1).tolist()
    seen = bytearray(len(flat))  # per fan position: its face is visited
    ones = b"\x01" * (max(degree, default=0) + 1)
    count_seen = seen.count

    def visit(spans: list[tuple[int, int]]) -> None:
        """Mark the faces at fan positions ``q0:q1`` of every span visited, at all three corners."""
        for q0, q1 in spans:
            seen[q0:q1] = ones[: q1 - q0]
            for q in pos_a[q0:q1]:
                seen[q] = 1
            for q in pos_b[q0:q1]:
                seen[q] = 1

    def fragmentation(spans: list[tuple[int, int]]) -> int:
        """How many runs of unvisited faces a patch adds around its ring vertices (rule 2).

        A vertex's runs are its fan positions ``k`` that are unvisited after a
        visited one (``k - 1``; before the first position of an open fan counts
        as visited, a closed fan wraps around), so marking position ``m``
        changes only the terms at ``m`` and ``m + 1``: the sum of those changes,
        with the patch's positions marked 2 meanwhile.
        """
        ends = [(fan_a[q], pos_a[q]) for q0, q1 in spans for q in range(q0, q1)]
        ends += [(fan_b[q], pos_b[q]) for q0, q1 in spans for q in range(q0, q1)]
        for _, m in ends:
            seen[m] = 2
        change = 0
        for v, m in ends:
            lo, hi = offsets[v], offsets[v + 1]
            before = m - 1 if m > lo else hi - 1 if closed_fan[v] else -1
            after = m + 1 if m + 1 < hi else lo if closed_fan[v] else -1
            change -= before < 0 or seen[before] == 1  # m started a run
            change += after >= 0 and seen[after] == 0  # m + 1 starts one now
        for _, m in ends:
            seen[m] = 0
        return change

    def general(center: int, lo: int, hi: int) -> tuple[list, list[tuple[int, int]]]:
        """Ring (improved) or chains (plain) and fan spans of a non-manifold center (rules 7, 8)."""
        edges, spans = [], []
        for q in range(lo, hi):
            if not seen[q]:
                edges.append((fan_a[q], fan_b[q]))
                spans.append((q, q + 1))
        chains = _trails(edges)
        if not improved:
            return chains, spans
        closed = [c for c in chains if c[0] == c[-1]]
        if closed:
            chains.remove(closed[0])
            chains.append(closed[0])
        ring: list[int] = []
        for chain in chains[:-1]:
            ring += chain
            ring.append(center)
        last = chains[-1]
        if last[0] == last[-1]:
            top = last.index(max(last))
            ring += last[top:-1] + last[:top]
        else:
            ring += last
            s, e = last[0], last[-1]
            if open_end(last, 0):
                emitted = {(fan_a[q], fan_b[q]) for q in range(lo, hi) if seen[q]}
                if (e, s) not in emitted and (s, e) not in emitted:
                    ring.append(center)
        return ring, spans

    def find_arcs(flags: bytearray, j: int, stop: int, gap: int, arcs: list, gaps: list) -> None:
        """Append the runs ``[i, j)`` of unvisited positions in ``[j, stop)`` to ``arcs`` and the
        visited faces before each to ``gaps`` (the first counts ``gap`` more)."""
        i = flags.find(0, j, stop)
        while i >= 0:
            gaps.append(gap + i - j)
            gap = 0
            j = flags.find(1, i, stop)
            if j < 0:
                j = stop
            arcs.append((i, j))
            i = flags.find(0, j, stop)

    def join(ring: list[int], center: int, arcs: list, gaps: list[int], fb: list[int], d: int) -> int:
        """Append the ring pieces of ``arcs[1:]`` (one fan, ``fb[i - 1]`` is ``a`` of ``i``) to
        ``ring``: through a gap of two, after the center past a wider one (rule 5); returns
        where the last segment starts."""
        segment = 0
        for (i, j), g in zip(arcs[1:], gaps[1:], strict=True):
            if g == 2:
                ring += fb[i - 2 : j] if i >= 2 else fb[i - 2 + d : j + d]
                continue
            if g > 2:
                ring.append(center)
                segment = len(ring)
            ring += fb[i - 1 : j]
        return segment

    def open_end(ring: list[int], segment: int) -> bool:
        """The last segment would be closed implicitly (rule 8): three rows or more, highest first."""
        return len(ring) - segment >= 3 and ring[segment] == max(ring[segment:])

    def several_fans(center: int, lo: int, hi: int) -> tuple[list, list[tuple[int, int]]]:
        """Ring (improved) or chains (plain) and fan spans of a center where open fans meet (rule 3)."""
        flags = seen[lo:hi]
        fa, fb = fan_a[lo:hi], fan_b[lo:hi]
        arcs: list[tuple[int, int]] = []
        gaps: list[int] = []
        bounds = [p - lo for p in fan_starts[bisect_left(fan_starts, lo) : bisect_left(fan_starts, hi)]]
        bounds.append(hi - lo)
        for n in range(len(bounds) - 1):
            found = len(arcs)
            # a gap of more than 2: a separator, arcs of different fans are never joined
            find_arcs(flags, bounds[n], bounds[n + 1], bounds[n] if n == 0 else 3, arcs, gaps)
            if len(arcs) > found:
                fan_end = bounds[n + 1]  # the end of the fan the last arc lies in
        spans = [(lo + i, lo + j) for i, j in arcs]
        if not improved:
            return [[fa[i]] + fb[i:j] for i, j in arcs], spans
        i, j = arcs[0]
        ring = [fa[i]] + fb[i:j]
        segment = 0  # where the last segment starts in ring
        for n in range(1, len(arcs)):
            i, j = arcs[n]
            g = gaps[n]
            if g == 2:
                ring.append(fa[i - 1])
            elif g > 2:
                ring.append(center)
                segment = len(ring)
            ring.append(fa[i])
            ring += fb[i:j]
        if open_end(ring, segment):
            after = arcs[-1][1]
            if (
                after == fan_end or not flags[after] or fb[after] != ring[segment]
            ):  # not the visited face after
                ring.append(center)
        return ring, spans

    def patch(center: int) -> tuple[list, list[tuple[int, int]]]:
        """Ring (improved) or chains (plain) and the fan spans of the faces of the patch around ``center``.

        Within one fan ``a`` of a position is ``b`` of the one before, so a ring
        piece ``[a_i, b_i, ..., b_(j-1)]`` is the slice ``b[i - 1:j]``.
        """
        lo, hi = offsets[center], offsets[center + 1]
        if not manifold[center]:
            return general(center, lo, hi)
        if several[center]:
            return several_fans(center, lo, hi)
        flags = seen[lo:hi]
        d = hi - lo
        arcs: list[tuple[int, int]] = []  # runs [i, j) of unvisited faces, in winding order
        gaps: list[int] = []  # the visited faces before each arc
        if closed_fan[center]:
            cut = flags.find(1) + 1
            if not cut:  # every face around the center is unvisited: a closed fan
                fb = fan_b[lo:hi]
                if not improved:
                    return [fb[-1:] + fb], [(lo, hi)]
                top = fb.index(max(fb))
                return fb[top:] + fb[:top], [(lo, hi)]
            # walk the doubled fan from just after the first visited face, once around
            flags *= 2
            fb = fan_b[lo:hi] * 2
            stop = cut + d  # position stop - 1 is that first visited face again
            find_arcs(flags, cut, stop, 0, arcs, gaps)
            gaps[0] += stop - arcs[-1][1]  # the trailing gap continues the first; open the ring at the widest
            widest = gaps.index(max(gaps))
            if widest:
                arcs = arcs[widest:] + arcs[:widest]
                gaps = gaps[widest:] + gaps[:widest]
            spans = []
            for i, j in arcs:
                if j <= d:
                    spans.append((lo + i, lo + j))
                elif i >= d:
                    spans.append((lo + i - d, lo + j - d))
                else:
                    spans += ((lo + i, hi), (lo, lo + j - d))
            if not improved:
                return [fb[i - 1 : j] for i, j in arcs], spans
            i, j = arcs[0]
            ring = fb[i - 1 : j]
            segment = join(ring, center, arcs, gaps, fb, d)
            if open_end(ring, segment) and fb[arcs[-1][1]] != ring[segment]:
                ring.append(center)  # the visited face after the last arc does not close it
            return ring, spans
        # one open fan: arcs in winding order, the first may start at the fan's open end
        fa0 = fan_a[lo]
        fb = fan_b[lo:hi]
        find_arcs(flags, 0, d, 0, arcs, gaps)
        spans = [(lo + i, lo + j) for i, j in arcs]
        if not improved:
            return [[fa0] + fb[:j] if i == 0 else fb[i - 1 : j] for i, j in arcs], spans
        i, j = arcs[0]
        ring = [fa0] + fb[:j] if i == 0 else fb[i - 1 : j]
        segment = join(ring, center, arcs, gaps, fb, d)  # a gap of two starts at i >= 3 here
        j = arcs[-1][1]
        if open_end(ring, segment) and (j == d or fb[j] != ring[segment]):
            ring.append(center)
        return ring, spans

    def cheapest(face: int) -> tuple[int, int]:
        """Extra rows and faces of the cheapest patch that ``face`` could open (rule 2, one step)."""
        best: tuple[float, int, int] | None = None
        for center in flat[3 * face : 3 * face + 3]:
            n = degree[center] - count_seen(1, offsets[center], offsets[center + 1])
            ring, spans = patch(center)
            extra = len(ring) + 2 - n + fragmentation(spans)  # may be negative
            if best is None or extra / (n + 1) < best[0]:
                best = (extra / (n + 1), extra, n)
        return best[1], best[2]

    n_faces = len(faces)
    out: list[int] = []
    for first in range(n_faces):
        if seen[first_corner[first]]:
            continue
        k = 3 * first
        c0, c1, c2 = flat[k], flat[k + 1], flat[k + 2]
        n0 = degree[c0] - count_seen(1, offsets[c0], offsets[c0 + 1])
        n1 = degree[c1] - count_seen(1, offsets[c1], offsets[c1 + 1])
        n2 = degree[c2] - count_seen(1, offsets[c2], offsets[c2 + 1])
        if not improved:  # the corner with the most unvisited faces, ties to the first
            center = c0 if n0 >= n1 and n0 >= n2 else c1 if n1 >= n2 else c2
            chains, spans = patch(center)
            for chain in chains:
                out.append(PATCH)
                out.append(center)
                out += chain
            visit(spans)
            continue
        center, ring, spans, best_cost, best_n = -1, [], [], 0.0, 0
        for candidate, n in ((c0, n0), (c1, n1), (c2, n2)):
            other, other_spans = patch(candidate)
            extra = len(other) + 2 - n + fragmentation(other_spans)
            marked = [p for q0, q1 in other_spans for q in range(q0, q1) for p in (q, pos_a[q], pos_b[q])]
            for p in marked:  # as if this patch were taken: the next patch's cost too (rule 2)
                seen[p] = 1
            after = first + 1
            while after < n_faces and seen[first_corner[after]]:
                after += 1
            pooled = n + 1
            if after < n_faces:
                next_extra, next_n = cheapest(after)
                extra += next_extra
                pooled += next_n + 1
            for p in marked:
                seen[p] = 0
            cost = extra / pooled
            if center < 0 or cost < best_cost or (cost == best_cost and n > best_n):
                center, ring, spans, best_cost, best_n = candidate, other, other_spans, cost, n
        out.append(PATCH)
        out.append(center)
        out += ring
        visit(spans)
    return out
