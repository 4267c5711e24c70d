"""Headless pictures of meshes: shaded surface + wireframe from several views, as a contact sheet.

Uses matplotlib's Agg backend only (no display, no GPU, no OpenGL), so it runs
on any server. The projection is done here in numpy (orthographic, painter's
algorithm: faces drawn back to front) and handed to a 2-D ``PolyCollection``,
which is far faster than ``mplot3d`` and gives pixel-exact image sizes.
Meshes are shown y-up (the OBJ/glTF convention), each centered and scaled to fit.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# (azimuth about the up axis, elevation) in degrees: front-left, back-right, from above.
DEFAULT_VIEWS: tuple[tuple[float, float], ...] = ((35.0, 20.0), (215.0, 20.0), (0.0, 75.0))
LIGHT = np.array([0.35, 0.55, 0.76])  # in view space (x right, y up, z toward the viewer)
PRED_COLOR = (0.36, 0.56, 0.85)
REF_COLOR = (0.72, 0.72, 0.70)


@dataclass(frozen=True)
class Panel:
    """One mesh to draw in one row of a sheet: a label, its arrays and its base colour."""

    label: str
    vertices: np.ndarray
    faces: np.ndarray
    color: tuple[float, float, float] = PRED_COLOR


def view_rotation(azimuth: float, elevation: float) -> np.ndarray:
    """World -> view rotation ``(3, 3)``: turn about y by ``azimuth``, then tilt by ``elevation``."""
    a, e = np.radians(azimuth), np.radians(elevation)
    turn = np.array([[np.cos(a), 0, -np.sin(a)], [0, 1, 0], [np.sin(a), 0, np.cos(a)]])
    tilt = np.array([[1, 0, 0], [0, np.cos(e), -np.sin(e)], [0, np.sin(e), np.cos(e)]])
    return tilt @ turn


def project(
    vertices: np.ndarray, faces: np.ndarray, rotation: np.ndarray, color: Sequence[float]
) -> tuple[np.ndarray, np.ndarray]:
    """2-D triangles back to front and their shaded RGB: ``(F, 3, 2)``, ``(F, 3)``.

    Vertices are centered on their box and scaled into the unit sphere first, so
    no view clips and every view has the same scale. Shading is two-sided
    Lambert (``|n . light|``) plus ambient, so flipped faces stay visible.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    used = np.unique(faces)
    lo, hi = vertices[used].min(axis=0), vertices[used].max(axis=0)
    centered = vertices - (lo + hi) / 2
    scale = max(float(np.linalg.norm(centered[used], axis=1).max()), 1e-12)
    tri = (centered / scale @ rotation.T)[faces]  # (F, 3, 3) in view space
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # (F, 3)
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    light = LIGHT / np.linalg.norm(LIGHT)
    shade = 0.28 + 0.72 * np.abs(normals @ light)  # (F,)
    order = np.argsort(tri[:, :, 2].mean(axis=1), kind="stable")  # far (small z) first
    rgb = np.clip(shade[order, None] * np.asarray(color)[None, :], 0, 1)  # (F, 3)
    return tri[order, :, :2], rgb


def draw_panel(ax, panel: Panel, view: tuple[float, float], wireframe: bool = True) -> None:
    """Draw one mesh from one view into a matplotlib axes (empty meshes get a note)."""
    from matplotlib.collections import PolyCollection

    ax.set_xlim(-1.02, 1.02)
    ax.set_ylim(-1.02, 1.02)
    ax.set_aspect("equal")
    ax.axis("off")
    faces = np.asarray(panel.faces).reshape(-1, 3)
    if len(faces) == 0:
        ax.text(0, 0, "no faces", ha="center", va="center", color="crimson", fontsize=10)
        return
    polygons, rgb = project(panel.vertices, faces, view_rotation(*view), panel.color)
    edge = rgb * 0.45 if wireframe else rgb
    width = 0.25 if len(faces) > 4000 else 0.4
    ax.add_collection(
        PolyCollection(
            polygons, facecolors=rgb, edgecolors=edge, linewidths=width if wireframe else 0, antialiased=True
        )
    )


def render_sheet(
    rows: Sequence[Sequence[Panel]],
    path: str | Path,
    views: Sequence[tuple[float, float]] = DEFAULT_VIEWS,
    cell_size: int = 256,
    title: str | None = None,
    wireframe: bool = True,
) -> Path:
    """Write a PNG contact sheet: one row per entry of ``rows``, each panel shown from every view.

    The image is exactly ``(len(views) * panels per row * cell_size)`` pixels wide
    and ``(rows * cell_size + title band)`` high. Panel labels sit at the top of
    their first view.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    if not rows or not all(rows):
        raise ValueError("render_sheet needs at least one row with at least one mesh")
    dpi = 100
    n_cols = max(len(row) for row in rows) * len(views)
    band = 28 if title else 0
    width, height = n_cols * cell_size, len(rows) * cell_size + band
    fig = Figure(figsize=(width / dpi, height / dpi), dpi=dpi, facecolor="white")
    for r, row in enumerate(rows):
        for p, panel in enumerate(row):
            for v, view in enumerate(views):
                col = p * len(views) + v
                bottom = height - band - (r + 1) * cell_size
                ax = fig.add_axes(
                    (col * cell_size / width, bottom / height, cell_size / width, cell_size / height)
                )
                draw_panel(ax, panel, view, wireframe)
                if v == 0:
                    ax.text(0.02, 0.98, panel.label, transform=ax.transAxes, ha="left", va="top", fontsize=8)
    if title:
        fig.text(0.5, 1 - band / 2 / height, title, ha="center", va="center", fontsize=10)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi, format="png")
    return path


def render_preview(
    vertices: np.ndarray,
    faces: np.ndarray,
    path: str | Path,
    reference: tuple[np.ndarray, np.ndarray] | None = None,
    title: str | None = None,
    views: Sequence[tuple[float, float]] = DEFAULT_VIEWS,
    cell_size: int = 256,
) -> Path:
    """One PNG for one prediction: its views, after the reference's views when ``reference`` is given."""
    faces = np.asarray(faces).reshape(-1, 3)
    row = [Panel(f"prediction ({len(faces)} faces)", vertices, faces, PRED_COLOR)]
    if reference is not None:
        ref_faces = np.asarray(reference[1]).reshape(-1, 3)
        row.insert(0, Panel(f"reference ({len(ref_faces)} faces)", reference[0], ref_faces, REF_COLOR))
    return render_sheet([row], path, views, cell_size, title)
