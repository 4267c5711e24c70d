"""`MeshPredictionWriter`: decode generated tokens, write meshes and records in the input's frame."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any, BinaryIO

import lightning as L
import numpy as np
from lightning.pytorch.callbacks import BasePredictionWriter

from mwl.geometry import dequantize, rewind_faces, snap_to_surface
from mwl.io import write_json, write_npy
from mwl.model.generate import DEFAULT_SAMPLING, SamplingConfig
from mwl.predict.inputs import PredictBatch, PredictItem
from mwl.predict.sampling import apply_protocol, input_seed

log = logging.getLogger("mwl.predict")

REFINE_SAMPLES = 100_000  # dense samples of a mesh input's surface that output vertices snap to
CHOICE_SAMPLES = 4096  # surface samples of each candidate scored against the condition's points


def decode_mesh(
    tokenizer, tokens: np.ndarray, points: np.ndarray | None = None, weld: bool = False
) -> tuple[np.ndarray, np.ndarray, int, int]:
    """The mesh of generated token rows ``[L, n_levels]``: vertices ``[V, 3]`` in the normalised
    cube, faces, how many faces the winding repair flipped and how many vertices the weld merged.
    With ``weld``, boundary edges whose ends lie within one grid cell are first stitched on the
    cells (:func:`mwl.weld.weld_cells`). With the condition's ``points`` ``[P, 6]``, faces wound
    against their surface normals are flipped (:func:`mwl.geometry.rewind_faces`); without, they
    stay as the model wound them."""
    cells, faces = tokenizer.decode(tokens)
    welded = 0
    if weld:
        from mwl.weld import weld_cells

        cells, faces, welded = weld_cells(cells, faces)
    vertices = dequantize(cells, tokenizer.resolution)  # (V, 3)
    if points is None:
        return vertices, faces, 0, welded
    return vertices, *rewind_faces(vertices, faces, points), welded


def stack_candidates(arrays: Sequence[np.ndarray]) -> np.ndarray:
    """Candidates' token rows ``[L_i, n_levels]`` as one int64 array ``[n, L_max, n_levels]``,
    each padded with rows of -1 (``PAD``) to the longest."""
    longest = max(len(a) for a in arrays)
    out = np.full((len(arrays), longest, arrays[0].shape[1]), -1, dtype=np.int64)
    for i, array in enumerate(arrays):
        out[i, : len(array)] = array
    return out


def read_candidates(path: Path | BinaryIO) -> list[np.ndarray]:
    """The candidates of a ``<name>.candidates.npy`` (:func:`stack_candidates`), padding removed."""
    stacked = np.load(path, allow_pickle=False)  # (n, L_max, n_levels)
    return [rows[: int((rows[:, 0] != -1).sum())] for rows in stacked]


def condition_distance(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> float:
    """How far a decoded candidate lies from its condition: the symmetric Chamfer distance
    between ``CHOICE_SAMPLES`` samples of its surface and the condition's points ``[P, 6]`` (both
    in the normalised frame; ``inf`` without faces). Best of n keeps the candidate with the
    lowest; it sees only the input, never a reference."""
    from mwl.metrics import point_metrics, sample_surface

    try:
        samples, normals = sample_surface(vertices, faces, CHOICE_SAMPLES, np.random.default_rng(0))
    except ValueError:  # no faces, or no area
        return float("inf")
    return point_metrics(samples, normals, points[:, :3], points[:, 3:])["cd"]


def input_reference(item: PredictItem, preset: str, seed: int):
    """Reference samples of an input's surface for ``mwl.metrics``: the mesh, or the points as given.

    A point cloud has no faces to sample, so its own points (at most the preset's
    count, normals estimated when absent) stand in for the reference samples.
    """
    from scipy.spatial import cKDTree

    from mwl.metrics import PROTOCOLS, ReferenceSamples, eval_normalization, reference_samples
    from mwl.preprocess import estimate_normals

    data, faces = item.source, item.source_faces
    if faces is not None:
        return reference_samples(data, faces, preset, seed)
    rng = np.random.default_rng(seed)
    n = PROTOCOLS[preset].samples
    data = data[rng.choice(len(data), n, replace=False)] if len(data) > n else data
    transform = eval_normalization(data[:, :3], None)
    xyz = transform.apply(data[:, :3])
    normals = data[:, 3:] if data.shape[1] == 6 else estimate_normals(xyz)
    normals = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    return ReferenceSamples(preset, seed, transform, xyz, normals, cKDTree(xyz))


class MeshPredictionWriter(BasePredictionWriter):
    """Decode generated tokens and write ``OUT/<name>.obj`` + ``OUT/<name>.json`` per input.

    Args:
        output_dir: Folder for the outputs (created).
        sampling: Sampling settings (one :class:`mwl.model.generate.SamplingConfig`, a nested
            group: ``--writer.sampling.temperature 0.85``, or ``sampling: {temperature: 0.85,
            candidates: 4}`` under ``writer:`` in a config file). With ``candidates`` above 1
            the writer keeps the candidate whose decoded surface lies nearest the input's
            condition points (:func:`condition_distance`). See docs/model.md.
        rewind: Winding repair: after decoding, flip each face whose normal opposes the input's
            surface normal at its centroid (:func:`mwl.geometry.rewind_faces`; the orientation
            guard's rule, applied to the faces no row decides, such as implicitly closed ones).
            On by default because the learning benchmark measured it better; ``false`` writes the
            faces as the model wound them. See docs/model.md.
        refine: Vertex refinement: move each output vertex that lies within one grid cell of
            the input surface onto it (the nearest of ``REFINE_SAMPLES`` samples of a mesh
            input, or of a point cloud's own points; :func:`mwl.geometry.snap_to_surface`).
            The connectivity stays the model's; the vertices leave the grid. Off by default.
        weld: Weld: after decoding, before the winding repair, stitch pairs of boundary edges
            whose ends lie within one grid cell of each other by merging those vertices on the
            grid (:func:`mwl.weld.weld_cells`), for the seams where the model wrote a new vertex
            a cell away instead of reusing its neighbour's. Ours: the MeshWeaver paper never
            merges vertices after decoding. Off by default. See docs/model.md.
        metrics: Score each output against its input surface with ``mwl.metrics``.
        metrics_preset: ``mwl.metrics`` preset (``default`` = 100K samples, ``10k``, ``bpt``).
        preview: Also write ``OUT/<name>.png`` (input and output, several views).
        suffix: Mesh format of the outputs (``obj``, ``ply``, ``glb``, ``stl``, ``off``).
        save_tokens: Also write the generated token rows as ``OUT/<name>.tokens.npy`` (int64
            ``[L, n_levels]``), for analyses of the sequences themselves; with more than one
            candidate also every candidate's as ``OUT/<name>.candidates.npy`` (int64
            ``[n, L_max, n_levels]``, padded with -1 rows; :func:`read_candidates`), what
            ``mwl-data pairs`` builds preference pairs from.
        protocol: ``mwl`` (the settings above as given) or ``paper``: sample and decode exactly
            as the MeshWeaver paper does, whatever the settings above say: temperature 0.5, no
            top-p/top-k, the generation scaffold, one candidate, no orientation, surface, coverage
            or overlap guard, no vertex snap or seam stitch (the ``sampling`` fields), no winding
            repair, no refinement, no weld
            (``mwl.predict.sampling.PAPER_SETTINGS``; each replaced setting is logged). The seed and
            the row limit stay as given. See docs/evaluation.md.
    """

    def __init__(
        self,
        output_dir: str = "predictions",
        sampling: SamplingConfig = DEFAULT_SAMPLING,
        rewind: bool = True,
        refine: bool = False,
        weld: bool = False,
        metrics: bool = True,
        metrics_preset: str = "default",
        preview: bool = False,
        suffix: str = "obj",
        save_tokens: bool = False,
        protocol: str = "mwl",
    ) -> None:
        super().__init__(write_interval="batch")
        self.output_dir = Path(output_dir)
        self.sampling, decoding = apply_protocol(
            protocol, sampling, dict(rewind=rewind, refine=refine, weld=weld), "writer"
        )
        self.protocol = protocol
        self.rewind, self.refine, self.weld = decoding["rewind"], decoding["refine"], decoding["weld"]
        self.metrics, self.metrics_preset, self.preview = metrics, metrics_preset, preview
        self.suffix = suffix.lstrip(".").lower()
        self.save_tokens = save_tokens
        self.written: list[dict[str, Any]] = []
        self.failed: list[str] = []

    def outputs(self, name: str) -> tuple[Path, Path]:
        return self.output_dir / f"{name}.{self.suffix}", self.output_dir / f"{name}.json"

    def is_done(self, name: str) -> bool:
        return all(p.is_file() for p in self.outputs(name))

    def on_predict_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """Hand the module its sampling settings (``MeshWeaverModule.sampling``) and start the outputs."""
        pl_module.sampling = self.sampling
        self.output_dir.mkdir(parents=True, exist_ok=True)
        self.written, self.failed = [], []

    def write_on_batch_end(
        self,
        trainer: L.Trainer,
        pl_module: L.LightningModule,
        prediction: list[dict[str, Any]],
        batch_indices: Sequence[int] | None,
        batch: PredictBatch,
        batch_idx: int,
        dataloader_idx: int = 0,
    ) -> None:
        for item in batch.failed:
            self.failed.append(item.error)
            log.error("skipped input: %s", item.error)
        for item, result in zip(batch.items, prediction, strict=True):
            self.written.append(self.write(item, result, pl_module))

    def write(
        self, item: PredictItem, result: dict[str, Any], pl_module: L.LightningModule
    ) -> dict[str, Any]:
        """Decode, map back to the input's frame, write the mesh, the JSON and (optionally) a preview."""
        from mwl.io import save_mesh

        tokenizer = pl_module.tokenizer
        arrays = [np.asarray(t) for t in result.get("candidates") or [result["tokens"]]]
        points = item.points if self.rewind else None  # (P, 6)
        # best of n: one per candidate, each welded (when on) before it is scored
        decoded = [decode_mesh(tokenizer, t, points, self.weld) for t in arrays]
        scores = [condition_distance(v, f, item.points) for v, f, *_ in decoded] if len(arrays) > 1 else [0.0]
        chosen = int(np.argmin(scores))
        tokens, (normalized, faces, rewound, welded) = arrays[chosen], decoded[chosen]
        vertices = item.normalization.invert(normalized)  # (V, 3) input frame
        snapped = 0
        if self.refine:
            vertices, snapped = self.snap(item, vertices, tokenizer.resolution)
        mesh_path, json_path = self.outputs(item.name)
        save_mesh(mesh_path, vertices, faces)
        if self.save_tokens:
            write_npy(self.output_dir / f"{item.name}.tokens.npy", tokens.astype(np.int64))
            if len(arrays) > 1:
                write_npy(self.output_dir / f"{item.name}.candidates.npy", stack_candidates(arrays))
        record: dict[str, Any] = {
            "name": item.name,
            "input": item.path,
            "kind": item.kind,
            "output": str(mesh_path),
            "faces": int(len(faces)),
            "vertices": int(len(vertices)),
            "rewound": rewound,
            "snapped": snapped,
            "welded": welded,
            "steps": int(len(tokens)),
            "candidates": len(decoded),
            "chosen": chosen,
            "candidate_distances": [float(x) for x in scores] if len(decoded) > 1 else None,
            "eos": bool(len(tokens) and tokens[-1, 0] == tokenizer.eos),
            "seconds": float(result["seconds"]),
            "batch_size": int(result["batch_size"]),
            "protocol": self.protocol,
            "sampling": asdict(self.sampling),
            "rewind": self.rewind,
            "refine": self.refine,
            "weld": self.weld,
            "tokenizer": tokenizer.config(),
            "frame": "input",
            "normalization": {"center": list(item.normalization.center), "scale": item.normalization.scale},
            "metrics": self.score(item, vertices, faces) if self.metrics else None,
        }
        if self.preview:
            record["preview"] = str(self.render(item, vertices, faces))
        write_json(json_path, record)
        return record

    def snap(self, item: PredictItem, vertices: np.ndarray, resolution: int) -> tuple[np.ndarray, int]:
        """The vertex refinement (``refine``) of one output in the input's frame."""
        from mwl.voxels import surface_samples

        if item.source_faces is None:
            surface = item.source[:, :3]  # a point cloud: its own points
        else:
            rng = np.random.default_rng(input_seed(self.sampling.seed + 1, item.name))
            surface = surface_samples(item.source, item.source_faces, REFINE_SAMPLES, rng)[:, :3]
        return snap_to_surface(vertices, surface, reach=item.normalization.scale / resolution)

    def score(self, item: PredictItem, vertices: np.ndarray, faces: np.ndarray) -> dict[str, Any]:
        """``mwl.metrics`` of the output against the input surface (NaN with ``ok: false`` on failure).

        ``evaluate_meshes`` also returns the output's mesh-quality figures (``mwl.topology``) and
        its completeness, for a point cloud against the input points themselves."""
        from mwl.metrics import evaluate_meshes, failed_result, protocol_name

        if len(faces) == 0:
            return failed_result(
                protocol_name(self.metrics_preset, "each", self.sampling.seed), "prediction has no faces"
            )
        reference = input_reference(item, self.metrics_preset, self.sampling.seed)
        result = evaluate_meshes(vertices, faces, reference=reference)
        if item.kind in ("points", "record"):
            result["reference"] = f"input points ({len(reference.points)})"
        return result

    def render(self, item: PredictItem, vertices: np.ndarray, faces: np.ndarray) -> Path:
        from mwl.render import render_preview

        reference = (item.source, item.source_faces) if item.source_faces is not None else None
        return render_preview(
            vertices, faces, self.output_dir / f"{item.name}.png", reference=reference, title=item.name
        )

    def on_predict_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        rank = f"rank {trainer.global_rank}: " if trainer.world_size > 1 else ""
        log.warning(
            "%swrote %d meshes to %s, skipped %d bad inputs",
            rank,
            len(self.written),
            self.output_dir,
            len(self.failed),
        )
