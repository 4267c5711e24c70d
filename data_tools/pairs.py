"""Preference pairs from a model's own samples: sample N per input, score, write chosen/rejected shards.

``mwl-data pairs SHARDS OUT --checkpoint CKPT`` takes the train split of prepared ``SHARDS``,
samples ``--candidates`` token sequences per record with ``mwl predict`` (the record itself as
input, ``SHARD.tar:KEY``: its stored voxels and points, the condition the pair carries; the
config's sampling settings; every candidate's tokens saved), decodes and
scores each candidate with :func:`reward` (mesh quality and fidelity to the record's surface
points, computed, never annotated), and writes the best and the worst of each group as a pair
into webdataset shards ``OUT/train-NNNNNN.tar``: ``tokens.npy`` the chosen sequence,
``rejected.npy`` the rejected one, the record's own ``voxels.npy`` and ``points.npy`` as the
condition, and ``meta.json`` with both scores. The shards are ordinary mwl shards (a
``stats.json`` with the tokenizer, an ``index.json``, record tables), so plain fine-tuning on
them is rejection-sampling fine-tuning, and ``model.preference`` trains DPO on them
(docs/posttraining.md).

Resumable: the sampling (the expensive part) skips inputs whose outputs exist, so re-running the
same command continues; scoring and shard writing are redone (this part's earlier shards removed
first), each shard written atomically. The source meshes are not read.
Shardable over nodes like ``prepare``: ``--shard-index I --num-shards N`` takes every N-th record
and numbers its shards so the parts never collide; ``mwl-data merge-stats``-style merging is not
needed because each part writes its own ``index.part-*.json`` and the shards of all parts form
one dataset (give the folder to ``data.train``).
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import logging
import os
import subprocess
import sys
import tarfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mwl.io import write_json

log = logging.getLogger("mwl.pairs")

# The reward: fidelity to the input (NC and completeness) plus closure of the surface (1 minus the
# boundary and non-manifold edge ratios), and a penalty for a sequence that never ended.
REWARD_WEIGHTS = {"nc": 1.0, "completeness": 1.0, "closed": 2.0, "manifold": 1.0}
NO_EOS_PENALTY = 1.0
FAILED_REWARD = -1.0  # a candidate without faces
SCORE_PRESET = "10k"  # prediction samples per candidate (mwl.metrics preset)


@dataclass(frozen=True)
class Record:
    """One train record of the input shards: its key, source mesh and arrays (as stored)."""

    key: str
    shard: Path
    source: str
    tokenizer: dict
    arrays: dict[str, bytes]  # tokens.npy, voxels.npy, points.npy as stored

    def as_input(self):
        """The record as an ``mwl predict`` input (``SHARD.tar:KEY``): sampled from its own
        stored condition, the one its pairs carry."""
        from mwl.predict.inputs import ShardRecord

        return ShardRecord(self.shard.resolve(), self.key)


def read_records(shards: Path) -> list[Record]:
    """The train records of a prepared folder, in shard order (array members kept as bytes)."""
    from mwl.schema import split_member

    index = json.loads((shards / "index.json").read_text())
    out: list[Record] = []
    for name in sorted(index["train"]):
        members: dict[str, dict[str, bytes]] = {}
        with tarfile.open(shards / name, mode="r:") as tar:
            for member in tar:
                parts = split_member(member.name)
                if member.isfile() and parts:
                    members.setdefault(parts[0], {})[parts[1]] = tar.extractfile(member).read()
        for key, fields in members.items():
            meta = json.loads(fields["meta.json"])
            arrays = {f: fields[f] for f in ("tokens.npy", "voxels.npy", "points.npy")}
            out.append(Record(key, shards / name, meta["source"], meta["tokenizer"], arrays))
    return out


def chosen_records(records: list[Record], limit: int | None, part: int, parts: int) -> list[Record]:
    """This part's records: the first ``limit`` in an order fixed by each key's hash (a subset that
    spans the corpus, the same on every machine), then every ``parts``-th from ``part``."""
    order = sorted(records, key=lambda r: hashlib.sha256(r.key.encode()).hexdigest())
    return order[:limit][part::parts] if limit else order[part::parts]


def reward(metrics: dict, eos: bool) -> float:
    """The scalar a candidate is ranked by (higher is better), from ``mwl.metrics.evaluate_meshes``
    against the record's surface points: ``nc + completeness + 2 (1 - boundary_edge_ratio) +
    (1 - non_manifold_edge_ratio)``, less 1 without EOS; -1 without faces."""
    if not metrics.get("ok"):
        return FAILED_REWARD
    w = REWARD_WEIGHTS
    value = (
        w["nc"] * metrics["nc"]
        + w["completeness"] * metrics["completeness"]
        + w["closed"] * (1.0 - metrics["boundary_edge_ratio"])
        + w["manifold"] * (1.0 - metrics["non_manifold_edge_ratio"])
    )
    return float(value - (0.0 if eos else NO_EOS_PENALTY))


def score_candidate(tokenizer, tokens: np.ndarray, reference) -> dict:
    """Decode one candidate (faces as the model wound them) and score it: the metrics, EOS, reward."""
    from mwl.metrics import evaluate_meshes
    from mwl.predict.writer import decode_mesh

    vertices, faces, _, _ = decode_mesh(tokenizer, tokens)
    metrics = evaluate_meshes(vertices, faces, reference=reference)
    eos = bool(len(tokens) and tokens[-1, 0] == tokenizer.eos)
    keys = ("nc", "cd", "completeness", "boundary_edge_ratio", "non_manifold_edge_ratio", "watertight")
    scores = {k: (float(metrics[k]) if metrics.get("ok") else None) for k in keys}
    return {
        **scores,
        "faces": int(len(faces)),
        "rows": int(len(tokens)),
        "eos": eos,
        "reward": reward(metrics, eos),
    }


def points_reference(points: np.ndarray):
    """``mwl.metrics`` reference samples from a record's stored surface points ``[P, 6]``."""
    from scipy.spatial import cKDTree

    from mwl.metrics import ReferenceSamples, eval_normalization

    xyz = points[:, :3].astype(np.float64)
    transform = eval_normalization(xyz, None)
    normals = points[:, 3:].astype(np.float64)
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    moved = transform.apply(xyz)
    return ReferenceSamples(SCORE_PRESET, 0, transform, moved, normals, cKDTree(moved))


def select_pairs(scores: list[dict], pairs: int, margin: float) -> list[tuple[int, int]]:
    """(chosen, rejected) candidate indices: the i-th best against the i-th worst, for i < ``pairs``,
    while the best's reward exceeds the worst's by at least ``margin``."""
    order = sorted(range(len(scores)), key=lambda i: (-scores[i]["reward"], i))
    out = []
    for i in range(min(pairs, len(order) // 2)):
        best, worst = order[i], order[-1 - i]
        if scores[best]["reward"] - scores[worst]["reward"] < margin:
            break
        out.append((best, worst))
    return out


def sample(args: argparse.Namespace, inputs: list, folder: Path) -> float:
    """``mwl predict`` of the records ``inputs`` (``ShardRecord``s) into ``folder`` with every
    candidate's tokens saved (resumes: predict skips inputs whose outputs exist; nothing runs when
    all are there); its wall time."""
    from mwl.predict.inputs import input_names
    from mwl.predict.sampling import writer_flag

    if all((folder / f"{name}.json").is_file() for name in input_names(inputs)):
        return 0.0
    listing = args.out / f".pairs{_part_suffix(args)}.txt"
    listing.write_text("".join(f"{record}\n" for record in inputs))  # absolute SHARD.tar:KEY lines
    argv = [
        sys.executable,
        "-m",
        "mwl.cli",
        "predict",
        "-c",
        str(args.config),
        "--ckpt_path",
        str(args.checkpoint),
    ]
    argv += [f"--data.train={args.shards}", f"--data.predict={listing}", f"--writer.output_dir={folder}"]
    argv += [f"--writer.sampling.candidates={args.candidates}", "--writer.save_tokens=true"]
    argv += ["--writer.metrics=false", "--writer.refine=false", f"--writer.sampling.seed={args.seed}"]
    argv += [writer_flag(option) for option in args.writer]
    env = dict(os.environ)
    if args.threads is not None:
        env.update(OMP_NUM_THREADS=str(args.threads), MKL_NUM_THREADS=str(args.threads))
    start = time.perf_counter()
    subprocess.run(argv, check=True, env=env)
    return time.perf_counter() - start


def _part_suffix(args: argparse.Namespace) -> str:
    return "" if args.num_shards == 1 else f".part-{args.shard_index:05d}-of-{args.num_shards:05d}"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("shards", type=Path, help="prepared folder (its train split is sampled)")
    parser.add_argument("out", type=Path, help="output folder: pair shards, stats, the samples")
    parser.add_argument("--checkpoint", type=Path, required=True, help="the model that samples")
    parser.add_argument("--config", type=Path, default=Path("configs/learning.yaml"), help="mwl config")
    parser.add_argument("--candidates", type=int, default=8, help="samples per input (default 8)")
    parser.add_argument("--pairs-per-input", type=int, default=1, help="i-th best vs i-th worst pairs")
    parser.add_argument("--margin", type=float, default=0.05, help="least reward gap of a pair")
    parser.add_argument(
        "--chosen",
        choices=("best", "record"),
        default="best",
        help="best: the best sample against the worst; record: the record's own (real) sequence against"
        " the worst samples",
    )
    parser.add_argument(
        "--samples", type=Path, default=None, help="where the samples are or go (default OUT/samples)"
    )
    parser.add_argument("--limit", type=int, default=None, help="at most this many records (all parts)")
    parser.add_argument("--seed", type=int, default=0, help="sampling seed (writer.sampling.seed)")
    parser.add_argument(
        "--writer",
        nargs="*",
        default=[],
        help="more writer settings as KEY=VALUE, e.g. temperature=1.0 (a sampling field) or weld=true",
    )
    parser.add_argument("--threads", type=int, default=None, help="torch threads of the sampling")
    parser.add_argument("--samples-per-shard", type=int, default=64, help="pairs per output shard")
    parser.add_argument("--shard-index", type=int, default=0, help="this part of a multi-node job")
    parser.add_argument("--num-shards", type=int, default=1, help="parts of a multi-node job")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def main(args: argparse.Namespace) -> int:
    from rich.progress import track

    from data_tools.shards import ShardWriter, remove_shards, remove_temporaries
    from mwl.predict.inputs import input_names
    from mwl.predict.writer import read_candidates
    from mwl.schema import npy_bytes
    from mwl.tokenizer import MeshTokenizer

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if not 0 <= args.shard_index < args.num_shards:
        log.error("--shard-index must be in [0, --num-shards)")
        return 2
    if args.candidates < 2:
        log.error("--candidates must be at least 2 (a pair needs two samples)")
        return 2
    try:
        records = chosen_records(read_records(args.shards), args.limit, args.shard_index, args.num_shards)
    except (OSError, KeyError, ValueError) as error:
        log.error("%s: not a prepared folder (%s)", args.shards, error)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    folder = args.samples or args.out / "samples"
    inputs = [record.as_input() for record in records]
    stats_path = args.out / f"stats{_part_suffix(args)}.json"
    earlier = json.loads(stats_path.read_text()).get("sample_seconds", 0.0) if stats_path.is_file() else 0.0
    sample_seconds = earlier + sample(args, inputs, folder)  # a resumed run adds its part

    begin = time.perf_counter()
    tokenizer = MeshTokenizer.from_config(records[0].tokenizer)
    suffix = _part_suffix(args)
    remove_temporaries(args.out, args.shard_index, args.num_shards, _part_suffix(args))
    # the pairs are written anew: an earlier run's shards of this part would otherwise outlive
    # it (a run with fewer pairs leaves higher-numbered ones that data.train would still read)
    remove_shards(args.out, args.shard_index, args.num_shards)
    writer = ShardWriter(args.out, "train", args.samples_per_shard, args.shard_index, args.num_shards)
    groups, written, skipped = [], 0, 0
    try:
        for record, name in track(
            list(zip(records, input_names(inputs), strict=True)),
            description="scoring",
            disable=args.quiet,
            transient=True,
        ):
            path = folder / f"{name}.candidates.npy"
            if not path.is_file():
                skipped += 1
                log.warning("no candidates for %s (%s)", record.key, record.source)
                continue
            candidates = read_candidates(path)
            points = np.load(io.BytesIO(record.arrays["points.npy"]), allow_pickle=False)
            reference = points_reference(points)
            scores = [score_candidate(tokenizer, tokens, reference) for tokens in candidates]
            if args.chosen == "record":  # the real mesh against the model's worst samples
                own = np.load(io.BytesIO(record.arrays["tokens.npy"]), allow_pickle=False).astype(np.int64)
                own_score = {"candidate": "record", **score_candidate(tokenizer, own, reference)}
                worst_first = sorted(range(len(scores)), key=lambda i: (scores[i]["reward"], i))
                chosen = [
                    (own, own_score, candidates[j], {"candidate": j, **scores[j]})
                    for j in worst_first[: args.pairs_per_input]
                    if own_score["reward"] - scores[j]["reward"] >= args.margin
                ]
            else:
                chosen = [
                    (
                        candidates[b],
                        {"candidate": b, **scores[b]},
                        candidates[w],
                        {"candidate": w, **scores[w]},
                    )
                    for b, w in select_pairs(scores, args.pairs_per_input, args.margin)
                ]
            groups.append({"key": record.key, "rewards": [s["reward"] for s in scores], "pairs": len(chosen)})
            for i, (best, best_score, worst, worst_score) in enumerate(chosen):
                meta = {
                    "key": record.key,
                    "source": record.source,
                    "chosen": best_score,
                    "rejected": worst_score,
                    "checkpoint": str(args.checkpoint),
                    "tokenizer": record.tokenizer,
                }
                writer.write(
                    {
                        "__key__": f"{record.key}_p{i}",
                        "tokens.npy": npy_bytes(best.astype(np.int32)),
                        "rejected.npy": npy_bytes(worst.astype(np.int32)),
                        "voxels.npy": record.arrays["voxels.npy"],
                        "points.npy": record.arrays["points.npy"],
                        "meta.json": json.dumps(meta, sort_keys=True).encode(),
                    }
                )
                written += 1
    except BaseException:
        writer.abort()
        raise
    index = {"train": writer.finish(), "val": {}}
    gaps = [max(g["rewards"]) - min(g["rewards"]) for g in groups]
    stats = {
        "tokenizer": records[0].tokenizer,
        "inputs": len(records),
        "scored": len(groups),
        "without_candidates": skipped,
        "pairs": written,
        "candidates": args.candidates,
        "margin": args.margin,
        "chosen": args.chosen,
        "reward": {"weights": REWARD_WEIGHTS, "no_eos_penalty": NO_EOS_PENALTY, "failed": FAILED_REWARD},
        "reward_gap_median": float(np.median(gaps)) if gaps else None,
        "best_reward_median": float(np.median([max(g["rewards"]) for g in groups])) if groups else None,
        "sample_seconds": sample_seconds,
        "score_seconds": time.perf_counter() - begin,
        "groups": groups,
    }
    write_json(stats_path, stats)
    write_json(args.out / f"index{suffix}.json", index)
    log.info(
        "%d pairs from %d inputs (%d without candidates); sampling %.0f s, scoring %.0f s",
        written,
        len(groups),
        skipped,
        sample_seconds,
        stats["score_seconds"],
    )
    return 0
