"""mwl.io: every supported format loads, scenes keep their transforms, bad files raise ValueError naming the file."""

from __future__ import annotations

import os

import numpy as np
import pytest
import trimesh

from mwl.io import atomic_write, load_mesh, load_points, save_mesh, write_json, write_npy


def _box() -> trimesh.Trimesh:
    return trimesh.creation.box(extents=(1.0, 2.0, 3.0))


@pytest.mark.parametrize("suffix", [".obj", ".ply", ".stl", ".off", ".glb", ".gltf"])
def test_round_trip_formats(tmp_path, suffix):
    box = _box()
    path = tmp_path / f"box{suffix}"
    save_mesh(path, box.vertices, box.faces)
    vertices, faces = load_mesh(path)
    assert vertices.dtype == np.float64 and faces.dtype == np.int64
    assert len(faces) == 12
    assert np.allclose(vertices[faces].reshape(-1, 3).min(0), [-0.5, -1.0, -1.5])
    assert np.allclose(vertices[faces].reshape(-1, 3).max(0), [0.5, 1.0, 1.5])


def test_scene_is_flattened_with_transforms(tmp_path):
    scene = trimesh.Scene()
    scene.add_geometry(_box(), node_name="a", geom_name="box")
    scene.add_geometry(
        _box(),
        node_name="b",
        geom_name="box",
        transform=trimesh.transformations.translation_matrix([10, 0, 0]),
    )
    path = tmp_path / "scene.glb"
    scene.export(path)
    vertices, faces = load_mesh(path)
    assert len(faces) == 24
    assert np.isclose(vertices[:, 0].max(), 10.5) and np.isclose(vertices[:, 0].min(), -0.5)


def test_save_is_atomic_and_leaves_no_temp(tmp_path):
    box = _box()
    save_mesh(tmp_path / "m.obj", box.vertices, box.faces)
    assert [p.name for p in tmp_path.iterdir()] == ["m.obj"]
    with pytest.raises(ValueError):
        save_mesh(tmp_path / "bad.obj", np.full((3, 3), np.nan), [[0, 1, 2]])
    assert not (tmp_path / "bad.obj").exists()


def test_atomic_write_replaces_whole_or_not_at_all_with_normal_permissions(tmp_path):
    target = tmp_path / "sub" / "a.json"
    write_json(target, {"b": 1, "a": [1, 2]})
    assert target.read_text() == '{\n "a": [\n  1,\n  2\n ],\n "b": 1\n}\n'
    with pytest.raises(RuntimeError), atomic_write(target, "w") as handle:
        handle.write("half")
        raise RuntimeError("killed")
    assert '"b": 1' in target.read_text() and sorted(p.name for p in target.parent.iterdir()) == ["a.json"]
    previous = os.umask(0o027)
    try:
        write_npy(tmp_path / "t.npy", np.arange(6).reshape(2, 3))
    finally:
        os.umask(previous)
    assert (tmp_path / "t.npy").stat().st_mode & 0o777 == 0o640
    assert np.load(tmp_path / "t.npy", allow_pickle=False).tolist() == [[0, 1, 2], [3, 4, 5]]


@pytest.mark.parametrize(
    ("name", "content", "needle"),
    [
        ("empty.obj", b"", "empty file"),
        ("garbage.ply", b"ply\nformat nonsense\n\x00\x01", "cannot parse"),
        ("model.fbx", b"Kaydara FBX Binary", "unsupported format"),
        ("lines.obj", b"v 0 0 0\nv 1 0 0\n", "no triangles"),
        ("nan.obj", b"v nan 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", "NaN"),
        ("facetless.stl", b"solid x\nendsolid x\n", "no triangles"),  # complete, not truncated
        ("stub.stl", b"\x00" * 40, r"truncated STL file \(binary, 40 bytes, shorter than the 84-byte header"),
    ],
)
def test_bad_files_raise_value_error_naming_the_file(tmp_path, name, content, needle):
    path = tmp_path / name
    path.write_bytes(content)
    with pytest.raises(ValueError, match=needle) as info:
        load_mesh(path)
    assert name in str(info.value)


def test_size_limit(tmp_path):
    box = _box()
    save_mesh(tmp_path / "m.obj", box.vertices, box.faces)
    with pytest.raises(ValueError, match="file too large"):
        load_mesh(tmp_path / "m.obj", max_bytes=10)


def test_load_points_formats(tmp_path, rng):
    points = rng.normal(size=(50, 6))
    np.save(tmp_path / "p.npy", points)
    assert np.allclose(load_points(tmp_path / "p.npy"), points)
    np.savetxt(tmp_path / "p.xyz", points[:, :3])
    assert load_points(tmp_path / "p.xyz").shape == (50, 3)
    cloud = trimesh.PointCloud(points[:, :3])
    cloud.export(tmp_path / "p.ply")
    assert np.allclose(load_points(tmp_path / "p.ply"), points[:, :3])
    np.save(tmp_path / "bad.npy", np.zeros((4, 2)))
    with pytest.raises(ValueError, match="shape"):
        load_points(tmp_path / "bad.npy")
    np.save(tmp_path / "obj.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(ValueError, match="obj.npy"):
        load_points(tmp_path / "obj.npy")


def test_gltf_with_external_buffers(tmp_path):
    for name, data in trimesh.Scene(_box()).export(file_type="gltf").items():
        (tmp_path / name).write_bytes(data)
    vertices, faces = load_mesh(tmp_path / "model.gltf")
    assert len(faces) == 12 and np.allclose(np.ptp(vertices, axis=0), [1, 2, 3])
