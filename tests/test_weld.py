"""mwl.weld on hand-built grid meshes, and the prediction writer's ``weld`` switch."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from mwl.weld import weld_cells


def edge_counts(faces: np.ndarray) -> np.ndarray:
    """How many faces use each distinct undirected edge."""
    edges = np.sort(np.asarray(faces)[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1)
    return np.unique(edges, axis=0, return_counts=True)[1]


def cracked_pair() -> tuple[np.ndarray, np.ndarray]:
    """Two triangles that should share the edge (4,0,0)-(0,4,0); the second wrote both of its
    copies one cell away, at (5,1,0) and (1,5,0)."""
    cells = np.array([[0, 0, 0], [4, 0, 0], [0, 4, 0], [5, 1, 0], [1, 5, 0], [5, 5, 0]])
    return cells, np.array([[0, 1, 2], [3, 5, 4]])


def cracked_plate() -> tuple[np.ndarray, np.ndarray]:
    """A 4 x 4 square plate (grid points 2 cells apart) written as two halves whose five shared
    seam vertices the right half wrote again, one cell to the right."""
    index = {}
    cells = []

    def vertex(x: int, y: int) -> int:
        if (x, y) not in index:
            index[(x, y)] = len(cells)
            cells.append((x, y, 7))
        return index[(x, y)]

    faces = []
    for half, columns in ((0, range(2)), (1, range(2, 4))):
        for i in columns:
            for j in range(4):
                xs = [2 * i + (half and i == 2), 2 * i + 2]  # the right half's seam copy at x = 5
                a, b = vertex(xs[0], 2 * j), vertex(xs[1], 2 * j)
                c, d = vertex(xs[1], 2 * j + 2), vertex(xs[0], 2 * j + 2)
                faces += [(a, b, c), (a, c, d)]
    return np.array(cells), np.array(faces)


def test_two_triangles_one_cell_apart_are_stitched_into_one_edge() -> None:
    cells, faces = cracked_pair()
    welded, welded_faces, merged = weld_cells(cells, faces)
    assert merged == 2 and len(welded) == 4 and len(welded_faces) == 2
    counts = edge_counts(welded_faces)
    assert len(counts) == 5 and (counts == 2).sum() == 1
    # the lower index keeps its cell; winding and face order are kept
    assert welded.tolist() == [[0, 0, 0], [4, 0, 0], [0, 4, 0], [5, 5, 0]]
    assert welded_faces.tolist() == [[0, 1, 2], [1, 3, 2]]


def test_a_seam_is_zipped_closed() -> None:
    cells, faces = cracked_plate()
    assert (edge_counts(faces) == 1).sum() == 16 + 2 * 4  # rim and both sides of the seam
    welded, welded_faces, merged = weld_cells(cells, faces)
    assert merged == 5 and len(welded) == 25 and len(welded_faces) == len(faces)
    assert (edge_counts(welded_faces) == 1).sum() == 16  # only the rim stays open


def test_vertices_two_cells_apart_need_reach_two() -> None:
    cells, faces = cracked_pair()
    cells[3:5] += [1, 1, 0]  # the copies now two cells away
    for rule in ("edges", "vertices"):
        assert weld_cells(cells, faces, reach=1, rule=rule)[2] == 0
        assert weld_cells(cells, faces, reach=2, rule=rule)[2] == 2
    assert np.array_equal(weld_cells(cells, faces, reach=1)[0], cells)


def test_vertices_joined_by_an_edge_are_not_merged() -> None:
    cells = np.array([[0, 0, 0], [1, 0, 0], [0, 5, 0]])  # a sliver: its short edge is one cell long
    faces = np.array([[0, 1, 2]])
    for rule in ("edges", "vertices"):
        welded, welded_faces, merged = weld_cells(cells, faces, rule=rule)
        assert merged == 0 and np.array_equal(welded, cells) and np.array_equal(welded_faces, faces)


def test_closed_meshes_are_unchanged() -> None:
    """A tetrahedron whose vertices lie within one cell of each other, and an octahedron whose
    opposite vertices (joined by no edge) lie two cells apart: no edge is a boundary edge."""
    tetrahedron = (
        np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]),
        np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]),
    )
    axes = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]])
    octahedron = (
        5 + axes,
        np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]]),
    )
    for cells, faces in (tetrahedron, octahedron):
        assert (edge_counts(faces) == 2).all()
        for rule in ("edges", "vertices"):
            for reach in (1, 2):
                welded, welded_faces, merged = weld_cells(cells, faces, reach=reach, rule=rule)
                assert merged == 0 and np.array_equal(welded, cells)
                assert np.array_equal(welded_faces, faces)


def test_a_stitch_that_would_make_a_non_manifold_edge_is_refused() -> None:
    """Two triangles share the edge x-z; a strip of two more, folded over them, wrote x again
    one cell away (p) with an edge to z. Stitching its boundary edge p-s onto x-w would put three
    faces on x-z: refused, unless ``manifold=False``. The vertex rule refuses the same merge of p
    onto x, but still pinches s onto w (a lone vertex merge, which the edge rule never makes)."""
    cells = np.array([[5, 5, 5], [9, 5, 5], [5, 9, 5], [5, 1, 5], [6, 6, 6], [6, 10, 6], [9, 9, 9]])
    faces = np.array([[0, 1, 2], [0, 3, 1], [4, 6, 1], [4, 5, 6]])  # x z w, x w' z, p r z, p s r
    for rule, pinched in (("edges", 0), ("vertices", 1)):
        _, kept_faces, merged = weld_cells(cells, faces, rule=rule)
        assert merged == pinched and edge_counts(kept_faces).max() == 2
        _, loose_faces, merged = weld_cells(cells, faces, rule=rule, manifold=False)
        assert merged == 2 and edge_counts(loose_faces).max() == 3


def test_the_weld_is_deterministic_and_counts_what_it_merged() -> None:
    cells, faces = cracked_plate()
    rng = np.random.default_rng(0)
    order = rng.permutation(len(faces))
    first = weld_cells(cells, faces[order])
    second = weld_cells(cells.copy(), faces[order].copy())
    assert all(np.array_equal(a, b) for a, b in zip(first[:2], second[:2], strict=True))
    assert first[2] == second[2] == len(cells) - len(first[0]) == 5
    with pytest.raises(ValueError, match="reach"):
        weld_cells(cells, faces, reach=-1)
    assert weld_cells(cells, faces, reach=0)[2] == 0


def test_writer_welds_only_when_told_to_and_not_under_the_paper_protocol(tmp_path: Path, caplog) -> None:
    """An echo model that writes the cracked plate: ``weld=True`` writes it zipped (25 vertices,
    the seam closed, ``welded`` 5 in the record), ``weld=False`` as generated (30 vertices);
    ``protocol: paper`` turns the weld off, in the writer and in GenerationEval."""
    from test_predict import EchoModule, predict

    from mwl.callbacks import GenerationEval
    from mwl.geometry import dequantize
    from mwl.io import load_mesh, save_mesh
    from mwl.predict import MeshPredictionWriter
    from mwl.topology import merge_coincident

    module = EchoModule({})
    resolution = module.tokenizer.resolution
    cells, faces = cracked_plate()
    welded_cells, welded_faces, _ = weld_cells(cells, faces)
    save_mesh(tmp_path / "in" / "plate.obj", dequantize(welded_cells, resolution), welded_faces)
    module.references = {"plate": module.tokenizer.encode(dequantize(cells, resolution), faces)}
    records, meshes = {}, {}
    for weld in (True, False):
        out = tmp_path / f"out-{weld}"
        predict(module, tmp_path / "in", out, weld=weld)
        records[weld] = json.loads((out / "plate.json").read_text())
        meshes[weld] = merge_coincident(*load_mesh(out / "plate.obj"))
    assert records[True]["weld"] and records[True]["welded"] == 5 and records[True]["vertices"] == 25
    assert not records[False]["weld"] and records[False]["welded"] == 0 and records[False]["vertices"] == 30
    assert (edge_counts(meshes[True][1]) == 1).sum() == 16 < (edge_counts(meshes[False][1]) == 1).sum()
    assert records[True]["metrics"]["boundary_edge_ratio"] < records[False]["metrics"]["boundary_edge_ratio"]
    with caplog.at_level("INFO", logger="mwl.predict"):
        assert not MeshPredictionWriter("unused", protocol="paper", weld=True).weld
    assert "weld True -> False" in caplog.text
    assert MeshPredictionWriter("unused", weld=True).weld
    assert not GenerationEval(protocol="paper", weld=True).weld and GenerationEval(weld=True).weld
