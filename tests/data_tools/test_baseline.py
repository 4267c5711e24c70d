"""`mwl-data baseline`: QEM decimation and the 7-bit quantisation floor, in the reference's frame."""

from __future__ import annotations

import argparse

import numpy as np
import pytest
import trimesh

from data_tools import baseline
from mwl.geometry import normalize, quantize_mesh
from mwl.io import load_mesh, save_mesh
from mwl.metrics import evaluate_meshes


def run(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    baseline.add_arguments(parser)
    return baseline.main(parser.parse_args(argv))


@pytest.fixture
def reference(tmp_path):
    mesh = trimesh.creation.icosphere(subdivisions=3)  # 1280 faces
    vertices = mesh.vertices * [3.0, 2.0, 1.0] + [10.0, -4.0, 2.0]  # an ellipsoid away from the origin
    save_mesh(tmp_path / "ref" / "egg.obj", vertices, mesh.faces)
    return tmp_path / "ref", vertices, np.asarray(mesh.faces)


def test_qem_halves_the_faces_and_keeps_the_frame(reference, tmp_path):
    folder, vertices, faces = reference
    assert run([str(folder), str(tmp_path / "out"), "--method", "qem", "--faces-ratio", "0.5"]) == 0
    out_vertices, out_faces = load_mesh(tmp_path / "out" / "egg.obj")
    assert abs(len(out_faces) - len(faces) / 2) <= 0.05 * len(faces)
    assert np.allclose(out_vertices.min(axis=0), vertices.min(axis=0), atol=0.1)
    assert np.allclose(out_vertices.max(axis=0), vertices.max(axis=0), atol=0.1)
    result = evaluate_meshes(out_vertices, out_faces, vertices, faces, preset="10k")
    assert result["ok"] and result["cd"] < 0.04 and result["nc"] > 0.95


def test_quantize_floor_lies_on_the_cell_centers(reference, tmp_path):
    folder, vertices, faces = reference
    assert run([str(folder), str(tmp_path / "q"), "--method", "quantize", "--resolution", "16"]) == 0
    out_vertices, out_faces = load_mesh(tmp_path / "q" / "egg.obj")
    _, transform = normalize(vertices, faces)
    grid = (transform.apply(out_vertices) + 0.5) * 16 - 0.5  # cell centers -> integers
    assert np.allclose(grid, np.round(grid), atol=1e-6)
    assert len(out_faces) == len(quantize_mesh(vertices, faces, 16)[1])
    coarse = evaluate_meshes(out_vertices, out_faces, vertices, faces, preset="bpt")["cd"]
    fine_vertices, fine_faces = baseline.quantization_floor(vertices, faces, 128)
    assert evaluate_meshes(fine_vertices, fine_faces, vertices, faces, preset="bpt")["cd"] < coarse


def test_existing_outputs_are_kept_and_bad_inputs_reported(reference, tmp_path, capsys):
    folder, _, _ = reference
    out = tmp_path / "out"
    run([str(folder), str(out), "--method", "quantize"])
    (out / "egg.obj").write_text("sentinel")
    (folder / "bad.obj").write_text("not a mesh")
    assert run([str(folder), str(out), "--method", "quantize"]) == 0
    assert (out / "egg.obj").read_text() == "sentinel"
    assert "bad" in capsys.readouterr().out
    assert run([str(folder), str(out), "--method", "quantize", "--overwrite"]) == 0
    assert (out / "egg.obj").read_text() != "sentinel"
    with pytest.raises(ValueError, match="faces ratio"):
        baseline.qem(*load_mesh(out / "egg.obj"), faces_ratio=1.5)
