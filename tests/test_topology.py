"""mwl.topology on hand-built meshes with known values, against trimesh, and completeness."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import trimesh

from mwl.metrics import COMPLETENESS_DISTANCE, RESULT_KEYS, evaluate_meshes
from mwl.topology import (
    MESH_KEYS,
    SLIVER_DEGREES,
    TOPOLOGY_KEYS,
    edge_uses,
    merge_coincident,
    min_angles,
    topology_metrics,
)


def tetrahedron(offset: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """A closed, consistently wound tetrahedron."""
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float64) + offset
    return vertices, np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])


def cube() -> tuple[np.ndarray, np.ndarray]:
    """The unit cube as 12 triangles over 8 shared vertices."""
    mesh = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    return np.asarray(mesh.vertices), np.asarray(mesh.faces)


def soup(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The same mesh with its own copy of every vertex per face (as STL stores it)."""
    return vertices[faces].reshape(-1, 3), np.arange(3 * len(faces)).reshape(-1, 3)


def triangle_with_angle(degrees: float) -> np.ndarray:
    """A right triangle whose smallest angle (at (1, 0, 0)) is ``degrees``."""
    return np.array([[0, 0, 0], [1, 0, 0], [0, math.tan(math.radians(degrees)), 0]])


def test_keys_and_json_ready():
    assert TOPOLOGY_KEYS == (
        "boundary_edge_ratio",
        "non_manifold_edge_ratio",
        "watertight",
        "vertices_per_face",
        "sliver_share",
        "components",
        "completeness",
    )
    result = topology_metrics(*tetrahedron())
    assert tuple(result) == MESH_KEYS == TOPOLOGY_KEYS[:-1]
    assert isinstance(result["components"], int)
    assert all(isinstance(result[key], float) for key in MESH_KEYS if key != "components")
    json.dumps(result, allow_nan=False)


def test_closed_tetrahedron():
    assert topology_metrics(*tetrahedron()) == {
        "boundary_edge_ratio": 0.0,
        "non_manifold_edge_ratio": 0.0,
        "watertight": 1.0,
        "vertices_per_face": 1.0,
        "sliver_share": 0.0,
        "components": 1,
    }


def test_single_triangle_and_two_sharing_an_edge():
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], dtype=np.float64)
    one = topology_metrics(vertices, np.array([[0, 1, 2]]))
    assert one["boundary_edge_ratio"] == 1.0 and one["vertices_per_face"] == 3.0
    assert one["watertight"] == 0.0 and one["components"] == 1 and one["non_manifold_edge_ratio"] == 0.0
    two = topology_metrics(vertices, np.array([[0, 1, 2], [1, 3, 2]]))
    assert two["boundary_edge_ratio"] == pytest.approx(4 / 5)
    assert two["vertices_per_face"] == 2.0 and two["components"] == 1 and two["watertight"] == 0.0


def test_cube_shared_and_as_a_soup_of_copies():
    vertices, faces = cube()
    shared = topology_metrics(vertices, faces)
    assert shared["vertices_per_face"] == pytest.approx(8 / 12)
    assert shared["boundary_edge_ratio"] == 0.0 and shared["watertight"] == 1.0 and shared["components"] == 1
    copies = soup(vertices, faces)
    assert len(copies[0]) == 36
    assert topology_metrics(*copies) == shared  # merging restores the shared cube
    merged_vertices, merged_faces = merge_coincident(*copies)
    assert len(merged_vertices) == 8 and merged_faces.shape == (12, 3)
    assert np.allclose(np.sort(merged_vertices, axis=0), np.sort(vertices, axis=0))
    # the merge tolerance is relative to the mesh's size: a tiny, far-away cube merges the same way
    tiny = soup(vertices * 1e-4 + 1e3, faces)
    assert topology_metrics(*tiny) == shared


def test_only_coincident_vertices_merge():
    vertices, faces = soup(*cube())
    moved = vertices.copy()
    moved[0] += 1e-6  # a millionth of the size apart: a distinct vertex, not a coincident one
    merged = merge_coincident(moved, faces)[0]
    assert len(merged) == 9
    result = topology_metrics(moved, faces)
    assert result["watertight"] == 0.0 and result["boundary_edge_ratio"] > 0
    # unreferenced vertices are dropped, faces keep their count and corners
    extra = np.vstack([vertices, [[5.0, 5.0, 5.0]]])
    merged_vertices, merged_faces = merge_coincident(extra, faces)
    assert len(merged_vertices) == 8
    assert np.array_equal(merged_vertices[merged_faces], vertices[faces])


def test_three_triangles_on_one_edge_are_non_manifold():
    vertices = np.array([[0, 0, 0], [0, 0, 1], [1, 0, 0], [0, 1, 0], [-1, 0, 0]], dtype=np.float64)
    faces = np.array([[0, 1, 2], [0, 1, 3], [0, 1, 4]])
    result = topology_metrics(vertices, faces)
    assert result["non_manifold_edge_ratio"] == pytest.approx(1 / 7)
    assert result["boundary_edge_ratio"] == pytest.approx(6 / 7)
    assert result["watertight"] == 0.0 and result["components"] == 1
    assert trimesh.Trimesh(vertices, faces, process=True).is_watertight is False


def test_closed_but_non_manifold_is_not_watertight():
    # two tetrahedra sharing their edge 0-1: no boundary edge, but that edge has four faces
    a, faces = tetrahedron()
    b = np.array([[0, 0, 0], [1, 0, 0], [0, -1, 0], [0, 0, -1]], dtype=np.float64)
    vertices = np.vstack([a, b[2:]])
    other = np.where(faces >= 2, faces + 2, faces)  # the second tetrahedron's vertices 2, 3 are 4, 5
    result = topology_metrics(vertices, np.vstack([faces, other]))
    assert result["boundary_edge_ratio"] == 0.0
    assert result["non_manifold_edge_ratio"] == pytest.approx(1 / 11)
    assert result["watertight"] == 0.0 and result["components"] == 1
    assert trimesh.Trimesh(vertices, np.vstack([faces, other]), process=True).is_watertight is False


def test_slivers_and_degenerate_faces():
    assert topology_metrics(triangle_with_angle(SLIVER_DEGREES - 0.5), [[0, 1, 2]])["sliver_share"] == 1.0
    assert topology_metrics(triangle_with_angle(SLIVER_DEGREES + 0.5), [[0, 1, 2]])["sliver_share"] == 0.0
    assert min_angles(triangle_with_angle(3.0), np.array([[0, 1, 2]]))[0] == pytest.approx(3.0)
    vertices = np.vstack(
        [
            triangle_with_angle(60.0),  # 0-2: a fine triangle
            triangle_with_angle(2.0) + [0, 0, 1],  # 3-5: a sliver
            [[0, 0, 2], [1, 0, 2], [2, 0, 2]],  # 6-8: zero area, three distinct vertices
        ]
    )
    faces = np.array([[0, 1, 2], [3, 4, 5], [6, 7, 8], [0, 0, 1]])  # the last: a repeated vertex
    result = topology_metrics(vertices, faces)
    assert result["sliver_share"] == pytest.approx(3 / 4)
    # the repeated-vertex face adds no edge: 3 open triangles, 9 edges, all boundary, 3 components
    assert result["boundary_edge_ratio"] == 1.0 and result["components"] == 3


def test_a_degenerate_face_leaves_the_edge_counts_alone():
    vertices, faces = tetrahedron()
    with_degenerate = np.vstack([faces, [[0, 0, 1]]])
    result = topology_metrics(vertices, with_degenerate)
    assert result["watertight"] == 1.0 and result["boundary_edge_ratio"] == 0.0
    assert result["components"] == 1 and result["sliver_share"] == pytest.approx(1 / 5)
    assert result["vertices_per_face"] == pytest.approx(4 / 5)
    # a face that becomes degenerate only through the merge counts the same way
    copy = np.vstack([vertices, vertices[:1]])  # vertex 4 sits on vertex 0
    assert topology_metrics(copy, np.vstack([faces, [[0, 4, 1]]])) == result


def test_components_join_faces_through_edges_only():
    a, fa = tetrahedron()
    b, fb = tetrahedron(offset=3.0)
    disjoint = topology_metrics(np.vstack([a, b]), np.vstack([fa, fb + 4]))
    assert disjoint["components"] == 2 and disjoint["watertight"] == 1.0
    # two tetrahedra touching at one vertex only: still two components
    c = a + [1.0, 0.0, 0.0]  # its vertex 0 lies on vertex 1 of the first
    touching = topology_metrics(np.vstack([a, c]), np.vstack([fa, fa + 4]))
    assert touching["components"] == 2 and touching["vertices_per_face"] == pytest.approx(7 / 8)


def test_empty_meshes():
    for vertices in (np.zeros((0, 3)), np.eye(3)):
        result = topology_metrics(vertices, np.zeros((0, 3), dtype=np.int64))
        assert result["watertight"] == 0.0 and result["components"] == 0
        for key in ("boundary_edge_ratio", "non_manifold_edge_ratio", "vertices_per_face", "sliver_share"):
            assert math.isnan(result[key])
    only_degenerate = topology_metrics(np.eye(3), [[0, 0, 1], [1, 2, 2]])
    assert only_degenerate["sliver_share"] == 1.0 and only_degenerate["components"] == 0
    assert only_degenerate["watertight"] == 0.0 and math.isnan(only_degenerate["boundary_edge_ratio"])


def test_bad_input_raises():
    with pytest.raises(ValueError, match="vertices"):
        topology_metrics(np.zeros((3, 2)), [[0, 1, 2]])
    with pytest.raises(ValueError, match="faces"):
        topology_metrics(np.eye(3), [[0, 1]])
    with pytest.raises(ValueError, match="indices"):
        topology_metrics(np.eye(3), [[0, 1, 3]])
    with pytest.raises(ValueError, match="finite"):
        topology_metrics(np.array([[0, 0, 0], [1, 0, 0], [np.nan, 1, 0]]), [[0, 1, 2]])


def trimesh_cases() -> dict[str, trimesh.Trimesh]:
    sphere = trimesh.creation.icosphere(subdivisions=2)
    box = trimesh.creation.box(extents=(1.0, 0.6, 0.3))
    return {
        "box": box,
        "icosphere": sphere,
        "icosphere without a face": trimesh.Trimesh(sphere.vertices, sphere.faces[1:], process=False),
        "box as a soup": trimesh.Trimesh(*soup(box.vertices, box.faces), process=False),
        "torus": trimesh.creation.torus(major_radius=1.0, minor_radius=0.3),
        "two boxes": trimesh.util.concatenate([box, box.copy().apply_translation([3, 0, 0])]),
    }


@pytest.mark.parametrize("name", list(trimesh_cases()))
def test_watertight_agrees_with_trimesh(name):
    mesh = trimesh_cases()[name]
    ours = topology_metrics(mesh.vertices, mesh.faces)
    merged = trimesh.Trimesh(mesh.vertices, mesh.faces, process=True)  # trimesh merges on process
    assert ours["watertight"] == float(merged.is_watertight)
    assert ours["components"] == len(merged.split(only_watertight=False))
    assert ours["vertices_per_face"] == pytest.approx(len(merged.vertices) / len(merged.faces))
    expected = {"icosphere without a face": 0.0}.get(name, 1.0)
    assert ours["watertight"] == expected


def test_boundary_of_an_open_sphere():
    sphere = trimesh.creation.icosphere(subdivisions=2)
    result = topology_metrics(sphere.vertices, sphere.faces[1:])
    edges = 3 * len(sphere.faces) // 2  # a closed triangle mesh has 1.5 edges per face
    assert result["boundary_edge_ratio"] == pytest.approx(3 / edges)
    assert result["non_manifold_edge_ratio"] == 0.0


def plane(width: float, height: float) -> tuple[np.ndarray, np.ndarray]:
    """A rectangle in z = 0 from (-0.95, -0.95) to (-0.95 + width, -0.95 + height)."""
    x0, y0 = -0.95, -0.95
    vertices = np.array(
        [[x0, y0, 0], [x0 + width, y0, 0], [x0 + width, y0 + height, 0], [x0, y0 + height, 0]],
        dtype=np.float64,
    )
    return vertices, np.array([[0, 1, 2], [0, 2, 3]])


def test_completeness_of_a_prediction_covering_half_the_reference():
    full, half = plane(1.9, 1.9), plane(1.9, 0.95)  # the square is the reference's frame as it is
    result = evaluate_meshes(*half, *full, preset="10k", normalize="reference")
    # covered: the half itself plus a strip of COMPLETENESS_DISTANCE beyond its edge
    expected = (0.95 + COMPLETENESS_DISTANCE) / 1.9
    assert result["completeness"] == pytest.approx(expected, abs=0.015)
    assert 0.45 < result["completeness"] < 0.6
    # ref->pred only: the whole square covers the half reference entirely; a mesh covers itself
    assert evaluate_meshes(*full, *half, preset="10k", normalize="reference")["completeness"] == 1.0
    assert evaluate_meshes(*full, *full, preset="10k")["completeness"] == 1.0
    # the topology figures describe the prediction alone
    assert result["boundary_edge_ratio"] == pytest.approx(4 / 5) and result["components"] == 1


def test_failed_predictions_are_nan_for_every_figure():
    vertices, faces = cube()
    result = evaluate_meshes(
        np.zeros((3, 3)), np.zeros((0, 3), dtype=np.int64), vertices, faces, preset="bpt"
    )
    assert result["ok"] is False
    assert set(TOPOLOGY_KEYS) <= set(RESULT_KEYS) and all(math.isnan(result[key]) for key in RESULT_KEYS)


def test_surface_report_counts_open_and_non_manifold_edges_disagreeing_and_zero_area_faces():
    import trimesh

    from mwl.topology import surface_report

    sphere = trimesh.creation.icosphere(subdivisions=1)
    assert surface_report(sphere.vertices, sphere.faces) == {
        "boundary_edges": 0,
        "non_manifold_edges": 0,
        "winding_disagreement": 0.0,
        "zero_area_faces": 0,
    }
    faces = sphere.faces.copy()
    faces[0] = faces[0, ::-1]  # one face turned: it and its three neighbours disagree
    assert surface_report(sphere.vertices, faces)["winding_disagreement"] == 4 / len(faces)
    opened = surface_report(sphere.vertices, sphere.faces[1:])  # one face removed: a three-edge hole
    assert (opened["boundary_edges"], opened["non_manifold_edges"]) == (3, 0)
    fin = np.concatenate([sphere.faces, [[*sphere.faces[0, :2], 0]]])  # a third face on one edge
    fin[-1, 2] = next(v for v in range(len(sphere.vertices)) if v not in sphere.faces[0])
    assert surface_report(sphere.vertices, fin)["non_manifold_edges"] == 1
    cells = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0]])
    report = surface_report(cells, np.array([[0, 1, 2], [0, 1, 3], [0, 0, 3]]))
    assert report["zero_area_faces"] == 2  # the collinear face and the one with a repeated vertex


def test_orient_closed_parts_turns_only_closed_parts_that_are_inside_out():
    import trimesh

    from mwl.topology import orient_closed_parts

    box = trimesh.creation.box()
    sphere = trimesh.creation.icosphere(subdivisions=2)
    sphere.vertices += 3
    open_cap = trimesh.creation.icosphere(subdivisions=1)
    open_cap.vertices -= 3
    pieces = [(box, True), (sphere, False), (open_cap, True)]  # (mesh, turned inside out)
    vertices, faces, offset = [], [], 0
    for mesh, turned in pieces:
        part = mesh.faces[:-1] if mesh is open_cap else mesh.faces  # a hole: not closed
        faces.append((part[:, ::-1] if turned else part) + offset)
        vertices.append(mesh.vertices)
        offset += len(mesh.vertices)
    vertices, faces = np.concatenate(vertices), np.concatenate(faces)
    oriented, flipped = orient_closed_parts(vertices, faces)
    assert flipped == 1
    n_box = len(box.faces)
    assert trimesh.Trimesh(vertices, oriented[:n_box]).volume > 0  # the box turned out
    np.testing.assert_array_equal(oriented[n_box:], faces[n_box:])  # the sphere and the open cap kept
    soup = box.triangles.reshape(-1, 3)  # unwelded, as an STL stores it: merged before the test
    assert orient_closed_parts(soup, np.arange(len(soup)).reshape(-1, 3)[:, ::-1])[1] == 1


def test_edge_uses_is_numpy_s_unique_of_the_sorted_edges() -> None:
    rng = np.random.default_rng(5)
    faces = rng.integers(0, 12, size=(200, 3))  # repeats, shared edges, degenerate faces
    edges, uses = edge_uses(faces)
    expected, counts = np.unique(
        np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1), axis=0, return_counts=True
    )
    np.testing.assert_array_equal(edges, expected)
    np.testing.assert_array_equal(uses, counts)
    assert edge_uses(np.zeros((0, 3), dtype=np.int64))[0].shape == (0, 2)
