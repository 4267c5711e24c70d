"""Where the learning model goes wrong: teacher-forced accuracy per token kind, and along sampled sequences.

``python -m benchmarks.learning_diagnostics --checkpoint CKPT [--shards DIR] [--predictions DIR]``

1. **Per token kind** (teacher forcing on the validation shards of ``--shards``): every target
   row is a BOS, a patch center (the row after a BOS), a ring vertex, a separator (a ring row
   back on the center's own cell, rule 5 of docs/tokenizer.md) or the EOS; ring rows split into
   those that write a new vertex (``ring``) and those that write one an earlier row wrote (``reuse``). For each kind: rows,
   scaffold-masked accuracy per level (what sampling sees) and whole-row accuracy (every level
   right: the vertex lands in the right cell).
2. **Along sampled sequences** (``--predictions``: a ``mwl predict`` output folder written with
   ``--writer.save_tokens true``, the references found by name in ``--heldout``): each sequence is
   decoded prefix by prefix, and every face is attributed to the tenth of the sequence where it
   appears. Per tenth: faces, share of faces off the reference surface (centroid farther than
   ``--off`` grid cells) and share of on-surface faces whose normal opposes the reference's
   (flipped winding). Errors that grow along the sequence point to drift (exposure bias); errors
   flat from the first tenth point to the per-step accuracy.
3. **What the boundary edges are** (``--predictions`` again): each decoded output's boundary
   edges (used by one face), the share of them that another boundary edge, sharing no vertex
   with it and joined to it by no edge, runs beside with both ends at most 1 (or 2) cells away
   (a seam a weld can close: the row missed a vertex its neighbour placed), and the share that
   lie in small boundary loops of 3-4 edges (one or two missing triangles, what a hole filler
   closes), 5-12 edges, or longer (a patch's whole border). Also after the weld.
4. **How far back reuses point** (``--predictions`` again, and the references found by name in
   ``--heldout``, encoded): the share of rows that are ``reuse`` rows (item 1's kinds) and, for
   those, how many rows back the same row was last written: median, 90th percentile, and the
   share more than :data:`FAR` rows back. A model that reuses far more often than the
   references point back, reuses wrong vertices (non-manifold edges) rather than a neighbour's.
5. **Faces laid on earlier faces** (``--predictions`` again, and the encoded references): the share
   of the faces a sequence writes that lie on a face an earlier row wrote, a second layer of
   surface (the overlap guard's rule, :func:`mwl.model.generate.lying_faces`; docs/model.md),
   over all faces and as the median of the sequences.
6. **Reference rows the guards refuse** (``--guards DIR``: meshes, each encoded and conditioned as
   ``mwl predict`` conditions it, seed 0): the share of each reference sequence's rows whose own
   choice the orientation or the surface guard forbids where the scaffold and the grammar allow it
   (:func:`mwl.model.generate.guard_rejections`, with the checkpoint's scaffold),
   and for the orientation guard the cosine between each refused face's normal and the condition's
   surface normal at its centroid (``mwl.geometry.surface_normals``); and the share of the
   quantised reference faces that face against that normal, with their median area in cells²
   (faces that quantising turned over). A model that writes the reference exactly is pushed off
   it at each refused row.

Writes ``--out`` (default ``work/learning/diagnostics.json``) and prints a Markdown table.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from benchmarks import REPO
from benchmarks.common import arguments, table_lines

KINDS = ("BOS", "center", "ring", "reuse", "separator", "EOS")
"""Row kinds: ``ring`` a ring row that writes a new vertex, ``reuse`` one that writes a vertex an
earlier row wrote (what closes a surface: where such a row misses, a seam opens)."""
TENTHS = 10
FAR = 100
"""Item 4: a reuse more than this many rows back counts as far."""


def token_kinds(tokens: np.ndarray, length: int, bos: int, eos: int) -> np.ndarray:
    """Kind index (into ``KINDS``) of each of the first ``length`` rows of ``tokens[T, n_levels]``."""
    level0 = tokens[:length, 0]
    kinds = np.full(length, KINDS.index("ring"))
    kinds[level0 == bos] = KINDS.index("BOS")
    kinds[level0 == eos] = KINDS.index("EOS")
    after_bos = np.zeros(length, dtype=bool)
    after_bos[1:] = level0[:-1] == bos
    vertex = (level0 != bos) & (level0 != eos)
    kinds[after_bos & vertex] = KINDS.index("center")
    # separator: a ring row equal to its patch's center row
    center_of = np.maximum.accumulate(np.where(after_bos & vertex, np.arange(length), 0))
    same = (tokens[:length] == tokens[center_of]).all(axis=1)
    _, first, inverse = np.unique(tokens[:length], axis=0, return_index=True, return_inverse=True)
    seen = first[inverse.reshape(-1)] < np.arange(length)  # the same row was written before
    kinds[vertex & ~after_bos & seen & ~same] = KINDS.index("reuse")
    kinds[vertex & ~after_bos & same & (center_of > 0)] = KINDS.index("separator")
    return kinds


def reuse_gaps(tokens: np.ndarray, length: int, bos: int, eos: int) -> np.ndarray:
    """Rows back ``[R]`` from each ``reuse`` row (:func:`token_kinds`) of the first ``length`` rows
    of ``tokens[T, n_levels]`` to the last earlier row equal to it."""
    rows = tokens[:length]
    _, inverse = np.unique(rows, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    order = np.lexsort((np.arange(length), inverse))  # rows grouped by value, in sequence order
    same = np.zeros(length, dtype=bool)
    same[1:] = inverse[order[1:]] == inverse[order[:-1]]
    previous = np.full(length, -1)
    previous[order[same]] = order[np.flatnonzero(same) - 1]  # the last earlier equal row
    reuse = token_kinds(tokens, length, bos, eos) == KINDS.index("reuse")
    return (np.arange(length) - previous)[reuse]


def gap_summary(gaps: list[np.ndarray], rows: int) -> dict:
    """Item 4's figures of the reuse ``gaps`` of sequences holding ``rows`` rows in all."""
    every = np.concatenate(gaps) if gaps else np.zeros(0, dtype=np.int64)
    found = len(every) > 0
    return {
        "sequences": len(gaps),
        "rows": rows,
        "reuse_share": len(every) / max(rows, 1),
        "gap_median": float(np.median(every)) if found else None,
        "gap_p90": float(np.percentile(every, 90)) if found else None,
        "far_share": float(np.mean(every > FAR)) if found else None,
    }


def reuse_distances(predictions: Path, heldout: Path) -> dict:
    """Item 4 for the sampled sequences of ``predictions`` and their references in ``heldout``."""
    found: dict[str, tuple[list[np.ndarray], list[int]]] = {"sampled": ([], []), "references": ([], [])}
    for name, tokens, tokenizer in sampled_and_references(predictions, heldout):
        gaps, rows = found[name]
        gaps.append(reuse_gaps(tokens, len(tokens), tokenizer.bos, tokenizer.eos))
        rows.append(len(tokens))
    return {name: gap_summary(gaps, sum(rows)) for name, (gaps, rows) in found.items()}


def lying_summary(lying: list[tuple[int, int]]) -> dict:
    """Item 5's figures of sequences with ``(faces, lying faces)`` each."""
    faces = sum(f for f, _ in lying)
    return {
        "sequences": len(lying),
        "faces": faces,
        "lying_share": sum(n for _, n in lying) / max(faces, 1),
        "lying_share_median": float(np.median([n / max(f, 1) for f, n in lying])) if lying else None,
    }


def faces_on_faces(predictions: Path, heldout: Path) -> dict:
    """Item 5 for the sampled sequences of ``predictions`` and their references in ``heldout``."""
    import torch

    from mwl.model.generate import lying_faces
    from mwl.model.grid import Grid

    found: dict[str, list[tuple[int, int]]] = {"sampled": [], "references": []}
    for name, tokens, tokenizer in sampled_and_references(predictions, heldout):
        closing, lying = lying_faces(Grid(tokenizer), torch.from_numpy(tokens.astype(np.int64)))
        found[name].append((int(closing.sum()), int(lying.sum())))
    return {name: lying_summary(lying) for name, lying in found.items()}


GUARDS = {"orientation": (True, False), "surface": (False, True)}  # name: (orient, surface)


def guarded_references(meshes: Path, checkpoint: Path, num_points: int = 2048) -> dict:
    """Item 6 for every mesh of the folder ``meshes`` with ``checkpoint``'s tokenizer."""
    import torch
    from scipy.spatial import cKDTree

    from mwl.geometry import normalize, surface_normals
    from mwl.io import load_mesh
    from mwl.lit import MeshWeaverModule
    from mwl.model.generate import guard_rejections, replay
    from mwl.model.guards import Guards
    from mwl.predict.inputs import PredictItem, collate_predictions
    from mwl.predict.sampling import input_seed
    from mwl.preprocess import condition_from_mesh

    module = MeshWeaverModule.load_from_checkpoint(checkpoint, map_location="cpu", weights_only=True)
    model, tokenizer = module.model.float().eval(), module.tokenizer
    grid = model.grid
    refused = {name: [] for name in GUARDS}
    rows, cosines, against, areas, decoded = [], [], 0, [], 0
    for path in sorted(meshes.glob("*.obj")):
        vertices, faces = load_mesh(path)
        tokens = torch.from_numpy(tokenizer.encode(normalize(vertices, faces)[0], faces).astype(np.int64))
        rng = np.random.default_rng(input_seed(0, path.stem))
        condition = condition_from_mesh(vertices, faces, tokenizer.resolution, num_points, rng)
        item = PredictItem(0, path.stem, str(path), voxels=condition.voxels, points=condition.points)
        batch = collate_predictions([item])
        with torch.no_grad():  # the sampler's scaffold: the encoder's voxel hierarchy of the condition
            scaffold = model.encode(batch.voxel_coords, batch.points)[0] if model.config.scaffold else None
        rows.append(len(tokens))
        cells, quantised = tokenizer.decode(tokens.numpy())
        corners = cells[quantised].astype(np.float64)  # (F, 3, 3) finest cells
        normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        anchors = (corners.mean(1) + 0.5) / tokenizer.resolution - 0.5
        points = condition.points.astype(np.float64)
        tree = cKDTree(points[:, :3])
        facing = (normals * surface_normals(tree, points[:, 3:], anchors)).sum(1)
        against += int((facing < 0).sum())
        areas += (np.linalg.norm(normals[facing < 0], axis=1) / 2).tolist()
        decoded += len(quantised)
        for name, (orient, surface) in GUARDS.items():
            guards = Guards.build(
                batch.voxel_coords,
                batch.points,
                tokenizer.resolution,
                orient=orient,
                surface=surface,
                coverage=None,
            )
            rejected = guard_rejections(grid, tokens, guards, scaffold=scaffold)
            refused[name].append(int(rejected.sum()))
            if name != "orientation":
                continue
            for step, (_, fine, _, face) in enumerate(replay(grid, tokens[None])):
                if bool(rejected[step]):
                    corner = torch.stack([face.center[0], face.prev[0], fine[0]]).double()  # (3, 3) cells
                    normal = torch.linalg.cross(corner[1] - corner[0], corner[2] - corner[0]).numpy()
                    anchor = ((corner.mean(0).numpy() + 0.5) / tokenizer.resolution - 0.5)[None]
                    surface_normal = surface_normals(tree, points[:, 3:], anchor)[0]
                    length = np.linalg.norm(normal) * np.linalg.norm(surface_normal)
                    cosines.append(float(normal @ surface_normal / length) if length > 0 else 0.0)
    total = max(sum(rows), 1)
    out = {
        name: {"rows": sum(rows), "refused": sum(r), "share": sum(r) / total} for name, r in refused.items()
    }
    out["orientation"]["refused_cosine_quartiles"] = (
        np.percentile(cosines, [25, 50, 75]).round(3).tolist() if cosines else None
    )
    out["meshes"] = len(rows)
    out["faces_against"] = {
        "faces": decoded,
        "share": against / max(decoded, 1),
        "area_median": float(np.median(areas)) if areas else None,
    }
    return out


def teacher_forced(checkpoint: Path, shards: str, threads: int, val: str | None = None) -> dict:
    """Scaffold-masked accuracy on the validation shards (``val``; by default the ``val-*`` shards
    beside ``shards``): ``kinds``, per token kind and level, and ``whole_sequences``, how many
    sequences have every row right. Greedy decoding from the same condition with the guards off
    would write each of those token for token, up to rounding in near ties: it masks with the
    scaffold and the grammar, never less than the scaffold alone."""
    import torch

    from mwl.data import MeshDataModule
    from mwl.lit import MeshWeaverModule
    from mwl.model.meshweaver import scaffold_masked

    torch.set_num_threads(threads)
    module = MeshWeaverModule.load_from_checkpoint(checkpoint, map_location="cpu", weights_only=True)
    model = module.model.float().eval()
    tokenizer = module.tokenizer
    data = MeshDataModule(train=shards, val=val, max_tokens=4096, max_batch_size=8, num_workers=0)
    data.setup("fit")
    n_levels = tokenizer.n_levels
    right = np.zeros((len(KINDS), n_levels))
    counted = np.zeros((len(KINDS), n_levels))
    rows_right = np.zeros(len(KINDS))
    rows_total = np.zeros(len(KINDS))
    sequences = sequences_right = 0
    with torch.no_grad():
        for batch in data.val_dataloader():
            tokens = batch.tokens.numpy()
            correct = np.ones(tokens.shape[:2], dtype=bool)
            present = np.zeros(tokens.shape[:2], dtype=bool)
            kinds = np.full(tokens.shape[:2], -1)
            for b, length in enumerate(batch.lengths.tolist()):
                kinds[b, :length] = token_kinds(tokens[b], length, tokenizer.bos, tokenizer.eos)
            for lv, (logits, target, rows, allowed) in enumerate(model.level_logits(batch, None, True)):
                masked = scaffold_masked(logits, allowed, target)
                hit = (masked.argmax(-1) == target).numpy()
                r = rows.numpy()
                kind = kinds[r[:, 0], r[:, 1]]
                np.add.at(right[:, lv], kind, hit)
                np.add.at(counted[:, lv], kind, 1)
                correct[r[:, 0], r[:, 1]] &= hit
                present[r[:, 0], r[:, 1]] = True
            kind = kinds[present]
            np.add.at(rows_right, kind, correct[present])
            np.add.at(rows_total, kind, 1)
            sequences += len(tokens)
            sequences_right += int(every_row_right(correct, present).sum())
    table = {}
    for k, name in enumerate(KINDS):
        table[name] = {
            "rows": int(rows_total[k]),
            "share": float(rows_total[k] / max(rows_total.sum(), 1)),
            "row_accuracy": float(rows_right[k] / rows_total[k]) if rows_total[k] else None,
            **{
                f"acc_l{lv}": float(right[k, lv] / counted[k, lv]) if counted[k, lv] else None
                for lv in range(n_levels)
            },
        }
    return {"kinds": table, "whole_sequences": {"count": sequences, "right": sequences_right}}


def every_row_right(correct: np.ndarray, present: np.ndarray) -> np.ndarray:
    """(B,) whether every scored row of each sequence is right; ``correct``, ``present``: (B, L)
    bool, a row's every level right and whether it was scored at all (padding is not)."""
    return (correct | ~present).all(axis=1)


def sampled_records(predictions: Path, heldout: Path | None = None):
    """Every output of ``predictions`` with saved tokens: ``(record, tokens, tokenizer, reference)``,
    the reference the held-out file of the input's name, ``None`` where ``heldout`` lacks it (or
    none is given)."""
    from mwl.tokenizer import MeshTokenizer

    for record_path in sorted(predictions.glob("*.json")):
        record = json.loads(record_path.read_text())
        token_path = predictions / f"{record['name']}.tokens.npy"
        if not token_path.is_file():
            continue
        reference = heldout / Path(record.get("input", "")).name if heldout is not None else None
        tokens = np.load(token_path, allow_pickle=False)
        tokenizer = MeshTokenizer.from_config(record["tokenizer"])
        yield record, tokens, tokenizer, reference if reference is not None and reference.is_file() else None


def sampled_and_references(predictions: Path, heldout: Path):
    """``("sampled", tokens, tokenizer)`` for every output of ``predictions`` with saved tokens, each
    followed by ``("references", tokens, tokenizer)``, its reference in ``heldout`` encoded the way
    the model's sequences are, where ``heldout`` has it (items 4 and 5)."""
    from mwl.geometry import normalize
    from mwl.io import load_mesh

    for _, tokens, tokenizer, reference in sampled_records(predictions, heldout):
        yield "sampled", tokens, tokenizer
        if reference is not None:
            vertices, faces = load_mesh(reference)
            yield "references", tokenizer.encode(normalize(vertices, faces)[0], faces), tokenizer


def along_sequences(predictions: Path, heldout: Path, off: float, seed: int = 0) -> dict:
    """Per tenth of each sampled sequence: faces, off-surface share, flipped share (see module doc)."""
    import trimesh
    from scipy.spatial import cKDTree

    from mwl.geometry import Normalization, dequantize
    from mwl.io import load_mesh

    faces = np.zeros(TENTHS)
    off_surface = np.zeros(TENTHS)
    flipped = np.zeros(TENTHS)
    on_surface = np.zeros(TENTHS)
    first_off = []
    rng = np.random.default_rng(seed)
    for record, tokens, tokenizer, reference in sampled_records(predictions, heldout):
        if reference is None:
            continue
        norm = Normalization(tuple(record["normalization"]["center"]), record["normalization"]["scale"])
        ref_vertices, ref_faces = load_mesh(reference)
        ref = trimesh.Trimesh(norm.apply(ref_vertices), ref_faces, process=False)
        points, face_index = trimesh.sample.sample_surface(ref, 20000, seed=int(rng.integers(2**31)))
        tree, normals = cKDTree(points), ref.face_normals[face_index]
        cell = 1.0 / tokenizer.resolution
        cuts = np.linspace(0, len(tokens), TENTHS + 1).round().astype(int)
        # a prefix may close a ring that the full sequence continues: count only the final faces
        final = set(_corner_keys(*tokenizer.decode(tokens)))
        seen: set[tuple] = set()
        first = None
        for tenth in range(TENTHS):
            cells, tri = tokenizer.decode(tokens[: cuts[tenth + 1]])
            if len(tri) == 0:
                continue
            keys = _corner_keys(cells, tri)
            new = np.array([key in final and key not in seen for key in keys])
            seen.update(keys)
            if not new.any():
                continue
            corners = dequantize(cells, tokenizer.resolution)[tri[new]]  # (F, 3, 3)
            centroid = corners.mean(axis=1)
            normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
            distance, nearest = tree.query(centroid)
            far = distance > off * cell
            faces[tenth] += new.sum()
            off_surface[tenth] += far.sum()
            near = ~far & (np.linalg.norm(normal, axis=1) > 0)
            on_surface[tenth] += near.sum()
            flipped[tenth] += ((normal * normals[nearest]).sum(axis=1) < 0)[near].sum()
            if first is None and far.any():
                first = (cuts[tenth] + 1) / len(tokens)
        first_off.append(1.0 if first is None else first)
    return {
        "sequences": len(first_off),
        "off_cells": off,
        "faces": faces.tolist(),
        "off_surface_share": (off_surface / np.maximum(faces, 1)).tolist(),
        "flipped_share": (flipped / np.maximum(on_surface, 1)).tolist(),
        "first_off_surface_tenth_median": float(np.median(first_off)) if first_off else None,
    }


LOOP_BINS = ((3, 4), (5, 12), (13, None))  # boundary loop lengths in edges: small, middle, long


def boundary_kinds(predictions: Path, weld: bool = False) -> dict:
    """Per output (and in all): boundary edges, the shares beside another within 1 and 2 cells,
    and the shares in boundary loops of each ``LOOP_BINS`` length (see module doc, item 3);
    with ``weld``, of the outputs after ``mwl.weld.weld_cells`` (what ``--writer.weld`` does)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    from mwl.topology import edge_uses
    from mwl.weld import weld_cells

    totals = {"edges": 0, "boundary": 0, "beside_1": 0, "beside_2": 0, **{_bin(b): 0 for b in LOOP_BINS}}
    ratios = []
    for _, tokens, tokenizer, _ in sampled_records(predictions):
        cells, faces = tokenizer.decode(tokens)
        if weld:
            cells, faces, _ = weld_cells(cells, faces)
        if len(faces) == 0:
            continue
        unique, uses = edge_uses(faces)
        boundary = unique[uses == 1]  # (B, 2)
        totals["edges"] += len(unique)
        totals["boundary"] += len(boundary)
        ratios.append(len(boundary) / len(unique))
        if len(boundary) == 0:
            continue
        ends = cells[boundary].reshape(len(boundary), 6).astype(np.float64)  # (B, 6) both ends' cells
        tree = cKDTree(np.concatenate([ends, ends[:, [3, 4, 5, 0, 1, 2]]]))  # each edge both ways
        both_ways = np.concatenate([boundary, boundary[:, ::-1]])  # (2B, 2) row j: edge j % B, matched
        joined = set(map(tuple, unique.tolist()))  # every edge of the output (lower index first)
        for reach in (1, 2):
            pairs = tree.query_ball_point(ends, r=reach, p=np.inf)
            beside = [
                _beside(boundary[i], [both_ways[j] for j in near], joined) for i, near in enumerate(pairs)
            ]
            totals[f"beside_{reach}"] += int(np.sum(beside))
        vertices, inverse = np.unique(boundary.reshape(-1), return_inverse=True)
        pairs = inverse.reshape(-1, 2)
        graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(vertices),) * 2)
        _, labels = connected_components(graph, directed=False)
        loop_edges = np.bincount(labels[pairs[:, 0]])  # edges per boundary component
        lengths = loop_edges[labels[pairs[:, 0]]]  # (B,) the length of each edge's loop
        for low, high in LOOP_BINS:
            totals[_bin((low, high))] += int(((lengths >= low) & ((lengths <= high) if high else True)).sum())
    share = {k: v / max(totals["boundary"], 1) for k, v in totals.items() if k not in ("edges", "boundary")}
    return {
        "outputs": len(ratios),
        "boundary_edge_ratio_median": float(np.median(ratios)) if ratios else None,
        **totals,
        "shares_of_boundary_edges": share,
    }


def _beside(edge: np.ndarray, partners: list[np.ndarray], joined: set[tuple[int, int]]) -> bool:
    """Whether one of ``partners`` (boundary edges, ends matched to ``edge``'s) shares no vertex
    with ``edge`` and no output edge joins matched ends: a seam a merge of vertices could close,
    not the far side of a strip of faces one cell wide."""
    u, v = int(edge[0]), int(edge[1])
    for a, b in partners:
        a, b = int(a), int(b)
        if {a, b} & {u, v} or (min(u, a), max(u, a)) in joined or (min(v, b), max(v, b)) in joined:
            continue
        return True
    return False


def _bin(bounds: tuple[int, int | None]) -> str:
    low, high = bounds
    return f"loop_{low}_{high}" if high else f"loop_{low}_up"


def _corner_keys(cells: np.ndarray, faces: np.ndarray) -> list[tuple]:
    """One hashable key per face: its three corner cells, sorted (winding and row order ignored)."""
    return [tuple(sorted(map(tuple, cells[face].tolist()))) for face in faces]


def markdown(result: dict) -> str:
    lines = []
    if "kinds" in result:
        kinds = result["kinds"]
        levels = sorted(k for k in next(iter(kinds.values())) if k.startswith("acc_l"))

        def fmt(value):
            return "—" if value is None else f"{value:.3f}"

        rows = [
            [
                name,
                row["rows"],
                f"{row['share']:.3f}",
                *map(fmt, (row[lv] for lv in levels)),
                fmt(row["row_accuracy"]),
            ]
            for name, row in kinds.items()
        ]
        lines += [
            f"Teacher-forced, scaffold-masked accuracy per token kind (`{result['checkpoint']}`, val shards):",
            "",
            *table_lines(
                ("kind", "rows", "share", *levels, "whole row"), rows, "l" + "r" * (len(levels) + 3)
            ),
            "",
        ]
        if "whole_sequences" in result:
            whole = result["whole_sequences"]
            lines += [f"Sequences with every row right: {whole['right']} of {whole['count']}.", ""]
    if "sequences" in result:
        seq = result["sequences"]
        lines += [
            f"Along {seq['sequences']} sampled sequences (faces by the tenth of the sequence they appear in; "
            f"off surface = centroid more than {seq['off_cells']} cells from the reference):",
            "",
            *table_lines(
                ("tenth", *(str(i + 1) for i in range(TENTHS))),
                [
                    ("faces", *(f"{int(x)}" for x in seq["faces"])),
                    ("off surface", *(f"{x:.2f}" for x in seq["off_surface_share"])),
                    ("flipped (on surface)", *(f"{x:.2f}" for x in seq["flipped_share"])),
                ],
                "l" + "r" * TENTHS,
            ),
        ]
    for key, after in (("boundary", ""), ("boundary_welded", " after the weld (`--writer.weld`)")):
        if key not in result:
            continue
        bnd = result[key]
        shares = bnd["shares_of_boundary_edges"]
        lines += [
            "",
            f"The boundary edges of {bnd['outputs']} outputs{after} ({bnd['boundary']} of {bnd['edges']} edges;"
            f" median ratio {bnd['boundary_edge_ratio_median']:.3f}), as shares of the boundary edges:",
            "",
            *table_lines(
                ("beside another ≤ 1 cell", "≤ 2 cells", "in loops of 3-4 edges", "5-12", "13 or more"),
                [[f"{shares[k]:.3f}" for k in ("beside_1", "beside_2", *map(_bin, LOOP_BINS))]],
                "rrrrr",
            ),
        ]
    if "reuse_gaps" in result:
        gaps = result["reuse_gaps"]

        def figure(value, pattern):
            return "—" if value is None else format(value, pattern)

        lines += [
            "",
            f"How far back reuse rows point (rows back to the last equal row; far: more than {FAR}):",
            "",
            *table_lines(
                ("", "sequences", "reuse rows", "median gap", "90th percentile", "far"),
                [
                    (
                        name,
                        row["sequences"],
                        f"{row['reuse_share']:.3f}",
                        figure(row["gap_median"], ".0f"),
                        figure(row["gap_p90"], ".0f"),
                        figure(row["far_share"], ".3f"),
                    )
                    for name, row in gaps.items()
                ],
                "lrrrrr",
            ),
        ]
    if "faces_on_faces" in result:
        lines += [
            "",
            "Faces laid on a face an earlier row wrote (the overlap guard's rule):",
            "",
            *table_lines(
                ("", "sequences", "faces", "lying on earlier faces", "median per sequence"),
                [
                    (
                        name,
                        row["sequences"],
                        row["faces"],
                        f"{row['lying_share']:.3f}",
                        "—" if row["lying_share_median"] is None else f"{row['lying_share_median']:.3f}",
                    )
                    for name, row in result["faces_on_faces"].items()
                ],
                "lrrrr",
            ),
        ]
    if "guards" in result:
        guarded = result["guards"]
        quartiles = guarded["orientation"]["refused_cosine_quartiles"]
        lines += [
            "",
            f"Reference rows the guards refuse ({guarded['meshes']} meshes, conditioned as `mwl predict` does):",
            "",
            *table_lines(
                ("guard", "rows", "refused", "share"),
                [
                    (name, guarded[name]["rows"], guarded[name]["refused"], f"{guarded[name]['share']:.4f}")
                    for name in GUARDS
                ],
                "lrrr",
            ),
            "",
            "Cosine of the refused faces' normals with the surface normal at their centroids (quartiles): "
            + ("—" if quartiles is None else ", ".join(f"{q:.2f}" for q in quartiles)),
            "",
            "Quantised reference faces that face against the condition's surface normal: "
            + f"{guarded['faces_against']['share']:.4f} of {guarded['faces_against']['faces']}, median area "
            + (
                "—"
                if guarded["faces_against"]["area_median"] is None
                else f"{guarded['faces_against']['area_median']:.2f}"
            )
            + " cell².",
        ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = arguments("learning_diagnostics", __doc__)
    parser.add_argument("--checkpoint", type=Path, default=REPO / "checkpoints" / "learning.ckpt")
    parser.add_argument("--shards", default=str(REPO / "work" / "learning" / "shards"))
    parser.add_argument("--predictions", type=Path, default=None, help="predict output with tokens")
    parser.add_argument("--heldout", type=Path, default=REPO / "work" / "learning" / "heldout" / "seed99")
    parser.add_argument("--off", type=float, default=1.5, help="off-surface distance in grid cells")
    parser.add_argument("--guards", type=Path, default=None, help="meshes for item 6")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=Path, default=REPO / "work" / "learning" / "diagnostics.json")
    args = parser.parse_args(argv)
    result: dict = {"checkpoint": str(args.checkpoint)}
    if args.shards:
        result.update(teacher_forced(args.checkpoint, args.shards, args.threads))
    if args.predictions is not None:
        result["sequences"] = along_sequences(args.predictions, args.heldout, args.off)
        result["boundary"] = boundary_kinds(args.predictions)
        result["boundary_welded"] = boundary_kinds(args.predictions, weld=True)
        result["reuse_gaps"] = reuse_distances(args.predictions, args.heldout)
        result["faces_on_faces"] = faces_on_faces(args.predictions, args.heldout)
    if args.guards is not None:
        result["guards"] = guarded_references(args.guards, args.checkpoint)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(markdown(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
