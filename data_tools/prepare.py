"""Preprocess raw meshes (a folder or a list file) into webdataset shards for training.

Pipeline per source file (DESIGN §1, §4): load (scenes flattened) -> clean ->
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
import hashlib
import json
import logging
import os
import resource
import sys
import time
from collections import Counter, deque
from pathlib import Path

import numpy as np

from data_tools import stats as stats_lib
from data_tools.augment import ROTATIONS, Augmentation, draw
from data_tools.shards import (
    SPLITS,
    ShardWriter,
    finished_shards,
    global_shard_number,
    json_bytes,
    npy_bytes,
    remove_temporaries,
    shard_name,
)

log = logging.getLogger("mwl.prepare")

# Files that sit beside meshes (materials, textures, buffers, docs) and are not sources.
COMPANION_SUFFIXES = {
    ".mtl",
    ".png",
    ".jpg",
    ".jpeg",
    ".tga",
    ".bmp",
    ".webp",
    ".ktx2",
    ".bin",
    ".json",
    ".md",
    ".txt",
    ".gif",
    ".tif",
    ".tiff",
    ".exr",
    ".hdr",
    ".dds",
}
# Arguments that do not change the content (left out of stats.json and the resume signature).
RUNTIME_ONLY = {"workers", "quiet", "overwrite", "entry", "command", "out"}


# ----------------------------------------------------------------------------- sources


def list_sources(input_path: Path) -> list[str]:
    """Source paths, sorted: every non-companion file under a folder, or the lines of a list file.

    List files hold one path per line (``#`` comments and blank lines ignored);
    relative paths are relative to the list file's folder.
    """
    if input_path.is_dir():
        files = [
            p
            for p in input_path.rglob("*")
            if p.is_file()
            and not any(part.startswith(".") for part in p.relative_to(input_path).parts)
            and p.suffix.lower() not in COMPANION_SUFFIXES
        ]
        return sorted(str(p) for p in files)
    if input_path.is_file():
        lines = [line.strip() for line in input_path.read_text().splitlines()]
        paths = [line for line in lines if line and not line.startswith("#")]
        return [str(p if Path(p).is_absolute() else input_path.parent / p) for p in paths]
    raise ValueError(f"{input_path}: input is neither a folder nor a list file")


def classify(message: str) -> str:
    """A stable drop-reason key from a loader's ``ValueError`` message."""
    for needle, reason in (
        ("unsupported format", "unsupported_format"),
        ("empty file", "empty_file"),
        ("file too large", "file_too_large"),
        ("not a file", "missing_file"),
        ("cannot parse", "parse_error"),
        ("no triangles", "no_triangles"),
        ("NaN", "nan_or_inf"),
        ("zero extent", "degenerate"),
        ("without vertices", "degenerate"),
    ):
        if needle in message:
            return reason
    return "invalid_mesh"


# ----------------------------------------------------------------------------- worker

_CONFIG: dict = {}


def _init_worker(config: dict) -> None:
    """Per-process setup: the run's settings and a tokenizer (built once per worker)."""
    from mwl.tokenizer import MeshTokenizer

    _CONFIG.clear()
    _CONFIG.update(config)
    _CONFIG["tokenizer_object"] = MeshTokenizer.from_config(config["tokenizer"])


def _dropped(entry: dict, reason: str, message: str) -> dict:
    entry.update(status="dropped", reason=reason, message=message, samples=[])
    return entry


def process_source(index: int, source: str) -> tuple[dict, list[tuple[str, dict]], dict]:
    """One source file -> (journal entry, records for the shards, per-stage seconds + peak RSS).

    Never raises for bad input: the entry says why the file was dropped.
    """
    from data_tools.mesh_repair import edge_report, repair
    from mwl.geometry import clean, normalize
    from mwl.io import load_mesh
    from mwl.preprocess import SampleRejected, prepare_sample

    config, tokenizer = _CONFIG, _CONFIG["tokenizer_object"]
    timings: dict[str, float] = {}
    entry = {"index": index, "source": source, "copy_drops": {}}
    start = time.perf_counter()
    try:
        path = Path(source)
        size = path.stat().st_size if path.is_file() else None
        if size is not None and size > config["max_file_bytes"]:
            return _dropped(entry, "file_too_large", f"{size / 2**20:.1f} MiB > --max-file-mb"), [], timings
        digest = hashlib.sha1(path.read_bytes()).hexdigest() if size is not None else None
        entry["hash"] = digest
        vertices, faces = load_mesh(path, max_bytes=config["max_file_bytes"])
        if len(faces) > config["max_input_faces"]:
            return (
                _dropped(
                    entry,
                    "too_many_input_faces",
                    f"{len(faces)} faces > --max-input-faces {config['max_input_faces']}",
                ),
                [],
                timings,
            )
        vertices, faces = clean(vertices, faces)
        entry["input_faces"] = int(len(faces))
        vertices, source_norm = normalize(vertices, faces)
    except ValueError as error:
        timings["load"] = time.perf_counter() - start
        return _dropped(entry, classify(str(error)), str(error)), [], timings
    timings["load"] = time.perf_counter() - start

    if config["repair"]:
        start = time.perf_counter()
        vertices, faces, entry["repaired"] = repair(vertices, faces)
        if entry["repaired"]:
            vertices, faces = clean(vertices, faces)
        timings["repair"] = time.perf_counter() - start
    if config["decimate_above"] and len(faces) > config["decimate_above"]:
        import fast_simplification

        start = time.perf_counter()
        reduction = 1 - config["decimate_above"] / len(faces)
        vertices, faces = fast_simplification.simplify(
            vertices.astype(np.float64), faces, target_reduction=reduction
        )
        vertices, faces = clean(np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64))
        entry["decimated"] = True
        timings["decimate"] = time.perf_counter() - start

    digest = entry["hash"]
    rng = np.random.default_rng([config["seed"], int(digest[:16], 16)])
    split = "val" if int(digest[-8:], 16) / 2**32 < config["val_fraction"] else "train"
    entry.update(split=split, samples=[])
    records = []
    drops: Counter = Counter()
    for copy in range(config["augment"]):
        if copy == 0 and config["keep_original"]:
            augmentation = Augmentation.identity()
        else:
            augmentation = draw(
                rng, config["rotation"], config["scale_min"], config["scale_max"], config["up_axis"]
            )
        try:
            copy_vertices, copy_norm = normalize(augmentation.apply(vertices), faces)
            sample = prepare_sample(
                copy_vertices,
                faces,
                tokenizer,
                config["points"],
                rng,
                min_faces=config["min_faces"],
                max_faces=config["max_faces"],
                timings=timings,
            )
        except SampleRejected as rejected:
            drops[rejected.reason] += 1
            continue
        except ValueError as error:
            drops[classify(str(error))] += 1
            continue
        key = f"{digest[:16]}_{copy:03d}"
        topology = edge_report(sample["faces"])
        summary = {
            "key": key,
            "faces": int(len(sample["faces"])),
            "tokens": int(len(sample["tokens"])),
            "voxels": int(len(sample["voxels"])),
            **topology,
        }
        meta = {
            "source": source,
            "source_hash": digest,
            "key": key,
            "split": split,
            "copy": copy,
            "faces": summary["faces"],
            "vertices": int(len(sample["vertices"])),
            "tokens": summary["tokens"],
            "augmentation": augmentation.to_json(),
            "normalization": {
                "source": {"center": list(source_norm.center), "scale": source_norm.scale},
                "copy": {"center": list(copy_norm.center), "scale": copy_norm.scale},
            },
            "tokenizer": config["tokenizer"],
            "version": config["version"],
            **topology,
        }
        records.append(
            (
                split,
                {
                    "__key__": key,
                    "tokens.npy": npy_bytes(sample["tokens"]),
                    "voxels.npy": npy_bytes(sample["voxels"]),
                    "points.npy": npy_bytes(sample["points"]),
                    "meta.json": json_bytes(meta),
                },
            )
        )
        entry["samples"].append(summary)
    entry["copy_drops"] = dict(sorted(drops.items()))
    if not records:
        reason = drops.most_common(1)[0][0] if drops else "no_copies"
        entry.update(status="dropped", reason=reason, message=f"every copy was filtered out ({dict(drops)})")
    else:
        entry.update(status="ok", reason=None, message=None)
    timings["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return entry, records, timings


def _safe_process(index: int, source: str) -> tuple[dict, list, dict]:
    """``process_source`` that turns any unexpected exception into a dropped entry (the run goes on)."""
    try:
        return process_source(index, source)
    except Exception as error:  # a bug or a library crash on one file must not stop a 100K-file job
        entry = {"index": index, "source": source, "copy_drops": {}}
        return _dropped(entry, "error", f"{type(error).__name__}: {error}"), [], {}


# ----------------------------------------------------------------------------- journal / resume


class Journal:
    """Append-only JSON lines, one per processed source, in source order; the basis of resume and stats."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def read(self, sources: list[str]) -> list[dict]:
        """Entries that match ``sources`` in order; stops at the first torn or mismatching line."""
        entries = []
        if not self.path.exists():
            return entries
        for line in self.path.read_text().splitlines():
            try:
                entry = json.loads(line)
            except json.JSONDecodeError:
                break
            if entry.get("index") != len(entries) or entry.get("source") != sources[len(entries)]:
                break
            entries.append(entry)
        return entries

    def rewrite(self, entries: list[dict]) -> None:
        temp = self.path.with_suffix(".tmp")
        temp.write_text("".join(json.dumps(e, sort_keys=True) + "\n" for e in entries))
        os.replace(temp, self.path)
        self._handle = open(self.path, "a")  # noqa: SIM115 - closed in close()

    def append(self, entry: dict) -> None:
        self._handle.write(json.dumps(entry, sort_keys=True) + "\n")
        self._handle.flush()

    def close(self) -> None:
        self._handle.close()


def resume_point(entries: list[dict], skip: dict[str, int]) -> int:
    """First source whose records are not all in finished shards (sources before it are kept as done)."""
    written = dict.fromkeys(SPLITS, 0)
    for position, entry in enumerate(entries):
        if entry["status"] == "ok":
            written[entry["split"]] += len(entry["samples"])
            if written[entry["split"]] > skip[entry["split"]]:
                return position
    return len(entries)


# ----------------------------------------------------------------------------- command


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "input", type=Path, help="folder of meshes (searched recursively) or a file listing paths"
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
    group.add_argument("--up-axis", choices=("x", "y", "z"), default="y", help="axis for --rotation up")
    group.add_argument(
        "--scale-min", type=float, default=0.75, help="per-axis scale range of augmented copies"
    )
    group.add_argument("--scale-max", type=float, default=1.25)
    group = parser.add_argument_group("sample content")
    group.add_argument("--tokenizer-partition", default="16,8", help="space partition, e.g. 16,8 or 8,4,4")
    group.add_argument(
        "--center-vocab", action="store_true", help="centre-vocabulary token form instead of BOS rows"
    )
    group.add_argument("--points", type=int, default=8192, help="surface points per sample (default 8192)")
    group = parser.add_argument_group("output and execution")
    group.add_argument("--val-fraction", type=float, default=0.02, help="fraction of sources for validation")
    group.add_argument(
        "--samples-per-shard", type=int, default=1000, help="records per shard (last one fewer)"
    )
    group.add_argument(
        "--seed", type=int, default=0, help="augmentation/sampling seed (with each file's hash)"
    )
    group.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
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
    tokenizer = MeshTokenizer(partition, center_vocab=args.center_vocab)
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
    if args.augment < 1 or args.samples_per_shard < 1 or args.workers < 1 or args.points < 1:
        raise ValueError("--augment, --samples-per-shard, --workers and --points must be >= 1")
    if not 0 <= args.val_fraction <= 1:
        raise ValueError("--val-fraction must lie in [0, 1]")
    if not 0 < args.scale_min <= args.scale_max:
        raise ValueError("need 0 < --scale-min <= --scale-max")


def _write_json(path: Path, value: dict) -> None:
    temp = path.with_name(f".{path.name}.tmp")
    temp.write_text(json.dumps(value, indent=1, sort_keys=True) + "\n")
    os.replace(temp, path)


def _results(sources: list[str], first: int, workers: int, config: dict):
    """(entry, records, timings) per source from ``first`` on, in order, with a bounded look-ahead."""
    if workers == 1:
        _init_worker(config)
        for index in range(first, len(sources)):
            yield _safe_process(index, sources[index])
        return
    import multiprocessing

    window = 4 * workers  # bounded memory: at most this many finished-but-unwritten sources
    with multiprocessing.get_context("fork").Pool(
        workers, _init_worker, (config,), maxtasksperchild=200
    ) as pool:
        pending: deque = deque()
        index = first
        while index < len(sources) or pending:
            while index < len(sources) and len(pending) < window:
                pending.append(pool.apply_async(_safe_process, (index, sources[index])))
                index += 1
            yield pending.popleft().get()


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


def main(args: argparse.Namespace) -> int:
    if not logging.getLogger().handlers:
        logging.basicConfig(
            level=logging.INFO, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr
        )
    try:
        _check_args(args)
        all_sources = list_sources(args.input)
        config = _config(args)
    except ValueError as error:
        log.error("%s", error)
        return 2
    sources = all_sources[args.shard_index :: args.num_shards]
    out: Path = args.out
    state = out / ".prepare"
    state.mkdir(parents=True, exist_ok=True)
    suffix = _part_suffix(args)
    signature = {
        "arguments": _arguments(args),
        "config": config,
        "sources": hashlib.sha1("\n".join(sources).encode()).hexdigest(),
    }
    signature_path = state / f"signature{suffix}.json"
    journal = Journal(state / f"journal{suffix}.jsonl")
    if signature_path.exists() and json.loads(signature_path.read_text()) != signature:
        if not args.overwrite:
            log.error("%s holds a run with other settings or inputs; use --overwrite or another OUT", out)
            return 2
        for split in SPLITS:
            for local in range(10**6):
                shard = out / shard_name(split, global_shard_number(local, args.shard_index, args.num_shards))
                if not shard.exists():
                    break
                shard.unlink()
        journal.path.unlink(missing_ok=True)
    _write_json(signature_path, signature)
    remove_temporaries(out)

    parts = (args.shard_index, args.num_shards)
    skip = {s: finished_shards(out, s, args.samples_per_shard, *parts) for s in SPLITS}
    entries = journal.read(sources)
    first = resume_point(entries, skip)
    entries = entries[:first]
    journal.rewrite(entries)
    start = {
        s: sum(len(e["samples"]) for e in entries if e["status"] == "ok" and e["split"] == s) for s in SPLITS
    }
    writers = {
        s: ShardWriter(out, s, args.samples_per_shard, *parts, start=start[s], skip=skip[s]) for s in SPLITS
    }
    seen = {e["hash"] for e in entries if e["status"] == "ok"}
    if first:
        log.info(
            "resuming at source %d of %d (%s shards kept)",
            first,
            len(sources),
            ", ".join(f"{skip[s] // args.samples_per_shard} {s}" for s in SPLITS),
        )

    stage_seconds: Counter = Counter()
    peak_rss = 0.0
    faces_done = 0
    began = time.perf_counter()
    try:
        with _progress(args.quiet) as progress:
            task = progress.add_task("prepare", total=len(sources), completed=first, rate="")
            for entry, records, timings in _results(sources, first, args.workers, config):
                if entry["status"] == "ok" and entry["hash"] in seen:
                    _dropped(entry, "duplicate", "same content as an earlier source")
                    records = []
                if entry["status"] == "ok":
                    seen.add(entry["hash"])
                else:
                    log.warning("skip %s: %s (%s)", entry["source"], entry["reason"], entry["message"])
                journal.append(entry)
                entries.append(entry)
                for split, record in records:
                    writers[split].write(record)
                peak_rss = max(peak_rss, timings.pop("peak_rss_mib", 0.0))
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

    summary = stats_lib.summarize(entries)
    summary.update(
        stats_version=stats_lib.STATS_VERSION,
        mwl_version=config["version"],
        tokenizer=config["tokenizer"],
        arguments=_arguments(args),
        shards={s: len(index[s]) for s in SPLITS},
    )
    _write_json(out / f"stats{suffix}.json", summary)
    _write_json(out / f"index{suffix}.json", index)
    _write_json(
        state / f"timings{suffix}.json",
        {
            "seconds": elapsed,
            "stages": dict(stage_seconds),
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
    if total == 0:
        log.error(
            "no samples written: all %d sources were dropped (%s); see %s",
            len(sources),
            summary["sources"]["dropped_by_reason"],
            out / f"stats{suffix}.json",
        )
        return 1
    return 0
