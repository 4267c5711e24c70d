"""Surface metrics of a predicted mesh against a reference: CD, HD, NC and |NC|.

Implements the fixed protocol ``mwl-eval-v1`` (docs/evaluation.md) exactly, so
numbers are comparable across runs, machines and peers:

1. each mesh is normalised on its own (bounding box of the referenced vertices
   centered at 0, longest side 1.9, i.e. the cube [-0.95, 0.95]); with
   ``normalize="reference"`` the reference's transform is applied to both, which
   also penalises a global offset or scale;
2. ``n`` area-uniform surface samples per mesh, each with its face's signed unit
   normal, from seeded generators with separate streams for the prediction and
   the reference (bit-reproducible; reference samples can be cached);
3. CD = mean nearest-neighbour L2 distance pred -> ref + ref -> pred (not squared);
4. HD = max of the two directed maxima;
5. NC = mean of the two directed mean cosines to the nearest sample's normal,
   |NC| the same with absolute cosines;
6. completeness = share of reference samples whose nearest prediction sample lies
   within ``COMPLETENESS_DISTANCE`` (0.05);
7. a prediction without faces or with zero area scores NaN with ``ok = False``.

Beside these, every result carries the reference-free mesh-quality figures of
:func:`mwl.topology.topology_metrics` (boundary and non-manifold edge ratios,
watertight, vertices per face, sliver share, components) of the prediction as
given. Neither addition changes a figure above, so the version stays ``mwl-eval-v1``.

Pure numpy + scipy (no torch), so evaluation runs anywhere.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.spatial import cKDTree

from mwl.geometry import Normalization, normalization_of, validate_mesh
from mwl.topology import MESH_KEYS, SLIVER_DEGREES, TOPOLOGY_KEYS, topology_metrics
from mwl.voxels import surface_samples

PROTOCOL_VERSION = "mwl-eval-v1"
HALF_EXTENT = 0.95  # normalised meshes span [-0.95, 0.95] along their longest side
NormalizeMode = Literal["each", "reference"]
NORMALIZE_MODES: tuple[str, ...] = ("each", "reference")
# About one cell of a 32^3 grid over the normalised side 1.9 (1.9 / 32 = 0.059): a reference
# sample counts as covered when the prediction passes within that distance of it.
COMPLETENESS_DISTANCE = 0.05
METRIC_KEYS: tuple[str, ...] = (
    "cd",
    "cd_pred_to_ref",
    "cd_ref_to_pred",
    "hd",
    "nc",
    "abs_nc",
    "completeness",
)  # what point_metrics returns
# Every number of an evaluate_meshes result: the metrics above, then the mesh-quality figures.
RESULT_KEYS: tuple[str, ...] = METRIC_KEYS + tuple(k for k in TOPOLOGY_KEYS if k not in METRIC_KEYS)


@dataclass(frozen=True)
class Preset:
    """A named sample count; ``default`` is the protocol, the others match peers' papers."""

    name: str
    samples: int
    note: str


PROTOCOLS: dict[str, Preset] = {
    "default": Preset("default", 100_000, "mwl protocol: resolves differences of 1e-3 (floor CD x10 ~ 0.08)"),
    "10k": Preset("10k", 10_000, "fast, for validation during training (floor CD x10 ~ 0.2)"),
    "bpt": Preset("bpt", 1_024, "as BPT and peers (floor CD x10 ~ 0.7; coarse)"),
}
PRESETS: tuple[str, ...] = tuple(PROTOCOLS)


def protocol_name(preset: str = "default", normalize: str = "each", seed: int = 0) -> str:
    """The identifier every output carries, e.g. ``mwl-eval-v1/default/each/seed0``."""
    _check_options(preset, normalize)
    return f"{PROTOCOL_VERSION}/{preset}/{normalize}/seed{seed}"


def protocol_description(preset: str = "default", normalize: str = "each", seed: int = 0) -> dict:
    """A JSON-ready description of the protocol (what reports embed beside the numbers)."""
    _check_options(preset, normalize)
    return {
        "name": protocol_name(preset, normalize, seed),
        "version": PROTOCOL_VERSION,
        "preset": preset,
        "samples": PROTOCOLS[preset].samples,
        "normalize": normalize,
        "seed": seed,
        "cd": "mean L2 nearest-neighbour distance pred->ref + ref->pred (not squared), meshes in [-0.95, 0.95]",
        "hd": "max of the two directed maximum nearest-neighbour distances",
        "nc": "mean of the two directed mean cosines between sample normals and their nearest sample's normal",
        "abs_nc": "as nc with |cos|",
        "completeness": f"share of reference samples whose nearest prediction sample lies within"
        f" {COMPLETENESS_DISTANCE} (ref->pred), meshes in [-0.95, 0.95]",
        "mesh_quality": "of the prediction as given, without the reference, after merging vertices"
        " whose coordinates agree when rounded to 1e-9 of its bounding-box diagonal; faces with a"
        " repeated vertex are left out of the edge counts and components",
        "boundary_edge_ratio": "undirected edges used by exactly one face / all distinct undirected edges",
        "non_manifold_edge_ratio": "undirected edges used by more than two faces / all distinct undirected edges",
        "watertight": "1 when every edge is used by exactly two faces, else 0; its mean is the watertight share",
        "vertices_per_face": "distinct vertices the faces use / faces",
        "sliver_share": f"share of faces with a repeated vertex, zero area or an angle below {SLIVER_DEGREES:g} degrees",
        "components": "connected components of the faces, two faces joined when they share an edge",
    }


def _check_options(preset: str, normalize: str) -> None:
    if preset not in PROTOCOLS:
        raise ValueError(f"unknown metrics preset {preset!r}; choose one of {', '.join(PRESETS)}")
    if normalize not in NORMALIZE_MODES:
        raise ValueError(f"unknown normalize mode {normalize!r}; choose one of {', '.join(NORMALIZE_MODES)}")


def eval_normalization(vertices: np.ndarray, faces: np.ndarray) -> Normalization:
    """Bounding-box center to 0, longest side to [-0.95, 0.95] (referenced vertices only)."""
    unit = normalization_of(vertices, faces)  # longest side 1
    return Normalization(center=unit.center, scale=unit.scale / (2 * HALF_EXTENT))


def _streams(seed: int) -> tuple[np.random.Generator, np.random.Generator]:
    """Independent generators for the prediction and the reference samples."""
    pred, ref = np.random.SeedSequence(seed).spawn(2)
    return np.random.default_rng(pred), np.random.default_rng(ref)


def sample_surface(
    vertices: np.ndarray, faces: np.ndarray, n: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """``n`` area-uniform points on the triangles and their faces' signed unit normals.

    Returns ``(points [n, 3], normals [n, 3])`` float64, drawn by the same sampler
    as preprocessing (``mwl.voxels.surface_samples``), so a seed fixes the result.
    The samples come sorted by a coarse grid cell: the order carries no meaning,
    but spatially coherent queries make the k-d tree look-ups ~40 % faster.
    Raises ``ValueError`` when the mesh has no faces or zero total area.
    """
    if len(faces) == 0:
        raise ValueError("mesh has no faces")
    samples = surface_samples(vertices, faces, n, rng)  # (n, 6)
    samples = samples[_grid_order(samples[:, :3])]
    return samples[:, :3], samples[:, 3:]


def _grid_order(points: np.ndarray, cells: int = 64) -> np.ndarray:
    """Stable argsort of points by their cell in a ``cells^3`` grid over their bounding box."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    grid = np.clip(
        ((points - lo) / np.maximum(hi - lo, 1e-12) * cells).astype(np.int64), 0, cells - 1
    )  # (n, 3)
    return np.argsort((grid[:, 0] * cells + grid[:, 1]) * cells + grid[:, 2], kind="stable")


@dataclass(frozen=True)
class ReferenceSamples:
    """The reference side of an evaluation, precomputed once and reusable.

    Holds the reference's own normalisation (used for the prediction too when
    ``normalize="reference"``), its surface samples and their k-d tree.
    """

    preset: str
    seed: int
    normalization: Normalization
    points: np.ndarray  # (n, 3) in the normalised frame
    normals: np.ndarray  # (n, 3)
    tree: cKDTree


def reference_samples(
    ref_vertices: np.ndarray, ref_faces: np.ndarray, preset: str = "default", seed: int = 0
) -> ReferenceSamples:
    """Normalise and sample a reference mesh; raises ``ValueError`` when it cannot be sampled.

    The samples do not depend on ``normalize``: the reference is always in its
    own frame, so one cache serves both modes.
    """
    _check_options(preset, "each")
    ref_vertices, ref_faces = validate_mesh(ref_vertices, ref_faces, "reference")
    if len(ref_faces) == 0:
        raise ValueError("reference: mesh has no faces")
    transform = eval_normalization(ref_vertices, ref_faces)
    try:
        points, normals = sample_surface(
            transform.apply(ref_vertices), ref_faces, PROTOCOLS[preset].samples, _streams(seed)[1]
        )
    except ValueError as error:
        raise ValueError(f"reference: {error}") from None
    return ReferenceSamples(preset, seed, transform, points, normals, cKDTree(points))


class ReferenceCache:
    """Reference samples keyed by mesh content, for repeated evaluation against the same references.

    ``cache.get(vertices, faces)`` returns the cached :class:`ReferenceSamples`
    of an identical mesh, computing it on first use; the key is a digest of the
    arrays, so callers need no naming scheme. Bounded by ``max_items`` (oldest
    entries are dropped first).
    """

    def __init__(self, preset: str = "10k", seed: int = 0, max_items: int = 4096) -> None:
        _check_options(preset, "each")
        self.preset, self.seed, self.max_items = preset, seed, max_items
        self._items: dict[str, ReferenceSamples] = {}

    def __len__(self) -> int:
        return len(self._items)

    def get(self, ref_vertices: np.ndarray, ref_faces: np.ndarray) -> ReferenceSamples:
        v = np.ascontiguousarray(ref_vertices, dtype=np.float64)
        f = np.ascontiguousarray(ref_faces, dtype=np.int64)
        key = hashlib.sha1(v.tobytes() + b"|" + f.tobytes()).hexdigest()
        if key not in self._items:
            if len(self._items) >= self.max_items:
                self._items.pop(next(iter(self._items)))
            self._items[key] = reference_samples(v, f, self.preset, self.seed)
        return self._items[key]


def failed_result(protocol: str, error: str) -> dict:
    """The result of a prediction that cannot be scored: NaN for every figure (:data:`RESULT_KEYS`,
    mesh quality included), ``ok = False``."""
    return {**dict.fromkeys(RESULT_KEYS, float("nan")), "ok": False, "error": error, "protocol": protocol}


def point_metrics(
    pred_points: np.ndarray,
    pred_normals: np.ndarray,
    ref_points: np.ndarray,
    ref_normals: np.ndarray,
    ref_tree: cKDTree | None = None,
) -> dict[str, float]:
    """CD (and both directions), HD, NC, |NC| and completeness between two oriented point sets.

    Completeness is the share of ``ref_points`` whose nearest prediction point lies
    within :data:`COMPLETENESS_DISTANCE`, read off the ref->pred distances CD already needs.
    """
    ref_tree = cKDTree(ref_points) if ref_tree is None else ref_tree
    d_pr, i_pr = ref_tree.query(pred_points, k=1)  # (Np,): nearest reference sample of each pred sample
    d_rp, i_rp = cKDTree(pred_points).query(ref_points, k=1)  # (Nr,)
    cos_pr = np.einsum("ij,ij->i", pred_normals, ref_normals[i_pr])  # (Np,)
    cos_rp = np.einsum("ij,ij->i", ref_normals, pred_normals[i_rp])  # (Nr,)
    return {
        "cd": float(d_pr.mean() + d_rp.mean()),
        "cd_pred_to_ref": float(d_pr.mean()),
        "cd_ref_to_pred": float(d_rp.mean()),
        "hd": float(max(d_pr.max(), d_rp.max())),
        "nc": float(0.5 * (cos_pr.mean() + cos_rp.mean())),
        "abs_nc": float(0.5 * (np.abs(cos_pr).mean() + np.abs(cos_rp).mean())),
        "completeness": float(np.count_nonzero(d_rp <= COMPLETENESS_DISTANCE) / len(d_rp)),
    }


def evaluate_meshes(
    pred_vertices: np.ndarray,
    pred_faces: np.ndarray,
    ref_vertices: np.ndarray | None = None,
    ref_faces: np.ndarray | None = None,
    preset: str = "default",
    seed: int = 0,
    normalize: NormalizeMode = "each",
    reference: ReferenceSamples | None = None,
) -> dict:
    """Score a predicted mesh against a reference under ``mwl-eval-v1``.

    Give the reference either as ``ref_vertices, ref_faces`` or precomputed as
    ``reference`` (from :func:`reference_samples` / :class:`ReferenceCache`; its
    preset and seed then apply). Returns ``{"cd", "cd_pred_to_ref",
    "cd_ref_to_pred", "hd", "nc", "abs_nc", "completeness", "boundary_edge_ratio",
    "non_manifold_edge_ratio", "watertight", "vertices_per_face", "sliver_share",
    "components", "ok", "error", "protocol"}`` (the mesh-quality figures of
    :func:`mwl.topology.topology_metrics`, computed on the prediction as given); a
    prediction that is malformed, has no faces or zero area gives NaN for every
    figure, ``ok = False`` and the reason in ``error``. A bad reference raises
    ``ValueError`` (it is the caller's data, not the model's failure).
    """
    if reference is None:
        if ref_vertices is None or ref_faces is None:
            raise ValueError("evaluate_meshes needs ref_vertices and ref_faces, or reference")
        _check_options(preset, normalize)
        reference = reference_samples(ref_vertices, ref_faces, preset, seed)
    preset, seed = reference.preset, reference.seed
    protocol = protocol_name(preset, normalize, seed)
    try:
        pred_vertices, pred_faces = validate_mesh(pred_vertices, pred_faces, "prediction")
        if len(pred_faces) == 0:
            return failed_result(protocol, "prediction has no faces")
        transform = (
            reference.normalization
            if normalize == "reference"
            else eval_normalization(pred_vertices, pred_faces)
        )
        points, normals = sample_surface(
            transform.apply(pred_vertices), pred_faces, PROTOCOLS[preset].samples, _streams(seed)[0]
        )
    except ValueError as error:
        message = str(error)
        return failed_result(
            protocol, message if message.startswith("prediction") else f"prediction: {message}"
        )
    metrics = point_metrics(points, normals, reference.points, reference.normals, reference.tree)
    quality = topology_metrics(pred_vertices, pred_faces)
    return {**metrics, **{k: quality[k] for k in MESH_KEYS}, "ok": True, "error": None, "protocol": protocol}
