"""Deterministic webdataset shards: fixed samples per shard, temp name + rename, reproducible tar headers.

A shard holds exactly ``samples_per_shard`` records (the last one of a split
fewer), so which record lands in which shard depends only on the ordered
stream of records, never on timing or worker count. Tar headers carry a fixed
mtime, owner and mode, so re-running (or resuming) a job gives byte-identical
files. A shard is written as ``.NAME.tmp`` and renamed when complete: a file
with a final name is always whole.
"""

from __future__ import annotations

import os
from pathlib import Path

from mwl.io import write_json
from mwl.schema import SPLITS, records_json, records_path, scan_shard, shard_name

TAR_MTIME = 946684800  # 2000-01-01T00:00:00Z, fixed so archives are reproducible


def global_shard_number(local: int, part: int, parts: int) -> int:
    """Shard numbers interleave across ``--num-shards`` parts, so names never collide: local*parts + part."""
    return local * parts + part


class ShardWriter:
    """Writes one split's records into ``OUT/{split}-%06d.tar`` with fixed-size shards.

    A resumed run passes ``start`` (records of the sources it does not process
    again) and ``skip`` (records already in finished shards, a multiple of
    ``samples_per_shard`` or all of them); records before ``skip`` are counted
    but not written again.
    """

    def __init__(
        self,
        out: Path,
        split: str,
        samples_per_shard: int,
        part: int,
        parts: int,
        start: int = 0,
        skip: int = 0,
    ) -> None:
        self.out, self.split, self.size = Path(out), split, samples_per_shard
        self.part, self.parts = part, parts
        self.count = start  # records of this split so far (written, skipped or before the resume point)
        self.skip = skip
        self._tar = None
        self._temp: Path | None = None
        self._name: str | None = None
        self._in_shard = 0

    def _open(self) -> None:
        import webdataset as wds

        local = self.count // self.size
        self._name = shard_name(self.split, global_shard_number(local, self.part, self.parts))
        self._temp = self.out / f".{self._name}.tmp"
        self._file = open(self._temp, "wb")  # noqa: SIM115 - closed in _close
        self._tar = wds.TarWriter(
            self._file, encoder=False, mtime=TAR_MTIME, user="mwl", group="mwl", mode=0o644
        )
        self._in_shard = 0

    def _close(self) -> None:
        self._tar.close()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        final = self.out / self._name
        # the record table first: a shard under its final name always has its table beside it
        write_json(records_path(final), records_json(scan_shard(self._temp), self._temp))
        os.replace(self._temp, final)
        self._tar = None

    def write(self, record: dict[str, bytes | str]) -> None:
        """Append one record (``__key__`` + ``name.npy``/``name.json`` -> bytes)."""
        if self.count < self.skip:
            self.count += 1
            return
        if self._tar is None:
            self._open()
        self._tar.write(record)
        self._in_shard += 1
        self.count += 1
        if self._in_shard == self.size:
            self._close()

    def finish(self) -> dict[str, int]:
        """Close the last (possibly short) shard; return ``{shard name: records}``."""
        if self._tar is not None:
            self._close()
        index = {}
        for local in range(-(-self.count // self.size)):
            name = shard_name(self.split, global_shard_number(local, self.part, self.parts))
            index[name] = min(self.size, self.count - local * self.size)
        return index

    def abort(self) -> None:
        """Drop the unfinished shard (on errors/interrupts), leaving only whole shards behind."""
        if self._tar is not None:
            self._tar.close()
            self._file.close()
            self._temp.unlink(missing_ok=True)
            self._tar = None


def finished_shards(out: Path, split: str, samples_per_shard: int, part: int, parts: int) -> int:
    """Records of ``split`` in this part's finished shards: the leading run of final-named files."""
    local = 0
    while (out / shard_name(split, global_shard_number(local, part, parts))).exists():
        local += 1
    return local * samples_per_shard


def remove_shards(out: Path, part: int, parts: int) -> None:
    """Delete this part's finished shards (``--overwrite`` of a run with other settings)."""
    for split in SPLITS:
        local = 0
        while (shard := out / shard_name(split, global_shard_number(local, part, parts))).exists():
            shard.unlink()
            records_path(shard).unlink(missing_ok=True)
            local += 1


def remove_temporaries(out: Path, part: int, parts: int) -> None:
    """Delete unfinished shards a killed run of this part left behind (other parts may be running)."""
    for temp in Path(out).glob(".*-*.tar.tmp"):
        number = temp.name.removesuffix(".tar.tmp").rsplit("-", 1)[-1]
        if number.isdigit() and int(number) % parts == part:
            temp.unlink(missing_ok=True)
