"""Preprocess raw meshes (a folder, a list file or a manifest) into webdataset shards for training.

Pipeline per source file (docs/data.md): load (scenes flattened) -> float32 -> +Y up ->
clean -> normalise -> optional manifold3d repair -> optional decimation -> inside-out
closed parts turned -> geometry and shape hashes (deduplication, split) -> K augmented
copies (rotation + anisotropic scale, re-normalised) -> quantise + clean -> face filter
-> tokenize -> voxelize -> sample points -> ``train``/``val`` shards.

Reliability: a bad file is skipped with its reason (``stats.json`` and one log line).
Every source gets a journal line in ``OUT/.prepare/`` before its records are written,
shards are written under a temporary name and renamed when full, and all randomness
comes from per-source seeds (``--seed`` + file hash), so re-running an interrupted
command resumes where it stopped and produces byte-identical shards, ``index.json``
and ``stats.json``; re-running it on a grown input processes only the new sources.
The settings are declared once, in :mod:`data_tools.prepare_settings`.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from pathlib import Path

from data_tools import stats as stats_lib
from data_tools.journal import Journal, resume_point
from data_tools.prepare_settings import PrepareSettings, signature
from data_tools.prepare_worker import (
    duplicate_keys,
    duplicate_of,
    init_worker,
    mark_dropped,
    new_entry,
    preload,
    safe_process,
)
from data_tools.shards import ShardWriter, finished_shards, remove_shards, remove_temporaries
from data_tools.sources import Source, input_root, list_sources, part_of
from mwl.io import atomic_write, write_json
from mwl.schema import SPLITS, WIDS_SUFFIX, records_path, wids_index

log = logging.getLogger("mwl.prepare")

# ----------------------------------------------------------------------------- command


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "input",
        type=Path,
        help="folder of meshes (searched recursively), a file listing paths, or a CSV/JSONL manifest "
        "(path, optional up_axis, split, weight, tags per row; docs/data.md)",
    )
    parser.add_argument("out", type=Path, help="output folder for shards, stats.json and index.json")
    PrepareSettings.add_arguments(parser)


def _results(sources: list[Source], first: int, workers: int, config: dict, timeout: float):
    """(entry, records, timings) per source from ``first`` on, in order, with a bounded look-ahead.

    ``workers == 0`` runs in this process (for debugging). Otherwise each file is
    handled in a worker process, so a crash or an out-of-memory kill on one file
    costs that file only: it is dropped with reason ``timeout`` after ``timeout``
    seconds, like a file that takes too long. The pool is then started anew, so a worker still
    stuck on that file holds up none of the files after it.
    """
    if first >= len(sources):
        return  # nothing to do: no pool, no tokenizer, no worker imports for a run that only re-reads
    if workers == 0:
        init_worker(config)
        for index in range(first, len(sources)):
            yield safe_process(index, sources[index])
        return
    import multiprocessing

    workers = min(workers, len(sources) - first)
    preload()
    window = 4 * workers  # bounded memory: at most this many finished-but-unwritten sources

    def start_pool():
        return multiprocessing.get_context("fork").Pool(workers, init_worker, (config,), maxtasksperchild=200)

    def submit(pool, position: int):
        return position, pool.apply_async(safe_process, (position, sources[position]))

    pool = start_pool()
    try:
        pending: deque = deque()
        index = first
        while index < len(sources) or pending:
            while index < len(sources) and len(pending) < window:
                pending.append(submit(pool, index))
                index += 1
            position, result = pending.popleft()
            try:
                yield result.get(timeout=timeout)
            except multiprocessing.TimeoutError:
                # the worker may still be busy with the file (hung rather than crashed): a new pool,
                # so that the sources queued behind it are not timed out in its place
                pool.terminate()
                pool.join()
                pool = start_pool()
                pending = deque(
                    (queued, waiting) if waiting.ready() else submit(pool, queued)
                    for queued, waiting in pending
                )
                entry = new_entry(position, sources[position])
                message = (
                    f"no result after {timeout:g} s (worker crashed, was killed, or the file is too slow)"
                )
                yield mark_dropped(entry, "timeout", message), [], {}
    finally:
        pool.terminate()
        pool.join()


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


def _other_layouts(state: Path, suffix: str) -> list[str]:
    """The part layouts of earlier runs in ``state`` other than this run's (``suffix``: its part
    suffix): ``"1 part"``, ``"4 parts"``, from their signature files."""

    def parts_of(name: str) -> int:
        return int(name.rsplit("-of-", 1)[1]) if "-of-" in name else 1

    mine = parts_of(suffix) if suffix else 1
    found = {parts_of(path.name.removesuffix(".json")) for path in state.glob("signature*.json")}
    return [f"{n} part{'s' if n > 1 else ''}" for n in sorted(found - {mine})]


def _open_run(settings: PrepareSettings, out: Path, current: list[Source], signature: dict) -> Run | None:
    """Start, resume or grow the run in OUT; None if refused (a run with other settings).

    The processing order is the earlier run's (``.prepare/sources.jsonl``), then the
    sources new to the input, sorted: a plain re-run resumes where it stopped and gives
    the same bytes; a grown input processes only its new sources, whose records go to
    new shards, so the old ones keep their keys, splits and shards. Sources of the
    earlier run that left the input keep their records and are reported. A source is
    its path and its manifest options: a row whose options change counts as a new source
    (and its old records as a removed one).
    """
    state, suffix = out / ".prepare", settings.part_suffix()
    state.mkdir(parents=True, exist_ok=True)
    parts = (settings.shard_index, settings.num_shards)
    signature_path = state / f"signature{suffix}.json"
    order_path = _order_path(state, suffix)
    journal = Journal(state / f"journal{suffix}.jsonl")
    layouts = _other_layouts(state, suffix)
    if layouts:
        log.error(
            "%s holds a run split into another number of parts (%s); its shards would be taken for"
            " this run's or overwritten: use another OUT",
            out, ", ".join(layouts),
        )  # fmt: skip
        return None
    if signature_path.exists() and json.loads(signature_path.read_text()) != signature:
        if not settings.overwrite:
            log.error(
                "%s holds a run with other settings (or of an earlier mwl); use --overwrite or another OUT",
                out,
            )
            return None
    if settings.overwrite:  # rebuilt from the sources as they are now, whatever the earlier run was
        remove_shards(out, *parts)
        journal.path.unlink(missing_ok=True)
        order_path.unlink(missing_ok=True)
    write_json(signature_path, signature)
    remove_temporaries(out, *parts, suffix)

    previous = _read_order(order_path)
    done = {s: finished_shards(out, s, *parts) for s in SPLITS}
    entries = journal.read(previous)
    present = set(current)
    point = resume_point(entries, {s: sum(done[s].values()) for s in SPLITS})
    # the sources from the resume point on are processed again: if one has left the input, the
    # stream of records the finished shards were cut from changes
    if any(source not in present for source in previous[point:]):
        entries, done = _trim_to_stream(entries, done, out)
    else:
        entries = entries[:point]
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
        s: ShardWriter(out, s, settings.samples_per_shard, *parts, start=start[s], done=done[s])
        for s in SPLITS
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


@dataclass
class Progress:
    """What the loop measured: wall and worker CPU seconds, CPU seconds per stage, peak RSS."""

    began: float = field(default_factory=time.perf_counter)
    stages: Counter = field(default_factory=Counter)
    worker_cpu: float = 0.0
    peak_rss: float = 0.0
    faces: int = 0

    def add(self, entry: dict, timings: dict) -> None:
        self.peak_rss = max(self.peak_rss, timings.pop("peak_rss_mib", 0.0))
        self.worker_cpu += timings.pop("cpu", 0.0)
        self.stages.update(timings)
        self.faces += sum(sample["faces"] for sample in entry["samples"])

    def rate(self) -> str:
        return f"{self.faces / max(time.perf_counter() - self.began, 1e-9):,.0f} faces/s"


def _process(run: Run, settings: PrepareSettings, config: dict) -> Progress:
    """Process the sources from the resume point on: journal, deduplicate, write records."""
    first = len(run.entries)
    seen = duplicate_keys(e for e in run.entries if e["status"] == "ok")  # (kind, hash) -> first source
    progress = Progress()
    results = _results(run.order, first, settings.workers, config, settings.timeout)
    try:
        with _progress(settings.quiet) as bar:
            task = bar.add_task("prepare", total=len(run.order), completed=first, rate="")
            for entry, records, timings in results:
                first_source = duplicate_of(entry, seen)
                if first_source is not None:
                    mark_dropped(entry, "duplicate", f"{entry['source']}: same geometry as {first_source}")
                    entry["duplicate_of"] = first_source
                    records = []
                if entry["status"] == "ok":
                    seen.update(duplicate_keys([entry]))
                else:
                    log.warning("skip %s: %s (%s)", entry["source"], entry["reason"], entry["message"])
                run.journal.append(entry)
                run.entries.append(entry)
                for split, record in records:
                    run.writers[split].write(record)
                progress.add(entry, timings)
                bar.update(task, advance=1, rate=progress.rate())
    except BaseException:
        for writer in run.writers.values():
            writer.abort()
        run.journal.close()
        raise
    run.journal.close()
    return progress


def _report(
    run: Run, settings: PrepareSettings, out: Path, signature: dict, progress: Progress, first: int
) -> int:
    """Write stats, index, wids indexes and timings of the finished run; log the summary; the exit code."""
    index = {s: run.writers[s].finish() for s in SPLITS}
    elapsed = time.perf_counter() - progress.began
    suffix = settings.part_suffix()
    summary = stats_lib.summarize(run.entries, removed=run.removed)
    summary.update(
        stats_version=stats_lib.STATS_VERSION,
        mwl_version=signature["config"]["version"],
        tokenizer=signature["config"]["tokenizer"],
        arguments=signature["arguments"],
        shards={s: len(index[s]) for s in SPLITS},
    )
    write_json(out / f"stats{suffix}.json", summary)
    write_json(out / f"index{suffix}.json", index)
    if not suffix:  # a multi-part job gets its wids indexes from merge-stats
        for split in SPLITS:
            write_json(out / f"{split}{WIDS_SUFFIX}", wids_index(split, index[split], out))
    timings = {
        "seconds": elapsed,
        "stages": dict(progress.stages),
        "worker_cpu_seconds": progress.worker_cpu,
        "peak_rss_mib": progress.peak_rss,
        "workers": settings.workers,
        "sources_processed": len(run.order) - first,
        "faces": progress.faces,
    }
    write_json(out / ".prepare" / f"timings{suffix}.json", timings)
    total, sources = summary["samples"]["total"], summary["sources"]
    log.info(
        "%d samples (%d train, %d val) from %d of %d sources in %.1f s; dropped: %s",
        total, summary["samples"]["train"], summary["samples"]["val"], sources["kept"], len(run.order),
        elapsed, sources["dropped_by_reason"] or "none",
    )  # fmt: skip
    if total and settings.val_fraction > 0 and summary["samples"]["val"] == 0:
        log.warning("no validation samples: too few sources for --val-fraction %g", settings.val_fraction)
    if total == 0 and set(sources["dropped_by_reason"]) == {"duplicate"}:
        log.warning("no samples of its own: every source duplicates one kept elsewhere")
    elif total == 0:
        log.error(
            "no samples written: all %d sources were dropped (%s); see %s",
            len(run.order), sources["dropped_by_reason"], out / f"stats{suffix}.json",
        )  # fmt: skip
        return 1
    return 0


def main(args: argparse.Namespace) -> int:
    if not logging.getLogger().handlers:
        logging.basicConfig(
            level=logging.INFO, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr
        )
    settings = PrepareSettings.from_args(args)
    try:
        settings.check()
        sources = list_sources(args.input)
        root = input_root(args.input)
        current = [s for s in sources if part_of(s.path, settings.num_shards, root) == settings.shard_index]
        run_signature = signature(settings, args.input)
    except ValueError as error:
        log.error("%s", error)
        return 2
    run = _open_run(settings, args.out, current, run_signature)
    if run is None:
        return 2
    first = len(run.entries)
    progress = _process(run, settings, run_signature["config"])
    return _report(run, settings, args.out, run_signature, progress, first)
