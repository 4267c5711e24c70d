"""mwl.preprocess: a record's tokens, voxels and points agree with each other and with the conditions for prediction."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from mwl.geometry import normalize
from mwl.io import load_mesh
from mwl.preprocess import (
    SampleRejected,
    condition_from_mesh,
    condition_from_points,
    estimate_normals,
    prepare_sample,
)
from mwl.tokenizer import MeshTokenizer
from mwl.tokenizer.levels import levels_to_cells


def _sphere():
    mesh = trimesh.creation.icosphere(subdivisions=3)  # 1280 faces
    vertices, _ = normalize(mesh.vertices, mesh.faces)
    return vertices, np.asarray(mesh.faces)


@pytest.mark.parametrize("center_vocab", [False, True])
def test_every_token_vertex_lies_in_an_occupied_cell(rng, center_vocab):
    vertices, faces = _sphere()
    tokenizer = MeshTokenizer((16, 8), center_vocab=center_vocab)
    sample = prepare_sample(vertices, faces, tokenizer, 256, rng)
    tokens, voxels, points = sample["tokens"], sample["voxels"], sample["points"]
    assert tokens.dtype == np.int16 and voxels.dtype == np.int16 and points.dtype == np.float16
    assert points.shape == (256, 6)
    assert np.array_equal(voxels, np.unique(voxels, axis=0))
    rows = tokens[(tokens[:, 1:] >= 0).all(axis=1)].astype(np.int64)
    rows[:, 0] %= tokenizer.partition[0] ** 3  # center-vocabulary ids fold back onto the cell ids
    cells = levels_to_cells(rows, tokenizer.partition)
    occupied = {tuple(c) for c in voxels.tolist()}
    assert len(cells) > 0 and all(tuple(c) in occupied for c in cells.tolist())
    decoded_cells, decoded_faces = tokenizer.decode(tokens)
    assert len(decoded_faces) == len(sample["faces"])


def test_points_lie_on_the_surface(rng):
    vertices, faces = _sphere()
    points = prepare_sample(vertices, faces, MeshTokenizer(), 500, rng)["points"].astype(np.float64)
    radius = np.linalg.norm(points[:, :3], axis=1)
    assert radius.max() <= 0.5 + 1e-2 and radius.min() > 0.45
    assert (np.abs(np.linalg.norm(points[:, 3:], axis=1) - 1) < 1e-2).all()
    assert ((points[:, :3] * points[:, 3:]).sum(axis=1) > 0).all()  # outward normals


def test_face_filter_rejects_before_tokenizing(rng):
    vertices, faces = _sphere()
    with pytest.raises(SampleRejected) as info:
        prepare_sample(vertices, faces, MeshTokenizer(), 16, rng, min_faces=5000)
    assert info.value.reason == "too_few_faces"
    with pytest.raises(SampleRejected) as info:
        prepare_sample(vertices, faces, MeshTokenizer(), 16, rng, max_faces=100)
    assert info.value.reason == "too_many_faces"


def test_condition_from_mesh_keeps_the_normalization(rng):
    vertices, faces = _sphere()
    moved = vertices * 7 + np.array([1.0, 2.0, 3.0])
    condition = condition_from_mesh(moved, faces, 64, 128, rng)
    assert condition.voxels.dtype == np.int16 and condition.points.dtype == np.float32
    assert condition.points.shape == (128, 6)
    assert np.allclose(condition.normalization.invert(condition.normalization.apply(moved)), moved)
    assert np.allclose(condition.normalization.apply(moved), vertices, atol=1e-9)


def test_condition_from_points_estimates_outward_normals(rng):
    directions = rng.normal(size=(3000, 3))
    sphere = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    normals = estimate_normals(sphere)
    assert np.median((normals * sphere).sum(axis=1)) > 0.99
    condition = condition_from_points(sphere * 3, 32, 1000, rng)
    assert condition.points.shape == (1000, 6)
    assert (np.abs(np.linalg.norm(condition.points[:, 3:], axis=1) - 1) < 1e-4).all()
    given = condition_from_points(np.concatenate([sphere, 2 * sphere], axis=1), 32, 10, rng)
    assert np.allclose(np.linalg.norm(given.points[:, 3:], axis=1), 1, atol=1e-5)
    # every point's cell is occupied
    cells = np.clip(np.floor((condition.points[:, :3].astype(np.float64) + 0.5) * 32), 0, 31).astype(int)
    occupied = {tuple(c) for c in condition.voxels.tolist()}
    assert all(tuple(c) in occupied for c in cells.tolist())
    with pytest.raises(ValueError, match="shape"):
        condition_from_points(np.zeros((5, 4)), 32, 10, rng)


def test_tiny_and_huge_inputs_are_refused_with_a_reason(rng):
    from mwl.geometry import normalization_of

    for count in (1, 2):
        with pytest.raises(ValueError, match=f"point cloud has {count} points; at least 3"):
            condition_from_points(rng.normal(size=(count, 3)), 32, 64, rng)
    assert condition_from_points(rng.normal(size=(3, 3)), 32, 64, rng).points.shape == (64, 6)
    with pytest.raises(ValueError, match="coordinates too large"):
        normalization_of(np.array([[1e308, 0, 0], [-1e308, 1, 0], [0, 0, 1]]))


def test_shared_meshes_prepare(shared_meshes, rng):
    for path in shared_meshes[:2]:
        vertices, faces = load_mesh(path)
        vertices, _ = normalize(vertices, faces)
        sample = prepare_sample(vertices, faces, MeshTokenizer(), 64, rng)
        assert len(sample["tokens"]) > 0 and len(sample["voxels"]) >= len(
            np.unique(sample["vertices"], axis=0)
        )
