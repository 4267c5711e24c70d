"""Packed attention rows: the share of padded slots the packed layout removes, on the shared meshes.

``python -m benchmarks.bench_packing [--quick]`` writes ``benchmarks/results/packing.md``. Each
shared mesh becomes a training record as ``mwl.preprocess.prepare_sample`` makes it for the
``paper`` preset (partition 16x8: 128^3 voxels, window 8, encoder stages 128, 64, 32, 16, each
with an unshifted and a shifted window layer). For every window-attention layer it counts the
slots the padded layout allocates (windows x largest window, the ``group_table`` shape) against
the real rows (occupied cells), and the attention-score entries (windows x largest^2 against
the sum of squared window sizes); for the level heads' grouped cross-attention (level 0: one
group per mesh, level 1: one per occupied level-0 parent of the vertex rows) the key slots,
query slots and score entries of the padded ``[U, Q]`` x ``[U, S]`` tables against the packed
rows. Batches of 1 and of 4 (consecutive meshes of a seeded shuffle). ``--quick``: every fourth
mesh. Counting only (no model runs), on CPU.
"""

from __future__ import annotations

import statistics
import sys
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from benchmarks import RESULTS, shared_meshes_dir
from benchmarks.common import arguments, command_line, heading, table_lines, write_result
from mwl.model import ModelConfig
from mwl.model.grid import Grid, VoxelLevels
from mwl.sparse import PackedGroups, SparseTensor, pack_groups, window_groups

TARGET = 0.90


def records(paths: list[Path], config: ModelConfig) -> list[tuple[str, Tensor, Tensor]]:
    """(name, voxels ``[M, 3]`` int64, token rows ``[L, n_levels]`` int64) of every mesh that
    gives a training record."""
    from mwl.geometry import normalize
    from mwl.io import load_mesh
    from mwl.preprocess import SampleRejected, prepare_sample

    tokenizer = config.tokenizer()
    out = []
    for path in paths:
        try:
            vertices, faces = load_mesh(path)
            normalized, _ = normalize(vertices, faces)
            sample = prepare_sample(normalized, np.asarray(faces), tokenizer, 16, np.random.default_rng(0))
        except (ValueError, OSError, SampleRejected):
            continue
        voxels = torch.from_numpy(sample["voxels"].astype(np.int64))
        out.append((path.name, voxels, torch.from_numpy(sample["tokens"].astype(np.int64))))
    return out


Counts = dict[str, list[int]]  # kind -> [padded layout, real rows, packed layout]


def add(counts: Counts, kind: str, padded: int, real: int, packed: int) -> None:
    entry = counts.setdefault(kind, [0, 0, 0])
    for i, n in enumerate((padded, real, packed)):
        entry[i] += n


def window_counts(batch: list[tuple[str, Tensor, Tensor]], config: ModelConfig, counts: Counts) -> None:
    """Window-attention slots and score entries of every encoder layer on one batch."""
    coords = torch.cat([torch.cat([torch.full((len(v), 1), b), v], 1) for b, (_, v, _) in enumerate(batch)])
    x = SparseTensor.from_coords(coords, coords.new_zeros(len(coords), 0), config.resolution, len(batch))
    r = config.resolution
    while r >= config.partition[0]:
        for depth in range(config.encoder_depth):
            shift = config.window // 2 if depth % 2 else 0
            group, n_groups = window_groups(x, config.window, shift)
            sizes = torch.bincount(group, minlength=n_groups)  # (G,) real rows per window
            windows = pack_groups(group, n_groups)  # the layout SparseWindowAttention packs
            lengths = windows.offsets.diff()  # (G,) rows the packed layout holds per window
            widest = int(sizes.max())
            add(counts, "window rows", n_groups * widest, int(sizes.sum()), int(windows.offsets[-1]))
            add(counts, "window scores", n_groups * widest**2, int((sizes**2).sum()), int((lengths**2).sum()))
        if r // 2 >= config.partition[0]:
            coarse, _ = x.coarsen(2)
            x = SparseTensor(coarse, coarse.new_zeros(len(coarse), 0), r // 2, len(batch))
        r //= 2


def cross_counts(batch: list[tuple[str, Tensor, Tensor]], config: ModelConfig, counts: Counts) -> None:
    """Grouped cross-attention slots (queries, keys) and score entries of every level head, with the
    groups the training forward forms (``MeshWeaver.level_logits``)."""
    grid = Grid(config.tokenizer())
    coords = torch.cat([torch.cat([torch.full((len(v), 1), b), v], 1) for b, (_, v, _) in enumerate(batch)])
    fine = SparseTensor.from_coords(coords, coords.new_zeros(len(coords), 0), config.resolution, len(batch))
    feats = []
    for res in grid.resolutions:
        cells, _ = fine.coarsen(config.resolution // res)
        feats.append(SparseTensor(cells, cells.new_zeros(len(cells), 0), res, len(batch)))
    levels = VoxelLevels.build(feats, config.partition)
    rows = torch.cat([t for _, _, t in batch])  # (N, n_levels)
    item = torch.cat([torch.full((len(t),), b) for b, (_, _, t) in enumerate(batch)])  # (N,)
    for lv in range(grid.n_levels):
        keep = rows[:, lv] >= 0
        parent = grid.cells(rows[keep], upto=lv)[lv - 1] if lv > 0 else None
        group = levels.group_of(lv, item[keep], parent)
        unique, inverse = torch.unique(group, return_inverse=True)
        queries = torch.bincount(inverse)  # (U,) rows per group
        keys = levels.masks[lv][unique].sum(1)  # (U,) null slot + the group's feature rows
        width = levels.masks[lv].shape[1]  # padded key slots (the table over all groups)
        # the layouts MeshWeaver.cross_context packs
        q_rows = PackedGroups.from_counts(torch.argsort(inverse, stable=True), queries)
        k_rows = PackedGroups.from_counts(levels.tables[lv][unique][levels.masks[lv][unique]], keys)
        q_len, k_len = q_rows.offsets.diff(), k_rows.offsets.diff()  # (U,) each
        add(
            counts,
            f"level {lv} query rows",
            len(unique) * q_rows.max_len,
            int(queries.sum()),
            len(q_rows.order),
        )
        add(counts, f"level {lv} key rows", len(unique) * width, int(keys.sum()), len(k_rows.order))
        padded_scores = len(unique) * int(queries.max()) * width
        add(
            counts,
            f"level {lv} scores",
            padded_scores,
            int((queries * keys).sum()),
            int((q_len * k_len).sum()),
        )


def shares(counts: Counts) -> dict[str, float]:
    """Per kind: ``<kind>`` the share of the padded layout's slots that packing saves
    (1 - packed / padded), ``<kind> padding removed`` the share of its padding slots that the
    packed layout leaves out ((padded - packed) / (padded - real); 1 where nothing is padded)."""
    out = {}
    for kind, (padded, real, packed) in counts.items():
        out[kind] = 1 - packed / padded
        out[f"{kind} padding removed"] = (padded - packed) / (padded - real) if padded > real else 1.0
    return out


def measure(data: list[tuple[str, Tensor, Tensor]], config: ModelConfig, size: int) -> list[dict[str, float]]:
    """Per batch of ``size`` (consecutive items of ``data``): share removed per kind, plus totals."""
    out = []
    for start in range(0, len(data) - size + 1, size):
        batch = data[start : start + size]
        counts: Counts = {}
        window_counts(batch, config, counts)
        cross_counts(batch, config, counts)
        out.append(shares(counts))
    return out


def summary(rows: list[dict[str, float]], kind: str) -> tuple[float, float, float]:
    values = [r[kind] for r in rows]
    return statistics.median(values), statistics.fmean(values), min(values)


def report(results: dict[int, list[dict[str, float]]], command: str, n_meshes: int) -> str:
    kinds = [k for k in results[1][0] if not k.endswith("padding removed")]
    meshes = (
        f"Meshes: {n_meshes} shared meshes as `paper` training records (128^3 voxels, window 8, "
        "stages 128-64-32-16, 2 window layers each, shifted second)."
    )
    table = []
    for size, batches in results.items():
        for kind in kinds:
            median, mean, low = summary(batches, kind)
            gone = summary(batches, f"{kind} padding removed")[0]
            table.append((size, kind, *(f"{100 * share:.1f} %" for share in (gone, median, mean, low))))
    header = "batch | what | padding removed (median) | slots saved: median | mean | min"
    lines = [
        *heading("Packed attention rows: padded slots removed", command, [meshes], dated=False),
        "Padded = the `group_table` layout (groups x largest group, what the CPU path allocates);",
        "real = occupied rows; packed = the rows the packed layout (`mwl.sparse.packed`) allocates.",
        "*Padding removed* = (padded - packed) / (padded - real): the share of padding slots the",
        "packed layout leaves out. *Slots saved* = 1 - packed / padded: the share of the padded",
        "layout's allocation that goes away. Per batch (summed over the batch's layers), then the",
        "median / mean / minimum over batches. Rows: query / key rows; scores: attention-score",
        "entries (groups x largest^2 vs the sum of squared group sizes; cross: queries x keys).",
        "",
        *table_lines(header, table, "rlrrrr"),
    ]
    gone = min(summary(rows, "window rows padding removed")[2] for rows in results.values())
    verdict = "met" if gone >= TARGET else "NOT met"
    saved = ", ".join(f"{100 * summary(rows, 'window rows')[0]:.1f} %" for rows in results.values())
    lines += [
        "",
        f'Target (issue "GPU path"): >= {100 * TARGET:.0f} % of the padded slots removed: {verdict} '
        f"(window attention: at least {100 * gone:.1f} % in every batch; the padded layout's window "
        f"rows shrink by a median {saved} for batch {', '.join(str(s) for s in results)}).",
        "Level 0 cross-attention has one group per mesh: a batch of 1 has nothing to pad.",
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    args = arguments("bench_packing", __doc__, quick="every fourth mesh").parse_args(argv)
    torch.set_num_threads(1)
    folder = shared_meshes_dir()
    paths = sorted(folder.glob("*.obj")) if folder.is_dir() else []
    if not paths:
        print(f"no shared meshes at {folder}", file=sys.stderr)
        return 1
    if args.quick:
        paths = paths[::4]
    config = ModelConfig.preset("paper")
    data = records(paths, config)
    shuffled = [data[i] for i in np.random.default_rng(0).permutation(len(data))]
    results = {size: measure(shuffled, config, size) for size in (1, 4)}
    text = report(results, command_line("bench_packing", quick=args.quick), len(data))
    write_result(RESULTS / "packing.md", text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
