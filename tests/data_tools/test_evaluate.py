"""`mwl-data evaluate`: pairing by stem, failures counted (not skipped), JSON report."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
import trimesh

from data_tools import evaluate
from mwl.io import save_mesh
from mwl.metrics import evaluate_meshes


def run(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    evaluate.add_arguments(parser)
    return evaluate.main(parser.parse_args(argv))


def shapes() -> dict[str, trimesh.Trimesh]:
    return {
        "ball": trimesh.creation.icosphere(subdivisions=2),
        "box": trimesh.creation.box(extents=(1.0, 0.6, 0.3)),
        "cone": trimesh.creation.cone(radius=0.5, height=1.0, sections=16),
        "ring": trimesh.creation.torus(
            major_radius=1.0, minor_radius=0.3, major_sections=16, minor_sections=8
        ),
    }


@pytest.fixture
def folders(tmp_path):
    ref, pred = tmp_path / "ref", tmp_path / "pred"
    meshes = shapes()
    for name, mesh in meshes.items():
        save_mesh(ref / f"{name}.obj", mesh.vertices, mesh.faces)
    save_mesh(
        pred / "ball.ply", meshes["ball"].vertices * 2, meshes["ball"].faces
    )  # other format, other scale
    save_mesh(pred / "box.obj", meshes["box"].vertices, meshes["box"].faces[:, ::-1])  # flipped normals
    (pred / "ring.obj").write_text("")  # an empty prediction file; "cone" has none at all
    save_mesh(pred / "extra.obj", meshes["cone"].vertices, meshes["cone"].faces)  # no reference
    (ref / "broken.obj").write_text("this is not a mesh\n")
    return pred, ref


def test_report_counts_missing_and_empty_predictions_as_failures(folders, tmp_path):
    pred, ref = folders
    out = tmp_path / "report.json"
    assert run([str(pred), str(ref), "--preset", "bpt", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["protocol"] == "mwl-eval-v1/bpt/each/seed0"
    assert report["protocol_details"]["samples"] == 1024
    rows = {row["name"]: row for row in report["per_mesh"]}
    assert sorted(rows) == ["ball", "box", "cone", "ring"]
    assert report["n"] == 4 and report["n_ok"] == 2 and report["success_rate"] == 0.5
    assert rows["cone"]["ok"] is False and rows["cone"]["error"] == "missing prediction"
    assert rows["ring"]["ok"] is False and "empty" in rows["ring"]["error"]
    assert rows["cone"]["cd"] is None  # NaN is written as null: strict JSON
    assert rows["box"]["nc"] < -0.9 < 0.9 < rows["box"]["abs_nc"]
    ok = [rows["ball"], rows["box"]]
    for key in ("cd", "hd", "nc", "abs_nc", "completeness", "vertices_per_face"):
        assert report["mean"][key] == pytest.approx(np.mean([row[key] for row in ok]))
    # the mesh-quality figures of the predictions, per mesh and in mean/median; null for failures
    for row in ok:
        assert row["watertight"] == 1.0 and row["boundary_edge_ratio"] == 0.0 and row["components"] == 1
        assert 0 < row["completeness"] <= 1 and row["sliver_share"] == 0.0
    assert rows["box"]["vertices_per_face"] == pytest.approx(8 / 12)
    assert report["mean"]["watertight"] == 1.0 and report["median"]["non_manifold_edge_ratio"] == 0.0
    assert all(rows["cone"][key] is None for key in ("watertight", "components", "completeness"))
    assert [bad["name"] for bad in report["bad_references"]] == ["broken"]
    assert report["unmatched_predictions"] == ["extra"]


def test_rows_match_the_library_and_workers_agree(folders, tmp_path):
    pred, ref = folders
    one, two = tmp_path / "one.json", tmp_path / "two.json"
    run(
        [
            str(pred),
            str(ref),
            "--preset",
            "bpt",
            "--normalize",
            "reference",
            "--seed",
            "2",
            "--json",
            str(one),
        ]
    )
    run(
        [
            str(pred),
            str(ref),
            "--preset",
            "bpt",
            "--normalize",
            "reference",
            "--seed",
            "2",
            "--workers",
            "2",
            "--json",
            str(two),
        ]
    )
    first, second = json.loads(one.read_text()), json.loads(two.read_text())
    assert first == second
    ball = shapes()["ball"]
    direct = evaluate_meshes(ball.vertices * 2, ball.faces, ball.vertices, ball.faces, "bpt", 2, "reference")
    row = next(row for row in first["per_mesh"] if row["name"] == "ball")
    assert row["cd"] == pytest.approx(direct["cd"], rel=1e-6)  # files store float32-ish text
    assert row["cd"] > 0.5  # twice the size in the reference's frame


def test_single_files_pair_whatever_their_names(tmp_path):
    mesh = shapes()["ball"]
    save_mesh(tmp_path / "a.obj", mesh.vertices, mesh.faces)
    save_mesh(tmp_path / "b.stl", mesh.vertices, mesh.faces)
    pairs, unmatched = evaluate.pair_files(tmp_path / "a.obj", tmp_path / "b.stl")
    assert [(name, p.name, r.name) for name, p, r in pairs] == [("b", "a.obj", "b.stl")] and unmatched == []


def test_bad_inputs_give_an_error_code(tmp_path):
    assert run([str(tmp_path / "missing"), str(tmp_path)]) == 2
    assert run([str(tmp_path), str(tmp_path)]) == 2  # no references at all
