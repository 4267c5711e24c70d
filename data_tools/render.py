"""Draw meshes into a PNG contact sheet (shaded + wireframe, several views), references beside predictions.

``mwl-data render MESH... --out sheet.png`` draws one row per mesh (files or
folders), each from every view. With ``--reference`` (files in the same order,
or one folder whose files are paired by stem) every row shows the reference
first, then the prediction. Headless (matplotlib Agg); unreadable meshes are
skipped and reported.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from data_tools.evaluate import mesh_files
from mwl.io import load_mesh


def parse_view(text: str) -> tuple[float, float]:
    """``"35,20"`` -> (azimuth 35°, elevation 20°)."""
    try:
        azimuth, elevation = (float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"a view is AZIMUTH,ELEVATION in degrees, got {text!r}") from None
    return azimuth, elevation


def expand(paths: list[Path]) -> list[Path]:
    """Files as given, folders replaced by their mesh files (sorted by stem)."""
    out: list[Path] = []
    for path in paths:
        out.extend(mesh_files(path).values() if path.is_dir() else [path])
    return out


def pair_references(meshes: list[Path], references: list[Path]) -> list[Path | None]:
    """The reference of each mesh: by stem from one folder, else by position."""
    if len(references) == 1 and references[0].is_dir():
        by_stem = mesh_files(references[0])
        return [by_stem.get(mesh.stem) for mesh in meshes]
    if len(references) != len(meshes):
        raise ValueError(
            f"{len(meshes)} meshes but {len(references)} references; give as many, or one folder"
        )
    return list(references)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("meshes", type=Path, nargs="+", help="mesh files or folders, one row each")
    parser.add_argument("--out", type=Path, required=True, help="PNG to write")
    parser.add_argument(
        "--reference", type=Path, nargs="+", default=None, help="reference files (same order) or one folder"
    )
    parser.add_argument(
        "--view", type=parse_view, action="append", default=None, help="AZIMUTH,ELEVATION (repeatable)"
    )
    parser.add_argument("--cell-size", type=int, default=256, help="pixels per view panel (square)")
    parser.add_argument("--title", default=None, help="text above the sheet")
    parser.add_argument("--no-wireframe", action="store_true", help="shaded surface only")


def main(args: argparse.Namespace) -> int:
    from rich.console import Console

    from mwl.render import DEFAULT_VIEWS, PRED_COLOR, REF_COLOR, Panel, render_sheet

    console = Console()
    try:
        meshes = expand(args.meshes)
        references = pair_references(meshes, args.reference) if args.reference else [None] * len(meshes)
    except ValueError as error:
        console.print(f"[red]error[/]: {error}")
        return 2
    rows = []
    for mesh, reference in zip(meshes, references, strict=True):
        try:
            vertices, faces = load_mesh(mesh)
            row = [Panel(f"{mesh.stem} ({len(faces)} faces)", vertices, faces, PRED_COLOR)]
            if reference is not None:
                vertices, faces = load_mesh(reference)
                row.insert(0, Panel(f"reference ({len(faces)} faces)", vertices, faces, REF_COLOR))
        except ValueError as error:
            console.print(f"[yellow]skipped[/] {mesh}: {error}")
            continue
        rows.append(row)
    if not rows:
        console.print("[red]error[/]: nothing to draw")
        return 1
    path = render_sheet(
        rows, args.out, args.view or DEFAULT_VIEWS, args.cell_size, args.title, not args.no_wireframe
    )
    console.print(f"{len(rows)} rows -> {path}")
    return 0
