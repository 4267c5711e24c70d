"""Batched autoregressive generation (paper §3.3–3.4, docs/model.md).

Each step emits one row (a whole vertex, coarse to fine). Speed-ups: a self-attention
KV cache in every layer of every level (``use_cache``) and a cache of F[l]'s projections
(``use_cross_cache``: the cross-attention keys / values and the pointer keys of every voxel
projected once per generation, the chosen parent's gathered per step). A row makes no host
sync but the EOS check every ``DONE_CHECK_ROWS`` rows (the guards' tensors live on the
model's device; the coverage guard, when on, still syncs). Masks: the scaffold (cells
without voxels get -inf, at level l > 0 within the chosen parent) and the token grammar, so
every output decodes:

* BOS form: ``BOS, center, ring, ring, [ring ...], (BOS ... | EOS)``; the first row is BOS.
* center_vocab: ``center', ring, ring, [ring ...], (center' ... | EOS)``.
* A ring vertex differs from the previous vertex. The center may appear inside a ring
  only after a segment of >= 2 vertices: it separates two chains around it, or trails
  an open chain (the tokenizer's traversal rules 5 and 8); a new segment or the next
  patch / EOS follows it. A patch ends (next patch or EOS) after a segment of >= 2
  vertices or right after such a center row. A cell whose every (occupied)
  completion is forbidden is masked at the coarser levels already, so a finer level
  never runs out of choices. EOS is the fallback when nothing else is allowed.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial

import numpy as np
import torch
from torch import Tensor

from mwl.geometry import ORIENT_NEIGHBOURS, surface_normals
from mwl.model.grid import PAD, VoxelLevels

NEG_INF = float("-inf")
DONE_CHECK_ROWS = 8  # rows between the checks whether every input is done (each a host sync)
DRAW_ROWS = 256  # rows of uniforms each input's generator draws at a time (one generator per input)


@dataclass(frozen=True)
class SamplingConfig:
    """How meshes are sampled: the one set of settings that :func:`sample`,
    ``MeshWeaver.generate``, the prediction writer and ``GenerationEval`` take.

    ``temperature`` 0 is greedy (the paper samples at 0.5); ``top_k`` / ``top_p`` filter
    before sampling. ``seed``: each input's stream is ``input_seed(seed, name)`` in
    ``mwl predict``. Rows per mesh: ``max_steps``, else ``2 * max_faces``. ``scaffold``:
    mask empty voxels (``None``: the model config's default). ``orient`` and ``surface``:
    the orientation and surface guards; ``coverage``: the coverage guard, the share of occupied
    voxels the faces must reach before EOS (docs/model.md; all three ours, not the paper's).
    ``candidates``: best of n in ``mwl predict``: ``MeshWeaverModule.predict_step`` samples that
    many sequences per input and the writer keeps the one whose surface lies nearest the
    condition's points (``generate`` itself samples one per input)."""

    temperature: float = 0.5
    top_p: float | None = None
    top_k: int | None = None
    seed: int = 0
    max_faces: int = 8000
    max_steps: int | None = None
    scaffold: bool | None = None
    orient: bool = True
    surface: bool = False
    coverage: float | None = None
    candidates: int = 1

    def __post_init__(self) -> None:
        if self.candidates < 1:
            raise ValueError(f"candidates must be >= 1, got {self.candidates}")
        if self.coverage is not None and not 0 < self.coverage <= 1:
            raise ValueError(f"coverage must be in (0, 1], got {self.coverage}")
        if self.temperature < 0:
            raise ValueError(f"temperature must be >= 0, got {self.temperature}")
        if self.top_p is not None and not 0 < self.top_p <= 1:
            raise ValueError(f"top_p must be in (0, 1], got {self.top_p}")
        if self.top_k is not None and self.top_k < 1:
            raise ValueError(f"top_k must be >= 1, got {self.top_k}")
        if self.max_faces < 1 or (self.max_steps is not None and self.max_steps < 1):
            raise ValueError(
                f"need max_faces >= 1 and max_steps >= 1, got {self.max_faces}, {self.max_steps}"
            )

    @property
    def steps_limit(self) -> int:
        """Decoding rows allowed: ``max_steps``, else ``2 * max_faces`` (a mesh needs ~1.6 rows per face)."""
        return self.max_steps if self.max_steps is not None else 2 * self.max_faces


DEFAULT_SAMPLING = SamplingConfig()


@dataclass
class Sampled:
    """Generated rows ``tokens`` ``[B, L, n_levels]`` (PAD after each length), ``lengths`` ``[B]``
    (EOS row included) and, when asked for, the raw (unmasked) logits of every level
    ``[B, L, V_l]`` (levels > 0 of BOS/EOS rows hold the logits of a null parent)."""

    tokens: Tensor
    lengths: Tensor
    logits: list[Tensor] | None


@dataclass
class _Grammar:
    """Per-sample patch state: ``ring`` = -2 before the first patch, -1 after a BOS (center
    expected), else vertices of the current ring segment (since the center or since the
    center row that separated it); ``separated``: the last row was such a center row;
    center / previous fine cells."""

    ring: Tensor
    separated: Tensor
    center: Tensor
    prev: Tensor


@torch.no_grad()
def sample(
    model,
    voxel_coords: Tensor,
    points: Tensor,
    sampling: SamplingConfig = DEFAULT_SAMPLING,
    *,
    generator: torch.Generator | Sequence[torch.Generator] | None = None,
    use_cache: bool = True,
    use_cross_cache: bool = True,
    return_logits: bool = False,
    progress: Callable[[int, Tensor, Tensor], None] | None = None,
) -> Sampled:
    """Generate up to ``sampling.steps_limit`` rows for each of the ``B = points.shape[0]`` conditions.

    ``voxel_coords`` ``[M, 4]`` (batch index, cell at resolution R) and ``points``
    ``[B, P, 6]`` as in :class:`mwl.batch.MeshBatch`; ``sampling`` says how
    (:class:`SamplingConfig`). ``generator`` makes it reproducible: one for the batch
    (``torch.multinomial``), or one per condition, whose uniforms :class:`_Uniforms` draws a
    block of rows at a time for :func:`_inverse_cdf`, so that each condition's output depends
    only on its own stream, whatever else shares the batch. ``progress(step, tokens, done)``
    is called after every decoded row (``tokens[B, step + 1, n_levels]`` so far). The
    orientation guard masks, at every level, the cells that could only close a face whose
    normal opposes the condition's surface normals there (:func:`_facing`). The surface guard
    keeps, at every level, only the cells that can close a face whose centroid and new edges'
    midpoints lie on the occupied voxels, or when there are none the cells that come nearest
    (:func:`_on_surface`).
    """
    max_steps = sampling.steps_limit
    scaffold = model.config.scaffold if sampling.scaffold is None else sampling.scaffold
    grid, dec = model.grid, model.decoder
    n = grid.n_levels
    b = points.shape[0]
    device = points.device
    voxels, prefix = model.encode(voxel_coords, points)
    g = prefix.shape[1]
    arange_b = torch.arange(b, device=device)
    projected = [  # F[l]'s cross-attention keys / values and pointer keys, once per generation
        (model.project_kv(lv, voxels), model.project_keys(lv, voxels)) if use_cross_cache else (None, None)
        for lv in range(n)
    ]
    caches = dec.new_caches(g + max_steps) if use_cache else None
    history: list[Tensor | None] = [None] * n

    def run(level: int, x: Tensor, start: int) -> Tensor:
        if caches is not None:
            return dec.run_level(level, x, start, caches[level])
        history[level] = x if history[level] is None else torch.cat([history[level], x], dim=1)
        return dec.run_level(level, history[level])[:, -x.shape[1] :]

    # Prefill the condition tokens through every level (their choices are "none").
    dec.cascade(prefix, lambda lv, h: torch.full(h.shape[:2], PAD, device=device), partial(run, start=0))

    tokens = torch.full((b, max_steps, n), PAD, dtype=torch.long, device=device)
    lengths = torch.zeros(b, dtype=torch.long, device=device)
    done = torch.zeros(b, dtype=torch.bool, device=device)
    logits_out = [[] for _ in range(n)] if return_logits else None
    fine_zero = torch.zeros(b, 3, dtype=torch.long, device=device)
    state = _Grammar(
        torch.full((b,), -2, dtype=torch.long, device=device), torch.zeros_like(done), fine_zero, fine_zero
    )
    seen = torch.zeros(b, 2, dtype=torch.bool, device=device)  # a center / a vertex was emitted
    guards = _Guards.build(voxel_coords, points, grid.resolution, sampling)
    uniforms = None
    if generator is not None and not isinstance(generator, torch.Generator) and sampling.temperature > 0:
        uniforms = _Uniforms(generator, b, n + 1, device)  # a column per level, one for the EOS re-draw
    x = model.embedding.start(b)  # (B, 1, D)
    for step in range(max_steps):
        anchors = (torch.stack([state.center, state.prev], dim=1), seen)  # what the locality bias reads
        if uniforms is not None:
            draw = uniforms.row(step)  # (B, n + 1)
        else:
            draw = generator if isinstance(generator, torch.Generator) else None
        pick = _RowPicker(
            model, voxels, projected, state, anchors, scaffold, guards, sampling, draw, logits_out
        )
        dec.cascade(x, pick, partial(run, start=g + step))
        row, parent = pick.row, pick.parent
        live = ~done
        tokens[:, step] = torch.where(live[:, None], row, PAD)
        lengths = torch.where(live, step + 1, lengths)
        done |= row[:, 0] == grid.eos
        vertex = grid.is_vertex(row[:, 0])
        opened = grid.is_center(row[:, 0]) if grid.center_vocab else vertex & (state.ring == -1)
        seen = seen | torch.stack([opened, vertex], dim=1)
        if guards.coverage is not None:
            guards.coverage.add(grid, state, row, parent, opened)
        state = _advance(grid, state, row, parent)
        if progress is not None:
            progress(step, tokens[:, : step + 1], done)
        # rows after every input is done write nothing, so checking every few rows keeps the output
        if (step + 1) % DONE_CHECK_ROWS == 0 and bool(done.all()):
            break
        x = model.embedding(row, arange_b, voxels.feats)[:, None]  # (B, 1, D)
    steps = int(lengths.max())
    tokens = tokens[:, :steps]
    logits = [torch.stack(ls, dim=1)[:, :steps] for ls in logits_out] if logits_out is not None else None
    return Sampled(tokens, lengths, logits)


class _Uniforms:
    """Each input's uniforms in [0, 1) for :func:`_inverse_cdf`, drawn from its own generator
    ``DRAW_ROWS`` rows at a time: a block ``[B, DRAW_ROWS, columns]`` (float64, on the model's
    device). The Python loop over the generators runs once a block instead of at every row and
    level, and an input's draws depend on its generator alone: not on the batch, its order, or
    ``max_steps``."""

    def __init__(
        self, generators: Sequence[torch.Generator], batch: int, columns: int, device: torch.device
    ) -> None:
        if len(generators) != batch:
            raise ValueError(f"need one generator per input, got {len(generators)} for {batch} inputs")
        self.generators, self.columns, self.device = list(generators), columns, device
        self.block: Tensor | None = None

    def row(self, step: int) -> Tensor:
        """Float64 ``[B, columns]``: the uniforms of row ``step`` (rows are asked for in order)."""
        if step % DRAW_ROWS == 0:
            self.block = torch.stack(
                [
                    torch.rand(DRAW_ROWS, self.columns, generator=g, device=g.device, dtype=torch.float64)
                    for g in self.generators
                ]
            ).to(self.device)  # (B, DRAW_ROWS, columns)
        return self.block[:, step % DRAW_ROWS]


@dataclass
class _Guards:
    """What the sampling guards read: the condition points ``[B, P, 3]`` and their unit normals
    ``[B, P, 3]`` (float64, where the model runs; orientation guard; ``None``: off), with a k-d
    tree of each condition's points where that is the CPU (:func:`_use_trees`), and the
    distance field ``[B, R, R, R]`` (surface guard; ``None``: off), and what the faces cover so
    far (coverage guard; ``None``: off)."""

    points: Tensor | None
    normals: Tensor | None
    trees: list | None
    distance: Tensor | None
    coverage: _Coverage | None

    @classmethod
    def build(
        cls, voxel_coords: Tensor, points: Tensor, resolution: int, sampling: SamplingConfig
    ) -> _Guards:
        from scipy.spatial import cKDTree

        b = points.shape[0]
        condition = points.double() if sampling.orient else None  # (B, P, 6)
        trees = None
        if condition is not None and _use_trees(points.device):
            trees = [cKDTree(p[:, :3]) for p in condition.numpy()]
        distance = _surface_distance(voxel_coords, b, resolution) if sampling.surface else None
        coverage = None
        if sampling.coverage is not None:
            coverage = _Coverage.build(voxel_coords, b, resolution, sampling.coverage)
        if condition is None:
            return cls(None, None, None, distance, coverage)
        return cls(condition[:, :, :3], condition[:, :, 3:], trees, distance, coverage)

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
class _Coverage:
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
    def build(cls, voxel_coords: Tensor, b: int, resolution: int, target: float) -> _Coverage:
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

    def holes(self, grid, parent: Tensor, level: int) -> Tensor:
        """Bool ``[B, D^3]``: level-``level`` candidate cells holding an uncovered occupied voxel."""
        scale = grid.resolution // grid.resolutions[level]
        r = grid.resolutions[level]
        b = parent.shape[0]
        open_ = (self.occupied & ~self.covered).view(b, r, scale, r, scale, r, scale).any(6).any(4).any(2)
        cells = grid.children(parent, level)  # (B, D^3, 3)
        batch = torch.arange(b, device=parent.device)[:, None].expand(cells.shape[:2])
        return open_[batch, cells[..., 0], cells[..., 1], cells[..., 2]]

    def add(self, grid, state: _Grammar, row: Tensor, fine: Tensor, opened: Tensor) -> None:
        """Mark what the face closed by ``row`` (finest cell ``fine`` ``[B, 3]``) covers, and end
        the search for a hole where ``opened`` ``[B]`` says the row started a patch."""
        vertex = grid.is_vertex(row[:, 0]) & ~opened
        formed = vertex & (state.ring >= 1) & ~(fine == state.center).all(-1)
        self.seeking &= ~opened
        for i in torch.nonzero(formed)[:, 0].tolist():
            corners = torch.stack([state.center[i], state.prev[i], fine[i]]).float()  # (3, 3)
            cells = _raster(corners, self.covered.shape[1])
            self.covered[i, cells[:, 0], cells[:, 1], cells[:, 2]] = True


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


class _RowPicker:
    """The ``choose`` of one decoding row's level cascade: score level ``l``'s hidden state,
    mask it (scaffold, grammar, guards), pick; the choice narrows level ``l + 1`` to its cell.
    After the cascade ``row`` ``[B, n_levels]`` holds the choices and ``parent`` ``[B, 3]``
    the finest cell. ``draw``: the row's uniforms ``[B, n_levels + 1]`` (:class:`_Uniforms`), or
    the one generator (or None) that ``torch.multinomial`` draws from."""

    def __init__(
        self, model, voxels, projected, state, anchors, scaffold, guards, sampling, draw, logits_out
    ):
        self.model, self.voxels, self.projected, self.state = model, voxels, projected, state
        self.anchors = anchors
        self.scaffold, self.guards, self.sampling, self.draw = scaffold, guards, sampling, draw
        self.logits_out = logits_out
        b, device = state.ring.shape[0], state.ring.device
        self.batch = torch.arange(b, device=device)
        self.row = torch.full((b, model.grid.n_levels), PAD, dtype=torch.long, device=device)
        self.special = self.center_row = torch.zeros(b, dtype=torch.bool, device=device)
        self.parent = torch.zeros(b, 3, dtype=torch.long, device=device)  # root for level 0

    def __call__(self, level: int, h: Tensor) -> Tensor:
        grid, voxels = self.model.grid, self.voxels
        group = voxels.group_of(level, self.batch, self.parent if level > 0 else None)
        if level > 0:
            group = torch.where(self.special, voxels.feats[level - 1].coords.shape[0], group)
        kv, keys = self.projected[level]
        logits = self.model.head_logits(
            level, h[:, 0], group, voxels, kv, anchors=self.anchors, key_cache=keys, per_row=True
        )
        if self.logits_out is not None:
            self.logits_out[level].append(logits)  # (B, V_l)
        allowed = self.choices(level)
        draw = self.draw[:, level] if isinstance(self.draw, Tensor) else self.draw
        choice = _pick(logits.masked_fill(~allowed, NEG_INF), self.sampling, draw)
        if level == 0 and self.guards.coverage is not None:
            choice = self.instead_of_eos(logits, choice)
        if level == 0:
            self.special = ~grid.is_vertex(choice)
            self.center_row = grid.is_center(choice)
            self.parent = grid.digits(choice % grid.cells0, grid.partition[0])
        else:
            choice = torch.where(self.special, PAD, choice)
            digits = grid.digits(choice.clamp(min=0), grid.partition[level])
            self.parent = self.parent * grid.partition[level] + digits
        self.row[:, level] = choice
        return choice[:, None]  # (B, 1)

    def choices(self, level: int) -> Tensor:
        """Bool ``[B, V_level]``: what the row may choose at ``level``: the scaffold and the
        grammar (:func:`_allowed`), narrowed by the guards, never empty (EOS at level 0; the
        finer levels of a BOS / EOS row, ``special``, are free)."""
        grid, guards, parent, state, special = (
            self.model.grid,
            self.guards,
            self.parent,
            self.state,
            self.special,
        )
        allowed = _allowed(
            grid, self.voxels, level, parent, state, self.scaffold, self.center_row
        )  # (B, V_l)
        if guards.points is not None:  # facing cells; when none is allowed, the row keeps its choices
            flipped = (~_facing(grid, guards, parent, state, level)).float()  # (B, D^3)
            allowed = _prefer(allowed, flipped, special, level, tie=0.0)
        if guards.distance is not None:  # cells on the surface, else the least far off
            excess = _on_surface(grid, guards.distance, parent, state, level)  # (B, D^3)
            allowed = _prefer(allowed, excess, special, level, tie=SURFACE_TIE)
        if guards.coverage is not None and bool(guards.coverage.seeking.any()):
            allowed = self.seek(allowed, level)
        if level == 0:
            allowed[:, grid.eos] |= ~allowed.any(-1)
        else:
            allowed |= special[:, None]
        return allowed

    def instead_of_eos(self, logits: Tensor, choice: Tensor) -> Tensor:
        """The coverage guard at level 0: rows that chose EOS ``[B]`` while their faces cover too
        little choose again, the start of a new patch (BOS, or a center with center_vocab) at an
        uncovered voxel; where the grammar allows no patch start, EOS stands. Only those rows
        draw again, so every other row's random stream is untouched."""
        grid, coverage = self.model.grid, self.guards.coverage
        early = (choice == grid.eos) & coverage.short()
        if not bool(early.any()):
            return choice
        coverage.seeking |= early
        again = self.choices(0)  # (B, V_0), now preferring uncovered centers
        starts = torch.zeros_like(again)
        if grid.center_vocab:
            starts[:, grid.cells0 : 2 * grid.cells0] = True
        else:
            starts[:, grid.bos] = True
        again &= starts
        redo = early & again.any(-1)
        coverage.seeking &= ~early | redo
        rows = torch.nonzero(redo)[:, 0]
        if rows.numel() == 0:
            return choice
        draw = self.draw[rows, -1] if isinstance(self.draw, Tensor) else self.draw
        picked = _pick(logits[rows].masked_fill(~again[rows], NEG_INF), self.sampling, draw)
        return choice.index_put((rows,), picked)

    def seek(self, allowed: Tensor, level: int) -> Tensor:
        """Narrow the patch-start choices of the rows the coverage guard sent looking for a hole
        to the cells that hold an uncovered occupied voxel (where any is allowed)."""
        grid, coverage, state = self.model.grid, self.guards.coverage, self.state
        if grid.center_vocab:  # the EOS row's re-draw picks the center itself at level 0
            rows = coverage.seeking & self.center_row if level > 0 else coverage.seeking
        else:
            rows = coverage.seeking & (state.ring == -1)
        if not bool(rows.any()):
            return allowed
        miss = (~coverage.holes(grid, self.parent, level) & rows[:, None]).float()  # (B, D^3)
        penalty = miss
        if level == 0:
            penalty = allowed.new_zeros(allowed.shape, dtype=torch.float32)
            start = grid.cells0 if grid.center_vocab else 0
            penalty[:, start : start + grid.cells0] = miss
        best = penalty.masked_fill(~allowed, float("inf")).amin(-1, keepdim=True)  # (B, 1)
        return allowed & (penalty <= best)


def _allowed(
    grid,
    voxels: VoxelLevels,
    level: int,
    parent: Tensor,
    state: _Grammar,
    scaffold: bool,
    center_row: Tensor,
) -> Tensor:
    """Bool mask ``[B, V_level]`` of the choices the scaffold and the grammar allow.

    ``center_row`` ``[B]``: the row's level-0 choice opened a patch (center_vocab), so
    no ring rule applies to its finer levels."""
    b = parent.shape[0]
    batch = torch.arange(b, device=parent.device)
    cells = grid.children(parent, level)  # (B, D^3, 3) at level resolution
    if scaffold:
        capacity = voxels.occupancy(level, batch, cells)  # (B, D^3)
    else:
        finer = 1
        for d in grid.partition[level + 1 :]:
            finer *= d**3
        capacity = torch.full(cells.shape[:2], finer, dtype=torch.long, device=parent.device)
    # Forbidden vertices: the center until the segment has 2 vertices, and the previous
    # vertex (distinct cells then, so each forbidden completion is counted once).
    scale = grid.resolution // grid.resolutions[level]
    ring = state.ring[:, None]
    hits = (state.center[:, None] // scale == cells).all(-1) & (ring >= 0) & (ring < 2)
    hits = hits.long() + ((state.prev[:, None] // scale == cells).all(-1) & (ring >= 1)).long()
    vertex_ok = capacity - hits * (~center_row[:, None]) > 0  # (B, D^3)
    if level > 0:
        return vertex_ok
    vertex_state = ring >= (0 if grid.center_vocab else -1)
    patch_end = (ring >= 2) | state.separated[:, None]
    patch_start = (ring == -2) | patch_end
    parts = [vertex_ok & vertex_state]
    if grid.center_vocab:
        parts.append((capacity > 0) & patch_start)
    else:
        parts.append(patch_start)  # BOS
    parts.append(patch_end)  # EOS
    return torch.cat(parts, dim=1)


def _prefer(allowed: Tensor, penalty: Tensor, special: Tensor, level: int, tie: float) -> Tensor:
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


def _facing(grid, guards: _Guards, parent: Tensor, state: _Grammar, level: int) -> Tensor:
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
    center, prev = state.center.float(), state.prev.float()  # (B, 3)
    edge = (prev - center)[:, None, None].expand_as(q)
    normal = torch.cross(edge, q - center[:, None, None], dim=-1)  # (B, D^3, 8, 3)
    if scale == 1:
        anchor = (center[:, None] + prev[:, None] + q[:, :, 0]) / 3  # (B, D^3, 3) face centroids
    else:
        anchor = ((center + prev) / 2)[:, None]  # (B, 1, 3) the edge's midpoint
    anchor = ((anchor + 0.5) / grid.resolution - 0.5).double()  # normalised cube
    surface = guards.normals_at(anchor).float()  # (B, A, 3), A = D^3 or 1
    facing = ((normal * surface[:, :, None]).sum(-1) >= 0).any(-1)  # (B, D^3)
    return facing | (state.ring < 1)[:, None]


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


def _on_surface(grid, distance: Tensor, parent: Tensor, state: _Grammar, level: int) -> Tensor:
    """Float ``[B, D^3]``, 0 for the level-``level`` candidate cells that can hold a ``q`` whose face
    ``(center, prev, q)`` keeps its centroid and the midpoints of its new edges ``(prev, q)``,
    ``(center, q)`` within ``SURFACE_SLACK`` cells of an occupied voxel. A coarse cell is judged
    at its center with the slack widened by how far its fine cells can move each probe (the
    distance is 1-Lipschitz), so no cell that holds a valid ``q`` is masked; else how many
    cells its worst probe lies beyond that. 0 where no face is formed (no previous ring vertex)."""
    scale = grid.resolution // grid.resolutions[level]
    cells = grid.children(parent, level).float() * scale + (scale - 1) / 2  # (B, D^3, 3) centers, fine units
    center, prev = state.center.float()[:, None], state.prev.float()[:, None]  # (B, 1, 3)
    probes = torch.stack([(center + prev + cells) / 3, (prev + cells) / 2, (center + cells) / 2], 2)
    index = probes.round().long().clamp(0, grid.resolution - 1)  # (B, D^3, 3 probes, 3)
    batch = torch.arange(cells.shape[0], device=cells.device)[:, None, None].expand(index.shape[:3])
    found = distance[batch, index[..., 0], index[..., 1], index[..., 2]]  # (B, D^3, 3)
    reach = (scale - 1) / 2 * 3**0.5  # farthest fine cell from the center
    slack = SURFACE_SLACK + torch.tensor([reach / 3, reach / 2, reach / 2], device=cells.device)
    if scale > 1:
        slack = slack + 3**0.5 / 2  # the coarse probe was rounded to a cell
    excess = (found - slack).amax(-1).clamp(min=0)  # (B, D^3) cells beyond the slack
    return torch.where((state.ring < 1)[:, None], 0.0, excess)


def _advance(grid, state: _Grammar, row: Tensor, fine: Tensor) -> _Grammar:
    """Patch state after emitting ``row`` ``[B, n_levels]`` whose finest cell is ``fine`` ``[B, 3]``."""
    tok0 = row[:, 0]
    vertex = grid.is_vertex(tok0)
    if grid.center_vocab:
        center = grid.is_center(tok0)
    else:
        center = vertex & (state.ring == -1)
    in_ring = vertex & ~center & (state.ring >= 0)
    separator = in_ring & (fine == state.center).all(-1)
    ring = torch.where(in_ring, state.ring + 1, state.ring)
    ring = torch.where(center | separator, 0, ring)
    if not grid.center_vocab:
        ring = torch.where(tok0 == grid.bos, -1, ring)
    pick = center[:, None]
    return _Grammar(
        ring,
        separator,
        torch.where(pick, fine, state.center),
        torch.where(vertex[:, None], fine, state.prev),
    )


def _pick(logits: Tensor, sampling: SamplingConfig, draw: torch.Generator | Tensor | None) -> Tensor:
    """One choice per row of masked logits ``[B, V]``: greedy at temperature 0, else sampled:
    by :func:`_inverse_cdf` from each row's uniform ``draw`` ``[B]``, or by ``torch.multinomial``
    from one generator (None: torch's default one)."""
    temperature, top_k, top_p = sampling.temperature, sampling.top_k, sampling.top_p
    if temperature == 0:
        return logits.argmax(-1)
    logits = logits.float() / temperature
    if top_k is not None:
        kth = torch.topk(logits, min(top_k, logits.shape[-1]), dim=-1).values[:, -1:]
        logits = logits.masked_fill(logits < kth, NEG_INF)
    if top_p is not None:
        sorted_logits, order = torch.sort(logits, descending=True, dim=-1)
        probs = sorted_logits.softmax(-1)
        drop = probs.cumsum(-1) - probs > top_p  # keeps the first token always
        logits = logits.scatter(-1, order, sorted_logits.masked_fill(drop, NEG_INF))
    probs = logits.softmax(-1)
    if isinstance(draw, Tensor):
        return _inverse_cdf(probs, draw)
    return torch.multinomial(probs, 1, generator=draw)[:, 0]


def _inverse_cdf(probs: Tensor, u: Tensor) -> Tensor:
    """Long ``[B]``: for each row of ``probs`` ``[B, V]`` and its uniform ``u`` ``[B]`` in [0, 1),
    the first class whose cumulative probability (float64) exceeds ``u`` times the row's total:
    class ``i`` takes the ``u`` of an interval of length ``p_i / total``. Batched, on the device.

    A class of probability zero is never chosen: its cumulative value is that of the classes
    before it (the running maximum; a device's parallel scan need not keep a flat step flat), so
    it is never the first to exceed anything. And ``u < 1`` keeps ``u * total`` below the total
    (rounding to nearest stays at least half an ulp under it), so some class always exceeds it."""
    cdf = torch.where(probs > 0, probs.double().cumsum(-1), 0.0).cummax(-1).values  # (B, V) non-decreasing
    return torch.searchsorted(cdf, u[:, None].double() * cdf[:, -1:], right=True)[:, 0]  # (B,)
