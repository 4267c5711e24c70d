"""The sampling guards of :func:`mwl.model.generate.sample` (ours, not the paper's; docs/model.md,
"Masks during generation"): each narrows the choices the scaffold and the grammar allow at every level
of a row, never to none.

* Orientation (``orient``): drop the cells that could only close a face whose normal opposes the
  condition's surface normals there (:func:`_facing`).
* Surface (``surface``): keep the cells that can close a face whose centroid and new edges'
  midpoints lie on the occupied voxels, else those that come nearest (:func:`_on_surface`).
* Coverage (``coverage``): refuse EOS while the faces cover too little of the occupied voxels;
  the patch opened instead starts in a hole (:class:`Coverage`; the sampler re-draws the row).
* Overlap (``overlap``): at the finest level, drop the cells whose face would lie on a face the
  sequence already wrote, a second layer of surface (:class:`Overlap`).

Beside the guards, two experiments rewrite a sampled ring vertex instead of narrowing the choices:
the vertex snap (``snap``, :class:`Snap`) and the seam stitch (``stitch``, :class:`Stitch`).

The guards read the grammar only through :class:`Face`, the face a row's vertex would close.
Their tensors live on the model's device: orientation, surface and overlap add no host sync to
a row, coverage does (it reads whether an input asked to stop too early).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from mwl.geometry import ORIENT_NEIGHBOURS, surface_normals
from mwl.model.grid import Grid


@dataclass(frozen=True)
class Face:
    """The face ``(center, prev, q)`` that a row's vertex ``q`` would close: the fine cells
    ``[B, 3]`` of the patch center and of the previous vertex, and ``closes`` ``[B]``: the ring
    has a previous vertex, so a vertex does close a face (elsewhere no face is formed and the
    guards pass every cell)."""

    center: Tensor
    prev: Tensor
    closes: Tensor

    def except_where(self, opening: Tensor) -> Face:
        """This face for rows of which ``opening`` ``[B]`` open a new patch (a center id of the
        ``center_vocab`` form, known once level 0 is chosen): such a row closes no face, so its
        finer levels are not narrowed against the previous patch's face."""
        return Face(center=self.center, prev=self.prev, closes=self.closes & ~opening)


@dataclass
class Guards:
    """What the sampling guards read: the condition points ``[B, P, 3]`` and their unit normals
    ``[B, P, 3]`` (float64, where the model runs; orientation guard; ``None``: off), with a k-d
    tree of each condition's points where that is the CPU (:func:`_use_trees`), and the
    distance field ``[B, R, R, R]`` (surface guard; ``None``: off), and what the faces cover so
    far (coverage guard; ``None``: off)."""

    points: Tensor | None
    normals: Tensor | None
    trees: list | None
    distance: Tensor | None
    coverage: Coverage | None

    @classmethod
    def build(
        cls,
        voxel_coords: Tensor,
        points: Tensor,
        resolution: int,
        *,
        orient: bool,
        surface: bool,
        coverage: float | None,
    ) -> Guards:
        """The guards that are on for conditions ``voxel_coords`` ``[M, 4]`` and ``points``
        ``[B, P, 6]`` at ``resolution``: ``orient`` and ``surface`` switch theirs, ``coverage`` is
        the coverage guard's target share (``None``: off), as :class:`SamplingConfig` names them."""
        from scipy.spatial import cKDTree

        b = points.shape[0]
        condition = points.double() if orient else None  # (B, P, 6)
        trees = None
        if condition is not None and _use_trees(points.device):
            trees = [cKDTree(p[:, :3]) for p in condition.numpy()]
        distance = _surface_distance(voxel_coords, b, resolution) if surface else None
        covered = None if coverage is None else Coverage.build(voxel_coords, b, resolution, coverage)
        if condition is None:
            return cls(None, None, None, distance, covered)
        return cls(condition[:, :, :3], condition[:, :, 3:], trees, distance, covered)

    def normals_at(self, anchor: Tensor) -> Tensor:
        """Float64 ``[B, A, 3]``: the surface normal at each anchor ``[B, A, 3]`` (float64,
        normalised cube) by :func:`mwl.geometry.surface_normals`' rule: with the k-d trees on the
        CPU, else :func:`nearest_normals` on the device (the same numbers, no host copy)."""
        if self.trees is None:
            return nearest_normals(self.points, self.normals, anchor)
        normals, anchor = self.normals.numpy(), anchor.numpy()
        return torch.from_numpy(
            np.stack([surface_normals(t, n, a) for t, n, a in zip(self.trees, normals, anchor, strict=True)])
        )

    def narrow(
        self, allowed: Tensor, *, grid: Grid, level: int, parent: Tensor, face: Face, special: Tensor
    ) -> Tensor:
        """The ``allowed`` choices ``[B, V_level]`` of a row's level ``level`` (in the parent cells
        ``[B, 3]``) that the orientation and surface guards keep: facing cells, then those on the
        surface (else the least far off); where a guard would leave a row no choice, it keeps its
        choices. ``special`` ``[B]``: BOS / EOS rows, whose finer levels carry no penalty."""
        if self.points is not None:
            flipped = (~_facing(grid, self, parent, face, level)).float()  # (B, D^3)
            allowed = prefer(allowed, flipped, special, level, tie=0.0)
        if self.distance is not None:
            excess = _on_surface(grid, self.distance, parent, face, level)  # (B, D^3)
            allowed = prefer(allowed, excess, special, level, tie=SURFACE_TIE)
        return allowed


def _use_trees(device: torch.device) -> bool:
    """Whether the orientation guard asks scipy's k-d trees (built once per generation) for the
    nearest condition points: on the CPU, where the tensors are host memory and the brute force
    of :func:`nearest_normals` is ~25x slower (learning config: 512 anchors, 2,048 points); on an
    accelerator the brute force runs where the tensors are, with no host copy per row."""
    return device.type == "cpu"


NEAREST_CHUNK = 1 << 22  # distances [B, anchors, P] computed at a time by nearest_normals (32 MB float64)


def nearest_normals(points: Tensor, normals: Tensor, query: Tensor, k: int = ORIENT_NEIGHBOURS) -> Tensor:
    """:func:`mwl.geometry.surface_normals` in torch, batched, on the tensors' device: the same
    rule and, in float64, the same numbers (the orientation guard decides alike on every
    device; a test checks both on random inputs). The input surface's normal ``[B, A, 3]`` at
    each query point ``[B, A, 3]``: the mean of the unit normals ``[B, P, 3]`` of the ``k``
    points ``[B, P, 3]`` nearest to it, not renormalised.

    Exact brute force in the k-d tree's arithmetic: squared distances summed over x, y, z in
    that order, the ``k`` normals summed in order of distance (as numpy's mean does), then
    divided by ``k``; queries in chunks of ``NEAREST_CHUNK`` distances."""
    b, a, p = query.shape[0], query.shape[1], points.shape[1]
    k = min(k, p)
    batch = torch.arange(b, device=query.device)[:, None, None]
    chunk = max(1, NEAREST_CHUNK // max(b * p, 1))
    out = []
    for start in range(0, a, chunk):
        q = query[:, start : start + chunk, None]  # (B, c, 1, 3)
        diff = q[..., 0] - points[:, None, :, 0]  # (B, c, P)
        distance = diff * diff
        for axis in (1, 2):
            diff = q[..., axis] - points[:, None, :, axis]
            distance = distance + diff * diff
        nearest = distance.topk(k, dim=-1, largest=False).indices  # (B, c, k) by rising distance
        picked = normals[batch, nearest]  # (B, c, k, 3)
        total = picked[:, :, 0]
        for j in range(1, k):
            total = total + picked[:, :, j]
        out.append(total / k)
    return torch.cat(out, dim=1) if out else query.new_zeros(query.shape)


COVER_REACH = 1  # cells: a face covers the voxels within this Chebyshev distance of its points


@dataclass
class Coverage:
    """The coverage guard's state: the occupied voxels ``[B, R, R, R]``, those a generated face
    has come within ``COVER_REACH`` cells of, the share ``target`` of occupied voxels to reach
    before EOS, and ``seeking`` ``[B]``: the row asked for EOS too early, so the patch it opens
    instead must start at an uncovered voxel. When the model asks to stop while holes remain,
    it opens a new patch in one of them; the model itself chooses which and weaves it."""

    occupied: Tensor
    covered: Tensor
    target: float
    seeking: Tensor

    @classmethod
    def build(cls, voxel_coords: Tensor, b: int, resolution: int, target: float) -> Coverage:
        """Nothing covered yet of the occupied voxels ``voxel_coords`` ``[M, 4]`` of ``b`` inputs."""
        occupied = torch.zeros(
            b, resolution, resolution, resolution, dtype=torch.bool, device=voxel_coords.device
        )
        c = voxel_coords.long()
        occupied[c[:, 0], c[:, 1], c[:, 2], c[:, 3]] = True
        seeking = torch.zeros(b, dtype=torch.bool, device=voxel_coords.device)
        return cls(occupied, torch.zeros_like(occupied), target, seeking)

    def short(self) -> Tensor:
        """Bool ``[B]``: inputs whose faces cover less than ``target`` of the occupied voxels."""
        reached = (self.occupied & self.covered).sum((1, 2, 3))
        return reached < self.target * self.occupied.sum((1, 2, 3))

    def holes(self, grid: Grid, parent: Tensor, level: int) -> Tensor:
        """Bool ``[B, D^3]``: level-``level`` candidate cells holding an uncovered occupied voxel."""
        scale = grid.resolution // grid.resolutions[level]
        r = grid.resolutions[level]
        b = parent.shape[0]
        open_ = (self.occupied & ~self.covered).view(b, r, scale, r, scale, r, scale).any(6).any(4).any(2)
        cells = grid.children(parent, level)  # (B, D^3, 3)
        batch = torch.arange(b, device=parent.device)[:, None].expand(cells.shape[:2])
        return open_[batch, cells[..., 0], cells[..., 1], cells[..., 2]]

    def add(self, *, grid: Grid, face: Face, row: Tensor, fine: Tensor, opened: Tensor) -> None:
        """Mark what the ``face`` closed by ``row`` ``[B, n_levels]`` (finest cell ``fine`` ``[B, 3]``)
        covers, and end the search for a hole where ``opened`` ``[B]`` says the row started a patch."""
        vertex = grid.is_vertex(row[:, 0]) & ~opened
        formed = vertex & face.closes & ~(fine == face.center).all(-1)
        self.seeking &= ~opened
        for i in torch.nonzero(formed)[:, 0].tolist():
            corners = torch.stack([face.center[i], face.prev[i], fine[i]]).float()  # (3, 3)
            cells = _raster(corners, self.covered.shape[1])
            self.covered[i, cells[:, 0], cells[:, 1], cells[:, 2]] = True

    def seek(self, allowed: Tensor, *, grid: Grid, level: int, parent: Tensor, rows: Tensor) -> Tensor:
        """Narrow the level-``level`` choices ``allowed`` ``[B, V_level]`` (in the parent cells
        ``[B, 3]``) of ``rows`` ``[B]``, those the guard sent looking for a hole that now place the
        new patch's center, to the cells that hold an uncovered occupied voxel (where any is
        allowed). Level 0's patch-start columns are the center ids with center_vocab, else the
        vertex cells (the BOS form's center is the vertex after BOS)."""
        if not bool(rows.any()):
            return allowed
        miss = (~self.holes(grid, parent, level) & rows[:, None]).float()  # (B, D^3)
        penalty = miss
        if level == 0:
            penalty = allowed.new_zeros(allowed.shape, dtype=torch.float32)  # (B, V_0)
            start = grid.cells0 if grid.center_vocab else 0
            penalty[:, start : start + grid.cells0] = miss
        best = penalty.masked_fill(~allowed, float("inf")).amin(-1, keepdim=True)  # (B, 1)
        return allowed & (penalty <= best)


OVERLAP_NEAREST = 128  # earlier faces (nearest by centroid) a candidate face is tested against
OVERLAP_PLANE = 0.5  # cells: a probe this near an earlier face's plane, inside it, lies on that face
OVERLAP_PARALLEL = 0.8  # |cos| between the normals above which two faces can lie on each other
OVERLAP_PROBES = ((0.6, 0.2, 0.2), (0.2, 0.6, 0.2), (0.2, 0.2, 0.6), (1 / 3, 1 / 3, 1 / 3))
OVERLAP_HITS = 3  # probes of a candidate face on one earlier face that make it overlap


class Overlap:
    """The overlap guard (``overlap``; ours, not the paper's): the faces written so far, so that a ring
    vertex whose face ``(center, prev, q)`` would lie on one of them is dropped at the finest level.
    Sampled meshes of the learning model lay over a quarter of their faces on an earlier face (a
    second layer, whose edges match neither layer: boundary edges), the references 2 %.

    A candidate face overlaps an earlier face when at least ``OVERLAP_HITS`` of its interior probes
    (``OVERLAP_PROBES``, barycentric) lie within ``OVERLAP_PLANE`` cells of that face's plane and
    inside it, and the two normals are near parallel (``OVERLAP_PARALLEL``). A neighbour across a
    shared edge lies beside the earlier face, not on it, so it passes; a face folded back over it
    does not. Only the ``OVERLAP_NEAREST`` earlier faces nearest the edge ``(center, prev)`` are
    tested: a fixed shape, no host sync. Faces the decoder closes implicitly (rule 8) are not
    recorded.

    Each earlier face is kept as its first corner ``a`` ``[B, S, 3]``, its centroid, its unit normal
    and the map ``frame`` ``[B, S, 3, 3]`` of a point ``x`` to ``(u, v, h)`` with
    ``x - a = u (b - a) + v (c - a) + h n``: the probe lies on the face when ``u, v > 0``,
    ``u + v < 1`` and ``|h| < OVERLAP_PLANE``. A probe is linear in ``q``, so one product of each
    frame with the candidate cells serves every probe."""

    def __init__(self, *, batch: int, max_steps: int, device: torch.device) -> None:
        self.corner = torch.zeros(batch, max_steps, 3, device=device)
        self.centroid = torch.zeros(batch, max_steps, 3, device=device)
        self.normal = torch.zeros(batch, max_steps, 3, device=device)
        self.frame = torch.zeros(batch, max_steps, 3, 3, device=device)
        self.written = torch.zeros(batch, max_steps, dtype=torch.bool, device=device)
        self.count = 0
        self.weights = torch.tensor(OVERLAP_PROBES, device=device)  # (P, 3) of (center, prev, q)

    def add(self, *, face: Face, fine: Tensor, vertex: Tensor) -> None:
        """Record the face that the row just written (finest cell ``fine`` ``[B, 3]``, a vertex
        where ``vertex`` ``[B]``) closed, where it closed one with area."""
        a, b, c = face.center.float(), face.prev.float(), fine.float()  # (B, 3)
        normal = torch.linalg.cross(b - a, c - a)
        length = normal.norm(dim=-1)
        unit = normal / length.clamp(min=1e-9)[:, None]
        ok = vertex & face.closes & (length > 1e-6)
        basis = torch.stack([b - a, c - a, unit], -1)  # (B, 3, 3): columns e1, e2, n
        basis = torch.where(ok[:, None, None], basis, torch.eye(3, device=basis.device))
        i = self.count
        self.corner[:, i], self.centroid[:, i], self.normal[:, i] = a, (a + b + c) / 3, unit
        self.frame[:, i] = torch.linalg.inv(basis)
        self.written[:, i] = ok
        self.count += 1

    def penalty(self, grid: Grid, *, parent: Tensor, face: Face, level: int) -> Tensor:
        """Float ``[B, D^3]``: 1 for the finest-level candidate cells (in the parent cells ``[B, 3]``)
        whose face would overlap an earlier face, else 0; 0 at coarser levels and where no face is
        formed."""
        cells = grid.children(parent, level)  # (B, C, 3), C = D^3
        if self.count == 0 or grid.resolution != grid.resolutions[level]:
            return torch.zeros(cells.shape[:2], device=cells.device)
        k = min(self.count, OVERLAP_NEAREST)
        written = self.written[:, : self.count]  # (B, S)
        center, prev = face.center.float(), face.prev.float()  # (B, 3)
        middle = ((center + prev) / 2)[:, None]  # (B, 1, 3)
        far = (self.centroid[:, : self.count] - middle).square().sum(-1)
        nearest = far.masked_fill(~written, float("inf")).topk(k, dim=1, largest=False).indices  # (B, K)
        batch = torch.arange(cells.shape[0], device=cells.device)[:, None]
        frame, corner = self.frame[batch, nearest], self.corner[batch, nearest]  # (B, K, 3, 3), (B, K, 3)
        normal, live = self.normal[batch, nearest], written[batch, nearest]  # (B, K, 3), (B, K)
        q = cells.float()  # (B, C, 3)
        w = self.weights  # (P, 3)
        fixed = w[None, :, 0, None] * center[:, None] + w[None, :, 1, None] * prev[:, None]  # (B, P, 3)
        base = torch.einsum("bkij,bpkj->bpki", frame, fixed[:, :, None] - corner[:, None])  # (B, P, K, 3)
        moved = torch.einsum("bkij,bcj->bcki", frame, q)  # (B, C, K, 3)
        uvh = base[:, None] + w[None, None, :, 2, None, None] * moved[:, :, None]  # (B, C, P, K, 3)
        u, v, h = uvh.unbind(-1)
        on = (u > 0) & (v > 0) & (u + v < 1) & (h.abs() < OVERLAP_PLANE)  # (B, C, P, K)
        new_normal = torch.linalg.cross((prev - center)[:, None].expand_as(q), q - center[:, None])
        new_normal = new_normal / new_normal.norm(dim=-1, keepdim=True).clamp(min=1e-9)  # (B, C, 3)
        parallel = (new_normal @ normal.transpose(1, 2)).abs() > OVERLAP_PARALLEL  # (B, C, K)
        hits = (on.sum(2) >= OVERLAP_HITS) & parallel & live[:, None]
        return torch.where(face.closes[:, None], hits.any(-1).float(), 0.0)


class Snap:
    """The vertex snap (``snap``; ours, not the paper's): a ring vertex written within ``reach``
    cells (Chebyshev) of a vertex the sequence already wrote, without being one, is written as that
    vertex instead (the nearest, the earliest on a tie), so the patch reuses its neighbour's vertex
    where the model would place a near-duplicate a cell away and leave a seam open. Never onto the
    current face's center or previous vertex (a face without area). The rows that follow read the
    snapped row. Tensors ``[B, max_steps, 3]`` of the fine cells written, on the model's device."""

    def __init__(self, *, batch: int, max_steps: int, reach: int, device: torch.device) -> None:
        self.cells = torch.zeros(batch, max_steps, 3, dtype=torch.long, device=device)
        self.written = torch.zeros(batch, max_steps, dtype=torch.bool, device=device)
        self.reach, self.count = reach, 0

    def apply(
        self, grid: Grid, *, row: Tensor, fine: Tensor, face: Face, ring: Tensor
    ) -> tuple[Tensor, Tensor]:
        """``row`` ``[B, n_levels]`` and its fine cell ``[B, 3]``, snapped where ``ring`` ``[B]``
        (a ring vertex row) allows and an earlier vertex lies within reach."""
        if self.count == 0:
            return row, fine
        past, written = self.cells[:, : self.count], self.written[:, : self.count]  # (B, S, 3), (B, S)
        offset = past - fine[:, None]  # (B, S, 3)
        distance = offset.abs().amax(-1)  # (B, S) Chebyshev, in cells
        reused = (written & (distance == 0)).any(1)  # the row already writes an earlier vertex
        ok = written & (distance <= self.reach)
        ok &= ~(past == face.center[:, None]).all(-1) & ~(past == face.prev[:, None]).all(-1)
        snap = ring & ok.any(1) & ~reused  # (B,)
        order = torch.where(ok, (offset * offset).sum(-1), torch.iinfo(torch.long).max)  # (B, S)
        target = past[torch.arange(len(fine), device=fine.device), order.argmin(1)]  # (B, 3)
        fine = torch.where(snap[:, None], target, fine)
        return torch.where(snap[:, None], grid.vertex_row(fine), row), fine

    def add(self, fine: Tensor, vertex: Tensor) -> None:
        """Record the row just written: its fine cell ``[B, 3]`` where ``vertex`` ``[B]``."""
        self.cells[:, self.count] = fine
        self.written[:, self.count] = vertex
        self.count += 1


STITCH_CANDIDATES = 8  # nearest stitch targets of a row checked for a fit


class Stitch:
    """The seam stitch (``stitch``; ours, not the paper's): a ring vertex ``q`` whose face
    ``(center, prev, q)`` could close an open edge of the faces written so far, from the other side,
    by being a vertex a cell or two away, is written as that vertex. The open edges are the directed
    edges ``u -> v`` of the faces so far that no face runs the other way (``v -> u``): the face
    closes ``u -> prev`` across its edge ``prev -> q`` when ``q = u``, and ``center -> v`` across
    ``q -> center`` when ``q = v``. The first ring vertex of a fan (or of a segment after the center
    row that separates it) closes no face yet, but the fan's first face ``(center, q, next)`` will
    run ``center -> q``, so ``q = u`` of an open ``u -> center`` is taken there. So where the model writes a vertex a cell beside its neighbour's,
    leaving a seam, the two patches share the edge instead, wound alike. A stitch never makes an
    edge that three faces use, or two faces wound alike (:meth:`fits`). The nearest such vertex
    within ``reach`` cells (Chebyshev) of ``q`` is taken (of the ``STITCH_CANDIDATES`` nearest, the
    first that fits; the earliest edge on a tie); a ``q`` that closes an open edge itself stays. The rows that follow read the stitched row. Faces the decoder closes
    implicitly (rule 8) are not recorded. Tensors ``[B, 3 max_steps, ...]`` of the directed edges
    written, on the model's device; no host sync."""

    def __init__(self, *, batch: int, max_steps: int, reach: int, device: torch.device) -> None:
        slots = 3 * max_steps
        self.tail = torch.zeros(batch, slots, 3, dtype=torch.long, device=device)
        self.head = torch.zeros(batch, slots, 3, dtype=torch.long, device=device)
        self.written = torch.zeros(batch, slots, dtype=torch.bool, device=device)
        self.twinned = torch.zeros(batch, slots, dtype=torch.bool, device=device)  # a face runs v -> u
        self.reach, self.count = reach, 0

    def targets(self, face: Face) -> tuple[Tensor, Tensor]:
        """The vertices ``[B, E, 3]`` whose face ``(center, prev, vertex)`` closes an open edge (for
        a fan's first ring vertex: whose first face will), and which of the ``E`` edges written so
        far offer one (bool ``[B, E]``)."""
        tail, head = self.tail[:, : self.count], self.head[:, : self.count]  # (B, E, 3)
        open_ = self.written[:, : self.count] & ~self.twinned[:, : self.count]
        closes = face.closes[:, None]
        into_prev = open_ & (head == face.prev[:, None]).all(-1) & closes  # u -> prev: closed by q = u
        from_center = open_ & (tail == face.center[:, None]).all(-1) & closes  # center -> v: by q = v
        into_center = open_ & (head == face.center[:, None]).all(-1) & ~closes  # u -> center: the fan's
        # first face (center, q, next) runs center -> q, so q = u closes it
        target = torch.where((into_prev | into_center)[..., None], tail, head)
        own = (target == face.center[:, None]).all(-1) | ((target == face.prev[:, None]).all(-1) & closes)
        return target, (into_prev | from_center | into_center) & ~own

    def apply(
        self, grid: Grid, *, row: Tensor, fine: Tensor, face: Face, ring: Tensor
    ) -> tuple[Tensor, Tensor]:
        """``row`` ``[B, n_levels]`` and its fine cell ``[B, 3]``, stitched where ``ring`` ``[B]`` (a
        ring vertex row) allows and a vertex that closes an open edge lies within reach."""
        if self.count == 0:
            return row, fine
        target, ok = self.targets(face)  # (B, E, 3), (B, E)
        offset = target - fine[:, None]  # (B, E, 3)
        ok &= ring[:, None] & (offset.abs().amax(-1) <= self.reach)
        order = torch.where(ok, (offset * offset).sum(-1), torch.iinfo(torch.long).max)  # (B, E)
        nearest = order.topk(min(STITCH_CANDIDATES, self.count), dim=1, largest=False).indices  # (B, T)
        batch = torch.arange(len(fine), device=fine.device)[:, None]
        candidate, good = target[batch, nearest], ok[batch, nearest]  # (B, T, 3), (B, T)
        good &= self.fits(candidate, face)
        first = torch.where(good, torch.arange(good.shape[1], device=fine.device), good.shape[1]).argmin(1)
        pick = candidate[batch[:, 0], first]  # (B, 3) the nearest good one
        stitch = good.any(1)
        fine = torch.where(stitch[:, None], pick, fine)
        return torch.where(stitch[:, None], grid.vertex_row(fine), row), fine

    def fits(self, q: Tensor, face: Face) -> Tensor:
        """Bool ``[B, T]``: the face ``(center, prev, q)`` of each candidate ``q`` ``[B, T, 3]`` runs
        its new edges ``prev -> q`` and ``q -> center`` (a fan's first ring vertex: ``center -> q``)
        where no face runs yet, and across no edge that two faces share already: it adds no edge
        used by three faces or by two faces wound alike."""
        tail, head = self.tail[:, None, : self.count], self.head[:, None, : self.count]  # (B, 1, E, 3)
        written, twinned = self.written[:, None, : self.count], self.twinned[:, None, : self.count]
        fits = torch.ones(q.shape[:2], dtype=torch.bool, device=q.device)
        center, prev = face.center[:, None].expand_as(q), face.prev[:, None].expand_as(q)
        closes = face.closes[:, None]
        for u, v, where in ((prev, q, closes), (q, center, closes), (center, q, ~closes)):
            u, v = u[:, :, None], v[:, :, None]  # (B, T, 1, 3)
            same = written & (tail == u).all(-1) & (head == v).all(-1)  # (B, T, E)
            full = written & twinned & (tail == v).all(-1) & (head == u).all(-1)
            fits &= ~((same | full).any(-1) & where)
        return fits

    def add(self, *, face: Face, fine: Tensor, vertex: Tensor) -> None:
        """Record the directed edges of the face that the row just written (finest cell ``fine``
        ``[B, 3]``, a ring vertex where ``vertex`` ``[B]``) closed, where it closed one."""
        formed = vertex & face.closes & ~(fine == face.center).all(-1) & ~(fine == face.prev).all(-1)
        corners = (face.center, face.prev, fine)
        for i in range(3):
            u, v = corners[i], corners[(i + 1) % 3]  # (B, 3)
            tail, head = self.tail[:, : self.count], self.head[:, : self.count]
            twin = self.written[:, : self.count] & (tail == v[:, None]).all(-1) & (head == u[:, None]).all(-1)
            self.twinned[:, : self.count] |= twin & formed[:, None]
            self.tail[:, self.count], self.head[:, self.count] = u, v
            self.written[:, self.count] = formed
            self.twinned[:, self.count] = twin.any(1)
            self.count += 1


def _raster(corners: Tensor, resolution: int) -> Tensor:
    """Long ``[N, 3]``: the cells within ``COVER_REACH`` of points spaced at most half a cell
    apart over the triangle ``corners`` ``[3, 3]`` (cell coordinates)."""
    a, b, c = corners
    steps = int(torch.stack([(b - a).norm(), (c - a).norm(), (c - b).norm()]).max().item() * 2) + 1
    t = torch.linspace(0, 1, steps + 1, device=corners.device)
    u, v = torch.meshgrid(t, t, indexing="ij")
    keep = u + v <= 1 + 1e-6
    points = a + u[keep, None] * (b - a) + v[keep, None] * (c - a)  # (N, 3)
    reach = torch.arange(-COVER_REACH, COVER_REACH + 1, device=corners.device)
    offsets = torch.cartesian_prod(reach, reach, reach)  # (K, 3)
    cells = (points.round().long()[:, None] + offsets).reshape(-1, 3)
    return cells.clamp(0, resolution - 1).unique(dim=0)


def prefer(allowed: Tensor, penalty: Tensor, special: Tensor, level: int, tie: float) -> Tensor:
    """The ``allowed`` choices ``[B, V_level]`` whose ``penalty`` (``[B, D^3]``, over the vertex
    cells) lies within ``tie`` of the lowest allowed one: a guard's preference that never leaves a
    row without a choice. The BOS / EOS (and center-range) columns after the vertex cells at
    level 0, and the finer levels of BOS / EOS rows (``special``), carry no penalty."""
    if level == 0:
        penalty = torch.cat(
            [penalty, penalty.new_zeros(penalty.shape[0], allowed.shape[1] - penalty.shape[1])], 1
        )
    else:
        penalty = penalty.masked_fill(special[:, None], 0.0)
    best = penalty.masked_fill(~allowed, float("inf")).amin(-1, keepdim=True)  # (B, 1)
    return allowed & (penalty <= best + tie)


def _facing(grid: Grid, guards: Guards, parent: Tensor, face: Face, level: int) -> Tensor:
    """Bool ``[B, D^3]``: level-``level`` candidate cells in which the face ``(center, prev, q)``
    can face the way the surface does, for some finest cell ``q`` of the candidate. True
    everywhere when the ring has no previous vertex (no face is formed); degenerate faces are
    never masked, so only flips are removed.

    The surface normal is :func:`mwl.geometry.surface_normals` at an anchor (the mean normal of
    the condition points nearest to it; :func:`mwl.geometry.rewind_faces` applies the same rule
    to the decoded faces). At the finest level the anchor is each candidate face's own centroid
    (where the face lies, so edges and thin parts are judged right: the learning benchmark
    measured about 4 % of the on-surface face area wound wrong with one anchor per row). At coarser
    levels, where a candidate is a block of cells, it is the edge ``(center, prev)``, and a
    block's corners are tested, so a block that straddles the boundary stays allowed.

    ``guards.points`` and ``guards.normals``: the condition points in the normalised cube and
    their unit normals, as the encoder sees them; a decoded face ``(c, p, q)`` faces along
    ``(p - c) x (q - c)``."""
    scale = grid.resolution // grid.resolutions[level]
    cells = grid.children(parent, level)  # (B, D^3, 3) at this level's resolution
    corner = torch.tensor(
        [[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], device=cells.device
    ) * (scale - 1)  # (8, 3) finest-cell offsets of a cell's corners
    q = (cells[:, :, None] * scale + corner).float()  # (B, D^3, 8, 3) finest cells
    center, prev = face.center.float(), face.prev.float()  # (B, 3)
    edge = (prev - center)[:, None, None].expand_as(q)
    normal = torch.cross(edge, q - center[:, None, None], dim=-1)  # (B, D^3, 8, 3)
    if scale == 1:
        anchor = (center[:, None] + prev[:, None] + q[:, :, 0]) / 3  # (B, D^3, 3) face centroids
    else:
        anchor = ((center + prev) / 2)[:, None]  # (B, 1, 3) the edge's midpoint
    anchor = ((anchor + 0.5) / grid.resolution - 0.5).double()  # normalised cube
    surface = guards.normals_at(anchor).float()  # (B, A, 3), A = D^3 or 1
    facing = ((normal * surface[:, :, None]).sum(-1) >= 0).any(-1)  # (B, D^3)
    return facing | ~face.closes[:, None]


SURFACE_SLACK = 1.75  # cells: a probe within the 3x3x3 neighbourhood of an occupied cell is on the surface
SURFACE_TIE = 0.5  # cells: when no choice is on the surface, keep those within this of the nearest


def _surface_distance(voxel_coords: Tensor, b: int, resolution: int) -> Tensor:
    """Float ``[B, R, R, R]``: Euclidean distance in cells from each cell to the nearest occupied one
    (scipy's exact distance transform, once per generation; CPU, about 0.2 s per input at 128^3)."""
    from scipy.ndimage import distance_transform_edt

    empty = np.ones((b, resolution, resolution, resolution), dtype=bool)
    c = voxel_coords.long().cpu().numpy()
    empty[c[:, 0], c[:, 1], c[:, 2], c[:, 3]] = False
    distance = np.stack(
        [distance_transform_edt(e) if (~e).any() else np.full(e.shape, np.inf) for e in empty]
    )
    return torch.as_tensor(distance, dtype=torch.float32, device=voxel_coords.device)


def _on_surface(grid: Grid, distance: Tensor, parent: Tensor, face: Face, level: int) -> Tensor:
    """Float ``[B, D^3]``, 0 for the level-``level`` candidate cells that can hold a ``q`` whose face
    ``(center, prev, q)`` keeps its centroid and the midpoints of its new edges ``(prev, q)``,
    ``(center, q)`` within ``SURFACE_SLACK`` cells of an occupied voxel. A coarse cell is judged
    at its center with the slack widened by how far its fine cells can move each probe (the
    distance is 1-Lipschitz), so no cell that holds a valid ``q`` is masked; else how many
    cells its worst probe lies beyond that. 0 where no face is formed (no previous ring vertex)."""
    scale = grid.resolution // grid.resolutions[level]
    cells = grid.children(parent, level).float() * scale + (scale - 1) / 2  # (B, D^3, 3) centers, fine units
    center, prev = face.center.float()[:, None], face.prev.float()[:, None]  # (B, 1, 3)
    probes = torch.stack([(center + prev + cells) / 3, (prev + cells) / 2, (center + cells) / 2], 2)
    index = probes.round().long().clamp(0, grid.resolution - 1)  # (B, D^3, 3 probes, 3)
    batch = torch.arange(cells.shape[0], device=cells.device)[:, None, None].expand(index.shape[:3])
    found = distance[batch, index[..., 0], index[..., 1], index[..., 2]]  # (B, D^3, 3)
    reach = (scale - 1) / 2 * 3**0.5  # farthest fine cell from the center
    per_probe = torch.full((3,), reach / 2, device=cells.device)  # filled on the device: no copy
    per_probe[0] = reach / 3
    slack = SURFACE_SLACK + per_probe
    if scale > 1:
        slack = slack + 3**0.5 / 2  # the coarse probe was rounded to a cell
    excess = (found - slack).amax(-1).clamp(min=0)  # (B, D^3) cells beyond the slack
    return torch.where(~face.closes[:, None], 0.0, excess)
