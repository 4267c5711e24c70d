"""Generation: caches match the full forward, scaffold and grammar masks, sampling controls,
what a row costs (FLOPs, host syncs)."""

from __future__ import annotations

from functools import partial

import numpy as np
import pytest
import torch

from benchmarks.counters import count_flops, count_syncs
from mwl.batch import MeshBatch
from mwl.geometry import normalize, surface_normals
from mwl.model import MeshWeaver, ModelConfig, SamplingConfig, guards
from mwl.model import generate as generation
from mwl.model.generate import _Grammar, sample
from mwl.model.groups import HeadGroups
from mwl.tokenizer import MeshTokenizer


def tiny(**overrides) -> MeshWeaver:
    torch.manual_seed(0)
    return MeshWeaver(ModelConfig.preset("tiny", **overrides)).eval()


def _run(model, batch, steps, return_logits=False, use_cache=True, use_cross_cache=True, **settings):
    """``steps`` rows sampled with a fixed seed; ``settings`` of SamplingConfig (temperature 1,
    no guards unless given)."""
    settings = {"temperature": 1.0, "orient": False, **settings}
    generator = torch.Generator().manual_seed(7)
    return sample(
        model,
        batch.voxel_coords,
        batch.points,
        SamplingConfig(max_steps=steps, **settings),
        generator=generator,
        return_logits=return_logits,
        use_cache=use_cache,
        use_cross_cache=use_cross_cache,
    )


@pytest.mark.parametrize(
    "config",
    [
        {},
        {"partition": (8, 4, 4), "center_vocab": True},
        {"vertex_pointer": True},
        {"partition": (8, 4, 4), "center_vocab": True, "vertex_pointer": True},
        {"vertex_pointer": True, "pointer_recency": True},
        {"coverage_bias": True},
        {"partition": (8, 4, 4), "center_vocab": True, "coverage_bias": True, "vertex_pointer": True},
    ],
)
def test_cached_generation_logits_equal_the_full_forward(batch_of, config):
    model = tiny(**config)
    if config.get("pointer_recency"):  # a bias per gap bucket that generation must reproduce
        with torch.no_grad():
            model.reuse.recency.normal_(std=0.1)
    if config.get("coverage_bias"):  # zero at first: counts that generation must reproduce
        with torch.no_grad():
            for linear in model.coverage.maps:
                linear.weight.normal_(std=0.5)
                linear.bias.normal_(std=1.0)
    batch = batch_of(model.config)
    out = _run(model, batch, 25, return_logits=True, use_cache=True, use_cross_cache=True)
    generated = MeshBatch(out.tokens, out.lengths, batch.voxel_coords, batch.points)
    with torch.no_grad():
        forward = model.level_logits(generated, prune=None)
    for level, (logits, _, rows, _) in enumerate(forward):
        assert rows.shape[0] > 0
        step_logits = out.logits[level][rows[:, 0], rows[:, 1]]
        torch.testing.assert_close(step_logits, logits, atol=1e-4, rtol=1e-4)
    slow = _run(model, batch, 25, return_logits=True, use_cache=False, use_cross_cache=False)
    assert torch.equal(slow.tokens, out.tokens)
    for a, b in zip(slow.logits, out.logits, strict=True):
        torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)


def _check_grammar(grid, rows):
    """Ring segments of >= 2 vertices, closed by the next patch, EOS or a center row; no
    ring vertex equal to its predecessor, and the center only after such a segment."""
    cells = grid.cells(rows)[-1]  # (L, 3)
    vertex = grid.is_vertex(rows[:, 0])
    starts = grid.is_center(rows[:, 0]) if grid.center_vocab else torch.roll(rows[:, 0] == grid.bos, 1)
    if not grid.center_vocab:
        assert rows[0, 0] == grid.bos
    segment, separated, center, prev = None, False, None, None
    for i in range(rows.shape[0]):
        if not vertex[i] or (starts[i] and grid.center_vocab):
            assert segment is None or segment >= 2 or separated, "patch closed with < 2 ring vertices"
            if rows[i, 0] == grid.eos:
                return
            if not vertex[i]:
                continue
        if starts[i] and (grid.center_vocab or i > 0):
            segment, separated, center, prev = 0, False, cells[i], cells[i]
            continue
        assert not torch.equal(cells[i], prev), "ring vertex repeats its predecessor"
        separated = torch.equal(cells[i], center)
        assert not separated or segment >= 2, "center inside a ring before a 2-vertex segment"
        segment, prev = 0 if separated else segment + 1, cells[i]


@pytest.mark.parametrize("config", [{}, {"center_vocab": True}, {"partition": (8, 4, 4)}])
def test_scaffold_puts_every_vertex_in_an_occupied_cell_and_grammar_holds(batch_of, config):
    model = tiny(**config)
    batch = batch_of(model.config)
    occupied = {tuple(c) for c in batch.voxel_coords.tolist()}
    out = _run(model, batch, 80, scaffold=True, temperature=1.5)
    n_vertices = 0
    for b in range(2):
        rows = out.tokens[b, : out.lengths[b]]
        vertex = model.grid.is_vertex(rows[:, 0])
        cells = model.grid.cells(rows[vertex])[-1]
        assert all((b, *c) in occupied for c in cells.tolist())
        n_vertices += int(vertex.sum())
        _check_grammar(model.grid, rows)
    assert n_vertices > 10  # random weights: some vertices before EOS, all of them on the scaffold
    free = _run(model, batch, 40, scaffold=False, temperature=1.5)
    outside = [
        (b, *c) not in occupied
        for b in range(2)
        for c in model.grid.cells(free.tokens[b][model.grid.is_vertex(free.tokens[b, :, 0])])[-1].tolist()
    ]
    assert any(outside)  # the test can fail: without the scaffold random weights leave the surface


def test_generate_returns_decodable_arrays_and_respects_controls(batch_of):
    model = tiny()
    batch = batch_of(model.config)
    greedy = [
        model.generate(batch.voxel_coords, batch.points, SamplingConfig(max_steps=15, temperature=0))
        for _ in range(2)
    ]
    assert all((a == b).all() for a, b in zip(*greedy, strict=True))
    g = [torch.Generator().manual_seed(3) for _ in range(2)]
    runs = [
        model.generate(
            batch.voxel_coords, batch.points, SamplingConfig(max_steps=15, top_k=5, top_p=0.9), generator=x
        )
        for x in g
    ]
    assert all((a == b).all() for a, b in zip(*runs, strict=True))
    tokenizer = model.config.tokenizer()
    for tokens in runs[0]:
        assert tokens.ndim == 2 and tokens.shape[1] == 2 and len(tokens) <= 15
        cells, faces = tokenizer.decode(tokens)
        assert len(faces) > 0 and (faces[:, 0] != faces[:, 1]).all()


@pytest.mark.parametrize("center_vocab", [False, True])
def test_generation_stops_each_sample_at_the_first_allowed_eos(batch_of, center_vocab):
    model = tiny(center_vocab=center_vocab)
    batch = batch_of(model.config)
    eos = model.grid.eos

    def favour_eos(module, args, logits):  # EOS wins wherever the grammar allows it
        logits[..., eos] += 1e4
        return logits

    model.decoder.heads[0].register_forward_hook(favour_eos)
    out = _run(model, batch, 40)
    # BOS, center, two ring vertices, EOS (center_vocab: center', two ring vertices, EOS)
    shortest = 4 if center_vocab else 5
    assert out.lengths.tolist() == [shortest, shortest]
    assert (out.tokens[:, -1, 0] == eos).all()


def test_bf16_autocast_forward_and_cached_generation(batch_of):
    model = tiny()
    batch = batch_of(model.config)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        model.train()
        out = model(batch)
        out["loss"].backward()
        model.eval()
        tokens = model.generate(batch.voxel_coords, batch.points, SamplingConfig(max_steps=10, top_p=0.9))
    assert torch.isfinite(out["loss"]) and len(tokens) == 2


def _grammar_rejections(grid, rows: torch.Tensor) -> list[tuple[int, int]]:
    """(row, level) pairs of a token sequence ``[L, n_levels]`` that the generation masks forbid."""
    state = _Grammar.start(1, torch.device("cpu"))
    rejected = []
    for i, row in enumerate(rows[:, None, :]):  # (1, n_levels)
        parent = torch.zeros(1, 3, dtype=torch.long)
        special = ~grid.is_vertex(row[:, 0])
        for lv in range(grid.n_levels):
            if lv > 0 and bool(special[0]):
                break
            allowed = state.allowed(
                grid, level=lv, parent=parent, scaffold=None, center_row=grid.is_center(row[:, 0])
            )
            if not bool(allowed[0, row[0, lv]]):
                rejected.append((i, lv))
            d = grid.partition[lv]
            parent = parent * d + grid.digits(row[:, lv] % grid.cells0 if lv == 0 else row[:, lv], d)
        state = state.advance(grid, row, parent)
    return rejected


@pytest.mark.parametrize("center_vocab", [False, True])
def test_grammar_masks_accept_every_tokenized_mesh(center_vocab, shared_meshes):
    """Generation must be able to emit what training teaches: every encoded row is allowed."""
    from mwl.io import load_mesh

    config = ModelConfig.preset("tiny", center_vocab=center_vocab)
    tokenizer = config.tokenizer()
    model = MeshWeaver(config)
    for path in shared_meshes[::12]:
        vertices, faces = load_mesh(path)
        tokens = torch.from_numpy(tokenizer.encode(normalize(vertices, faces)[0], faces).astype("int64"))
        assert _grammar_rejections(model.grid, tokens) == [], path.name


def _guarded(model, batch, **guards):
    """120 rows sampled at temperature 1.0 with a fixed seed, with the guards given."""
    generator = torch.Generator().manual_seed(1)
    settings = SamplingConfig(max_steps=120, temperature=1.0, **{"orient": False, **guards})
    return model.generate(batch.voxel_coords, batch.points, settings, generator=generator)


def _flipped_share(model, batch, tokens_list) -> float:
    """Share of decoded faces whose normal opposes the mean normal of the 8 nearest condition points."""
    tokenizer = model.config.tokenizer()
    flipped = total = 0
    for b, tokens in enumerate(tokens_list):
        cells, faces = tokenizer.decode(tokens)
        corners = (torch.as_tensor(cells, dtype=torch.float32)[faces] + 0.5) / tokenizer.resolution - 0.5
        normal = torch.linalg.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        nearest = torch.cdist(corners.mean(1), batch.points[b, :, :3]).topk(8, largest=False).indices
        surface = batch.points[b, :, 3:][nearest].mean(1)
        flipped += int(((normal * surface).sum(-1) < 0).sum())
        total += len(faces)
    return flipped / max(total, 1)


def test_orientation_guard_removes_flipped_faces(batch_of):
    model = tiny()
    batch = batch_of(model.config)
    runs = {orient: _guarded(model, batch, orient=orient) for orient in (False, True)}
    unguarded, guarded = (_flipped_share(model, batch, runs[o]) for o in (False, True))
    # an untrained model winds its faces at random; what the guard leaves are the implicit
    # closing faces and faces whose edge and centroid see different normals (at creases)
    assert unguarded > 0.3 and guarded < unguarded / 3


def test_surface_guard_scores_candidates_by_their_distance_from_the_surface():
    from mwl.model.grid import Grid
    from mwl.model.guards import Face, _on_surface, _surface_distance

    grid = Grid(MeshTokenizer(partition=(4, 8)))  # 32^3, coarse cells of 8^3
    plane = torch.tensor([[0, x, y, 10] for x in range(32) for y in range(32)])  # occupied: z = 10
    distance = _surface_distance(plane, 1, 32)
    center, prev = torch.tensor([[8, 8, 10]]), torch.tensor([[12, 8, 10]])
    face = Face(center=center, prev=prev, closes=torch.tensor([True]))
    fine = _on_surface(grid, distance, torch.tensor([[1, 1, 1]]), face, 1)[0]  # coarse cell z 8..15
    cells = grid.children(torch.tensor([[1, 1, 1]]), 1)[0]
    on_plane = (cells[:, 2] - 10).abs() <= 1  # probes then lie within one cell of the plane
    assert (fine[on_plane] == 0).all() and (fine[(cells[:, 2] - 10).abs() >= 4] > 0).all()
    coarse = _on_surface(grid, distance, torch.zeros(1, 3, dtype=torch.long), face, 0)[0]
    holders = grid.children(torch.zeros(1, 3, dtype=torch.long), 0)[0][:, 2] == 1  # coarse z = 1 holds z = 10
    assert (coarse[holders] == 0).all() and (coarse[~holders] > 0).any()
    # no face yet (the ring has no previous vertex): nothing is scored
    first = Face(center=center, prev=prev, closes=torch.tensor([False]))
    assert (_on_surface(grid, distance, torch.tensor([[1, 1, 1]]), first, 1) == 0).all()


def test_surface_guard_keeps_faces_on_the_occupied_voxels(batch_of):
    from mwl.model.guards import SURFACE_SLACK, _surface_distance

    model = tiny()
    batch = batch_of(model.config)
    tokenizer = model.config.tokenizer()
    distance = _surface_distance(batch.voxel_coords, 2, tokenizer.resolution)

    def off_share(surface: bool) -> float:
        runs = _guarded(model, batch, surface=surface)
        off = total = 0
        for b, tokens in enumerate(runs):
            cells, faces = tokenizer.decode(tokens)
            centroid = torch.as_tensor(cells, dtype=torch.float32)[faces].mean(1).round().long()
            off += int((distance[b, centroid[:, 0], centroid[:, 1], centroid[:, 2]] > SURFACE_SLACK).sum())
            total += len(faces)
        return off / max(total, 1)

    unguarded, guarded = off_share(False), off_share(True)
    # an untrained model jumps between random coarse cells, so many faces cannot be on the surface;
    # the guard still picks the nearest fine cells
    assert unguarded > 0.3 and guarded < unguarded - 0.05


def _covered_share(tokenizer, tokens, voxel_coords, b: int) -> float:
    """Share of input ``b``'s occupied voxels within one cell (Chebyshev) of a point of a decoded face,
    from points every tenth of a cell over each face."""
    cells, faces = tokenizer.decode(tokens)
    r = tokenizer.resolution
    occupied = torch.zeros(r, r, r, dtype=torch.bool)
    mine = voxel_coords[voxel_coords[:, 0] == b, 1:]
    occupied[mine[:, 0], mine[:, 1], mine[:, 2]] = True
    near = torch.zeros_like(occupied)
    corners = torch.as_tensor(cells, dtype=torch.float32)[
        torch.as_tensor(faces, dtype=torch.long)
    ]  # (F, 3, 3)
    t = torch.linspace(0, 1, 11 * r)
    for a, p, q in corners:
        n = int(max((p - a).norm(), (q - a).norm(), (q - p).norm()) * 10) + 2
        u, v = torch.meshgrid(t[:: max(1, len(t) // n)], t[:: max(1, len(t) // n)], indexing="ij")
        keep = u + v <= 1
        points = (a + u[keep, None] * (p - a) + v[keep, None] * (q - a)).round().long()
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                for dz in (-1, 0, 1):
                    c = (points + torch.tensor([dx, dy, dz])).clamp(0, r - 1)
                    near[c[:, 0], c[:, 1], c[:, 2]] = True
    return float((occupied & near).sum() / occupied.sum())


def test_coverage_guard_holds_eos_until_the_faces_reach_the_occupied_voxels(batch_of, monkeypatch):
    model = tiny()
    batch = batch_of(model.config)
    tokenizer = model.config.tokenizer()
    head_logits = model.head_logits

    def eager_to_stop(groups, *args, **kwargs):  # a model that asks for EOS at every chance
        logits = head_logits(groups, *args, **kwargs)
        if groups.level == 0:
            logits[:, model.grid.eos] += 8.0
        return logits

    monkeypatch.setattr(model, "head_logits", eager_to_stop)
    generator = torch.Generator().manual_seed(3)
    target, limit = 0.6, 400
    for coverage in (None, target):
        settings = SamplingConfig(max_steps=limit, temperature=1.0, orient=False, coverage=coverage)
        out = sample(model, batch.voxel_coords, batch.points, settings, generator=generator)
        shares = []
        for b in range(2):
            rows = out.tokens[b, : out.lengths[b]]
            assert rows[-1, 0] == model.grid.eos or out.lengths[b] == limit
            shares.append(_covered_share(tokenizer, rows.numpy(), batch.voxel_coords, b))
        if coverage is None:
            assert max(shares) < target, shares  # it stops with most of the surface bare
        else:
            assert min(shares) >= target, shares


def _endless(model) -> None:
    """Make ``model`` never choose EOS, so that a generation runs for all its rows."""
    eos = model.grid.eos

    def no_eos(module, args, logits):
        return logits.index_fill(-1, torch.tensor([eos]), -1e4)

    model.decoder.heads[0].register_forward_hook(no_eos)


def test_pointer_keys_are_projected_once_per_generation(batch_of, monkeypatch):
    model = tiny()
    model.requires_grad_(False)  # the FLOP counter's module hooks want no parameter views in no_grad
    _endless(model)
    batch = batch_of(model.config)
    calls = []
    for head in model.decoder.heads:
        keys = head.pointer_keys
        monkeypatch.setattr(head, "pointer_keys", lambda feats, keys=keys: calls.append(1) or keys(feats))
    for rows in (3, 12):
        calls.clear()
        cached = _run(model, batch, rows)
        assert len(calls) == model.grid.n_levels  # once per level, not per row
    assert torch.equal(cached.tokens, _run(model, batch, 12, use_cross_cache=False).tokens)
    with torch.no_grad():
        voxels, _ = model.encode(batch.voxel_coords, batch.points)
    c, d = model.config.encoder_dim, model.config.dim
    every_key = sum(2 * f.coords.shape[0] * c * d for f in voxels.feats)  # FLOPs: keys of every voxel
    flops = [count_flops(lambda n=n: _run(model, batch, n))[1] for n in (1, 3)]
    assert flops[1] - flops[0] < 2 * every_key  # two rows cost less than projecting the keys once


def test_the_pointer_key_cache_saves_the_projection_of_every_voxel(batch_of):
    model = tiny()
    model.requires_grad_(False)
    batch = batch_of(model.config)
    with torch.no_grad():
        voxels, _ = model.encode(batch.voxel_coords, batch.points)
        h = torch.randn(2, model.config.dim)
        for level in range(model.grid.n_levels):
            group = voxels.group_of(
                level, torch.arange(2), voxels.feats[0].coords[[0, -1], 1:] if level else None
            )
            kv, keys = model.project_kv(level, voxels), model.project_keys(level, voxels)

            def logits(per_row: bool, key_cache=None, level=level, group=group, kv=kv):
                groups = HeadGroups(level=level, group=group, voxels=voxels, grid=model.grid, per_row=per_row)
                return model.head_logits(groups, h, kv, key_cache=key_cache)

            uncached, flops = count_flops(partial(logits, True))
            cached, flops_cached = count_flops(partial(logits, True, keys))
            assert torch.equal(cached, uncached)
            assert torch.equal(cached, logits(False))  # one group per row: the logits of the grouped rows
            m = voxels.feats[level].coords.shape[0]
            assert flops - flops_cached == 2 * m * model.config.encoder_dim * model.config.dim


@pytest.mark.parametrize("k", [8, 3, 40])
def test_nearest_normals_is_the_kd_tree_rule_in_torch(monkeypatch, k):
    from scipy.spatial import cKDTree

    monkeypatch.setattr(guards, "NEAREST_CHUNK", 1000)  # several chunks of queries
    rng = np.random.default_rng(k)
    points = rng.uniform(-0.5, 0.5, (3, 30, 3))
    normals = rng.normal(size=(3, 30, 3))
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    queries = rng.uniform(-0.6, 0.6, (3, 77, 3))
    reference = np.stack(
        [surface_normals(cKDTree(p), n, q, k) for p, n, q in zip(points, normals, queries, strict=True)]
    )
    found = guards.nearest_normals(*map(torch.from_numpy, (points, normals, queries)), k)
    assert found.dtype == torch.float64 and np.array_equal(found.numpy(), reference)  # to the last bit


def test_orientation_guard_on_the_device_decides_as_the_kd_trees(batch_of, monkeypatch):
    model = tiny()
    _endless(model)  # 60 rows each: the guard decides many faces
    batch = batch_of(model.config)
    settings = {"orient": True, "temperature": 1.0}
    with_trees = _run(model, batch, 60, **settings)

    def no_host(*args):
        raise AssertionError("the guard went to the host")

    monkeypatch.setattr(guards, "_use_trees", lambda device: False)  # what an accelerator runs
    monkeypatch.setattr(guards, "surface_normals", no_host)
    on_device = _run(model, batch, 60, **settings)
    assert torch.equal(on_device.tokens, with_trees.tokens)
    assert not torch.equal(_run(model, batch, 60, orient=False).tokens, with_trees.tokens)  # the guard acted


@pytest.mark.parametrize(
    ("attention", "per_input", "pointer"),
    [("padded", False, False), ("packed", True, False), ("padded", True, True)],
)
def test_a_generated_row_makes_no_host_sync_but_the_done_check(
    batch_of, monkeypatch, attention, per_input, pointer
):
    # packed: the CUDA default, whose group sizes were host syncs; pointer: the vertex pointer's
    # keys and mixture, with the coverage bias's counts
    model = tiny(attention=attention, vertex_pointer=pointer, coverage_bias=pointer)
    _endless(model)
    batch = batch_of(model.config)
    monkeypatch.setattr(guards, "_use_trees", lambda device: False)  # the guard on the device
    settings = {"temperature": 1.0, "orient": True, "surface": True, "snap": 1, "stitch": 2, "overlap": True}

    def run(n: int):
        generator = (
            [torch.Generator().manual_seed(s) for s in (1, 2)]
            if per_input
            else torch.Generator().manual_seed(0)
        )
        return sample(
            model,
            batch.voxel_coords,
            batch.points,
            SamplingConfig(max_steps=n, **settings),
            generator=generator,
        )

    counts = {}
    for n in (10, 42):
        out, counts[n] = count_syncs(lambda n=n: run(n))
        assert out.lengths.tolist() == [n, n]
    extra = counts[42].by_op.copy()
    extra.subtract(counts[10].by_op)
    checks = 42 // generation.DONE_CHECK_ROWS - 10 // generation.DONE_CHECK_ROWS
    assert +extra == {"_local_scalar_dense": checks}  # 32 rows, 4 syncs: whether every input is done


def test_vertex_row_writes_the_cell_it_is_given():
    grid = tiny().grid
    fine = torch.randint(0, grid.resolution, (500, 3))
    assert torch.equal(grid.cells(grid.vertex_row(fine))[-1], fine)


def test_snap_writes_the_earlier_vertex_a_cell_away_but_never_the_face_s_own():
    grid = tiny().grid
    snap = guards.Snap(batch=4, max_steps=8, reach=1, device=torch.device("cpu"))
    earlier = torch.tensor([[5, 5, 5], [5, 5, 5], [5, 5, 5], [5, 5, 5]])
    snap.add(earlier, torch.tensor([True, True, True, False]))  # input 3 wrote no vertex
    fine = torch.tensor([[6, 5, 4], [6, 5, 4], [7, 5, 5], [6, 5, 5]])  # 1, 1, 2 and 1 cells away
    center = torch.tensor([[0, 0, 0], [5, 5, 5], [0, 0, 0], [0, 0, 0]])  # input 1: it is the center
    face = guards.Face(
        center=center, prev=torch.zeros(4, 3, dtype=torch.long), closes=torch.ones(4, dtype=bool)
    )
    row, snapped = snap.apply(
        grid, row=grid.vertex_row(fine), fine=fine, face=face, ring=torch.ones(4, dtype=bool)
    )
    assert snapped.tolist() == [[5, 5, 5], [6, 5, 4], [7, 5, 5], [6, 5, 5]]
    assert torch.equal(row, grid.vertex_row(snapped))
    unchanged, _ = snap.apply(
        grid, row=grid.vertex_row(fine), fine=fine, face=face, ring=torch.zeros(4, dtype=bool)
    )
    assert torch.equal(unchanged, grid.vertex_row(fine))  # not a ring vertex: never snapped


def test_sampling_with_the_snap_leaves_no_vertex_a_cell_from_an_earlier_one(batch_of):
    model = tiny()
    _endless(model)
    batch = batch_of(model.config)
    grid = model.grid

    def near_duplicates(snap: int) -> int:
        out = _run(model, batch, 60, snap=snap)
        seen, count = [], 0
        for row, fine, ring, face in generation.replay(grid, out.tokens):
            for b in torch.nonzero(ring).flatten().tolist():
                cells = [c for c in seen if c[0] == b]
                own = {tuple(face.center[b].tolist()), tuple(face.prev[b].tolist())}
                near = [
                    c[1]
                    for c in cells
                    if 0 < max(abs(x - y) for x, y in zip(c[1], fine[b].tolist(), strict=True)) <= 1
                ]
                repeat = any(c[1] == tuple(fine[b].tolist()) for c in cells)
                count += bool(not repeat and [c for c in near if c not in own])
            seen += [
                (b, tuple(fine[b].tolist()))
                for b in torch.nonzero(grid.is_vertex(row[:, 0])).flatten().tolist()
            ]
        return count

    assert near_duplicates(0) > 0  # the untrained model places vertices a cell from earlier ones
    assert near_duplicates(1) == 0


def test_stitch_closes_an_open_edge_from_its_other_side_and_nothing_else():
    grid = tiny().grid
    one = torch.tensor([True])
    stitch = guards.Stitch(batch=1, max_steps=8, reach=2, device=torch.device("cpu"))
    a, b, c = torch.tensor([[10, 10, 10]]), torch.tensor([[20, 10, 10]]), torch.tensor([[10, 20, 10]])
    stitch.add(face=guards.Face(center=a, prev=b, closes=one), fine=c, vertex=one)  # edges a->b, b->c, c->a

    def written(center, prev, fine, ring=True, closes=True):
        face = guards.Face(
            center=torch.tensor([center]), prev=torch.tensor([prev]), closes=torch.tensor([closes])
        )
        fine = torch.tensor([fine])
        row, out = stitch.apply(
            grid, row=grid.vertex_row(fine), fine=fine, face=face, ring=torch.tensor([ring])
        )
        assert torch.equal(row, grid.vertex_row(out))
        return out[0].tolist()

    assert written([15, 5, 10], [20, 10, 10], [11, 9, 10]) == [10, 10, 10]  # q = a closes a->b across b->a
    assert written([10, 20, 10], [5, 15, 10], [11, 11, 10]) == [
        10,
        10,
        10,
    ]  # center c: closes c->a across a->c
    assert written([15, 5, 10], [20, 10, 10], [13, 9, 10]) == [13, 9, 10]  # 3 cells away: beyond reach
    assert written([15, 5, 10], [20, 10, 10], [11, 9, 10], ring=False) == [11, 9, 10]  # not a ring vertex
    assert written([15, 5, 10], [20, 10, 10], [11, 9, 10], closes=False) == [11, 9, 10]  # nothing into 15,5
    # a fan around b: its first ring vertex a, whose first face (b, a, next) will close a->b
    assert written([20, 10, 10], [20, 10, 10], [11, 9, 10], closes=False) == [10, 10, 10]
    assert written([15, 5, 10], [10, 10, 10], [19, 9, 10]) == [19, 9, 10]  # a->b runs from prev: no stitch
    # the face across a->b written: the edge is shared by two faces now and offers nothing
    stitch.add(face=guards.Face(center=torch.tensor([[15, 5, 10]]), prev=b, closes=one), fine=a, vertex=one)
    assert written([16, 4, 10], [20, 10, 10], [11, 9, 10]) == [11, 9, 10]
    # a face that already runs (5,15) -> a: stitching onto a would run that edge twice the same way
    p = torch.tensor([[5, 15, 10]])
    stitch.add(face=guards.Face(center=p, prev=a, closes=one), fine=torch.tensor([[0, 0, 10]]), vertex=one)
    assert written([10, 20, 10], [5, 15, 10], [11, 11, 10]) == [11, 11, 10]


def test_sampling_with_the_stitch_leaves_no_open_edge_within_reach_unclosed(batch_of):
    model = tiny()
    _endless(model)
    batch = batch_of(model.config)
    grid = model.grid

    def missed(reach: int) -> int:
        out = _run(model, batch, 80, stitch=reach)
        b = out.tokens.shape[0]
        replay = guards.Stitch(batch=b, max_steps=out.tokens.shape[1], reach=2, device=out.tokens.device)
        count = 0
        for _, fine, ring, face in generation.replay(grid, out.tokens):
            if replay.count:
                target, ok = replay.targets(face)
                distance = (target - fine[:, None]).abs().amax(-1)  # (B, E)
                ok &= replay.fits(target, face)  # the targets a stitch may take
                near = (ok & (distance <= 2)).any(1)
                closed = (ok & (distance == 0)).any(1)
                count += int((ring & near & ~closed).sum())
            replay.add(face=face, fine=fine, vertex=ring)
        return count

    assert missed(0) > 0  # the untrained model writes vertices beside those that would close a seam
    assert missed(2) == 0


def test_overlap_guard_drops_faces_that_lie_on_an_earlier_face_but_not_its_neighbours():
    grid = tiny().grid  # partition (16, 8): a finest-level candidate is one of a parent's 8^3 cells
    overlap = guards.Overlap(batch=1, max_steps=4, device=torch.device("cpu"))
    # an earlier face in the plane z = 4: (0, 8), (12, 8), (0, 20)
    earlier = guards.Face(
        center=torch.tensor([[0, 8, 4]]), prev=torch.tensor([[12, 8, 4]]), closes=torch.tensor([True])
    )
    overlap.add(face=earlier, fine=torch.tensor([[0, 20, 4]]), vertex=torch.tensor([True]))

    def lying(center, prev, parent, closes=True) -> dict[tuple[int, int, int], float]:
        """The guard's penalty of each finest cell of the level-0 ``parent``."""
        face = guards.Face(
            center=torch.tensor([center]), prev=torch.tensor([prev]), closes=torch.tensor([closes])
        )
        parent = torch.tensor([parent])
        cells = grid.children(parent, 1)[0]  # (512, 3)
        penalty = overlap.penalty(grid, parent=parent, face=face, level=1)[0]
        return {tuple(c): float(p) for c, p in zip(cells.tolist(), penalty.tolist(), strict=True)}

    inside = lying([1, 9, 4], [6, 9, 4], [0, 1, 0])  # a face starting inside the earlier one
    assert inside[(1, 14, 4)] == 1.0  # lies on it
    assert inside[(1, 14, 7)] == 0.0  # tilted out of its plane
    assert inside[(1, 14, 0)] == 0.0  # 4 cells off its plane
    folded = lying([12, 8, 4], [0, 8, 4], [0, 1, 0])  # across the earlier face's edge (0,8)-(12,8) ...
    assert folded[(3, 11, 4)] == 1.0  # ... folded back over it
    assert folded[(6, 8, 4)] == 0.0  # on the edge: no area
    beside = lying([12, 8, 4], [0, 8, 4], [0, 0, 0])  # the cells on the other side of that edge
    assert max(v for c, v in beside.items()) == 0.0  # the neighbour across it is the surface going on
    assert max(lying([1, 9, 4], [6, 9, 4], [0, 1, 0], closes=False).values()) == 0.0  # no face formed
    face = guards.Face(
        center=torch.tensor([[1, 9, 4]]), prev=torch.tensor([[6, 9, 4]]), closes=torch.tensor([True])
    )
    coarse = overlap.penalty(grid, parent=torch.zeros(1, 3, dtype=torch.long), face=face, level=0)
    assert coarse.abs().sum() == 0  # coarser levels pass every cell


def test_sampling_with_the_overlap_guard_writes_fewer_faces_on_earlier_faces(batch_of):
    model = tiny()
    _endless(model)
    batch = batch_of(model.config)
    grid = model.grid

    def lying_faces(on: bool) -> int:
        out = _run(model, batch, 80, overlap=on)
        pairs = zip(out.tokens, out.lengths, strict=True)
        return sum(int(generation.lying_faces(grid, tokens[:n])[1].sum()) for tokens, n in pairs)

    off, on = lying_faces(False), lying_faces(True)
    assert off > 0  # the untrained model lays faces on earlier ones
    assert on < off / 4  # the guard keeps a face on an earlier one only where nothing else is allowed


def test_lying_faces_finds_a_patch_written_twice_and_nothing_in_a_real_mesh():
    import trimesh

    tokenizer = MeshTokenizer(partition=(16, 8))
    grid = tiny().grid
    mesh = trimesh.creation.icosphere(subdivisions=2)
    tokens = torch.from_numpy(tokenizer.encode(*normalize(mesh.vertices, mesh.faces)[:1], mesh.faces)).long()
    closing, lying = generation.lying_faces(grid, tokens)
    assert closing.sum() > 0 and not lying.any()
    second = int(np.flatnonzero(tokens[1:, 0].numpy() == tokenizer.bos)[0]) + 1  # the second patch's BOS
    twice = torch.cat([tokens[:-1], tokens[:second], tokens[-1:]])  # the first patch again, then EOS
    closing_twice, lying = generation.lying_faces(grid, twice)
    assert int(closing_twice.sum()) == int(closing.sum()) + second - 3
    again = lying[len(tokens) - 1 : len(tokens) - 1 + second]
    assert int(again.sum()) == second - 3  # BOS, center and first ring row close no face
    assert not lying[: len(tokens) - 1].any()


@pytest.mark.parametrize("center_vocab", [False, True])
def test_guard_rejections_find_nothing_the_guarded_sampler_wrote(batch_of, center_vocab):
    """The replay narrows each row as the sampler does: on sequences the sampler wrote with both
    guards and the scaffold on, it finds no row the guards forbid, and on the same model's
    unguarded sequences it does (it fails when the replay reads other parents, faces or masks)."""
    model = tiny(center_vocab=center_vocab)
    batch = batch_of(model.config)
    both = {"orient": True, "surface": True}
    guarded, unguarded = _run(model, batch, 60, **both), _run(model, batch, 60)
    found = {"guarded": 0, "unguarded": 0}
    for b in range(2):
        coords, points = _alone(batch, b)
        checks = guards.Guards.build(coords, points, model.grid.resolution, coverage=None, **both)
        scaffold, _ = model.encode(coords, points)
        for name, out in (("guarded", guarded), ("unguarded", unguarded)):
            tokens = out.tokens[b, : out.lengths[b]]
            found[name] += int(
                generation.guard_rejections(model.grid, tokens, checks, scaffold=scaffold).sum()
            )
    assert found["guarded"] == 0 and found["unguarded"] > 0


@pytest.mark.parametrize("center_vocab", [False, True])
def test_guard_rejections_pass_a_sphere_s_own_sequence_and_refuse_it_wound_inward(center_vocab):
    """With center_vocab a patch's center is a row of its own kind, whose finer levels close no
    face: the guards must not narrow them against the previous patch's face (they refused 49 of
    the sphere's 400 rows, every one a center row, before they were told)."""
    import trimesh

    from mwl.predict.inputs import PredictItem, collate_predictions
    from mwl.preprocess import condition_from_mesh

    model = tiny(center_vocab=center_vocab)
    tokenizer, grid = model.config.tokenizer(), model.grid
    mesh = trimesh.creation.icosphere(subdivisions=2)
    condition = condition_from_mesh(mesh.vertices, mesh.faces, 128, 2048, np.random.default_rng(0))
    batch = collate_predictions(
        [PredictItem(0, "sphere", "", voxels=condition.voxels, points=condition.points)]
    )
    build = partial(guards.Guards.build, batch.voxel_coords, batch.points, 128, coverage=None)
    orient, surface = build(orient=True, surface=False), build(orient=False, surface=True)
    off = build(orient=False, surface=False)

    def sequence(faces: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(tokenizer.encode(normalize(mesh.vertices, faces)[0], faces)).long()

    def rejected(faces: np.ndarray, which: guards.Guards) -> torch.Tensor:
        return generation.guard_rejections(grid, sequence(faces), which)

    outward = mesh.faces
    assert not rejected(outward, orient).any() and not rejected(outward, surface).any()
    inward = outward[:, ::-1]
    flipped = rejected(inward, orient)
    closing, _ = generation.lying_faces(grid, sequence(inward))
    assert closing.any() and torch.equal(flipped, closing)  # every row that closes a face, and only those
    assert (
        not rejected(inward, surface).any() and not rejected(inward, off).any()
    )  # on the surface all the same


def _alone(batch: MeshBatch, b: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Input ``b`` of ``batch`` as a batch of one: its voxel coords ``[M_b, 4]`` and points ``[1, P, 6]``."""
    mine = batch.voxel_coords[batch.voxel_coords[:, 0] == b]
    return torch.cat([torch.zeros_like(mine[:, :1]), mine[:, 1:]], 1), batch.points[b : b + 1]


def test_each_input_samples_from_its_own_stream_a_block_of_rows_at_a_time(batch_of, monkeypatch):
    monkeypatch.setattr(generation, "DRAW_ROWS", 16)  # 60 rows: four blocks
    model = tiny()
    _endless(model)
    batch = batch_of(model.config)
    seeds = (11, 12)
    settings = SamplingConfig(max_steps=60, temperature=1.0)  # the orientation guard on

    generators = [torch.Generator().manual_seed(s) for s in seeds]
    both = sample(model, batch.voxel_coords, batch.points, settings, generator=generators)
    for b, seed in enumerate(seeds):
        alone = sample(model, *_alone(batch, b), settings, generator=[torch.Generator().manual_seed(seed)])
        assert torch.equal(alone.tokens[0], both.tokens[b])  # whatever else shares the batch
        # its generator was read once per block of 16 rows, not at every row and level
        fresh = torch.Generator().manual_seed(seed)
        for _ in range(4):
            torch.rand(16, model.grid.n_levels + 1, generator=fresh, dtype=torch.float64)
        assert torch.equal(generators[b].get_state(), fresh.get_state())
    swapped = sample(model, batch.voxel_coords, batch.points, settings, generator=generators[::-1])
    assert not torch.equal(swapped.tokens, both.tokens)  # the streams do steer the draws


def test_inverse_cdf_never_picks_a_class_of_probability_zero():
    from mwl.model.generate import _inverse_cdf, _pick

    generator = torch.Generator().manual_seed(0)
    logits = torch.randn(4000, 9, generator=generator) * 3
    allowed = torch.rand(4000, 9, generator=generator) < 0.4
    allowed[:, 0] &= torch.arange(4000) % 2 == 0  # first and last classes masked in many rows
    allowed[:, -1] &= torch.arange(4000) % 3 == 0
    allowed[torch.arange(4000), torch.randint(1, 8, (4000,), generator=generator)] = True  # never empty
    masked = logits.masked_fill(~allowed, float("-inf"))
    u = torch.rand(4000, generator=generator, dtype=torch.float64)
    u[:1000] = 0.0  # the ends of [0, 1)
    u[1000:2000] = 1 - 2**-53
    picked = _pick(masked, SamplingConfig(temperature=1.0), u)
    assert allowed[torch.arange(4000), picked].all()
    assert allowed[torch.arange(4000), _pick(masked, SamplingConfig(temperature=1.0, top_k=2), u)].all()
    probs = masked.softmax(-1)
    first = allowed[:1000].int().argmax(-1)  # u = 0 takes the first allowed class
    assert torch.equal(_inverse_cdf(probs[:1000], u[:1000]), first)


def test_inverse_cdf_samples_the_distribution():
    from mwl.model.generate import _inverse_cdf

    probs = torch.tensor([0.05, 0.0, 0.3, 0.15, 0.0, 0.4, 0.1])
    n = 200_000
    u = torch.rand(n, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    counts = torch.bincount(_inverse_cdf(probs.expand(n, -1), u), minlength=7).double()
    assert counts[probs == 0].sum() == 0
    expected = probs.double()[probs > 0] * n
    chi2 = float(((counts[probs > 0] - expected) ** 2 / expected).sum())
    assert chi2 < 20.5  # chi-square, 4 degrees of freedom: p ~ 0.0004 for a fair sampler
