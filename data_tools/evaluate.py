"""Score predicted meshes against references (CD, HD, NC, |NC|) under the mwl-eval-v1 protocol.

Every row also carries completeness and the reference-free mesh-quality figures of
the prediction (``mwl.topology``: boundary and non-manifold edge ratios, watertight,
vertices per face, sliver share, components); ``mean``/``median`` cover them too, so
the mean of ``watertight`` is the watertight share of the successful predictions.

``mwl-data evaluate PRED REF`` pairs files by stem (``PRED/chair.obj`` with
``REF/chair.ply``; PRED and REF may also be single files), prints a table and
optionally writes JSON. A reference without a prediction, or with an empty or
unreadable one, is a failure: it is listed with ``ok: false`` and lowers the
success rate; the means are taken over the successful meshes only. References
that cannot be read are skipped and listed under ``bad_references``.
"""

from __future__ import annotations

import argparse
import json
import math
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from mwl.io import MESH_SUFFIXES, load_mesh
from mwl.metrics import NORMALIZE_MODES, PRESETS, RESULT_KEYS, evaluate_meshes, failed_result, protocol_name
from mwl.metrics import protocol_description as describe

SUMMARY_KEYS = ("cd", "hd", "nc", "abs_nc")
FAILURE_RULE = "failures (missing, empty or unscorable predictions) are excluded from mean/median and counted in success_rate"


def mesh_files(path: Path) -> dict[str, Path]:
    """Mesh files of a folder (or one file) by stem; ValueError when a stem appears twice."""
    path = Path(path)
    if path.is_file():
        return {path.stem: path}
    if not path.is_dir():
        raise ValueError(f"{path}: no such file or folder")
    found: dict[str, Path] = {}
    for file in sorted(path.iterdir()):
        if file.is_file() and file.suffix.lower() in MESH_SUFFIXES:
            if file.stem in found:
                raise ValueError(
                    f"{path}: two meshes share the name {file.stem!r} ({found[file.stem].name}, {file.name})"
                )
            found[file.stem] = file
    return found


def pair_files(pred: Path, ref: Path) -> tuple[list[tuple[str, Path | None, Path]], list[str]]:
    """(name, prediction or None, reference) per reference, plus predictions without a reference."""
    preds, refs = mesh_files(pred), mesh_files(ref)
    if Path(pred).is_file() and Path(ref).is_file():
        preds = {Path(ref).stem: Path(pred)}  # two single files are a pair whatever their names
    pairs = [(name, preds.get(name), path) for name, path in refs.items()]
    return pairs, sorted(set(preds) - set(refs))


def evaluate_pair(name: str, pred: Path | None, ref: Path, preset: str, normalize: str, seed: int) -> dict:
    """One per-mesh row; a bad reference gives ``{"name", "bad_reference": reason}``."""
    try:
        ref_vertices, ref_faces = load_mesh(ref)
    except (ValueError, OSError) as error:
        return {"name": name, "bad_reference": str(error)}
    row: dict = {"name": name, "prediction": str(pred) if pred else None, "reference": str(ref)}
    row["ref_faces"] = len(ref_faces)
    protocol = protocol_name(preset, normalize, seed)
    if pred is None:
        return {**row, "pred_faces": 0, **failed_result(protocol, "missing prediction")}
    try:
        pred_vertices, pred_faces = load_mesh(pred)
    except (ValueError, OSError) as error:
        return {**row, "pred_faces": 0, **failed_result(protocol, f"prediction: {error}")}
    try:
        result = evaluate_meshes(pred_vertices, pred_faces, ref_vertices, ref_faces, preset, seed, normalize)
    except ValueError as error:
        return {"name": name, "bad_reference": str(error)}
    return {**row, "pred_faces": len(pred_faces), **result}


def summarize(rows: list[dict], preset: str, normalize: str, seed: int) -> dict:
    """The JSON report: protocol, means/medians over successful meshes, success rate, rows."""
    scored = [row for row in rows if "bad_reference" not in row]
    ok = [row for row in scored if row["ok"]]

    def stat(fn, key):
        return float(fn([row[key] for row in ok])) if ok else float("nan")

    return {
        "protocol": protocol_name(preset, normalize, seed),
        "protocol_details": describe(preset, normalize, seed),
        "n": len(scored),
        "n_ok": len(ok),
        "success_rate": len(ok) / len(scored) if scored else float("nan"),
        "failures": FAILURE_RULE,
        "mean": {key: stat(np.mean, key) for key in RESULT_KEYS},
        "median": {key: stat(np.median, key) for key in RESULT_KEYS},
        "per_mesh": [{k: v for k, v in row.items() if k != "protocol"} for row in scored],
        "bad_references": [row for row in rows if "bad_reference" in row],
    }


def _json_ready(value):
    """NaN -> null, so the file is strict JSON."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_ready(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_json_ready(v) for v in value]
    return value


def print_report(report: dict, unmatched: list[str]) -> None:
    from rich.console import Console
    from rich.table import Table

    def fmt(x: float, digits: int = 4) -> str:
        return "—" if x is None or not math.isfinite(x) else f"{x:.{digits}f}"

    def yes_no(x: float) -> str:
        return "—" if x is None or not math.isfinite(x) else ("yes" if x else "no")

    table = Table(
        title=f"protocol {report['protocol']}  (CD shown x10)",
        caption="bnd: boundary-edge ratio, wt: watertight (mean: the share), v/f: vertices per face,"
        " compl: completeness",
    )
    columns = ("mesh", "faces pred/ref", "CD×10", "HD", "NC", "|NC|", "bnd", "wt", "v/f", "compl", "status")
    for column in columns:
        left = column in ("mesh", "status")
        table.add_column(column, justify="left" if left else "right", overflow="fold", no_wrap=not left)
    for row in report["per_mesh"]:
        status = "[green]ok[/]" if row["ok"] else f"[red]{row['error']}[/]"
        faces = f"{row['pred_faces']}/{row['ref_faces']}"
        table.add_row(
            row["name"],
            faces,
            fmt(10 * row["cd"]),
            fmt(row["hd"]),
            fmt(row["nc"]),
            fmt(row["abs_nc"]),
            fmt(row["boundary_edge_ratio"], 3),
            yes_no(row["watertight"]),
            fmt(row["vertices_per_face"], 2),
            fmt(row["completeness"], 3),
            status,
        )
    mean = report["mean"]
    table.add_section()
    table.add_row(
        f"mean of {report['n_ok']}",
        "",
        fmt(10 * mean["cd"]),
        fmt(mean["hd"]),
        fmt(mean["nc"]),
        fmt(mean["abs_nc"]),
        fmt(mean["boundary_edge_ratio"], 3),
        fmt(mean["watertight"], 2),  # the watertight share
        fmt(mean["vertices_per_face"], 2),
        fmt(mean["completeness"], 3),
        "",
    )
    console = Console()
    console.print(table)
    console.print(
        f"success rate {report['n_ok']}/{report['n']} = {fmt(report['success_rate'], 3)}; {FAILURE_RULE}"
    )
    for bad in report["bad_references"]:
        console.print(f"[yellow]skipped reference[/] {bad['name']}: {bad['bad_reference']}")
    if unmatched:
        console.print(
            f"[yellow]{len(unmatched)} predictions have no reference[/]: {', '.join(unmatched[:10])}"
        )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("pred", type=Path, help="predicted mesh file or folder")
    parser.add_argument("ref", type=Path, help="reference mesh file or folder (pairs by file stem)")
    parser.add_argument(
        "--preset", choices=PRESETS, default="default", help="samples per mesh: default 100K, 10k, bpt 1,024"
    )
    parser.add_argument(
        "--normalize",
        choices=NORMALIZE_MODES,
        default="each",
        help="each: every mesh in its own box (protocol default); reference: the reference's box for both",
    )
    parser.add_argument("--seed", type=int, default=0, help="sampling seed (part of the protocol name)")
    parser.add_argument("--json", type=Path, default=None, help="write the report as JSON here")
    parser.add_argument("--workers", type=int, default=1, help="processes scoring pairs in parallel")


def main(args: argparse.Namespace) -> int:
    from rich.progress import track

    try:
        pairs, unmatched = pair_files(args.pred, args.ref)
    except ValueError as error:
        print(f"error: {error}")
        return 2
    if not pairs:
        print(f"error: no reference meshes ({', '.join(MESH_SUFFIXES)}) in {args.ref}")
        return 2
    jobs = [(name, pred, ref, args.preset, args.normalize, args.seed) for name, pred, ref in pairs]
    if args.workers > 1:
        with ProcessPoolExecutor(args.workers) as pool:
            futures = [pool.submit(evaluate_pair, *job) for job in jobs]
            rows = [f.result() for f in track(futures, description="evaluating", transient=True)]
    else:
        rows = [evaluate_pair(*job) for job in track(jobs, description="evaluating", transient=True)]
    report = summarize(rows, args.preset, args.normalize, args.seed)
    report["unmatched_predictions"] = unmatched
    print_report(report, unmatched)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(_json_ready(report), indent=2))
    return 0 if report["n"] else 1
