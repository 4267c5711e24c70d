"""Batched autoregressive generation (paper §3.3–3.4, docs/model.md): the sampler's loop, the
token grammar and the picking of each level's choice; the sampling guards that narrow the
choices further are :mod:`mwl.model.guards`.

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

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from functools import partial
from typing import Protocol

import torch
from torch import Tensor

from mwl.model.config import ModelConfig
from mwl.model.coverage import CoverageBias, written_counts
from mwl.model.decoder import Decoder, VertexEmbedding
from mwl.model.grid import PAD, Grid, VoxelLevels
from mwl.model.groups import HeadGroups
from mwl.model.guards import Face, Guards, Overlap, Snap, Stitch, prefer
from mwl.model.reuse import VertexPointer, WrittenKeys

NEG_INF = float("-inf")
DONE_CHECK_ROWS = 8  # rows between the checks whether every input is done (each a host sync)
DRAW_ROWS = 256  # rows of uniforms each input's generator draws at a time (one generator per input)
NO_PATCH = -2  # _Grammar.ring before the first patch
AWAIT_CENTER = -1  # _Grammar.ring after a BOS row: the next vertex is the patch's center (BOS form)


@dataclass(frozen=True, kw_only=True)
class SamplingConfig:
    """How meshes are sampled: the one set of settings that :func:`sample`,
    ``MeshWeaver.generate``, the prediction writer (``--writer.sampling.*``) and
    ``GenerationEval`` take. Each field's documentation is its command-line help. The three
    guards (orientation, surface, coverage) are ours, not the paper's (docs/model.md)."""

    temperature: float = 0.5
    """Sampling temperature (the paper samples at 0.5); 0 = greedy."""
    top_p: float | None = None
    """Nucleus sampling: keep the most likely ids per level up to this total probability (None: off)."""
    top_k: int | None = None
    """Keep the k most likely ids per level (None: off)."""
    seed: int = 0
    """Sampling seed: in ``mwl predict`` input ``name`` samples with the stream ``input_seed(seed, name)``,
    so an output never depends on batch size, order, ranks or resumption."""
    max_faces: int = 8000
    """Bounds generation to ``2 * max_faces`` decoding rows (unless ``max_steps`` is given)."""
    max_steps: int | None = None
    """Decoding rows per mesh (overrides ``max_faces``)."""
    scaffold: bool | None = None
    """Generation scaffold: mask empty voxels while sampling (None: the model config's default)."""
    orient: bool = True
    """Orientation guard: mask cells that could only close a face facing against the input's surface
    normals; on by default because the learning benchmark measured it better; false samples as the
    paper does."""
    surface: bool = False
    """Surface guard: keep the cells whose face keeps its centroid and new edge midpoints near the
    input's occupied voxels."""
    coverage: float | None = None
    """Coverage guard: while the output's faces reach less than this share of the input's occupied
    voxels, an EOS the model asks for opens a new patch at an uncovered voxel instead (None: off)."""
    snap: int = 0
    """Vertex snap: a ring vertex written within this many cells of a vertex already written is
    written as that vertex (0: off; ours, an experiment)."""
    stitch: int = 0
    """Seam stitch: a ring vertex within this many cells of a vertex whose face would close an open
    edge of the faces written so far, from its other side, is written as that vertex (0: off; ours,
    an experiment)."""
    overlap: bool = False
    """Overlap guard: drop the cells whose face would lie on a face already written, a second layer
    of surface (ours, an experiment)."""
    candidates: int = 1
    """Best of n in ``mwl predict``: sample this many sequences per input (the first with the input's
    own stream, so 1 is the plain output) and keep the one whose surface lies nearest the condition's
    points. ``generate`` itself samples one per input."""

    def __post_init__(self) -> None:
        if self.candidates < 1:
            raise ValueError(f"candidates must be >= 1, got {self.candidates}")
        if self.snap < 0 or self.stitch < 0:
            raise ValueError(f"snap and stitch must be >= 0, got {self.snap} and {self.stitch}")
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


class SamplingModel(Protocol):
    """What :func:`sample` reads of a :class:`mwl.model.MeshWeaver`. A structural type: the
    model's module imports this one (``MeshWeaver.generate`` calls :func:`sample`), so this one
    cannot import it."""

    config: ModelConfig
    grid: Grid
    decoder: Decoder
    embedding: VertexEmbedding
    reuse: VertexPointer | None
    coverage: CoverageBias | None

    def encode(self, voxel_coords: Tensor, points: Tensor) -> tuple[VoxelLevels, Tensor]: ...

    def project_kv(self, level: int, voxels: VoxelLevels) -> Tensor | None: ...

    def project_keys(self, level: int, voxels: VoxelLevels) -> Tensor | None: ...

    def head_logits(
        self,
        groups: HeadGroups,
        h: Tensor,
        kv_cache: Tensor | None = None,
        *,
        key_cache: Tensor | None = None,
    ) -> Tensor: ...


Draw = torch.Generator | Tensor | None
"""What a row samples from: its uniforms ``[B, n_levels + 1]`` (one generator per input,
:class:`_Uniforms`), the one generator that ``torch.multinomial`` draws from, or None (torch's
default generator; greedy sampling draws nothing)."""


@torch.no_grad()
def sample(
    model: SamplingModel,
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
    is called after every decoded row (``tokens[B, step + 1, n_levels]`` so far). The guards
    that ``sampling`` switches on narrow every level's choices (:class:`mwl.model.guards.Guards`).
    """
    max_steps = sampling.steps_limit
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
    guards = Guards.build(
        voxel_coords,
        points,
        grid.resolution,
        orient=sampling.orient,
        surface=sampling.surface,
        coverage=sampling.coverage,
    )
    scaffold = model.config.scaffold if sampling.scaffold is None else sampling.scaffold
    written = None
    if model.reuse is not None:
        written = WrittenKeys(model.reuse, batch=b, max_steps=max_steps, device=device)
    overlap = Overlap(batch=b, max_steps=max_steps, device=device) if sampling.overlap else None
    picker = _RowPicker(
        _Setup(
            model=model,
            voxels=voxels,
            projected=projected,
            scaffold=scaffold,
            guards=guards,
            sampling=sampling,
            batch=arange_b,
            logits_out=logits_out,
            tokens=tokens,
            written=written,
            overlap=overlap,
        )
    )
    # a column of uniforms per level, one for the coverage guard's EOS re-draw
    draws = _row_draws(generator, sampling=sampling, batch=b, columns=n + 1, device=device)
    state = _Grammar.start(b, device)
    x = model.embedding.start(b)  # (B, 1, D)
    snapper = (
        Snap(batch=b, max_steps=max_steps, reach=sampling.snap, device=device) if sampling.snap else None
    )
    stitcher = (
        Stitch(batch=b, max_steps=max_steps, reach=sampling.stitch, device=device)
        if sampling.stitch
        else None
    )
    reads_rings = stitcher is not None or snapper is not None or overlap is not None
    for step in range(max_steps):
        picker.begin(state, draws(step), step)
        dec.cascade(x, picker, partial(run, start=g + step))
        row, parent = picker.row, picker.parent
        live = ~done
        # read once: the stitch and the snap rewrite ring rows into ring rows
        ring = state.in_ring(grid, row) if reads_rings else None
        if stitcher is not None:
            row, parent = stitcher.apply(grid, row=row, fine=parent, face=picker.face, ring=ring)
            stitcher.add(face=picker.face, fine=parent, vertex=ring & live)
        if snapper is not None:
            row, parent = snapper.apply(grid, row=row, fine=parent, face=picker.face, ring=ring)
            snapper.add(parent, grid.is_vertex(row[:, 0]))
        if overlap is not None:
            overlap.add(face=picker.face, fine=parent, vertex=ring & live)
        tokens[:, step] = torch.where(live[:, None], row, PAD)
        lengths = torch.where(live, step + 1, lengths)
        done |= row[:, 0] == grid.eos
        if guards.coverage is not None:
            opened = state.opens(grid, row)
            guards.coverage.add(grid=grid, face=picker.face, row=row, fine=parent, opened=opened)
        state = state.advance(grid, row, parent)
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


def _row_draws(
    generator: torch.Generator | Sequence[torch.Generator] | None,
    *,
    sampling: SamplingConfig,
    batch: int,
    columns: int,
    device: torch.device,
) -> Callable[[int], Draw]:
    """The :data:`Draw` of each row ``step``: with one generator per input (and a temperature)
    its uniforms ``[B, columns]`` (:class:`_Uniforms`), else the one generator or None."""
    if generator is None or isinstance(generator, torch.Generator):
        return lambda step: generator
    if sampling.temperature == 0:
        return lambda step: None
    return _Uniforms(generator, batch, columns, device).row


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
class _Grammar:
    """Per-sample patch state. ``ring`` ``[B]``: ``NO_PATCH`` before the first patch,
    ``AWAIT_CENTER`` after a BOS (the BOS form's next vertex is the center), else the vertices of
    the current ring segment (since the center or since the center row that separated it);
    ``separated`` ``[B]``: the last row was such a center row; ``center`` / ``prev`` ``[B, 3]``:
    the fine cells of the patch center and of the previous vertex."""

    ring: Tensor
    separated: Tensor
    center: Tensor
    prev: Tensor

    @classmethod
    def start(cls, batch: int, device: torch.device) -> _Grammar:
        """The state of ``batch`` samples before their first row."""
        fine_zero = torch.zeros(batch, 3, dtype=torch.long, device=device)
        ring = torch.full((batch,), NO_PATCH, dtype=torch.long, device=device)
        return cls(ring, torch.zeros(batch, dtype=torch.bool, device=device), fine_zero, fine_zero)

    def face(self) -> Face:
        """The face a vertex row would close (what the guards read): one once the ring has a
        previous vertex."""
        return Face(center=self.center, prev=self.prev, closes=self.ring >= 1)

    def opens(self, grid: Grid, row: Tensor) -> Tensor:
        """Bool ``[B]``: ``row`` ``[B, n_levels]`` places a patch's center (a center id with
        center_vocab, else the vertex after BOS)."""
        tok0 = row[:, 0]
        if grid.center_vocab:
            return grid.is_center(tok0)
        return grid.is_vertex(tok0) & (self.ring == AWAIT_CENTER)

    def allowed(
        self, grid: Grid, *, level: int, parent: Tensor, scaffold: VoxelLevels | None, center_row: Tensor
    ) -> Tensor:
        """Bool mask ``[B, V_level]`` of the choices in the parent cells ``[B, 3]`` that the
        scaffold (the occupancy of ``scaffold``'s voxels; ``None``: off) and the grammar allow.

        ``center_row`` ``[B]``: the row's level-0 choice opened a patch (center_vocab), so
        no ring rule applies to its finer levels."""
        b = parent.shape[0]
        batch = torch.arange(b, device=parent.device)
        cells = grid.children(parent, level)  # (B, D^3, 3) at level resolution
        if scaffold is not None:
            capacity = scaffold.occupancy(level, batch, cells)  # (B, D^3)
        else:
            finer = 1
            for d in grid.partition[level + 1 :]:
                finer *= d**3
            capacity = torch.full(cells.shape[:2], finer, dtype=torch.long, device=parent.device)
        # Forbidden vertices: the center until the segment has 2 vertices, and the previous
        # vertex (distinct cells then, so each forbidden completion is counted once).
        scale = grid.resolution // grid.resolutions[level]
        ring = self.ring[:, None]
        hits = (self.center[:, None] // scale == cells).all(-1) & (ring >= 0) & (ring < 2)
        hits = hits.long() + ((self.prev[:, None] // scale == cells).all(-1) & (ring >= 1)).long()
        vertex_ok = capacity - hits * (~center_row[:, None]) > 0  # (B, D^3)
        if level > 0:
            return vertex_ok
        vertex_state = ring >= (0 if grid.center_vocab else AWAIT_CENTER)  # a patch is open
        patch_end = (ring >= 2) | self.separated[:, None]
        patch_start = (ring == NO_PATCH) | patch_end
        parts = [vertex_ok & vertex_state]
        if grid.center_vocab:
            parts.append((capacity > 0) & patch_start)
        else:
            parts.append(patch_start)  # BOS
        parts.append(patch_end)  # EOS
        return torch.cat(parts, dim=1)

    def in_ring(self, grid: Grid, row: Tensor) -> Tensor:
        """Bool ``[B]``: ``row`` ``[B, n_levels]`` places a ring vertex of the open patch (a
        vertex that is not the patch's center)."""
        return grid.is_vertex(row[:, 0]) & ~self.opens(grid, row) & (self.ring >= 0)

    def advance(self, grid: Grid, row: Tensor, fine: Tensor) -> _Grammar:
        """Patch state after emitting ``row`` ``[B, n_levels]`` whose finest cell is ``fine`` ``[B, 3]``."""
        tok0 = row[:, 0]
        vertex = grid.is_vertex(tok0)
        center = self.opens(grid, row)
        in_ring = self.in_ring(grid, row)
        separator = in_ring & (fine == self.center).all(-1)
        ring = torch.where(in_ring, self.ring + 1, self.ring)
        ring = torch.where(center | separator, 0, ring)
        if not grid.center_vocab:
            ring = torch.where(tok0 == grid.bos, AWAIT_CENTER, ring)
        pick = center[:, None]
        return _Grammar(
            ring,
            separator,
            torch.where(pick, fine, self.center),
            torch.where(vertex[:, None], fine, self.prev),
        )


def replay(grid: Grid, tokens: Tensor) -> Iterator[tuple[Tensor, Tensor, Tensor, Face]]:
    """The grammar replayed on written rows ``tokens`` ``[B, L, n_levels]``, as the sampler reads
    them: for each row ``[B, n_levels]`` in order, its finest cell ``[B, 3]``, whether it places a
    ring vertex of the open patch ``[B]`` and the :class:`Face` it would close."""
    state = _Grammar.start(tokens.shape[0], tokens.device)
    for step in range(tokens.shape[1]):
        row = tokens[:, step]
        fine = grid.cells(row)[-1]
        yield row, fine, state.in_ring(grid, row), state.face()
        state = state.advance(grid, row, fine)


def lying_faces(grid: Grid, tokens: Tensor) -> tuple[Tensor, Tensor]:
    """Bool ``[L]`` twice, for the rows of the written sequence ``tokens`` ``[L, n_levels]``: the row
    closes a face (``closing``), and that face lies on a face an earlier row closed (``lying``), by the
    overlap guard's rule (:class:`mwl.model.guards.Overlap`) replayed on the sequence: what the guard
    would have dropped. Rows from the EOS on are False; implicitly closed faces are not counted."""
    steps, device = tokens.shape[0], tokens.device
    check = Overlap(batch=1, max_steps=steps, device=device)
    d = grid.partition[-1]
    lying = torch.zeros(steps, dtype=torch.bool, device=device)
    closing = torch.zeros_like(lying)
    for step, (row, fine, ring, face) in enumerate(replay(grid, tokens[None])):
        if bool(row[0, 0] == grid.eos):
            break
        penalty = check.penalty(grid, parent=fine // d, face=face, level=grid.n_levels - 1)  # (1, d^3)
        closing[step] = ring[0] & face.closes[0] & ~(fine[0] == face.center[0]).all()
        lying[step] = (penalty[0, grid.index(fine[0] % d, d)] > 0) & closing[step]
        check.add(face=face, fine=fine, vertex=ring)
    return closing, lying


def guard_rejections(
    grid: Grid, tokens: Tensor, guards: Guards, *, scaffold: VoxelLevels | None = None
) -> Tensor:
    """Bool ``[L]``: the rows of the written sequence ``tokens`` ``[L, n_levels]`` whose own choice,
    at some level, the scaffold and the grammar allow and ``guards`` (built for this sequence's
    condition, a batch of one) forbid, replayed as :class:`_RowPicker` narrows a row's choices.
    ``scaffold``: the encoder's voxel hierarchy of the condition (``MeshWeaver.encode``) when the
    sampler masks empty voxels (the default), so a guard that would leave only empty cells keeps
    the row's choices, as it does in sampling; ``None``: no scaffold. On a reference sequence this
    is how often the guards would push a model that writes the reference off it. Rows from the EOS
    on are False."""
    state = _Grammar.start(1, tokens.device)
    rejected = torch.zeros(tokens.shape[0], dtype=torch.bool, device=tokens.device)
    vertex_row = torch.zeros(1, dtype=torch.bool, device=tokens.device)  # the picker's `special`
    for step in range(tokens.shape[0]):
        row = tokens[step : step + 1]  # (1, n_levels)
        if bool(row[0, 0] == grid.eos):
            break
        cells = grid.cells(row)  # per level (1, 3) at that level's resolution
        before = state.face()
        levels = 1 if bool(~grid.is_vertex(row[:, 0])[0]) else grid.n_levels  # BOS: level 0 only
        for level in range(levels):
            parent = torch.zeros_like(cells[0]) if level == 0 else cells[level - 1]
            center_row = vertex_row if level == 0 else grid.is_center(row[:, 0])  # as the picker sets it
            face = before if level == 0 else before.except_where(center_row)
            allowed = state.allowed(
                grid, level=level, parent=parent, scaffold=scaffold, center_row=center_row
            )
            narrowed = guards.narrow(
                allowed, grid=grid, level=level, parent=parent, face=face, special=vertex_row
            )
            token = row[0, level]
            rejected[step] |= allowed[0, token] & ~narrowed[0, token]
        state = state.advance(grid, row, cells[-1])
    return rejected


@dataclass(frozen=True, kw_only=True)
class _Setup:
    """What every row of one generation reads: the model, the voxel hierarchy of the conditions,
    each level's cached projections (``projected[l]``: F[l]'s cross-attention keys / values and
    pointer keys, ``None`` where not cached), whether the scaffold masks, the guards, the
    sampling settings, ``batch`` ``[B]`` (``0 .. B - 1``), when asked for, the list of each
    level's raw logits ``[B, V_l]`` per row (the vertex pointer's mixture where the model has
    one), the rows written so far ``tokens`` ``[B, max_steps, n_levels]``, with the vertex
    pointer the keys of those rows (``written``), and the faces written so far where the overlap
    guard is on (``overlap``)."""

    model: SamplingModel
    voxels: VoxelLevels
    projected: list[tuple[Tensor | None, Tensor | None]]
    scaffold: bool
    guards: Guards
    sampling: SamplingConfig
    batch: Tensor
    logits_out: list[list[Tensor]] | None
    tokens: Tensor
    written: WrittenKeys | None
    overlap: Overlap | None


class _RowPicker:
    """The ``choose`` of a decoding row's level cascade: score level ``l``'s hidden state, mask it
    (scaffold, grammar, guards), pick; the choice narrows level ``l + 1`` to its cell. Built once
    per generation; :meth:`begin` starts each row from its grammar state and :data:`Draw`. After
    the cascade ``row`` ``[B, n_levels]`` holds the choices and ``parent`` ``[B, 3]`` the finest
    cell; ``special`` ``[B]``: the row is BOS / EOS, ``center_row`` ``[B]``: a center id."""

    def __init__(self, setup: _Setup) -> None:
        self.setup = setup
        self.grid = setup.model.grid

    def begin(self, state: _Grammar, draw: Draw, step: int) -> None:
        """Start row ``step``, whose grammar state before it is ``state``, drawing from ``draw``."""
        b, device = state.ring.shape[0], state.ring.device
        self.state, self.draw, self.face, self.step = state, draw, state.face(), step
        self.row = torch.full((b, self.grid.n_levels), PAD, dtype=torch.long, device=device)
        self.special = self.center_row = torch.zeros(b, dtype=torch.bool, device=device)
        self.parent = torch.zeros(b, 3, dtype=torch.long, device=device)  # root for level 0

    def __call__(self, level: int, h: Tensor) -> Tensor:
        """Level ``level``'s choices ``[B, 1]`` from its hidden states ``h`` ``[B, 1, D]``."""
        grid, setup, voxels = self.grid, self.setup, self.setup.voxels
        group = voxels.group_of(level, setup.batch, self.parent if level > 0 else None)
        if level > 0:
            group = torch.where(self.special, voxels.feats[level - 1].coords.shape[0], group)
        kv, keys = setup.projected[level]
        groups = HeadGroups(level=level, group=group, voxels=voxels, grid=grid, per_row=True)
        logits = setup.model.head_logits(groups, h[:, 0], kv, key_cache=keys)  # (B, V_l)
        written = setup.written
        if written is not None:
            if level == 0:
                written.add(self.step, h[:, 0])
            logits = written.mix(
                grid,
                level=level,
                step=self.step,
                logits=logits,
                h=h[:, 0],
                tokens=setup.tokens,
                parent=self.parent,
            )
        coverage = setup.model.coverage
        if coverage is not None:
            counts = written_counts(
                grid, level=level, written=setup.tokens[:, : self.step], parent=self.parent
            )
            logits = coverage(grid, level=level, logits=logits, h=h[:, 0], counts=counts)  # (B, V_l)
        if setup.logits_out is not None:
            setup.logits_out[level].append(logits)
        allowed = self.choices(level)
        draw = self.draw[:, level] if isinstance(self.draw, Tensor) else self.draw
        choice = _pick(logits.masked_fill(~allowed, NEG_INF), setup.sampling, draw)
        if level == 0 and setup.guards.coverage is not None:
            choice = self.instead_of_eos(logits, choice)
        if level == 0:
            self.special = ~grid.is_vertex(choice)
            self.center_row = grid.is_center(choice)
            self.face = self.face.except_where(self.center_row)  # a new patch's center closes no face
            self.parent = grid.digits(choice % grid.cells0, grid.partition[0])
        else:
            choice = torch.where(self.special, PAD, choice)
            digits = grid.digits(choice.clamp(min=0), grid.partition[level])
            self.parent = self.parent * grid.partition[level] + digits
        self.row[:, level] = choice
        return choice[:, None]  # (B, 1)

    def choices(self, level: int) -> Tensor:
        """Bool ``[B, V_level]``: what the row may choose at ``level``: the scaffold and the
        grammar (:meth:`_Grammar.allowed`), narrowed by the guards, never empty (EOS at level 0;
        the finer levels of a BOS / EOS row, ``special``, are free)."""
        grid, guards = self.grid, self.setup.guards
        allowed = self.state.allowed(
            grid,
            level=level,
            parent=self.parent,
            scaffold=self.setup.voxels if self.setup.scaffold else None,
            center_row=self.center_row,
        )  # (B, V_l)
        allowed = guards.narrow(
            allowed, grid=grid, level=level, parent=self.parent, face=self.face, special=self.special
        )
        if self.setup.overlap is not None:
            lying = self.setup.overlap.penalty(grid, parent=self.parent, face=self.face, level=level)
            allowed = prefer(allowed, lying, self.special, level, tie=0.0)
        coverage = guards.coverage
        if coverage is not None and bool(coverage.seeking.any()):
            rows = coverage.seeking & self.placing_center(level)
            allowed = coverage.seek(allowed, grid=grid, level=level, parent=self.parent, rows=rows)
        if level == 0:
            allowed[:, grid.eos] |= ~allowed.any(-1)
        else:
            allowed |= self.special[:, None]
        return allowed

    def placing_center(self, level: int) -> Tensor:
        """Bool ``[B]``: the rows whose level-``level`` choice places a new patch's center: with
        center_vocab every row at level 0 (a center id is a level-0 choice; the coverage guard's
        EOS re-draw picks one) and the center rows above, else the rows right after a BOS."""
        if not self.grid.center_vocab:
            return self.state.ring == AWAIT_CENTER
        return self.center_row if level > 0 else torch.ones_like(self.center_row)

    def instead_of_eos(self, logits: Tensor, choice: Tensor) -> Tensor:
        """The coverage guard at level 0: rows that chose EOS ``[B]`` while their faces cover too
        little choose again, the start of a new patch (BOS, or a center with center_vocab) at an
        uncovered voxel; where the grammar allows no patch start, EOS stands. Only those rows
        draw again, so every other row's random stream is untouched."""
        grid, coverage = self.grid, self.setup.guards.coverage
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
        picked = _pick(logits[rows].masked_fill(~again[rows], NEG_INF), self.setup.sampling, draw)
        return choice.index_put((rows,), picked)


def _pick(logits: Tensor, sampling: SamplingConfig, draw: Draw) -> Tensor:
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
