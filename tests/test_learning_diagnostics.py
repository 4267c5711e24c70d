"""benchmarks.learning_diagnostics: token kinds of real sequences, and a perfect sequence scored as perfect."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from test_data import small_meshes

from benchmarks import REPO
from benchmarks.learning_diagnostics import (
    FAR,
    KINDS,
    along_sequences,
    boundary_kinds,
    every_row_right,
    faces_on_faces,
    guarded_references,
    markdown,
    reuse_distances,
    reuse_gaps,
    token_kinds,
)
from mwl.geometry import dequantize, normalization_of
from mwl.io import save_mesh
from mwl.tokenizer import MeshTokenizer


def test_token_kinds_follow_the_patch_grammar() -> None:
    tokenizer = MeshTokenizer(partition=(4, 8))
    for vertices, faces in small_meshes(5):
        tokens = tokenizer.encode(vertices, faces)
        kinds = token_kinds(tokens, len(tokens), tokenizer.bos, tokenizer.eos)
        names = np.array(KINDS)[kinds]
        assert names[-1] == "EOS" and (names == "EOS").sum() == 1
        bos = np.flatnonzero(names == "BOS")
        assert len(bos) and bos[0] == 0 and (names[bos + 1] == "center").all()
        assert (names == "center").sum() == len(bos)
        # a separator row repeats its patch's center; ring rows never do
        center_rows = np.maximum.accumulate(np.where(names == "center", np.arange(len(names)), 0))
        repeats = (tokens == tokens[center_rows]).all(axis=1) & (names != "center")
        assert np.array_equal(
            repeats[: len(names)] & (names != "BOS") & (names != "EOS"), names == "separator"
        )
        # a reuse row writes a vertex an earlier row wrote, a ring row a new one
        for row in np.flatnonzero((names == "ring") | (names == "reuse")):
            written = (tokens[:row] == tokens[row]).all(axis=1).any()
            assert written == (names[row] == "reuse"), row
        assert (names == "reuse").any() and (names == "ring").any()


def test_a_sequence_is_right_only_when_every_scored_row_is() -> None:
    correct = np.array([[True, True, False], [True, False, True], [False, False, False]])
    present = np.array([[True, True, False], [True, True, True], [False, False, False]])
    # right up to its padding; one wrong row; nothing scored (no row can be wrong)
    assert every_row_right(correct, present).tolist() == [True, False, True]
    report = markdown(
        {
            "checkpoint": "c.ckpt",
            "kinds": {"ring": {"rows": 3, "share": 1.0, "acc_l0": 1.0, "row_accuracy": 1.0}},
            "whole_sequences": {"count": 3, "right": 2},
        }
    )
    assert "every row right: 2 of 3" in report


def test_reuse_gaps_count_rows_back_to_the_last_equal_row_of_reuse_rows_only() -> None:
    tokenizer = MeshTokenizer(partition=(4, 8))
    bos, eos = [tokenizer.bos, -1], [tokenizer.eos, -1]
    a, b, c, d, e = [1, 2], [3, 4], [5, 6], [7, 0], [9, 1]
    # patch 1: A (center) B C A (separator); patch 2: D (center) C B E C
    rows = [bos, a, b, c, a, bos, d, c, b, e, c, eos]
    tokens = np.array(rows + [[-1, -1]] * 3)  # padding past the length
    kinds = np.array(KINDS)[token_kinds(tokens, len(rows), tokenizer.bos, tokenizer.eos)]
    assert kinds.tolist()[4] == "separator" and (kinds == "reuse").sum() == 3
    assert reuse_gaps(tokens, len(rows), tokenizer.bos, tokenizer.eos).tolist() == [7 - 3, 8 - 2, 10 - 7]


def test_a_sequence_that_is_its_reference_has_no_off_surface_or_flipped_faces(tmp_path: Path) -> None:
    tokenizer = MeshTokenizer(partition=(4, 8))
    heldout, predictions = tmp_path / "heldout", tmp_path / "predictions"
    predictions.mkdir()
    for i, (vertices, faces) in enumerate(small_meshes(3, seed=1)):
        vertices = vertices * 3.0 + 1.0  # the records carry the normalisation back to the input frame
        save_mesh(heldout / f"m{i}.obj", vertices, faces)
        norm = normalization_of(vertices, faces)
        np.save(predictions / f"m{i}.tokens.npy", tokenizer.encode(norm.apply(vertices), faces))
        record = {
            "name": f"m{i}",
            "input": str(heldout / f"m{i}.obj"),
            "tokenizer": tokenizer.config(),
            "normalization": {"center": list(norm.center), "scale": norm.scale},
        }
        (predictions / f"m{i}.json").write_text(json.dumps(record))
    result = along_sequences(predictions, heldout, off=1.5)
    assert result["sequences"] == 3 and sum(result["faces"]) > 0
    gaps = reuse_distances(predictions, heldout)  # sequences that are their references point back alike
    assert gaps["sampled"] == gaps["references"] and gaps["sampled"]["sequences"] == 3
    assert 0 < gaps["sampled"]["reuse_share"] < 1 and gaps["sampled"]["gap_median"] >= 1
    assert f"more than {FAR}" in markdown({"reuse_gaps": gaps})
    assert max(result["off_surface_share"]) == 0 and max(result["flipped_share"]) == 0
    assert result["first_off_surface_tenth_median"] == 1.0
    layers = faces_on_faces(predictions, heldout)  # item 5: alike, and a patch written twice is caught
    assert layers["sampled"] == layers["references"] and layers["sampled"]["faces"] > 0
    assert "lying on earlier faces" in markdown({"faces_on_faces": layers})
    originals = {path: np.load(path) for path in predictions.glob("*.tokens.npy")}
    for path, tokens in originals.items():
        second = int(np.flatnonzero(tokens[1:, 0] == tokenizer.bos)[0]) + 1  # the second patch's BOS
        np.save(path, np.concatenate([tokens[:-1], tokens[:second], tokens[-1:]]))
    doubled = faces_on_faces(predictions, heldout)["sampled"]

    def lying(row: dict) -> float:
        return row["lying_share"] * row["faces"]

    added = doubled["faces"] - layers["sampled"]["faces"]  # every face of the copy lies on the first
    assert added > 0 and lying(doubled) - lying(layers["sampled"]) == pytest.approx(added)
    for path, tokens in originals.items():
        np.save(path, tokens)

    # the same sequences with every fourth vertex row moved far away are caught
    for path in predictions.glob("*.tokens.npy"):
        tokens = np.load(path)
        vertex = np.flatnonzero((tokens[:, 0] != tokenizer.bos) & (tokens[:, 0] != tokenizer.eos))
        moved = tokens.copy()
        moved[vertex[::4], 0] = (moved[vertex[::4], 0] + 37) % 64
        np.save(path, moved)
    broken = along_sequences(predictions, heldout, off=1.5)
    assert max(broken["off_surface_share"]) > 0.2 and broken["first_off_surface_tenth_median"] < 0.5


def _saved(predictions: Path, name: str, cells: np.ndarray, faces: np.ndarray) -> None:
    """``cells``/``faces`` written as a prediction's tokens and record (what boundary_kinds reads)."""
    tokenizer = MeshTokenizer(partition=(4, 8))
    np.save(predictions / f"{name}.tokens.npy", tokenizer.encode(dequantize(cells, 32), faces))
    (predictions / f"{name}.json").write_text(json.dumps({"name": name, "tokenizer": tokenizer.config()}))


def test_boundary_kinds_tell_seams_beside_each_other_from_holes(tmp_path: Path) -> None:
    import trimesh

    predictions = tmp_path / "predictions"
    predictions.mkdir()
    box = trimesh.creation.box(extents=(8, 8, 8))
    cells = np.rint(box.vertices + 12).astype(np.int64)
    _saved(predictions, "closed", cells, box.faces)
    only = boundary_kinds(predictions)
    assert (only["outputs"], only["boundary"], only["edges"]) == (1, 0, 18)
    _saved(predictions, "holed", cells, box.faces[1:])  # one missing triangle: a loop of 3 edges
    square = np.array([[0, 0, 0], [4, 0, 0], [4, 4, 0], [0, 4, 0]]) + [2, 2, 20]
    two = np.concatenate([square, square + [5, 0, 0]])  # side by side, one cell apart
    _saved(predictions, "squares", two, np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]]))
    tiny = np.array([[5, 5, 5], [6, 5, 5], [5, 6, 5]])  # edges a cell long, each beside its loop's next
    _saved(predictions, "tiny", tiny, np.array([[0, 1, 2]]))
    strip = np.array([[0, 0, 0], [6, 0, 0], [6, 1, 0], [0, 1, 0]]) + [2, 20, 2]  # a cell wide
    _saved(predictions, "strip", strip, np.array([[0, 1, 2], [0, 2, 3]]))
    result = boundary_kinds(predictions)
    assert result["outputs"] == 5 and result["boundary"] == 3 + 8 + 3 + 4
    shares = result["shares_of_boundary_edges"]
    # the squares' facing sides; not edges sharing a vertex, nor the two sides of the strip (edges join them)
    assert shares["beside_1"] == 2 / 18
    assert shares["beside_2"] == 2 / 18
    assert shares["loop_3_4"] == 1.0 and shares["loop_5_12"] == shares["loop_13_up"] == 0


def test_guarded_references_count_the_rows_the_orientation_guard_refuses(tmp_path: Path, monkeypatch) -> None:
    """Item 6: a sphere's own sequence passes both guards. Conditioned on the sphere wound the other
    way (its normals pointing in), the orientation guard refuses the sequence's faces, and the
    surface guard, which reads only where the surface is, still refuses none."""
    import trimesh

    import mwl.preprocess

    mesh = trimesh.creation.icosphere(subdivisions=2)
    save_mesh(tmp_path / "sphere.obj", mesh.vertices, mesh.faces)
    checkpoint = REPO / "checkpoints" / "learning.ckpt"
    own = guarded_references(tmp_path, checkpoint)
    assert own["meshes"] == 1 and own["orientation"]["rows"] > 0
    assert own["orientation"]["refused"] == 0 and own["surface"]["refused"] == 0
    assert own["faces_against"]["faces"] > 0 and own["faces_against"]["share"] == 0
    condition = mwl.preprocess.condition_from_mesh
    monkeypatch.setattr(
        mwl.preprocess, "condition_from_mesh", lambda v, f, *args: condition(v, f[:, ::-1], *args)
    )
    inward = guarded_references(tmp_path, checkpoint)
    assert inward["orientation"]["share"] > 0.3 and inward["surface"]["refused"] == 0
    assert max(inward["orientation"]["refused_cosine_quartiles"]) < 0  # they face against the condition
    assert inward["faces_against"]["share"] > 0.9
    report = markdown({"guards": inward})
    assert f"| orientation | {inward['orientation']['rows']} | {inward['orientation']['refused']} |" in report
    assert "| surface |" in report and "median area" in report
