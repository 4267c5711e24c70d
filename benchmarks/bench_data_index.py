"""Start-up cost of the training index: scanning tars versus reading the record tables.

``python -m benchmarks.bench_data_index [--quick]``

Every DDP rank builds ``mwl.data.ShardIndex`` before the first step. Without record tables
that means reading every tar header and the header of two arrays per sample; with the
``.records.json`` tables ``prepare`` writes beside each shard it reads no tar at all.

1. A real shard of ``--per-shard`` synthetic records (small arrays, as prepare writes them)
   is scanned (``mwl.schema.scan_shard``, warm page cache): seconds per sample.
2. A synthetic index of ``--shards`` x ``--per-shard`` samples (default 1,000 x 1,000 = one
   million): the real shard's table copied beside sparse files of the recorded size, built
   with ``ShardIndex.build`` while any ``tarfile.open`` would fail the benchmark.

Writes ``benchmarks/results/data_index.md``.
"""

from __future__ import annotations

import statistics
import tarfile
import tempfile
import time
from functools import partial
from pathlib import Path

import numpy as np

from benchmarks import RESULTS
from benchmarks.common import arguments, command_line, machine, table_lines, time_calls, write_result


def write_shard(folder: Path, count: int) -> Path:
    """One shard of ``count`` records with the shapes of a small prepared sample, and its table."""
    from data_tools.shards import ShardWriter

    rng = np.random.default_rng(0)
    folder.mkdir(parents=True, exist_ok=True)
    writer = ShardWriter(folder, "train", count, part=0, parts=1)
    for i in range(count):
        writer.write(
            {
                "__key__": f"{i:016x}_000",
                "tokens.npy": _npy(rng.integers(0, 64, (int(rng.integers(200, 2000)), 2)).astype(np.int16)),
                "voxels.npy": _npy(rng.integers(0, 128, (int(rng.integers(500, 3000)), 3)).astype(np.int16)),
                "points.npy": _npy(np.zeros((64, 6), np.float16)),
                "meta.json": b"{}",
            }
        )
    writer.finish()
    return folder / "train-000000.tar"


def _npy(array: np.ndarray) -> bytes:
    from mwl.schema import npy_bytes

    return npy_bytes(array)


def main(argv: list[str] | None = None) -> int:
    parser = arguments("bench_data_index", __doc__, quick="100 x 1,000 samples")
    parser.add_argument("--shards", type=int, default=1000)
    parser.add_argument("--per-shard", type=int, default=1000)
    args = parser.parse_args(argv)
    if args.quick:
        args.shards = min(args.shards, 100)

    from mwl.data import ShardIndex
    from mwl.schema import records_path, scan_shard

    with tempfile.TemporaryDirectory() as temp:
        root = Path(temp)
        shard = write_shard(root / "real", args.per_shard)
        scans, _ = time_calls(partial(scan_shard, shard), 3, warmup=1)  # the warm-up fills the page cache
        scan_per_sample = statistics.fmean(scans) / args.per_shard

        table = records_path(shard).read_text()
        size = shard.stat().st_size
        synthetic = root / "synthetic"
        synthetic.mkdir()
        paths = []
        for number in range(args.shards):
            path = synthetic / f"train-{number:06d}.tar"
            with open(path, "wb") as handle:
                handle.truncate(size)  # sparse: the size the table describes, no data
            records_path(path).write_text(table)
            paths.append(path)

        opened = []
        real_open = tarfile.open

        def counting_open(*a, **k):
            opened.append(a)
            return real_open(*a, **k)

        tarfile.open = counting_open
        try:
            start = time.perf_counter()
            index = ShardIndex.build(paths)
            table_seconds = time.perf_counter() - start
        finally:
            tarfile.open = real_open
    samples = len(index)
    assert samples == args.shards * args.per_shard and not opened, (samples, len(opened))
    per_million_scan = scan_per_sample * 1e6
    per_million_table = table_seconds / samples * 1e6
    lines = [
        "## Training index start-up",
        "",
        f"`{command_line('bench_data_index', quick=args.quick)}` — {machine()}.",
        "",
        f"Every rank indexes the shards before its first step. Scanning a {args.per_shard}-record shard"
        " (tar headers plus two `.npy` headers per record, warm page cache, local disk) against"
        f" reading the `.records.json` tables of a synthetic {samples:,}-sample index ({args.shards:,}"
        " shards; no tar was opened):",
        "",
        *table_lines(
            "index from | per sample | per million samples",
            [
                ("tar scan", f"{scan_per_sample * 1e6:.1f} µs", f"{per_million_scan:.0f} s"),
                ("record tables", f"{table_seconds / samples * 1e6:.2f} µs", f"{per_million_table:.1f} s"),
            ],
            "lrr",
        ),
        "",
        "A cold cache or a network file system makes the scan slower still (it seeks through every"
        " shard); the tables are read sequentially, one small JSON file per shard.",
        "",
    ]
    write_result(RESULTS / "data_index.md", "\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
