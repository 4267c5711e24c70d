"""Join the stats.json and index.json of the parts of a multi-node prepare job (--num-shards).

``mwl-data prepare IN OUT --shard-index i --num-shards n`` writes
``stats.part-0000i-of-0000n.json`` and ``index.part-….json`` beside its shards;
``mwl-data merge-stats OUT`` sums them into ``OUT/stats.json`` and ``OUT/index.json``.
Parts written to other folders can be named explicitly with ``--parts``.
"""

from __future__ import annotations

import argparse
import json
import logging
import re
from pathlib import Path

from data_tools.stats import merge
from mwl.io import write_json
from mwl.schema import INDEX_NAME, STATS_NAME, WIDS_SUFFIX, wids_index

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
