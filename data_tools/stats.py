"""``stats.json`` of a prepare run: built from the per-source journal, mergeable across parts.

Histograms use fixed bin edges (not data-dependent ones) so that the stats of
``--num-shards`` parts add up exactly in ``mwl-data merge-stats``. Nothing here
depends on timing, so a resumed run writes the same bytes as an uninterrupted one.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable

import numpy as np

STATS_VERSION = 1
HISTOGRAM_EDGES = {
    "faces": [0, *range(500, 20001, 500)],
    "tokens": [0, *range(250, 20001, 250)],
    "voxels": [0, *range(5000, 200001, 5000)],
}


def histogram(values: Iterable[int], edges: list[int]) -> dict:
    """Counts per bin ``[edges[i], edges[i+1])``; the last bin is open (``>= edges[-1]``)."""
    counts = np.bincount(
        np.searchsorted(edges, np.asarray(list(values), dtype=np.int64), side="right") - 1,
        minlength=len(edges),
    )
    return {"edges": list(edges), "counts": counts.tolist()}


def summarize(entries: list[dict]) -> dict:
    """Totals, drop reasons and histograms from the journal entries of one run (or part)."""
    dropped_sources = Counter()
    dropped_samples = Counter()
    kept_sources = 0
    samples = {"train": 0, "val": 0}
    per_sample = {name: [] for name in HISTOGRAM_EDGES}
    quality = Counter()
    failures = []
    for entry in entries:
        dropped_samples.update(entry.get("copy_drops", {}))
        if entry["status"] != "ok":
            dropped_sources[entry["reason"]] += 1
            failures.append(
                {"source": entry["source"], "reason": entry["reason"], "message": entry["message"]}
            )
            continue
        kept_sources += 1
        for sample in entry["samples"]:
            samples[entry["split"]] += 1
            for name in HISTOGRAM_EDGES:
                per_sample[name].append(sample[name])
            quality["with_boundary"] += sample["boundary_edges"] > 0
            quality["non_manifold"] += sample["non_manifold_edges"] > 0
            quality["boundary_edges"] += sample["boundary_edges"]
            quality["non_manifold_edges"] += sample["non_manifold_edges"]
        quality["repaired_sources"] += bool(entry.get("repaired"))
        quality["decimated_sources"] += bool(entry.get("decimated"))
    faces, tokens = sum(per_sample["faces"]), sum(per_sample["tokens"])
    return {
        "sources": {
            "total": len(entries),
            "kept": kept_sources,
            "dropped": sum(dropped_sources.values()),
            "dropped_by_reason": dict(sorted(dropped_sources.items())),
        },
        "samples": {
            "train": samples["train"],
            "val": samples["val"],
            "total": samples["train"] + samples["val"],
            "dropped_by_reason": dict(sorted(dropped_samples.items())),
        },
        "totals": {
            "faces": faces,
            "tokens": tokens,
            "compression_ratio": tokens / (9 * faces) if faces else None,
        },
        "quality": {key: int(quality[key]) for key in sorted(quality)},
        "histograms": {name: histogram(values, HISTOGRAM_EDGES[name]) for name, values in per_sample.items()},
        "failures": failures,
    }


def merge(parts: list[dict]) -> dict:
    """Sum the counts of several stats (parts of one job); refuse parts with different tokenizers."""
    tokenizers = {repr(sorted(part["tokenizer"].items())) for part in parts}
    if len(tokenizers) > 1:
        raise ValueError(f"cannot merge stats with different tokenizer configs: {sorted(tokenizers)}")
    merged = {key: parts[0][key] for key in ("stats_version", "mwl_version", "tokenizer", "arguments")}
    merged["arguments"] = {k: v for k, v in merged["arguments"].items() if k not in ("shard_index", "input")}
    merged["parts"] = len(parts)
    for section in ("sources", "samples"):
        merged[section] = {}
        for key in parts[0][section]:
            if key == "dropped_by_reason":
                total = Counter()
                for part in parts:
                    total.update(part[section][key])
                merged[section][key] = dict(sorted(total.items()))
            else:
                merged[section][key] = sum(part[section][key] for part in parts)
    faces = sum(part["totals"]["faces"] for part in parts)
    tokens = sum(part["totals"]["tokens"] for part in parts)
    merged["totals"] = {
        "faces": faces,
        "tokens": tokens,
        "compression_ratio": tokens / (9 * faces) if faces else None,
    }
    keys = sorted({key for part in parts for key in part["quality"]})
    merged["quality"] = {key: sum(part["quality"].get(key, 0) for part in parts) for key in keys}
    merged["histograms"] = {
        name: {
            "edges": hist["edges"],
            "counts": np.sum([p["histograms"][name]["counts"] for p in parts], 0).tolist(),
        }
        for name, hist in parts[0]["histograms"].items()
    }
    merged["shards"] = {split: sum(part["shards"][split] for part in parts) for split in parts[0]["shards"]}
    merged["failures"] = [failure for part in parts for failure in part["failures"]]
    return merged
