"""Procedural CAD-like meshes (manifold3d booleans, extrusions, revolutions) for demos and tests.

Each mesh is a base solid (a revolved profile, an extruded polygon, a rounded
box, a sphere or a cylinder) combined with a few boolean features: bosses
(union), holes and pockets (difference), trims (intersection), with circular
segment counts drawn per part. A mesh is kept when its face count after 7-bit
quantisation and cleaning lies in ``[--min-faces, --max-faces]``, otherwise it is
redrawn. Mesh ``i`` depends only on ``(--seed, i)``, so any subset can be
regenerated and the corpus is identical on every machine with the same
manifold3d (its version is recorded in ``synth.json``; 3.x and 4.x are both
supported). Written as ``OUT/synth-SSSS-IIIII.obj`` plus ``OUT/synth.json``.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np

log = logging.getLogger("mwl.synth")

MAX_ATTEMPTS = 40
BASES = ("revolve", "extrude", "box", "sphere", "cylinder")


def _segments(rng: np.random.Generator, low: int = 12, high: int = 96) -> int:
    """A circular segment count, log-uniform in [low, high] (coarse and fine parts equally likely)."""
    return int(np.exp(rng.uniform(np.log(low), np.log(high + 1))))


def _profile(rng: np.random.Generator) -> list[list[float]]:
    """A random x > 0 profile for revolution: a stack of radii with heights (vase, knob, wheel...)."""
    n = int(rng.integers(3, 13))
    heights = np.sort(rng.uniform(-0.5, 0.5, n))
    heights[0], heights[-1] = -0.5, 0.5
    radii = rng.uniform(0.12, 0.5, n)
    outer = [[float(r), float(h)] for r, h in zip(radii, heights, strict=True)]
    inner_radius = float(rng.uniform(0.0, 0.08)) if rng.random() < 0.5 else 0.0
    inner = [[inner_radius, 0.5], [inner_radius, -0.5]]
    return outer + inner


def _round_offset(section, delta: float, segments: int):
    """``section`` offset by ``delta`` with round joins of ``segments`` per full circle.

    The segment count is passed by position: manifold3d 3.x names that parameter
    ``circular_segments``, 4.x ``quality``, and both keep it fourth, after the join
    type and the miter limit (2.0, the default of both).
    """
    from manifold3d import JoinType

    return section.offset(delta, JoinType.Round, 2.0, segments)


def _polygon(rng: np.random.Generator):
    """A random 2-D cross-section: star, regular polygon, rounded rectangle or slotted disc."""
    from manifold3d import CrossSection

    kind = rng.integers(4)
    if kind == 0:  # star
        n = int(rng.integers(4, 13))
        angles = np.linspace(0, 2 * np.pi, 2 * n, endpoint=False)
        radii = np.where(np.arange(2 * n) % 2 == 0, 0.5, rng.uniform(0.2, 0.4))
        return CrossSection([np.stack([radii * np.cos(angles), radii * np.sin(angles)], axis=1)])
    if kind == 1:  # regular polygon or disc
        return CrossSection.circle(0.5, int(rng.integers(5, 80)))
    if kind == 2:  # rounded rectangle
        w, h = rng.uniform(0.3, 0.8, 2)
        r = float(rng.uniform(0.02, 0.15))
        rect = _round_offset(CrossSection.square((w, h), center=True), -r, _segments(rng, 8, 48))
        return _round_offset(rect, r, _segments(rng, 8, 48))
    disc = CrossSection.circle(0.5, _segments(rng, 24, 192))  # slotted disc
    slot = CrossSection.square((float(rng.uniform(0.1, 0.3)), 0.6), center=True)
    return disc - slot.translate((0.3, 0.0))


def _base(rng: np.random.Generator, kind: str):
    from manifold3d import CrossSection, Manifold

    if kind == "revolve":
        return CrossSection([np.asarray(_profile(rng))]).revolve(_segments(rng, 16, 256))
    if kind == "extrude":
        twist = float(rng.uniform(0, 90)) if rng.random() < 0.3 else 0.0
        divisions = int(rng.integers(4, 24)) if twist else int(rng.integers(0, 3))
        scale_top = tuple(float(s) for s in rng.uniform(0.5, 1.0, 2)) if rng.random() < 0.3 else (1.0, 1.0)
        return _polygon(rng).extrude(float(rng.uniform(0.2, 1.0)), divisions, twist, scale_top)
    if kind == "box":
        size = rng.uniform(0.3, 1.0, 3)
        rounding = Manifold.sphere(float(rng.uniform(0.03, 0.1)), _segments(rng, 8, 32))
        return Manifold.cube(tuple(float(s) for s in size), center=True).minkowski_sum(rounding)
    if kind == "sphere":
        return Manifold.sphere(0.5, _segments(rng, 16, 128)).scale(
            tuple(float(s) for s in rng.uniform(0.5, 1.0, 3))
        )
    radius = float(rng.uniform(0.15, 0.5))
    return Manifold.cylinder(
        float(rng.uniform(0.3, 1.0)),
        radius,
        radius * float(rng.uniform(0.5, 1.0)),
        _segments(rng, 12, 192),
        center=True,
    )


def _feature(rng: np.random.Generator):
    """A small tool body for a boolean: cylinder (hole/boss), box (pocket/rib) or sphere (dimple)."""
    from manifold3d import Manifold

    kind = rng.integers(3)
    if kind == 0:
        radius = float(rng.uniform(0.03, 0.2))
        tool = Manifold.cylinder(
            float(rng.uniform(0.3, 1.4)), radius, radius, _segments(rng, 8, 128), center=True
        )
    elif kind == 1:
        tool = Manifold.cube(tuple(float(s) for s in rng.uniform(0.05, 0.5, 3)), center=True)
    else:
        tool = Manifold.sphere(float(rng.uniform(0.05, 0.25)), _segments(rng, 8, 64))
    angles = tuple(float(a) for a in rng.choice([0.0, 90.0, 45.0, float(rng.uniform(0, 360))], 3))
    return tool.rotate(angles).translate(tuple(float(t) for t in rng.uniform(-0.45, 0.45, 3)))


def synth_mesh(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, dict]:
    """One random CAD-like solid: float64 vertices ``[V, 3]``, int64 faces ``[F, 3]`` and its recipe."""
    base_kind = str(rng.choice(BASES))
    solid = _base(rng, base_kind)
    operations = []
    for _ in range(int(rng.integers(1, 10))):
        op = str(rng.choice(["union", "difference", "difference", "intersection"]))
        tool = _feature(rng)
        candidate = {
            "union": solid + tool,
            "difference": solid - tool,
            "intersection": solid ^ tool.scale((4, 4, 4)),
        }[op]
        if not candidate.is_empty() and candidate.volume() > 0.2 * solid.volume():
            solid = candidate
            operations.append(op)
    solid = solid.rotate(tuple(float(a) for a in rng.choice([0.0, 90.0, 180.0, 270.0], 3)))
    mesh = solid.to_mesh()
    vertices = np.asarray(mesh.vert_properties, dtype=np.float64)[:, :3]
    faces = np.asarray(mesh.tri_verts, dtype=np.int64)
    return vertices, faces, {"base": base_kind, "operations": operations}


def generate(seed: int, index: int, min_faces: int, max_faces: int) -> tuple[np.ndarray, np.ndarray, dict]:
    """Mesh ``index`` of the corpus ``seed``: redrawn until its quantised face count is in range."""
    from mwl.geometry import quantize_mesh

    rng = np.random.default_rng([seed, index])
    for attempt in range(MAX_ATTEMPTS):
        vertices, faces, recipe = synth_mesh(rng)
        if len(faces) < min_faces:
            continue
        _, quantized = quantize_mesh(vertices, faces)
        if min_faces <= len(quantized) <= max_faces:
            recipe.update(attempt=attempt, faces=len(faces), quantized_faces=len(quantized))
            return vertices, faces, recipe
    raise RuntimeError(f"synth: no mesh with {min_faces}-{max_faces} faces after {MAX_ATTEMPTS} attempts")


def manifold3d_version() -> str:
    """The installed manifold3d release: the corpus is identical only between equal versions."""
    from importlib.metadata import version

    return version("manifold3d")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out", type=Path, help="output folder (created)")
    parser.add_argument("--count", type=int, default=64, help="number of meshes (default 64)")
    parser.add_argument("--seed", type=int, default=0, help="corpus seed; mesh i depends on (seed, i) only")
    parser.add_argument("--min-faces", type=int, default=1000, help="minimum faces after 7-bit quantisation")
    parser.add_argument("--max-faces", type=int, default=16000, help="maximum faces after 7-bit quantisation")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def main(args: argparse.Namespace) -> int:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

    from mwl.io import save_mesh

    args.out.mkdir(parents=True, exist_ok=True)
    manifest = []
    columns = (
        "[progress.description]{task.description}",
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
    )
    with Progress(*columns, disable=args.quiet) as progress:
        task = progress.add_task("synth", total=args.count)
        for index in range(args.count):
            name = f"synth-{args.seed:04d}-{index:05d}.obj"
            vertices, faces, recipe = generate(args.seed, index, args.min_faces, args.max_faces)
            save_mesh(args.out / name, vertices, faces)
            manifest.append({"file": name, **recipe})
            progress.advance(task)
    record = {"seed": args.seed, "manifold3d": manifold3d_version(), "meshes": manifest}
    (args.out / "synth.json").write_text(json.dumps(record, indent=1))
    log.info("wrote %d meshes to %s", args.count, args.out)
    return 0
