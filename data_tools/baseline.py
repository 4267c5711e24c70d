"""Make baseline meshes from references (QEM decimation or the 7-bit quantisation floor) to evaluate beside mwl.

``mwl-data baseline REF OUT --method qem --faces-ratio 0.5`` decimates every
reference with quadric error metrics (fast-simplification), the classical tool
a user would pick instead of a learned model. ``--method quantize`` normalises,
quantises to ``--resolution`` cells per axis (128 = 7 bit), cleans and
dequantises: the best any 7-bit tokenized model can reach. Outputs keep the
reference's file stem and frame, so ``mwl-data evaluate OUT REF`` pairs them.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from data_tools.evaluate import mesh_files
from mwl.geometry import DEFAULT_RESOLUTION, dequantize, normalize, quantize_mesh
from mwl.io import load_mesh, save_mesh

METHODS = ("qem", "quantize")


def qem(vertices: np.ndarray, faces: np.ndarray, faces_ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """Quadric decimation to about ``faces_ratio`` of the face count (fast-simplification)."""
    import fast_simplification

    if not 0 < faces_ratio <= 1:
        raise ValueError(f"faces ratio must lie in (0, 1], got {faces_ratio}")
    if faces_ratio == 1:
        return vertices, faces
    target = max(1, round(faces_ratio * len(faces)))
    out_vertices, out_faces = fast_simplification.simplify(vertices, faces, target_count=target)
    return np.asarray(out_vertices, dtype=np.float64), np.asarray(out_faces, dtype=np.int64)


def quantization_floor(
    vertices: np.ndarray, faces: np.ndarray, resolution: int = DEFAULT_RESOLUTION
) -> tuple[np.ndarray, np.ndarray]:
    """The mesh a perfect tokenized model at ``resolution`` would emit, in the input's frame.

    Normalise to the unit cube, quantise + clean + order exactly as the
    tokenizer does (``quantize_mesh``), dequantise to cell centers, map back.
    """
    normalized, transform = normalize(vertices, faces)
    cells, out_faces = quantize_mesh(normalized, faces, resolution, normalized=True)
    return transform.invert(dequantize(cells, resolution)), out_faces


def make_baseline(
    vertices: np.ndarray,
    faces: np.ndarray,
    method: str,
    faces_ratio: float = 0.5,
    resolution: int = DEFAULT_RESOLUTION,
) -> tuple[np.ndarray, np.ndarray]:
    """Dispatch to :func:`qem` or :func:`quantization_floor`."""
    if method == "qem":
        return qem(vertices, faces, faces_ratio)
    if method == "quantize":
        return quantization_floor(vertices, faces, resolution)
    raise ValueError(f"unknown baseline method {method!r}; choose one of {', '.join(METHODS)}")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("ref", type=Path, help="reference mesh file or folder")
    parser.add_argument("out", type=Path, help="output folder (one mesh per reference, same stem)")
    parser.add_argument(
        "--method", choices=METHODS, default="qem", help="qem decimation or the quantisation floor"
    )
    parser.add_argument("--faces-ratio", type=float, default=0.5, help="qem: target share of the faces")
    parser.add_argument("--resolution", type=int, default=DEFAULT_RESOLUTION, help="quantize: cells per axis")
    parser.add_argument("--format", default="obj", help="output file suffix (obj, ply, stl, off, glb)")
    parser.add_argument("--overwrite", action="store_true", help="redo outputs that already exist")


def main(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import track

    console = Console()
    try:
        refs = mesh_files(args.ref)
    except ValueError as error:
        console.print(f"[red]error[/]: {error}")
        return 2
    made, kept, failed = 0, 0, []
    for name, path in track(refs.items(), description=f"baseline {args.method}", transient=True):
        out = args.out / f"{name}.{args.format.lstrip('.')}"
        if out.exists() and not args.overwrite:
            kept += 1
            continue
        try:
            vertices, faces = load_mesh(path)
            save_mesh(out, *make_baseline(vertices, faces, args.method, args.faces_ratio, args.resolution))
            made += 1
        except ValueError as error:
            failed.append((name, str(error)))
    console.print(f"{made} written, {kept} already present, {len(failed)} failed -> {args.out}")
    for name, reason in failed:
        console.print(f"[yellow]skipped[/] {name}: {reason}")
    return 1 if failed and not made and not kept else 0
