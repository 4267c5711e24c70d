"""mwl.render: headless PNGs of the right size that actually show something."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from matplotlib.image import imread

from mwl.render import Panel, project, render_preview, render_sheet, view_rotation


def torus() -> tuple[np.ndarray, np.ndarray]:
    mesh = trimesh.creation.torus(major_radius=1.0, minor_radius=0.3, major_sections=24, minor_sections=12)
    return np.asarray(mesh.vertices), np.asarray(mesh.faces)


def test_preview_with_reference_is_non_blank_and_sized(tmp_path):
    v, f = torus()
    path = render_preview(v * 3 + 1, f, tmp_path / "p.png", reference=(v, f), title="torus", cell_size=96)
    image = imread(path)  # (H, W, 4) floats
    # 2 meshes x 3 views of 96 px; one row of 96 px plus the 28 px title band.
    assert image.shape[:2] == (96 + 28, 2 * 3 * 96)
    rgb = image[..., :3]
    non_white = (rgb < 0.95).any(axis=-1)
    assert non_white.mean() > 0.1
    # Every view panel shows the mesh, and prediction panels are tinted blue, reference grey.
    for col in range(6):
        assert non_white[28:, col * 96 : (col + 1) * 96].mean() > 0.05
    left, right = rgb[28:, : 3 * 96][non_white[28:, : 3 * 96]], rgb[28:, 3 * 96 :][non_white[28:, 3 * 96 :]]
    assert (right[:, 2] - right[:, 0]).mean() > 0.1 > abs((left[:, 2] - left[:, 0]).mean())


def test_sheet_rows_and_empty_meshes(tmp_path):
    v, f = torus()
    rows = [[Panel("a", v, f)], [Panel("failed", v[:0], f[:0])]]
    image = imread(render_sheet(rows, tmp_path / "s.png", views=[(0, 0), (90, 30)], cell_size=64))
    assert image.shape[:2] == (2 * 64, 2 * 64)
    with pytest.raises(ValueError):
        render_sheet([], tmp_path / "none.png")


def test_projection_sorts_back_to_front():
    # Two triangles facing the viewer (view 0,0 looks down -z): the near one (z = 1) listed first.
    v = np.array([[0, 0, 1], [1, 0, 1], [0, 1, 1], [0, 0, -1], [2, 0, -1], [0, 2, -1]], dtype=np.float64)
    f = np.array([[0, 1, 2], [3, 4, 5]])
    polygons, rgb = project(v, f, view_rotation(0, 0), (1, 1, 1))
    assert polygons.shape == (2, 3, 2) and rgb.shape == (2, 3)
    far, near = polygons
    assert np.ptp(far[:, 0]) == pytest.approx(2 * np.ptp(near[:, 0]))  # the larger, far triangle comes first
    assert np.abs(polygons).max() <= 1.0 + 1e-9  # scaled into the unit sphere: no view clips
    assert np.allclose(rgb[0], rgb[1]) and 0.28 < rgb.min() <= rgb.max() <= 1  # same normal, same shade
