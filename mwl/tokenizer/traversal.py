"""Patch traversal of a triangle mesh (paper §3.2, after BPT), shared by every patch scheme.

The traversal turns a cleaned, canonically ordered face list into one flat list
of vertex ids: ``PATCH`` (-1) opens a patch, the next id is its center, the ids
after it are its ring. Consecutive ring vertices ``a, b`` around center ``c``
stand for the face ``(c, a, b)`` in the mesh's winding; a pair that contains
``c`` itself stands for no face. ``improved`` (the default, ``traversal="mwl"``
of the tokenizer) follows every rule below; the plain rule (BPT's, and the
paper's ``traversal="paper"``) leaves out the parts marked ``improved``. These
numbers are the ones used everywhere: in the functions below, in
``_traverse.c``, in docs/tokenizer.md and in the model's grammar masks.

1. Order. Faces are visited in canonical order (``mwl.geometry.canonical_order``);
   the first unvisited face opens the next patch, so the sequence is a
   function of the mesh alone.
2. Center. The center is one of that face's corners. Plain (BPT) rule: the
   corner with the most unvisited incident faces, ties to the first corner
   (the face's lowest vertex id, then in winding order). ``improved`` rule: the
   corner whose patch, together with the cheapest patch the next unvisited face
   could then open, costs the fewest extra rows per face,
   ``(extra_1 + extra_2) / (faces_1 + 1 + faces_2 + 1)``, ties to more faces
   (of its own patch), then the first corner. A patch's extra rows are
   ``ring + 2 - faces + fragmentation``, where ``fragmentation`` is how many
   runs of unvisited faces the patch adds around its ring vertices (a closed
   fan none of whose faces is visited counts as no run; the number may be
   negative): every new run costs a row when those faces are taken later.
   On the shared meshes: 0.1771 (own patch, no fragmentation) -> 0.1737
   (fragmentation) -> 0.1730 (and the next patch).
3. Whole fans. The patch takes *every* unvisited face around the center, so
   no face near it is left for a later, costlier patch. Walking around the
   center in winding order splits them into arcs (open chains: the fan ends at
   a boundary or an already visited face) or one full cycle (a closed fan). A
   vertex where several open fans meet (a "bowtie") is walked fan by fan; arcs
   of different fans are never joined (rule 5).
4. Open end first. A chain starts at its open end, so one chain of ``m``
   faces costs ``m + 1`` ring vertices; a cycle repeats its first vertex at the
   end (plain rule).
5. Joining (``improved``). Consecutive arcs are joined when the gap between
   them is one or two already visited faces: the ring walks through the gap,
   which re-emits those faces and the decoder drops them as duplicates; a gap
   of one face costs nothing, a gap of two one row. Arcs that cannot be joined
   are separated by the center itself inside the ring (its pairs are
   degenerate, so they stand for no face): one row, against two for a new
   patch. Around a closed fan with gaps the ring starts after the widest gap.
6. Plain rule: every arc or cycle is a patch of its own, with the same center.
7. Non-manifold centers. Centers on a non-manifold edge (three or more faces,
   or two of opposite winding), or with a closed fan beside other fans, have no
   fan order; their link (the directed opposite edges) is split greedily into
   trails, cycles last. Every face is still emitted, so the encoding stays
   lossless, only less compact.
8. Implicit closing (``improved``). The decoder closes the last segment
   ``s_1..s_k`` of a ring (after the last center inside it, ``k >= 3``) with
   the face ``(c, s_k, s_1)`` when ``s_1`` is the segment's highest vertex in
   canonical (z, y, x) order. A closed fan is written starting at its highest
   vertex without the repeat (one row less) and placed last in its patch; an
   open last segment that happens to start at its highest vertex gets a
   trailing center, unless the closing face is an already emitted face (the
   decoder then drops it as a duplicate).

The fan structure is built with numpy: per vertex its corners (a face's
vertex) in fan order with their opposite edge ``a -> b`` (half-edge twins by
one sort, fan order by list ranking). The greedy loop over it runs in one of
two backends with the same output (the tests check both on every mesh they
generate): ``"native"``, the C of ``_traverse.c`` (built at install, several
times faster), or ``"python"``, :class:`_PatchLoop` in this module (the
reference, and the fallback where no compiler was available). Callers choose
one explicitly (``MeshTokenizer(backend=...)``, :func:`traverse`); the loop's
state is one visited flag per fan position, set at all three corners of a face.
"""

from __future__ import annotations

from bisect import bisect_left

import numpy as np

from mwl.geometry import sort_with_order
from mwl.native import choose_backend, load_native

_native = load_native("mwl.tokenizer._traverse")  # None where not built: the fallback gives the same results


def resolve_backend(backend: str | None) -> str:
    """``backend`` checked, or for None the default: ``"native"`` where ``_traverse.c`` is built, else ``"python"``.

    Both backends give the same sequence, so the choice is about speed only.
    ``ValueError`` for an unknown name, or for ``"native"`` where it is not built.
    """
    return choose_backend(
        backend, native=_native, fallback="python", what="traversal", source="mwl/tokenizer/_traverse.c"
    )


PATCH = -1
NON_MANIFOLD = -2  # the twin of a half-edge on a non-manifold edge


def _twins(tail: np.ndarray, head: np.ndarray, n_vertices: int) -> np.ndarray:
    """Twin of every half-edge ``tail -> head``; -1 on a boundary, ``NON_MANIFOLD`` otherwise.

    An edge is manifold when exactly two half-edges use it, in opposite
    directions; one sort of the undirected edge keys finds them. Three or more
    faces on an edge, or two of opposite winding, make it non-manifold.
    """
    key = np.minimum(tail, head) * np.int64(n_vertices) + np.maximum(tail, head)
    sorted_key, order = sort_with_order(key)  # the order within one edge's half-edges does not matter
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
    return sort_with_order((vertex * n_corners + end) * (top + 1) + (top - dist))[1]  # a stable argsort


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
        a = faces[:, [1, 2, 0]].reshape(-1)  # np.roll(faces, -1, axis=1), without its generic overhead
        b = faces[:, [2, 0, 1]].reshape(-1)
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
        self.pos_a = in_face_position[:, [1, 2, 0]].reshape(-1)[order]
        self.pos_b = in_face_position[:, [2, 0, 1]].reshape(-1)[order]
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
    ``improved``: every rule of the module docstring (else the plain rule).
    ``backend``: ``"native"`` (the C loop of ``_traverse.c``), ``"python"``
    (:class:`_PatchLoop`, the reference) or None for :func:`resolve_backend`'s
    default; both give the same sequence.
    """
    faces = np.ascontiguousarray(faces, dtype=np.int64).reshape(-1, 3)
    backend = resolve_backend(backend)
    fans = _Fans(faces, n_vertices)
    if backend == "python":
        return _PatchLoop(faces, fans, improved).run()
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


Spans = list[tuple[int, int]]  # fan positions [q0, q1) of a patch's faces
Rings = list[list[int]]  # a patch's rings: one (improved) or one per chain (plain, rule 6)


def _find_arcs(flags: bytearray, start: int, stop: int, gap: int) -> tuple[Spans, list[int]]:
    """The runs ``[i, j)`` of unvisited positions in ``flags[start:stop]`` and the visited faces
    before each (the first counts ``gap`` more): the arcs of rule 3 and the gaps of rule 5."""
    arcs: Spans = []
    gaps: list[int] = []
    j = start
    i = flags.find(0, j, stop)
    while i >= 0:
        gaps.append(gap + i - j)
        gap = 0
        j = flags.find(1, i, stop)
        if j < 0:
            j = stop
        arcs.append((i, j))
        i = flags.find(0, j, stop)
    return arcs, gaps


def _closes_implicitly(ring: list[int], segment: int) -> bool:
    """Rule 8: the decoder closes the segment ``ring[segment:]``: three rows or more, the first the highest."""
    return len(ring) - segment >= 3 and ring[segment] == max(ring[segment:])


class _PatchLoop:
    """The greedy patch loop in Python: the reference for ``_traverse.c``, one method per rule.

    It holds the fan structure of :class:`_Fans` as lists and ``seen``, one
    visited flag per fan position (a face is marked at all three corners):
    the loop reads a few elements at a time, where lists are much faster than
    numpy arrays. Within one fan ``a`` of a position is ``b`` of the one
    before, so the ring piece of an arc ``[i, j)`` is ``a_i, b_i, ..., b_(j-1)``.
    """

    def __init__(self, faces: np.ndarray, fans: _Fans, improved: bool) -> None:
        self.improved = improved
        self.flat = faces.reshape(-1).tolist()
        self.offsets = fans.offsets.tolist()
        self.a, self.b = fans.a.tolist(), fans.b.tolist()
        self.pos_a, self.pos_b = fans.pos_a.tolist(), fans.pos_b.tolist()
        self.first_corner = fans.first_corner.tolist()
        self.fan_starts = fans.fan_starts.tolist()
        self.manifold = fans.manifold.tolist()
        self.closed = fans.closed.tolist()
        self.several = fans.several.tolist()
        self.seen = bytearray(len(self.flat))
        max_degree = int(np.diff(fans.offsets).max(initial=0))
        self.fill = {0: bytes(max_degree + 1), 1: b"\x01" * (max_degree + 1)}

    def run(self) -> list[int]:
        """Rule 1: the first unvisited face in canonical order opens the next patch, until none is left."""
        out: list[int] = []
        for face in range(len(self.first_corner)):
            if self.seen[self.first_corner[face]]:
                continue
            center, rings, spans = self.improved_center(face) if self.improved else self.plain_center(face)
            for ring in rings:
                out.append(PATCH)
                out.append(center)
                out += ring
            self.mark(spans, 1)
        return out

    def unvisited(self, center: int) -> int:
        """How many faces around ``center`` are not visited yet."""
        lo, hi = self.offsets[center], self.offsets[center + 1]
        return hi - lo - self.seen.count(1, lo, hi)

    def mark(self, spans: Spans, value: int) -> None:
        """Set the visited flag of the faces at fan positions ``q0:q1`` of every span, at all three corners."""
        seen, fill = self.seen, self.fill[value]
        for q0, q1 in spans:
            seen[q0:q1] = fill[: q1 - q0]
            for q in self.pos_a[q0:q1]:
                seen[q] = value
            for q in self.pos_b[q0:q1]:
                seen[q] = value

    def plain_center(self, face: int) -> tuple[int, Rings, Spans]:
        """Rule 2, plain: the corner with the most unvisited faces, ties to the first (``max`` keeps it)."""
        center = max(self.flat[3 * face : 3 * face + 3], key=self.unvisited)
        return (center, *self.patch(center))

    def improved_center(self, face: int) -> tuple[int, Rings, Spans]:
        """Rule 2, ``improved``: the corner whose patch and the next patch after it cost the fewest
        extra rows per face (one step of look-ahead: a center that leaves the next face a poor
        choice is no bargain), ties to more faces of its own, then the first corner."""
        best = None
        for center in self.flat[3 * face : 3 * face + 3]:
            n = self.unvisited(center)
            rings, spans = self.patch(center)
            extra, pooled = self.extra_rows(rings[0], n, spans), n + 1
            self.mark(spans, 1)  # as if this patch were taken
            after = face + 1
            while after < len(self.first_corner) and self.seen[self.first_corner[after]]:
                after += 1
            if after < len(self.first_corner):
                next_extra, next_n = self.cheapest(after)
                extra += next_extra
                pooled += next_n + 1
            self.mark(spans, 0)
            cost = extra / pooled
            if best is None or cost < best[0] or (cost == best[0] and n > best[1]):
                best = (cost, n, center, rings, spans)
        return best[2:]

    def cheapest(self, face: int) -> tuple[int, int]:
        """Rule 2, the look-ahead: extra rows and faces of the cheapest patch that ``face`` could open."""
        best = None
        for center in self.flat[3 * face : 3 * face + 3]:
            n = self.unvisited(center)
            rings, spans = self.patch(center)
            extra = self.extra_rows(rings[0], n, spans)
            if best is None or extra / (n + 1) < best[0]:
                best = (extra / (n + 1), extra, n)
        return best[1], best[2]

    def extra_rows(self, ring: list[int], n: int, spans: Spans) -> int:
        """Rule 2: the rows a patch of ``n`` faces costs beyond one per face (BOS, center and ring,
        less the faces), plus the runs it leaves to later patches; may be negative."""
        return len(ring) + 2 - n + self.fragmentation(spans)

    def fragmentation(self, spans: Spans) -> int:
        """Rule 2: how many runs of unvisited faces a patch adds around its ring vertices.

        A vertex's runs are its fan positions ``k`` that are unvisited after a
        visited one (``k - 1``; before the first position of an open fan counts
        as visited, a closed fan wraps around), so marking position ``m``
        changes only the terms at ``m`` and ``m + 1``: the sum of those changes,
        with the patch's positions marked 2 meanwhile.
        """
        seen, offsets, closed = self.seen, self.offsets, self.closed
        a, b, pos_a, pos_b = self.a, self.b, self.pos_a, self.pos_b
        ends = [(a[q], pos_a[q]) for q0, q1 in spans for q in range(q0, q1)]
        ends += [(b[q], pos_b[q]) for q0, q1 in spans for q in range(q0, q1)]
        for _, m in ends:
            seen[m] = 2
        change = 0
        for v, m in ends:
            lo, hi = offsets[v], offsets[v + 1]
            before = m - 1 if m > lo else hi - 1 if closed[v] else -1
            after = m + 1 if m + 1 < hi else lo if closed[v] else -1
            change -= before < 0 or seen[before] == 1  # m started a run
            change += after >= 0 and seen[after] == 0  # m + 1 starts one now
        for _, m in ends:
            seen[m] = 0
        return change

    def patch(self, center: int) -> tuple[Rings, Spans]:
        """Rule 3: the rings and fan spans of the patch of *every* unvisited face around ``center``."""
        lo, hi = self.offsets[center], self.offsets[center + 1]
        if not self.manifold[center]:
            return self.non_manifold(center, lo, hi)
        if self.several[center]:
            return self.several_fans(center, lo, hi)
        if self.closed[center]:
            return self.closed_fan(center, lo, hi)
        return self.open_fan(center, lo, hi)

    def open_fan(self, center: int, lo: int, hi: int) -> tuple[Rings, Spans]:
        """Rule 3, one open fan: its arcs in winding order; the first may start at the fan's open end."""
        d = hi - lo
        arcs, gaps = _find_arcs(self.seen[lo:hi], 0, d, 0)
        j = arcs[-1][1]
        closing_b = self.b[lo + j] if j < d else None  # the fan ends after the last arc
        rings = self.rings(center, self.a[lo:hi], self.b[lo:hi], arcs, gaps, closing_b)
        return rings, [(lo + i, lo + j) for i, j in arcs]

    def closed_fan(self, center: int, lo: int, hi: int) -> tuple[Rings, Spans]:
        """Rule 3, one closed fan: a cycle when none of its faces is visited, else its arcs, walked
        once around the doubled fan from just after the first visited face and opened after the
        widest gap (rule 5: the narrow gaps are the ones the ring can walk through)."""
        flags = self.seen[lo:hi]
        d = hi - lo
        cut = flags.find(1) + 1
        if not cut:
            return self.whole_closed_fan(lo, hi)
        stop = cut + d  # position stop - 1 is that first visited face again
        arcs, gaps = _find_arcs(flags * 2, cut, stop, 0)
        gaps[0] += stop - arcs[-1][1]  # the trailing gap continues the first
        widest = gaps.index(max(gaps))
        arcs, gaps = arcs[widest:] + arcs[:widest], gaps[widest:] + gaps[:widest]
        a, b = self.a[lo:hi] * 2, self.b[lo:hi] * 2
        rings = self.rings(center, a, b, arcs, gaps, b[arcs[-1][1]])
        spans: Spans = []
        for i, j in arcs:  # back from the doubled fan
            if j <= d:
                spans.append((lo + i, lo + j))
            elif i >= d:
                spans.append((lo + i - d, lo + j - d))
            else:
                spans += ((lo + i, hi), (lo, lo + j - d))
        return rings, spans

    def whole_closed_fan(self, lo: int, hi: int) -> tuple[Rings, Spans]:
        """Rules 4 and 8, a closed fan none of whose faces is visited: plain, the cycle repeats its
        first vertex; ``improved``, it starts at its highest vertex without the repeat (the decoder
        closes it)."""
        b = self.b[lo:hi]
        if not self.improved:
            return [b[-1:] + b], [(lo, hi)]
        top = b.index(max(b))
        return [b[top:] + b[:top]], [(lo, hi)]

    def several_fans(self, center: int, lo: int, hi: int) -> tuple[Rings, Spans]:
        """Rule 3, a center where several open fans meet (a bowtie): fan by fan; a gap of 3 before
        each later fan's arcs makes them separators (rule 5), as arcs of different fans share no face."""
        flags = self.seen[lo:hi]
        window = self.fan_starts[bisect_left(self.fan_starts, lo) : bisect_left(self.fan_starts, hi)]
        bounds = [p - lo for p in window] + [hi - lo]
        arcs: Spans = []
        gaps: list[int] = []
        fan_end = 0
        for n in range(len(bounds) - 1):
            fan_arcs, fan_gaps = _find_arcs(flags, bounds[n], bounds[n + 1], bounds[n] if n == 0 else 3)
            if fan_arcs:
                fan_end = bounds[n + 1]  # the end of the fan the last arc lies in
            arcs += fan_arcs
            gaps += fan_gaps
        j = arcs[-1][1]
        closing_b = self.b[lo + j] if j < fan_end else None
        rings = self.rings(center, self.a[lo:hi], self.b[lo:hi], arcs, gaps, closing_b)
        return rings, [(lo + i, lo + j) for i, j in arcs]

    def rings(
        self, center: int, a: list[int], b: list[int], arcs: Spans, gaps: list[int], closing_b: int | None
    ) -> Rings:
        """Rules 4, 5, 6 and 8: the rings of a manifold center's ``arcs`` (``a``, ``b`` of its fan).

        Each arc starts at its open end, ``a_i, b_i, ..., b_(j-1)`` (rule 4).
        Plain: every arc is a ring of its own (rule 6). ``improved``: one
        ring, through a gap of one or two visited faces, else after the center
        (rule 5); the last segment gets a trailing center where the decoder
        would close it and the visited face after the last arc, ``(a_j, b_j)``
        with ``b_j`` = ``closing_b`` (None: the fan ends there), does not
        already (rule 8).
        """
        if not self.improved:
            return [[a[i]] + b[i:j] for i, j in arcs]
        ring: list[int] = []
        segment = 0  # where the last segment starts in ring
        for n, ((i, j), gap) in enumerate(zip(arcs, gaps, strict=True)):
            if n and gap == 2:
                ring.append(a[i - 1])  # walk through both visited faces: one row
            elif n and gap > 2:
                ring.append(center)
                segment = len(ring)
            ring.append(a[i])  # after a gap of one this walks through it for free
            ring += b[i:j]
        if _closes_implicitly(ring, segment) and closing_b != ring[segment]:
            ring.append(center)
        return [ring]

    def non_manifold(self, center: int, lo: int, hi: int) -> tuple[Rings, Spans]:
        """Rules 7 and 8, a center without a fan order: its link's unvisited edges as trails; plain,
        each its own ring; ``improved``, one ring with the center between trails and a closed trail
        last (the decoder closes it, started at its highest vertex)."""
        edges = [(self.a[q], self.b[q]) for q in range(lo, hi) if not self.seen[q]]
        spans = [(q, q + 1) for q in range(lo, hi) if not self.seen[q]]
        chains = _trails(edges)
        if not self.improved:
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
            return [ring + last[top:-1] + last[:top]], spans
        ring += last
        if _closes_implicitly(last, 0):
            s, e = last[0], last[-1]
            emitted = {(self.a[q], self.b[q]) for q in range(lo, hi) if self.seen[q]}
            if (e, s) not in emitted and (s, e) not in emitted:
                ring.append(center)
        return [ring], spans
