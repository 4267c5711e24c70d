"""One mesh (or point cloud) to the model's inputs: used by ``mwl-data prepare`` and by prediction.

Training and prediction build their conditions here, in one place, so the
sparse voxels and surface points a model is trained on are computed exactly as
the ones it later sees:

- ``prepare_sample``: a normalised mesh -> tokens (the quantised, cleaned mesh),
  voxels (cells the *input* surface touches, plus every quantised vertex cell)
  and surface points with normals (docs/data.md, "What a shard holds").
- ``condition_from_mesh`` / ``condition_from_points``: a raw mesh or point
  cloud -> ``Condition`` (voxels, points and the normalisation to map the
  generated mesh back to the input's frame).

Pure numpy (+ scipy for the point-cloud normals); no torch.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from mwl.geometry import Normalization, normalize, quantize_mesh, validate_mesh
from mwl.voxels import surface_samples, voxelize_points, voxelize_surface

NORMAL_NEIGHBOURS = 16


class SampleRejected(ValueError):
    """A mesh that is valid but filtered out (``reason`` is a short, stable key for statistics)."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


@dataclass
class Condition:
    """What the model is conditioned on for one input.

    voxels:        int16 ``[M, 3]`` occupied cells at resolution R, unique and sorted.
    points:        float32 ``[P, 6]`` xyz in the normalised cube and unit normals.
    normalization: maps the input into the cube; ``normalization.invert`` maps outputs back.
    """

    voxels: np.ndarray
    points: np.ndarray
    normalization: Normalization


@contextmanager
def _timed(timings: dict[str, float] | None, stage: str) -> Iterator[None]:
    """Add the block's CPU time to ``timings[stage]`` (no-op when ``timings`` is None).

    CPU rather than wall time, so the split by stage is meaningful on a busy machine.
    """
    start = time.process_time()
    yield
    if timings is not None:
        timings[stage] = timings.get(stage, 0.0) + time.process_time() - start


def prepare_sample(
    vertices: np.ndarray,
    faces: np.ndarray,
    tokenizer,
    n_points: int,
    rng: np.random.Generator,
    *,
    min_faces: int | None = None,
    max_faces: int | None = None,
    timings: dict[str, float] | None = None,
) -> dict[str, np.ndarray]:
    """One training record from a mesh already normalised into ``[-0.5, 0.5]^3``.

    Returns ``tokens`` (tokenizer dtype ``[L, n_levels]``), ``voxels`` (int16
    ``[M, 3]``), ``points`` (float16 ``[n_points, 6]``), and the quantised mesh
    ``vertices`` (int64 cells ``[V, 3]``) and ``faces`` (int64 ``[F, 3]``) that
    the tokens encode. Raises ``SampleRejected`` ("too_few_faces",
    "too_many_faces") when the face count after quantising and cleaning lies
    outside ``[min_faces, max_faces]``, before the expensive stages run.
    ``timings`` (optional) accumulates CPU seconds per stage: quantize, tokenize,
    voxelize, sample.
    """
    resolution = tokenizer.resolution
    with _timed(timings, "quantize"):
        cells, qfaces = quantize_mesh(vertices, faces, resolution, normalized=True)
    if min_faces is not None and len(qfaces) < min_faces:
        raise SampleRejected("too_few_faces", f"{len(qfaces)} faces after quantisation < {min_faces}")
    if max_faces is not None and len(qfaces) > max_faces:
        raise SampleRejected("too_many_faces", f"{len(qfaces)} faces after quantisation > {max_faces}")
    if len(qfaces) == 0:
        raise SampleRejected("no_faces", "no faces left after quantisation")
    with _timed(timings, "tokenize"):  # cells, qfaces are quantize_mesh's output: no second quantising
        encode = getattr(tokenizer, "encode_quantized", tokenizer.encode)
        tokens = encode(cells, qfaces)
    with _timed(timings, "voxelize"):
        # voxelize_surface includes every vertex's cell, hence every quantised vertex
        voxels = voxelize_surface(vertices, faces, resolution)
    with _timed(timings, "sample"):
        points = surface_samples(vertices, faces, n_points, rng).astype(np.float16)
    return {"tokens": tokens, "voxels": voxels, "points": points, "vertices": cells, "faces": qfaces}


def condition_from_mesh(
    vertices: np.ndarray, faces: np.ndarray, resolution: int, n_points: int, rng: np.random.Generator
) -> Condition:
    """Prediction input from a mesh in any frame: normalise, voxelize its surface, sample points."""
    vertices, faces = validate_mesh(vertices, faces)
    if len(faces) == 0:
        raise ValueError("cannot condition on a mesh without faces")
    normalized, transform = normalize(vertices, faces)
    voxels = voxelize_surface(normalized, faces, resolution)
    points = surface_samples(normalized, faces, n_points, rng).astype(np.float32)
    return Condition(voxels=voxels, points=points, normalization=transform)


MIN_CLOUD_POINTS = 3  # the smallest neighbourhood a PCA normal can be estimated from


def estimate_normals(xyz: np.ndarray, k: int = NORMAL_NEIGHBOURS) -> np.ndarray:
    """Unit normals ``[N, 3]`` of a point cloud by PCA over each point's ``k`` nearest neighbours.

    The normal is the eigenvector of the neighbourhood covariance with the
    smallest eigenvalue. PCA leaves the sign open; it is chosen to point away
    from the cloud's centroid, which is right for closed, roughly star-shaped
    objects (most scans) and the best a local method can do without a viewpoint.
    """
    from scipy.spatial import cKDTree

    xyz = np.asarray(xyz, dtype=np.float64)
    k = max(3, min(k, len(xyz)))
    _, neighbours = cKDTree(xyz).query(xyz, k=k)  # (N, k)
    normals = np.empty_like(xyz)
    for start in range(0, len(xyz), 65536):  # bounded memory for large scans
        group = xyz[neighbours[start : start + 65536]]  # (n, k, 3)
        centered = group - group.mean(axis=1, keepdims=True)
        covariance = np.einsum("nki,nkj->nij", centered, centered)  # (n, 3, 3)
        normals[start : start + 65536] = np.linalg.eigh(covariance)[1][:, :, 0]
    outward = ((xyz - xyz.mean(axis=0)) * normals).sum(axis=1) < 0
    normals[outward] *= -1
    return normals


def condition_from_points(
    points: np.ndarray, resolution: int, n_points: int, rng: np.random.Generator
) -> Condition:
    """Prediction input from a point cloud ``[N, 3]`` (normals estimated) or ``[N, 6]`` (normals given).

    Voxels are the cells holding at least one point (a scan has no surface to
    voxelize); points are ``n_points`` drawn from the cloud (with replacement
    only when it has fewer). Given normals are rescaled to unit length; zero
    ones are re-estimated.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] not in (3, 6) or len(points) == 0:
        raise ValueError(f"point cloud must have shape (N, 3) or (N, 6) with N > 0, got {points.shape}")
    if not np.isfinite(points).all():
        raise ValueError("point cloud has NaN or infinite values")
    if len(points) < MIN_CLOUD_POINTS:
        raise ValueError(f"point cloud has {len(points)} points; at least {MIN_CLOUD_POINTS} are needed")
    normalized, transform = normalize(points[:, :3])
    if points.shape[1] == 6:
        normals = points[:, 3:].copy()
        length = np.linalg.norm(normals, axis=1)
        if (length == 0).any():
            normals[length == 0] = estimate_normals(normalized)[length == 0]
            length = np.linalg.norm(normals, axis=1)
        normals /= length[:, None]
    else:
        normals = estimate_normals(normalized)
    chosen = rng.choice(len(points), size=n_points, replace=len(points) < n_points)
    sampled = np.concatenate([normalized[chosen], normals[chosen]], axis=1).astype(np.float32)
    return Condition(voxels=voxelize_points(normalized, resolution), points=sampled, normalization=transform)


def draw_points(points: np.ndarray, count: int, shuffle: bool, rng: np.random.Generator) -> np.ndarray:
    """``count`` of a sample's stored points ``[P, 6]``: a random subset in stored order (with
    repeats when ``P < count``) for training, else the first ``count``."""
    pick = rng.choice(len(points), count, replace=len(points) < count)
    return points[np.sort(pick)] if shuffle else points[:count]
