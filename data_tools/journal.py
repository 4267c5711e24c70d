"""The per-source journal of ``mwl-data prepare``: what makes an interrupted run resumable.

One JSON line per processed source, in source order, written before the
source's records reach a shard. With the finished shards on disk it tells a
re-run where to start (``resume_point``) and holds everything ``stats.json`` is
computed from, so a resumed run ends with the same statistics as an
uninterrupted one.
"""

from __future__ import annotations

import json
from pathlib import Path

from data_tools.sources import Source
from mwl.io import atomic_write
from mwl.schema import SPLITS


class Journal:
    """Append-only JSON lines, one per processed source, in source order; the basis of resume and stats."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def read(self, sources: list[Source]) -> list[dict]:
        """Entries that match ``sources`` (path and options) in order; stops at the first torn or
        mismatching line."""
        entries = []
        if not self.path.exists():
            return entries
        for entry in self.entries():
            if len(entries) == len(sources) or entry.get("index") != len(entries):
                break
            source = sources[len(entries)]
            if entry.get("source") != source.path or entry.get("options", {}) != source.options():
                break
            entries.append(entry)
        return entries

    def entries(self) -> list[dict]:
        """Every whole entry, in order (a finished run's journal, as merge-stats reads it)."""
        out = []
        for line in self.path.read_text().splitlines():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                break
        return out

    def rewrite(self, entries: list[dict]) -> None:
        with atomic_write(self.path, "w") as handle:
            handle.write("".join(json.dumps(e, sort_keys=True) + "\n" for e in entries))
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
