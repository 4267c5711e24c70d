"""Join the parts of a multi-node prepare job (--num-shards), removing cross-part duplicates.

``mwl-data prepare IN OUT --shard-index i --num-shards n`` writes
``stats.part-0000i-of-0000n.json`` and ``index.part-….json`` beside its shards;
``mwl-data merge-stats OUT`` sums them into ``OUT/stats.json`` and ``OUT/index.json``.
Parts written to other folders can be named explicitly with ``--parts``.

Each part removes the geometric duplicates among its own sources; two parts can still
both keep one shape. Splits follow the geometry, so such a pair always lies in one split
(never in train and in val), but it would be trained on twice. Merging finds them in the
parts' journals (``.prepare/journal.part-….jsonl`` beside each part's stats) and keeps
the copy of the lowest part: the others' records are removed from their shards (each
rewritten whole, then renamed), their journal entries become ``duplicate`` drops and
their part's stats and index are written again, so a later run of that part (grown
input) resumes from the same state. Merging again changes nothing.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import tarfile
from pathlib import Path

from data_tools.journal import Journal
from data_tools.prepare_worker import duplicate_keys, duplicate_of, mark_dropped
from data_tools.stats import merge, summarize
from mwl.io import write_json
from mwl.schema import (
    INDEX_NAME,
    STATS_NAME,
    WIDS_SUFFIX,
    records_json,
    records_path,
    scan_shard,
    shard_table,
    split_member,
    wids_index,
)

log = logging.getLogger("mwl.merge_stats")
PART = re.compile(r"^stats\.part-(\d+)-of-(\d+)\.json$")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "out", type=Path, help="folder with the parts' stats; stats.json/index.json are written here"
    )
    parser.add_argument(
        "--parts",
        type=Path,
        nargs="*",
        default=None,
        help="stats.part-*.json files (default: all in OUT); index files are found beside them",
    )
    parser.add_argument("--allow-missing", action="store_true", help="merge even when some parts are absent")


def _journal_of(stats_path: Path) -> Path:
    suffix = stats_path.name.removeprefix("stats").removesuffix(".json")
    return stats_path.parent / ".prepare" / f"journal{suffix}.jsonl"


def _rewrite_without(shard: Path, keys: set[str]) -> int:
    """Write ``shard`` again without the records of ``keys`` (temp file + rename, its record
    table first); return how many records it keeps."""
    temp = shard.with_name(f".{shard.name}.tmp")
    with tarfile.open(shard, mode="r:") as source, open(temp, "wb") as handle:
        with tarfile.open(fileobj=handle, mode="w|") as target:
            for member in source:
                parts = split_member(member.name)
                if parts is None or parts[0] not in keys:
                    target.addfile(member, source.extractfile(member))
        handle.flush()
        os.fsync(handle.fileno())
    table = scan_shard(temp)
    write_json(records_path(shard), records_json(table, temp))
    os.replace(temp, shard)
    return len(table.keys)


def _remove_cross_part_duplicates(paths: list[Path]) -> None:
    """Keep each geometry in its lowest part only: see the module docstring."""
    first: dict[tuple[str, str], str] = {}  # (kind, hash) -> the source that keeps it
    for path in paths:
        journal = Journal(_journal_of(path))
        if not journal.path.exists():
            log.warning("%s: no journal beside it, so its duplicates of other parts stay", path)
            continue
        entries = journal.entries()
        doomed = set()
        for entry in entries:
            kept = duplicate_of(entry, first)
            if entry["status"] != "ok":
                continue
            if kept is None:
                first.update(duplicate_keys([entry]))
                continue
            doomed.update(sample["key"] for sample in entry["samples"])
            mark_dropped(entry, "duplicate", f"{entry['source']}: same geometry as {kept} (another part)")
            entry["duplicate_of"] = kept
        if not doomed:
            continue
        index_path = path.with_name(path.name.replace("stats.", "index.", 1))
        index = json.loads(index_path.read_text())
        for shards in index.values():
            for name in shards:
                if doomed & set(shard_table(path.parent / name).keys):
                    shards[name] = _rewrite_without(path.parent / name, doomed)
        journal.rewrite(entries)
        journal.close()
        stats = json.loads(path.read_text())
        removed = stats.get("removed_sources", [])
        stats.update(summarize(entries, removed=removed), shards={s: len(v) for s, v in index.items()})
        write_json(index_path, index)
        write_json(path, stats)
        log.info("%s: removed %d records of shapes another part holds", path.name, len(doomed))


def main(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    paths = sorted(args.parts) if args.parts else sorted(p for p in args.out.glob("stats.part-*.json"))
    paths = [p for p in paths if PART.match(p.name)]
    if not paths:
        log.error("no stats.part-*.json files in %s", args.out)
        return 1
    expected = {int(PART.match(p.name).group(2)) for p in paths}
    found = {int(PART.match(p.name).group(1)) for p in paths}
    if len(expected) > 1:
        log.error("parts of different jobs: num-shards %s", sorted(expected))
        return 1
    missing = sorted(set(range(expected.pop())) - found)
    if missing and not args.allow_missing:
        log.error("parts %s are missing (run them, or pass --allow-missing)", missing)
        return 1
    _remove_cross_part_duplicates(paths)
    parts = [json.loads(p.read_text()) for p in paths]
    try:
        merged = merge(parts)
    except ValueError as error:
        log.error("%s", error)
        return 1
    index: dict[str, dict[str, int]] = {"train": {}, "val": {}}
    for path in paths:
        part_index = json.loads(path.with_name(path.name.replace("stats.", "index.", 1)).read_text())
        for split, shards in part_index.items():
            index.setdefault(split, {}).update(shards)
    index = {split: dict(sorted(shards.items())) for split, shards in index.items()}
    merged["missing_parts"] = missing
    write_json(args.out / STATS_NAME, merged)
    write_json(args.out / INDEX_NAME, index)
    for split, shards in index.items():
        write_json(args.out / f"{split}{WIDS_SUFFIX}", wids_index(split, shards, args.out))
    log.info(
        "merged %d parts: %d samples (%d train, %d val) in %d shards",
        len(parts),
        merged["samples"]["total"],
        merged["samples"]["train"],
        merged["samples"]["val"],
        sum(len(v) for v in index.values()),
    )
    return 0
