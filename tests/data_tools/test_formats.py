"""The files real collections hold that need an optional module or are damaged: read right, or refused by name.

Each input goes through ``load_mesh`` and through ``mwl-data prepare``: a readable one must come out
with the original's faces and bounds, and a refused one must be dropped with a reason key and a
message that names the file and the cause (not a parser's crash or a later "zero extent").
"""

from __future__ import annotations

import argparse
import json
import re
import struct
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from data_tools import prepare
from mwl.io import load_mesh

DracoPy = pytest.importorskip("DracoPy")

FAST = ["--min-faces", "1", "--points", "32", "--workers", "0", "--quiet"]


def _sphere() -> trimesh.Trimesh:
    return trimesh.creation.icosphere(subdivisions=2, radius=0.75)


def _cp1252_obj(mesh: trimesh.Trimesh) -> bytes:
    """An OBJ with cp1252 bytes (0xE9, not UTF-8) in a comment, a group and a material name."""
    text = "# mod\xe8le export\xe9 par un outil\ng caf\xe9\nusemtl m\xe9tal\n" + mesh.export(file_type="obj")
    return text.encode("cp1252")


def _glb(tree: dict, blob: bytes) -> bytes:
    """A binary glTF: the JSON chunk (space-padded) and the BIN chunk (zero-padded) behind a 12-byte header."""
    text = json.dumps(tree).encode()
    text += b" " * (-len(text) % 4)
    blob += b"\0" * (-len(blob) % 4)
    body = struct.pack("<I4s", len(text), b"JSON") + text + struct.pack("<I4s", len(blob), b"BIN\0") + blob
    return struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body


def _compressed_glb(mesh: trimesh.Trimesh, extension: str, blob: bytes) -> bytes:
    """A glb whose one primitive keeps its geometry in ``blob`` under ``extension``, as Blender writes Draco.

    The accessors have no bufferView: the decoder fills them, position attribute id 0.
    """
    primitive = {
        "attributes": {"POSITION": 0},
        "indices": 1,
        "mode": 4,
        "extensions": {extension: {"bufferView": 0, "attributes": {"POSITION": 0}}},
    }
    tree = {
        "asset": {"version": "2.0"},
        "extensionsUsed": [extension],
        "extensionsRequired": [extension],
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [primitive]}],
        "accessors": [
            {
                "componentType": 5126,
                "count": len(mesh.vertices),
                "type": "VEC3",
                "min": mesh.bounds[0].tolist(),
                "max": mesh.bounds[1].tolist(),
            },
            {"componentType": 5125, "count": 3 * len(mesh.faces), "type": "SCALAR"},
        ],
        "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": len(blob)}],
        "buffers": [{"byteLength": len(blob) + (-len(blob) % 4)}],
    }
    return _glb(tree, blob)


def _draco_glb(mesh: trimesh.Trimesh) -> bytes:
    return _compressed_glb(mesh, "KHR_draco_mesh_compression", DracoPy.encode(mesh.vertices, mesh.faces))


def _truncated_binary_stl(mesh: trimesh.Trimesh) -> bytes:
    data = mesh.export(file_type="stl")
    return data[: len(data) - 30]  # the last triangle record cut in the middle


def _truncated_solid_header_stl(mesh: trimesh.Trimesh) -> bytes:
    """A truncated binary STL whose 80-byte header starts with "solid", as some CAD exporters write it."""
    data = _truncated_binary_stl(mesh)
    return b"solid part".ljust(80, b" ") + data[80:]


def _truncated_ascii_stl(mesh: trimesh.Trimesh) -> bytes:
    text = mesh.export(file_type="stl_ascii")
    return text[: len(text) // 2].encode()  # no endsolid, the last facet cut


READABLE = {"cp1252.obj": _cp1252_obj, "draco.glb": _draco_glb}
TRUNCATED = {
    "cut-binary.stl": _truncated_binary_stl,
    "cut-binary-solid.stl": _truncated_solid_header_stl,
    "cut-ascii.stl": _truncated_ascii_stl,
}


@pytest.fixture()
def collection(tmp_path) -> Path:
    folder = tmp_path / "in"
    folder.mkdir()
    for name, make in {**READABLE, **TRUNCATED}.items():
        (folder / name).write_bytes(make(_sphere()))
    return folder


def _prepare(folder: Path, out: Path) -> dict:
    """Run ``mwl-data prepare`` in this process; its stats.json."""
    parser = argparse.ArgumentParser()
    prepare.add_arguments(parser)
    prepare.main(parser.parse_args([str(folder), str(out), *FAST]))
    return json.loads((out / "stats.json").read_text())


def _failures(stats: dict) -> dict[str, dict]:
    return {Path(failure["source"]).name: failure for failure in stats["failures"]}


@pytest.mark.parametrize("name", sorted(READABLE))
def test_non_utf8_obj_and_draco_glb_read_with_their_geometry(collection, name):
    sphere = _sphere()
    vertices, faces = load_mesh(collection / name)
    assert len(faces) == len(sphere.faces)
    used = vertices[faces].reshape(-1, 3)
    # Draco quantises positions to 14 bits of the extent: a vertex moves by at most half a step
    assert np.allclose(used.min(0), sphere.bounds[0], atol=1e-4)
    assert np.allclose(used.max(0), sphere.bounds[1], atol=1e-4)


@pytest.mark.parametrize("name", sorted(TRUNCATED))
def test_truncated_stl_is_refused_as_truncated(collection, name):
    kind = "binary" if "binary" in name else "ASCII"
    with pytest.raises(ValueError, match=rf"{re.escape(name)}: truncated STL file \({kind}, "):
        load_mesh(collection / name)


def test_prepare_keeps_every_readable_file_and_names_every_drop(collection, tmp_path):
    stats = _prepare(collection, tmp_path / "out")
    failures = _failures(stats)
    assert set(failures) == set(TRUNCATED), failures
    assert stats["sources"]["kept"] == len(READABLE)
    for name, failure in failures.items():
        assert failure["reason"] == "truncated"
        assert name in failure["message"] and "truncated STL file" in failure["message"]


def test_missing_charset_normalizer_is_named_with_the_file(collection, tmp_path, monkeypatch):
    # trimesh imports charset_normalizer only for text that is not UTF-8: None makes that import fail
    monkeypatch.setitem(sys.modules, "charset_normalizer", None)
    path = collection / "cp1252.obj"
    message = rf"{re.escape(str(path))}: cannot read \.obj: needs the Python module charset_normalizer \(pip install charset-normalizer\)"
    with pytest.raises(ValueError, match=message):
        load_mesh(path)
    # a truncated binary STL sends trimesh to that import too, but the truncation is the cause
    with pytest.raises(ValueError, match="truncated STL file"):
        load_mesh(collection / "cut-binary.stl")
    failure = _failures(_prepare(collection, tmp_path / "out"))["cp1252.obj"]
    assert failure["reason"] == "missing_module"
    assert "cp1252.obj" in failure["message"] and "charset_normalizer" in failure["message"]


def test_draco_glb_without_dracopy_is_refused_by_name(collection, tmp_path, monkeypatch):
    # without DracoPy trimesh only logs a warning and reads the geometry as zeros
    monkeypatch.setitem(sys.modules, "DracoPy", None)
    path = collection / "draco.glb"
    message = (
        rf"{re.escape(str(path))}: cannot read \.glb: needs the Python module DracoPy for KHR_draco_mesh_compression "
        r"\(pip install DracoPy\)"
    )
    with pytest.raises(ValueError, match=message):
        load_mesh(path)
    failure = _failures(_prepare(collection, tmp_path / "out"))["draco.glb"]
    assert failure["reason"] == "missing_module"
    assert "draco.glb" in failure["message"] and "DracoPy" in failure["message"]


@pytest.mark.parametrize(
    ("extension", "blob", "needle", "reason"),
    [
        ("KHR_draco_mesh_compression", b"DRACO" + b"\x07" * 64, "data did not decode", "parse_error"),
        ("EXT_meshopt_compression", b"\x00" * 64, "unsupported glTF extension", "unsupported_extension"),
    ],
    ids=["corrupt-draco", "meshopt"],
)
def test_compressed_glb_that_does_not_decode_is_refused(tmp_path, extension, blob, needle, reason):
    folder = tmp_path / "in"
    folder.mkdir()
    path = folder / "packed.glb"
    path.write_bytes(_compressed_glb(_sphere(), extension, blob))
    with pytest.raises(ValueError, match=rf"{re.escape(str(path))}: .*{needle}"):
        load_mesh(path)
    failure = _failures(_prepare(folder, tmp_path / "out"))["packed.glb"]
    assert failure["reason"] == reason and extension in failure["message"]
