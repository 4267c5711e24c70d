"""Preprocess raw meshes (a folder or a list file) into webdataset shards for training.

Pipeline per source file (docs/data.md): load (scenes flattened) -> clean ->
normalise -> optional manifold3d repair -> optional decimation -> K augmented
copies (rotation + anisotropic scale, re-normalised) -> quantise + clean ->
face filter -> tokenize -> voxelize -> sample points -> ``train``/``val`` shards.

Reliability: a bad file is skipped with its reason (``stats.json`` and one log
line). Every source gets a journal line in ``OUT/.prepare/`` before its records
are written, shards are written under a temporary name and renamed when full,
and all randomness comes from per-source seeds (``--seed`` + file hash), so
re-running an interrupted command resumes where it stopped and produces
byte-identical shards, ``index.json`` and ``stats.json``.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from collections import Counter, deque
from dataclasses import dataclass
from pathlib import Path

from data_tools import stats as stats_lib
from data_tools.journal import Journal, resume_point
from data_tools.prepare_worker import (
    duplicate_keys,
    duplicate_of,
    init_worker,
    mark_dropped,
    new_entry,
    safe_process,
)
from data_tools.shards import ShardWriter, finished_shards, remove_shards, remove_temporaries
from data_tools.sources import Source, list_sources, part_of
from mwl.augment import ROTATIONS
from mwl.io import atomic_write, write_json
from mwl.schema import SPLITS, WIDS_SUFFIX, records_path, wids_index
from mwl.tokenizer.meshweaver import TRAVERSALS

log = logging.getLogger("mwl.prepare")

# Arguments that do not change the content (left out of stats.json and the resume signature).
RUNTIME_ONLY = {"workers", "timeout", "quiet", "overwrite", "entry", "command", "out"}


# ----------------------------------------------------------------------------- command


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "input",
        type=Path,
        help="folder of meshes (searched recursively), a file listing paths, or a CSV/JSONL manifest "
        "(path, optional up_axis, split, weight, tags per row; docs/data.md)",
    )
    parser.add_argument("out", type=Path, help="output folder for shards, stats.json and index.json")
    group = parser.add_argument_group("filtering and repair")
    group.add_argument(
        "--min-faces", type=int, default=1000, help="drop copies with fewer faces after quantising"
    )
    group.add_argument(
        "--max-faces", type=int, default=16000, help="drop copies with more faces after quantising"
    )
    group.add_argument(
        "--decimate-above",
        type=int,
        default=None,
        metavar="F",
        help="simplify sources with more than F faces to about F (fast-simplification) "
        "instead of dropping them (off by default)",
    )
    group.add_argument(
        "--repair",
        action="store_true",
        help="union overlapping closed parts with manifold3d (removes hidden interior faces)",
    )
    group.add_argument("--max-file-mb", type=float, default=512.0, help="skip larger files (default 512)")
    group.add_argument("--max-input-faces", type=int, default=5_000_000, help="skip files with more faces")
    group = parser.add_argument_group("augmentation")
    group.add_argument("--augment", type=int, default=1, metavar="K", help="copies per source (default 1)")
    group.add_argument(
        "--keep-original",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="copy 0 is the source unaugmented (default on)",
    )
    group.add_argument(
        "--rotation", choices=ROTATIONS, default="up", help="random rotation of augmented copies"
    )
    group.add_argument(
        "--up-axis",
        choices=("x", "y", "z"),
        default="y",
        help="the sources' up axis (a manifest row may give its own): turned to +Y in the shards, "
        "and --rotation up turns about it (default y)",
    )
    group.add_argument(
        "--scale-min", type=float, default=0.75, help="per-axis scale range of augmented copies"
    )
    group.add_argument("--scale-max", type=float, default=1.25)
    group = parser.add_argument_group("sample content")
    group.add_argument("--tokenizer-partition", default="16,8", help="space partition, e.g. 16,8 or 8,4,4")
    group.add_argument(
        "--center-vocab", action="store_true", help="center-vocabulary token form instead of BOS rows"
    )
    group.add_argument(
        "--traversal",
        choices=TRAVERSALS,
        default="mwl",
        help="tokenizer traversal: the improved rules (default) or the paper's plain rule",
    )
    group.add_argument("--points", type=int, default=8192, help="surface points per sample (default 8192)")
    group.add_argument(
        "--store-mesh",
        action="store_true",
        help="also store each copy's normalised mesh (mesh_vertices.npy, mesh_faces.npy): needed for "
        "online augmentation while training (--data.augment_rotation / --data.augment_scale)",
    )
    group = parser.add_argument_group("output and execution")
    group.add_argument("--val-fraction", type=float, default=0.02, help="fraction of sources for validation")
    group.add_argument(
        "--samples-per-shard", type=int, default=1000, help="records per shard (last one fewer)"
    )
    group.add_argument(
        "--seed", type=int, default=0, help="augmentation/sampling seed (with each file's hash)"
    )
    group.add_argument(
        "--workers",
        type=int,
        default=1,
        help="worker processes (default 1; 0 = in this process, for debugging)",
    )
    group.add_argument(
        "--timeout", type=float, default=600.0, help="seconds per file before it is dropped (default 600)"
    )
    group.add_argument("--shard-index", type=int, default=0, help="this part of a multi-node job (0-based)")
    group.add_argument(
        "--num-shards", type=int, default=1, help="parts of a multi-node job (SLURM array size)"
    )
    group.add_argument(
        "--overwrite", action="store_true", help="discard an earlier run in OUT with other settings"
    )
    group.add_argument("--quiet", action="store_true", help="no progress bar")


def _part_suffix(args: argparse.Namespace) -> str:
    return "" if args.num_shards == 1 else f".part-{args.shard_index:05d}-of-{args.num_shards:05d}"


def _config(args: argparse.Namespace) -> dict:
    from mwl import __version__
    from mwl.tokenizer import MeshTokenizer

    partition = tuple(int(d) for d in str(args.tokenizer_partition).split(","))
    tokenizer = MeshTokenizer(partition, center_vocab=args.center_vocab, traversal=args.traversal)
    return {
        "tokenizer": tokenizer.config(),
        "version": __version__,
        "seed": args.seed,
        "augment": args.augment,
        "keep_original": args.keep_original,
        "rotation": args.rotation,
        "up_axis": args.up_axis,
        "scale_min": args.scale_min,
        "scale_max": args.scale_max,
        "min_faces": args.min_faces,
        "max_faces": args.max_faces,
        "decimate_above": args.decimate_above,
        "repair": args.repair,
        "points": args.points,
        "store_mesh": args.store_mesh,
        "val_fraction": args.val_fraction,
        "max_file_bytes": int(args.max_file_mb * 2**20),
        "max_input_faces": args.max_input_faces,
    }


def _arguments(args: argparse.Namespace) -> dict:
    return {
        k: (str(v) if isinstance(v, Path) else v)
        for k, v in sorted(vars(args).items())
        if k not in RUNTIME_ONLY
    }


def _check_args(args: argparse.Namespace) -> None:
    if not 0 <= args.shard_index < args.num_shards:
        raise ValueError(f"--shard-index {args.shard_index} must lie in [0, --num-shards {args.num_shards})")
    if args.augment < 1 or args.samples_per_shard < 1 or args.workers < 0 or args.points < 1:
        raise ValueError("--augment, --samples-per-shard and --points must be >= 1, --workers >= 0")
    if not 0 <= args.val_fraction <= 1:
        raise ValueError("--val-fraction must lie in [0, 1]")
    if not 0 < args.scale_min <= args.scale_max:
        raise ValueError("need 0 < --scale-min <= --scale-max")


def _results(sources: list[Source], first: int, workers: int, config: dict, timeout: float):
    """(entry, records, timings) per source from ``first`` on, in order, with a bounded look-ahead.

    ``workers == 0`` runs in this process (for debugging). Otherwise each file is
    handled in a worker process, so a crash or an out-of-memory kill on one file
    costs that file only: it is dropped with reason ``timeout`` after ``timeout``
    seconds, like a file that takes too long, and the pool replaces the worker.
    """
    if workers == 0:
        init_worker(config)
        for index in range(first, len(sources)):
            yield safe_process(index, sources[index])
        return
    import multiprocessing

    window = 4 * workers  # bounded memory: at most this many finished-but-unwritten sources
    with multiprocessing.get_context("fork").Pool(
        workers, init_worker, (config,), maxtasksperchild=200
    ) as pool:
        pending: deque = deque()
        index = first
        while index < len(sources) or pending:
            while index < len(sources) and len(pending) < window:
                pending.append((index, pool.apply_async(safe_process, (index, sources[index]))))
                index += 1
            position, result = pending.popleft()
            try:
                yield result.get(timeout=timeout)
            except multiprocessing.TimeoutError:
                entry = new_entry(position, sources[position])
                message = (
                    f"no result after {timeout:g} s (worker crashed, was killed, or the file is too slow)"
                )
                yield mark_dropped(entry, "timeout", message), [], {}


def _progress(quiet: bool):
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    return Progress(
        TextColumn("[bold]prepare"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[rate]}"),
        TimeElapsedColumn(),
        TextColumn("ETA"),
        TimeRemainingColumn(),
        disable=quiet,
        transient=False,
    )


# Settings added after the first release, with the value that reproduces what earlier versions
# did: a run in OUT that predates them still resumes when they keep that value.
LATER_SETTINGS = {"store_mesh": False, "traversal": "mwl"}


def _comparable(signature: dict) -> dict:
    """``signature`` without the later settings that hold their backward-compatible value."""
    out = dict(signature)
    for part in ("arguments", "config"):
        settings = dict(out.get(part, {}))
        for key, value in LATER_SETTINGS.items():
            if settings.get(key, value) == value:
                settings.pop(key, None)
        out[part] = settings
    return out


def _order_path(state: Path, suffix: str) -> Path:
    return state / f"sources{suffix}.jsonl"


def _read_order(path: Path) -> list[Source]:
    """The processing order an earlier run of this OUT wrote (empty when there is none)."""
    if not path.exists():
        return []
    rows = [json.loads(line) for line in path.read_text().splitlines()]
    return [Source.from_options(row["path"], row.get("options", {})) for row in rows]


def _write_order(path: Path, order: list[Source]) -> None:
    with atomic_write(path, "w") as handle:
        for source in order:
            row = (
                {"path": source.path, "options": source.options()}
                if source.options()
                else {"path": source.path}
            )
            handle.write(json.dumps(row, sort_keys=True) + "\n")


def _trim_to_stream(
    entries: list[dict], done: dict[str, dict[str, int]], out: Path
) -> tuple[list[dict], dict[str, dict[str, int]]]:
    """Cut the journal back, and drop trailing finished shards, until every finished record
    belongs to a kept entry: needed when a source that is not kept (so would be processed
    again) has left the input, which changes the stream of records the shards were cut from."""
    while True:
        entries = entries[: resume_point(entries, {s: sum(done[s].values()) for s in SPLITS})]
        kept = {
            s: sum(len(e["samples"]) for e in entries if e["status"] == "ok" and e["split"] == s)
            for s in SPLITS
        }
        over = [s for s in SPLITS if kept[s] < sum(done[s].values())]
        if not over:
            return entries, done
        for split in over:
            name = list(done[split])[-1]
            (out / name).unlink()
            records_path(out / name).unlink(missing_ok=True)
            done[split] = dict(list(done[split].items())[:-1])


def _open_run(args: argparse.Namespace, current: list[Source], config: dict) -> Run | None:
    """Start, resume or grow the run in OUT; None if refused (a run with other settings).

    The processing order is the earlier run's (``.prepare/sources.jsonl``), then the
    sources new to the input, sorted: a plain re-run resumes where it stopped and gives
    the same bytes; a grown input processes only its new sources, whose records go to
    new shards, so the old ones keep their keys, splits and shards. Sources of the
    earlier run that left the input keep their records and are reported. A source is
    its path and its manifest options: a row whose options change counts as a new source
    (and its old records as a removed one).
    """
    out, state, suffix = args.out, args.out / ".prepare", _part_suffix(args)
    state.mkdir(parents=True, exist_ok=True)
    parts = (args.shard_index, args.num_shards)
    signature = {"arguments": _arguments(args), "config": config}
    signature_path = state / f"signature{suffix}.json"
    order_path = _order_path(state, suffix)
    journal = Journal(state / f"journal{suffix}.jsonl")
    if signature_path.exists() and _comparable(json.loads(signature_path.read_text())) != _comparable(
        signature
    ):
        if not args.overwrite:
            log.error(
                "%s holds a run with other settings (or of an earlier mwl); use --overwrite or another OUT",
                out,
            )
            return None
        remove_shards(out, *parts)
        journal.path.unlink(missing_ok=True)
        order_path.unlink(missing_ok=True)
    write_json(signature_path, signature)
    remove_temporaries(out, *parts)

    previous = _read_order(order_path)
    done = {s: finished_shards(out, s, *parts) for s in SPLITS}
    entries = journal.read(previous)
    present = set(current)
    if any(source not in present for source in previous[len(entries) :]):
        entries, done = _trim_to_stream(entries, done, out)
    else:
        entries = entries[: resume_point(entries, {s: sum(done[s].values()) for s in SPLITS})]
    kept = previous[: len(entries)]
    planned = [source for source in previous[len(entries) :] if source in present]
    known = set(kept) | set(planned)
    order = kept + planned + [source for source in current if source not in known]
    removed = [source.path for source in kept if source not in present]
    _write_order(order_path, order)
    journal.rewrite(entries)
    start = {
        s: sum(len(e["samples"]) for e in entries if e["status"] == "ok" and e["split"] == s) for s in SPLITS
    }
    writers = {
        s: ShardWriter(out, s, args.samples_per_shard, *parts, start=start[s], done=done[s]) for s in SPLITS
    }
    new = len(order) - len(kept) - len(planned)
    if entries:
        log.info(
            "%d of %d sources done before (%s shards kept); %d to do, %d of them new to the input",
            len(entries), len(order), ", ".join(f"{len(done[s])} {s}" for s in SPLITS), len(order) - len(entries), new,
        )  # fmt: skip
    if removed:
        log.warning(
            "%d sources of the earlier run are no longer in the input; their samples stay (first: %s)"
            " - use --overwrite to rebuild without them",
            len(removed), removed[0],
        )  # fmt: skip
    return Run(journal, entries, writers, order, removed)


@dataclass
class Run:
    """What ``_open_run`` hands the loop: the journal, the entries kept from before, the shard
    writers, the processing order and the earlier run's sources that left the input."""

    journal: Journal
    entries: list[dict]
    writers: dict[str, ShardWriter]
    order: list[Source]
    removed: list[str]


def main(args: argparse.Namespace) -> int:
    if not logging.getLogger().handlers:
        logging.basicConfig(
            level=logging.INFO, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr
        )
    try:
        _check_args(args)
        current = [
            s for s in list_sources(args.input) if part_of(s.path, args.num_shards) == args.shard_index
        ]
        config = _config(args)
    except ValueError as error:
        log.error("%s", error)
        return 2
    out: Path = args.out
    run = _open_run(args, current, config)
    if run is None:
        return 2
    journal, entries, writers, sources = run.journal, run.entries, run.writers, run.order
    first = len(entries)
    seen = duplicate_keys(e for e in entries if e["status"] == "ok")  # geometry or shape -> first source
    suffix = _part_suffix(args)
    state = out / ".prepare"

    stage_seconds: Counter = Counter()
    worker_cpu = 0.0
    peak_rss = 0.0
    faces_done = 0
    began = time.perf_counter()
    try:
        with _progress(args.quiet) as progress:
            task = progress.add_task("prepare", total=len(sources), completed=first, rate="")
            for entry, records, timings in _results(sources, first, args.workers, config, args.timeout):
                first_source = duplicate_of(entry, seen)
                if first_source is not None:
                    mark_dropped(entry, "duplicate", f"{entry['source']}: same geometry as {first_source}")
                    entry["duplicate_of"] = first_source
                    records = []
                if entry["status"] == "ok":
                    seen.update(duplicate_keys([entry]))
                else:
                    log.warning("skip %s: %s (%s)", entry["source"], entry["reason"], entry["message"])
                journal.append(entry)
                entries.append(entry)
                for split, record in records:
                    writers[split].write(record)
                peak_rss = max(peak_rss, timings.pop("peak_rss_mib", 0.0))
                worker_cpu += timings.pop("cpu", 0.0)
                stage_seconds.update(timings)
                faces_done += sum(sample["faces"] for sample in entry["samples"])
                elapsed = time.perf_counter() - began
                progress.update(task, advance=1, rate=f"{faces_done / max(elapsed, 1e-9):,.0f} faces/s")
    except BaseException:
        for writer in writers.values():
            writer.abort()
        journal.close()
        raise
    journal.close()
    index = {s: writers[s].finish() for s in SPLITS}
    elapsed = time.perf_counter() - began

    summary = stats_lib.summarize(entries, removed=run.removed)
    summary.update(
        stats_version=stats_lib.STATS_VERSION,
        mwl_version=config["version"],
        tokenizer=config["tokenizer"],
        arguments=_arguments(args),
        shards={s: len(index[s]) for s in SPLITS},
    )
    write_json(out / f"stats{suffix}.json", summary)
    write_json(out / f"index{suffix}.json", index)
    if not suffix:  # a multi-part job gets its wids indexes from merge-stats
        for split in SPLITS:
            write_json(out / f"{split}{WIDS_SUFFIX}", wids_index(split, index[split], out))
    write_json(
        state / f"timings{suffix}.json",
        {
            "seconds": elapsed,
            "stages": dict(stage_seconds),
            "worker_cpu_seconds": worker_cpu,
            "peak_rss_mib": peak_rss,
            "workers": args.workers,
            "sources_processed": len(sources) - first,
            "faces": faces_done,
        },
    )
    total = summary["samples"]["total"]
    log.info(
        "%d samples (%d train, %d val) from %d of %d sources in %.1f s; dropped: %s",
        total,
        summary["samples"]["train"],
        summary["samples"]["val"],
        summary["sources"]["kept"],
        len(sources),
        elapsed,
        summary["sources"]["dropped_by_reason"] or "none",
    )
    if total and args.val_fraction > 0 and summary["samples"]["val"] == 0:
        log.warning("no validation samples: too few sources for --val-fraction %g", args.val_fraction)
    if total == 0 and set(summary["sources"]["dropped_by_reason"]) == {"duplicate"}:
        log.warning("no samples of its own: every source duplicates one kept elsewhere")
    elif total == 0:
        log.error(
            "no samples written: all %d sources were dropped (%s); see %s",
            len(sources),
            summary["sources"]["dropped_by_reason"],
            out / f"stats{suffix}.json",
        )
        return 1
    return 0
