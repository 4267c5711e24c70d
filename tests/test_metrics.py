"""mwl.metrics against brute force and known cases of the mwl-eval-v1 protocol."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from mwl.metrics import (
    COMPLETENESS_DISTANCE,
    METRIC_KEYS,
    PROTOCOLS,
    ReferenceCache,
    evaluate_meshes,
    point_metrics,
    protocol_name,
    reference_samples,
    sample_surface,
)


def sphere() -> tuple[np.ndarray, np.ndarray]:
    mesh = trimesh.creation.icosphere(subdivisions=3)
    return np.asarray(mesh.vertices), np.asarray(mesh.faces)


def square(side: float = 1.9) -> tuple[np.ndarray, np.ndarray]:
    """A flat square in the z = 0 plane; side 1.9 makes the eval normalisation the identity."""
    h = side / 2
    vertices = np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], dtype=np.float64)
    return vertices, np.array([[0, 1, 2], [0, 2, 3]])


def unit_normals(rng: np.random.Generator, n: int) -> np.ndarray:
    normals = rng.normal(size=(n, 3))
    return normals / np.linalg.norm(normals, axis=1, keepdims=True)


def test_point_metrics_match_brute_force(rng):
    pred, ref = rng.random((200, 3)), rng.random((150, 3)) + 0.1
    n_pred, n_ref = unit_normals(rng, 200), unit_normals(rng, 150)
    dist = np.linalg.norm(pred[:, None] - ref[None], axis=-1)  # (200, 150)
    nearest_ref, nearest_pred = dist.argmin(axis=1), dist.argmin(axis=0)
    cos_pr = (n_pred * n_ref[nearest_ref]).sum(axis=1)
    cos_rp = (n_ref * n_pred[nearest_pred]).sum(axis=1)
    got = point_metrics(pred, n_pred, ref, n_ref)
    assert got["cd_pred_to_ref"] == pytest.approx(dist.min(axis=1).mean(), rel=1e-12)
    assert got["cd_ref_to_pred"] == pytest.approx(dist.min(axis=0).mean(), rel=1e-12)
    assert got["cd"] == pytest.approx(dist.min(axis=1).mean() + dist.min(axis=0).mean(), rel=1e-12)
    assert got["hd"] == pytest.approx(max(dist.min(axis=1).max(), dist.min(axis=0).max()), rel=1e-12)
    assert got["nc"] == pytest.approx(0.5 * (cos_pr.mean() + cos_rp.mean()), rel=1e-12)
    assert got["abs_nc"] == pytest.approx(0.5 * (np.abs(cos_pr).mean() + np.abs(cos_rp).mean()), rel=1e-12)
    completeness = (dist.min(axis=0) <= COMPLETENESS_DISTANCE).mean()
    assert 0 < completeness < 1  # some reference points are covered, some not: the case can fail
    assert got["completeness"] == pytest.approx(completeness, rel=1e-12)
    assert tuple(got) == METRIC_KEYS


# The six figures of the fixed pair below as the protocol computed them before completeness and
# the mesh-quality keys were added (which compute them bit for bit as before).
FIXED_PAIR = {
    ("10k", "each"): {
        "cd": 0.34765850519351593,
        "cd_pred_to_ref": 0.1681915406749785,
        "cd_ref_to_pred": 0.17946696451853744,
        "hd": 0.31750495691937636,
        "nc": -0.9695627571464487,
        "abs_nc": 0.9695627571464487,
    },
    ("bpt", "reference"): {
        "cd": 0.20835122648453522,
        "cd_pred_to_ref": 0.10288148983975827,
        "cd_ref_to_pred": 0.10546973664477695,
        "hd": 0.21464013265408274,
        "nc": -0.9623982623319235,
        "abs_nc": 0.9623982623319235,
    },
}


@pytest.mark.parametrize(("preset", "normalize"), list(FIXED_PAIR))
def test_existing_figures_are_unchanged_on_a_fixed_pair(preset, normalize):
    v, f = sphere()
    pred = (v + 0.01 * np.sin(7 * v))[:, ::-1] * [1.0, 0.8, 1.2]  # wobbled, mirrored, stretched
    result = evaluate_meshes(pred, f, v, f, preset=preset, normalize=normalize, seed=5)
    for key, value in FIXED_PAIR[preset, normalize].items():
        assert result[key] == pytest.approx(value, rel=1e-12, abs=0), key


def test_sample_surface_is_area_uniform_and_on_the_faces(rng):
    # Triangle 1 has three times the area of triangle 0; triangle 2 has zero area.
    vertices = np.array(
        [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [3, 0, 1], [0, 2, 1], [5, 5, 5], [6, 6, 6], [7, 7, 7]],
        dtype=np.float64,
    )
    vertices[4] = [np.sqrt(3), 0, 1]
    vertices[5] = [0, np.sqrt(3), 1]
    faces = np.array([[0, 1, 2], [3, 4, 5], [6, 7, 8]])
    points, normals = sample_surface(vertices, faces, 40_000, rng)
    upper = points[:, 2] > 0.5
    assert upper.mean() == pytest.approx(0.75, abs=0.01)
    assert np.allclose(points[upper, 2], 1) and np.allclose(points[~upper, 2], 0)
    assert (points[:, :2] >= -1e-12).all()
    assert (points[upper, 0] + points[upper, 1] <= np.sqrt(3) + 1e-9).all()
    assert (points[~upper, 0] + points[~upper, 1] <= 1 + 1e-9).all()
    assert np.allclose(normals, [0, 0, 1])


def test_mesh_against_itself_scores_the_sampling_floor():
    v, f = sphere()
    result = evaluate_meshes(v, f, v, f, preset="10k")
    assert result["ok"] and result["error"] is None
    # Separate streams: not identical samples, so a small positive floor (10K: CD x10 ~ 0.2).
    assert 0 < result["cd"] < 0.04
    assert result["cd_pred_to_ref"] == pytest.approx(result["cd_ref_to_pred"], rel=0.1)
    assert result["hd"] < 0.08
    assert result["nc"] > 0.98 and result["abs_nc"] >= result["nc"]


def test_default_preset_floor_is_lower_than_10k():
    v, f = sphere()
    default = evaluate_meshes(v, f, v, f)
    assert default["protocol"] == protocol_name("default", "each", 0)
    assert default["cd"] < 0.5 * evaluate_meshes(v, f, v, f, preset="10k")["cd"]


def test_unit_shift_gives_the_expected_cd():
    v, f = square()  # eval normalisation of this square is the identity
    shift = 0.5
    shifted = v + [0, 0, shift]
    result = evaluate_meshes(shifted, f, v, f, preset="10k", normalize="reference")
    # Every sample's nearest neighbour sits straight below/above it: distance ~ shift in each direction.
    assert result["cd_pred_to_ref"] == pytest.approx(shift, abs=2e-3)
    assert result["cd_ref_to_pred"] == pytest.approx(shift, abs=2e-3)
    assert result["cd"] == pytest.approx(2 * shift, abs=4e-3)
    assert result["hd"] == pytest.approx(shift, abs=5e-3)
    # Normalising each mesh on its own removes the offset: back to the floor.
    assert evaluate_meshes(shifted, f, v, f, preset="10k")["cd"] < 0.03


def test_reference_mode_penalises_scale_but_each_does_not():
    v, f = sphere()
    each = evaluate_meshes(2 * v, f, v, f, preset="10k")
    ref = evaluate_meshes(2 * v, f, v, f, preset="10k", normalize="reference")
    assert each["cd"] < 0.04 < ref["cd"]
    # Sphere of radius 0.95 vs 1.9 in the reference frame: every distance is 0.95.
    assert ref["cd"] == pytest.approx(2 * 0.95, rel=0.02)


def test_flipped_normals_separate_nc_from_abs_nc():
    v, f = sphere()
    same = evaluate_meshes(v, f, v, f, preset="10k")
    flipped = evaluate_meshes(v, f[:, ::-1], v, f, preset="10k")
    assert flipped["nc"] < -0.98
    assert flipped["abs_nc"] > 0.98
    assert flipped["abs_nc"] == pytest.approx(same["abs_nc"], abs=5e-3)
    assert flipped["cd"] == pytest.approx(same["cd"], rel=0.1)


def test_results_are_bit_reproducible_and_seeded():
    v, f = sphere()
    a = evaluate_meshes(v, f, v * 1.01, f, preset="10k", seed=3)
    b = evaluate_meshes(v, f, v * 1.01, f, preset="10k", seed=3)
    c = evaluate_meshes(v, f, v * 1.01, f, preset="10k", seed=4)
    assert a == b
    assert a["cd"] != c["cd"]
    assert c["protocol"].endswith("seed4")


def test_cached_reference_gives_identical_results():
    v, f = sphere()
    pred = v + 0.01 * np.sin(v * 7)
    direct = evaluate_meshes(pred, f, v, f, preset="bpt", seed=1, normalize="reference")
    cache = ReferenceCache(preset="bpt", seed=1)
    cached = evaluate_meshes(pred, f, reference=cache.get(v, f), normalize="reference")
    again = evaluate_meshes(pred, f, reference=cache.get(v.copy(), f.copy()), normalize="reference")
    assert direct == cached == again
    assert len(cache) == 1
    assert len(reference_samples(v, f, "bpt").points) == PROTOCOLS["bpt"].samples == 1024


@pytest.mark.parametrize(
    ("vertices", "faces", "reason"),
    [
        (np.zeros((3, 3)), np.zeros((0, 3), dtype=np.int64), "no faces"),
        (np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0.0]]), np.array([[0, 1, 2]]), "zero area"),
        (np.array([[0, 0, 0], [1, 0, 0], [np.nan, 1, 0]]), np.array([[0, 1, 2]]), "NaN"),
        (np.eye(3), np.array([[0, 1, 5]]), "face indices"),
    ],
)
def test_failed_predictions_score_nan(vertices, faces, reason):
    v, f = sphere()
    result = evaluate_meshes(vertices, faces, v, f, preset="bpt")
    assert result["ok"] is False
    assert reason in result["error"]
    assert all(np.isnan(result[key]) for key in METRIC_KEYS)


def test_bad_reference_or_options_raise():
    v, f = sphere()
    with pytest.raises(ValueError, match="reference"):
        evaluate_meshes(v, f, v, f[:0])
    with pytest.raises(ValueError, match="preset"):
        evaluate_meshes(v, f, v, f, preset="huge")
    with pytest.raises(ValueError, match="normalize"):
        evaluate_meshes(v, f, v, f, normalize="global")
