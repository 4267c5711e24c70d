"""``stats.json`` of a prepare run: built from the per-source journal, mergeable across parts.

Histograms use fixed bin edges (not data-dependent ones) so that the stats of
``--num-shards`` parts add up exactly in ``mwl-data merge-stats``. Nothing here
depends on timing, so a resumed run writes the same bytes as an uninterrupted one.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable

import numpy as np

STATS_VERSION = 2  # 2: examples per drop reason, duplicate groups, winding, zero-area faces, companions
HISTOGRAM_EDGES = {
    "faces": [0, *range(500, 20001, 500)],
    "tokens": [0, *range(250, 20001, 250)],
    "voxels": [0, *range(5000, 200001, 5000)],
}
EXAMPLES = 5  # sources named per drop reason (all of them are in ``failures``)


def histogram(values: Iterable[int], edges: list[int]) -> dict:
    """Counts per bin ``[edges[i], edges[i+1])``; the last bin is open (``>= edges[-1]``)."""
    counts = np.bincount(
        np.searchsorted(edges, np.asarray(list(values), dtype=np.int64), side="right") - 1,
        minlength=len(edges),
    )
    return {"edges": list(edges), "counts": counts.tolist()}


def _sample_quality(quality: Counter, sample: dict) -> None:
    """Add one sample's mesh figures (its journal summary) to the run's quality counters."""
    quality["with_boundary"] += sample["boundary_edges"] > 0
    quality["non_manifold"] += sample["non_manifold_edges"] > 0
    quality["boundary_edges"] += sample["boundary_edges"]
    quality["non_manifold_edges"] += sample["non_manifold_edges"]
    quality["with_winding_disagreement"] += sample.get("winding_disagreement", 0) > 0
    quality["with_zero_area_faces"] += sample.get("zero_area_faces", 0) > 0
    quality["zero_area_faces"] += sample.get("zero_area_faces", 0)


def _examples(failures: list[dict]) -> dict[str, list[str]]:
    """The first ``EXAMPLES`` sources of each drop reason."""
    out: dict[str, list[str]] = {}
    for failure in failures:
        names = out.setdefault(failure["reason"], [])
        if len(names) < EXAMPLES:
            names.append(failure["source"])
    return dict(sorted(out.items()))


def summarize(entries: list[dict], removed: list[str] = ()) -> dict:
    """Totals, drop reasons with examples, duplicate groups, mesh quality and histograms from
    the journal entries of one run (or part); ``removed``: sources of an earlier run that
    left the input (their samples are kept)."""
    dropped_sources = Counter()
    dropped_samples = Counter()
    kept_sources = 0
    samples = {"train": 0, "val": 0}
    per_sample = {name: [] for name in HISTOGRAM_EDGES}
    quality = Counter()
    failures, duplicates, companions = [], {}, []
    for entry in entries:
        dropped_samples.update(entry.get("copy_drops", {}))
        if entry.get("missing_companions"):
            companions.append({"source": entry["source"], "missing": entry["missing_companions"]})
        if entry["status"] != "ok":
            dropped_sources[entry["reason"]] += 1
            failures.append(
                {"source": entry["source"], "reason": entry["reason"], "message": entry["message"]}
            )
            if entry["reason"] == "duplicate":
                duplicates.setdefault(entry["duplicate_of"], []).append(entry["source"])
            continue
        kept_sources += 1
        for sample in entry["samples"]:
            samples[entry["split"]] += 1
            for name in HISTOGRAM_EDGES:
                per_sample[name].append(sample[name])
            _sample_quality(quality, sample)
        quality["repaired_sources"] += bool(entry.get("repaired"))
        quality["decimated_sources"] += bool(entry.get("decimated"))
        quality["sources_with_flipped_parts"] += bool(entry.get("flipped_parts"))
        quality["flipped_parts"] += entry.get("flipped_parts", 0)
    quality["sources_with_missing_companions"] = len(companions)
    faces, tokens = sum(per_sample["faces"]), sum(per_sample["tokens"])
    return {
        "sources": {
            "total": len(entries),
            "kept": kept_sources,
            "dropped": sum(dropped_sources.values()),
            "dropped_by_reason": dict(sorted(dropped_sources.items())),
            "removed": len(removed),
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
        "dropped_examples": _examples(failures),
        "duplicates": [{"kept": kept, "dropped": dropped} for kept, dropped in sorted(duplicates.items())],
        "missing_companions": companions,
        "removed_sources": list(removed),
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
    for key in ("failures", "duplicates", "missing_companions", "removed_sources"):
        merged[key] = [item for part in parts for item in part[key]]
    merged["dropped_examples"] = _examples(merged["failures"])
    return merged
