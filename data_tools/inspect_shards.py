"""Show a prepared dataset in the terminal: totals, drop reasons, histograms, one sample's arrays.

``mwl-data inspect OUT`` reads ``OUT/stats.json`` and ``OUT/index.json``
(``--sample`` also opens the first record of the first shard and checks its
keys and dtypes against the shard format of docs/data.md). Use ``--json`` for a machine-readable summary.
"""

from __future__ import annotations

import argparse
import io
import json
import tarfile
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from mwl.schema import (
    DTYPES,
    FIELDS,
    INDEX_NAME,
    SPLITS,
    STATS_NAME,
    file_sha256,
    member_crc32,
    read_records,
    records_path,
    split_member,
)

if TYPE_CHECKING:
    from rich.console import Console


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out", type=Path, help="a prepare output folder (with stats.json and index.json)")
    parser.add_argument("--sample", action="store_true", help="also open and check the first record")
    parser.add_argument("--failures", type=int, default=10, help="list this many dropped files (default 10)")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON instead of tables")
    parser.add_argument(
        "--verify",
        action="store_true",
        help="check every shard against the size and sha256 its record table holds (exit 1 on a mismatch)",
    )


def verify(out: Path, index: dict) -> list[str]:
    """Problems found checking each shard of ``index`` against its ``.records.json`` (empty: all good)."""
    from rich.progress import track

    problems = []
    shards = [out / name for split in SPLITS for name in index.get(split, {})]
    for shard in track(shards, description="verify", transient=True):
        if not shard.is_file():
            problems.append(f"{shard}: missing")
            continue
        try:
            table = json.loads(records_path(shard).read_text())
        except (OSError, ValueError):
            problems.append(f"{shard}: no readable record table {records_path(shard).name}")
            continue
        if table.get("bytes") != shard.stat().st_size:
            problems.append(
                f"{shard}: {shard.stat().st_size} bytes, the record table says {table.get('bytes')}"
            )
        elif table.get("sha256") != file_sha256(shard):
            problems.append(f"{shard}: sha256 differs from the one recorded at prepare time{_damaged(shard)}")
    return problems


def _damaged(shard: Path) -> str:
    """Which records of ``shard`` fail their CRC-32 (what training leaves out), as text."""
    recorded = read_records(shard)
    if recorded is None or recorded.crc32 is None:
        return ""
    now = member_crc32(recorded, shard)
    rows = np.flatnonzero((now != recorded.crc32).any(axis=1))
    if not len(rows):
        return " (every record's arrays pass their CRC-32: the damage lies in tar headers or meta.json)"
    names = ", ".join(recorded.keys[row] for row in rows[:10])
    return f"; records failing their CRC-32 (training leaves them out): {names}" + (
        " …" if len(rows) > 10 else ""
    )


def first_record(shard: Path) -> dict[str, object]:
    """The first record of a shard, decoded (npy with allow_pickle=False, json)."""
    record: dict[str, object] = {}
    with tarfile.open(shard) as tar:
        for member in tar:
            parts = split_member(member.name)
            if parts is None:
                continue
            key, ext = parts
            if record and key != record["__key__"]:
                break
            record["__key__"] = key
            data = tar.extractfile(member).read()
            record[ext] = (
                np.load(io.BytesIO(data), allow_pickle=False) if ext.endswith("npy") else json.loads(data)
            )
    return record


def _bar(count: int, peak: int, width: int = 40) -> str:
    return "█" * round(width * count / peak) if peak else ""


def _print_summary(console: Console, out: Path, stats: dict, index: dict) -> None:
    """The totals table: sources, samples, shards, faces and tokens, tokenizer, quality counts."""
    from rich.table import Table

    table = Table(title=f"{out}", show_header=False)
    sources, samples, totals = stats["sources"], stats["samples"], stats["totals"]
    rows = [
        ("sources", f"{sources['total']} ({sources['kept']} kept, {sources['dropped']} dropped)"),
        ("samples", f"{samples['total']} ({samples['train']} train, {samples['val']} val)"),
        ("shards", ", ".join(f"{len(index.get(s, {}))} {s}" for s in ("train", "val"))),
        ("faces / tokens", f"{totals['faces']:,} / {totals['tokens']:,}"),
        ("compression ratio", f"{totals['compression_ratio']:.4f}" if totals["compression_ratio"] else "-"),
        ("tokenizer", json.dumps(stats["tokenizer"])),
    ]
    rows += [(f"quality: {k}", str(v)) for k, v in stats["quality"].items()]
    for name, value in rows:
        table.add_row(name, value)
    console.print(table)


def _print_drops(console: Console, stats: dict) -> None:
    """One table of reasons per kind of drop (whole sources, single copies), most frequent first."""
    from rich.table import Table

    for title, reasons in (
        ("dropped sources", stats["sources"]["dropped_by_reason"]),
        ("dropped copies", stats["samples"]["dropped_by_reason"]),
    ):
        if reasons:
            drops = Table(title=title)
            drops.add_column("reason")
            drops.add_column("count", justify="right")
            for reason, count in sorted(reasons.items(), key=lambda item: -item[1]):
                drops.add_row(reason, str(count))
            console.print(drops)


def _print_histograms(console: Console, stats: dict) -> None:
    """A bar chart per histogram of ``stats.json``, from its first to its last non-empty bin."""
    from rich.table import Table

    for name, hist in stats["histograms"].items():
        counts, edges = hist["counts"], hist["edges"]
        nonzero = [i for i, c in enumerate(counts) if c]
        if not nonzero:
            continue
        chart = Table(title=f"{name} per sample")
        chart.add_column("bin")
        chart.add_column("count", justify="right")
        chart.add_column("")
        for i in range(nonzero[0], nonzero[-1] + 1):
            label = f"{edges[i]}–{edges[i + 1]}" if i + 1 < len(edges) else f">= {edges[i]}"
            chart.add_row(label, str(counts[i]), _bar(counts[i], max(counts)))
        console.print(chart)


def _print_record_check(console: Console, record: dict[str, object]) -> None:
    """Each shard field of ``record`` against the dtypes the shard format allows, and its meta.json."""
    from rich.table import Table

    check = Table(title=f"first record {record['__key__']}")
    for column in ("key", "dtype", "shape", "ok"):
        check.add_column(column)
    for key, dtypes in ((f, DTYPES[f]) for f in FIELDS):
        value = record.get(key)
        ok = value is not None and str(value.dtype) in dtypes
        check.add_row(
            key, str(getattr(value, "dtype", "-")), str(getattr(value, "shape", "-")), "✓" if ok else "✗"
        )
    check.add_row(
        "meta.json",
        "json",
        str(len(record.get("meta.json", {}))) + " keys",
        "✓" if "meta.json" in record else "✗",
    )
    console.print(check)


def main(args: argparse.Namespace) -> int:
    from rich.console import Console

    console = Console()
    stats_path, index_path = args.out / STATS_NAME, args.out / INDEX_NAME
    if not stats_path.exists():
        console.print(
            f"[red]{stats_path} not found (run `mwl-data prepare`, or `merge-stats` for multi-part jobs)"
        )
        return 1
    stats = json.loads(stats_path.read_text())
    index = json.loads(index_path.read_text()) if index_path.exists() else {}
    if args.verify:
        problems = verify(args.out, index)
        for problem in problems:
            console.print(f"[red]{problem}")
        count = sum(len(index.get(split, {})) for split in SPLITS)
        console.print(f"verified {count} shards: " + (f"{len(problems)} bad" if problems else "all intact"))
        if problems:
            return 1
    record = None
    if args.sample:
        shards = [args.out / name for split in ("train", "val") for name in index.get(split, {})]
        record = first_record(shards[0]) if shards else None
    if args.json:
        summary = {k: stats[k] for k in ("sources", "samples", "totals", "quality", "tokenizer", "shards")}
        if record is not None:
            summary["sample"] = {
                k: [str(v.dtype), list(v.shape)] for k, v in record.items() if hasattr(v, "dtype")
            }
        print(json.dumps(summary, indent=1))
        return 0
    _print_summary(console, args.out, stats, index)
    _print_drops(console, stats)
    _print_histograms(console, stats)
    for failure in stats["failures"][: args.failures]:
        line = f"{failure['source']}: {failure['reason']} ({failure['message']})"
        # a file name that is not UTF-8 (POSIX allows any bytes) is shown with its bad bytes replaced
        console.print(
            "[yellow]dropped[/] " + line.encode("utf-8", "surrogateescape").decode("utf-8", "replace")
        )
    if record is not None:
        _print_record_check(console, record)
    return 0
