"""Deterministic webdataset shards: fixed samples per shard, temp name + rename, reproducible tar headers.

A shard holds exactly ``samples_per_shard`` records (the last one a run wrote
fewer), so which record lands in which shard depends only on the ordered
stream of records, never on timing or worker count. Tar headers carry a fixed
mtime, owner and mode, so re-running (or resuming) a job gives byte-identical
files. A shard is written as ``.NAME.tmp`` and renamed when complete: a file
with a final name is always whole. The archives are written with the standard
library's ``tarfile`` in webdataset's layout (one member per field, ``KEY.FIELD``,
sorted), the bytes webdataset's ``TarWriter`` writes, without importing
webdataset (which imports torch) into the main process of ``prepare``.
"""

from __future__ import annotations

import contextlib
import io
import os
import tarfile
from pathlib import Path

from mwl.io import write_json
from mwl.schema import (
    RECORDS_SUFFIX,
    SPLITS,
    read_records,
    records_json,
    records_path,
    scan_shard,
    shard_name,
)

TAR_MTIME = 946684800  # 2000-01-01T00:00:00Z, fixed so archives are reproducible


def global_shard_number(local: int, part: int, parts: int) -> int:
    """Shard numbers interleave across ``--num-shards`` parts, so names never collide: local*parts + part."""
    return local * parts + part


class ShardWriter:
    """Writes one split's records into ``OUT/{split}-%06d.tar`` with fixed-size shards.

    ``done`` names the shards of this split already on disk with their record counts (a
    resumed or grown run; see :func:`finished_shards`): their records are counted but not
    written again, and new shards are numbered after them. ``start`` is the number of
    records of the sources not processed again (at most the records in ``done``): the
    stream of regenerated records skips the rest of ``done``'s records, then writes.
    Shards are full except the last one a finished run wrote, so a run grown later
    starts a new shard after that short one.
    """

    def __init__(
        self,
        out: Path,
        split: str,
        samples_per_shard: int,
        part: int,
        parts: int,
        start: int = 0,
        done: dict[str, int] | None = None,
    ) -> None:
        self.out, self.split, self.size = Path(out), split, samples_per_shard
        self.part, self.parts = part, parts
        self.shards = dict(done or {})  # shard name -> records, in order
        self.local = len(self.shards)  # this part's number of the next shard
        self.count = start  # records of this split so far (written, skipped or before the resume point)
        self.skip = sum(self.shards.values())
        self._tar = None
        self._temp: Path | None = None
        self._name: str | None = None
        self._in_shard = 0

    def _open(self) -> None:
        self._name = shard_name(self.split, global_shard_number(self.local, self.part, self.parts))
        self._temp = self.out / f".{self._name}.tmp"
        self._file = open(self._temp, "wb")  # noqa: SIM115 - closed in _close
        self._tar = tarfile.open(fileobj=self._file, mode="w|")  # noqa: SIM115 - closed in _close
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
        self.shards[self._name] = self._in_shard
        self.local += 1
        self._tar = None

    def write(self, record: dict[str, bytes | str]) -> None:
        """Append one record (``__key__`` + ``name.npy``/``name.json`` -> bytes)."""
        if self.count < self.skip:
            self.count += 1
            return
        if self._tar is None:
            self._open()
        key = record["__key__"]
        for name in sorted(record):  # webdataset's member order: the key's extensions, sorted
            if name == "__key__":
                continue
            value = record[name]
            data = value.encode("utf-8") if isinstance(value, str) else bytes(value)
            info = tarfile.TarInfo(f"{key}.{name}")
            info.size, info.mtime, info.mode = len(data), TAR_MTIME, 0o644
            info.uname = info.gname = "mwl"
            self._tar.addfile(info, io.BytesIO(data))
        self._in_shard += 1
        self.count += 1
        if self._in_shard == self.size:
            self._close()

    def finish(self) -> dict[str, int]:
        """Close the last (possibly short) shard; return ``{shard name: records}`` of every shard
        of this split and part, those of earlier runs included."""
        if self._tar is not None:
            self._close()
        return dict(self.shards)

    def abort(self) -> None:
        """Drop the unfinished shard (on errors/interrupts), leaving only whole shards behind.

        Closing may fail again for the reason the run failed (a full disk fails the flush);
        the temporary file is removed all the same."""
        if self._tar is not None:
            try:
                with contextlib.suppress(OSError):
                    self._tar.close()
                with contextlib.suppress(OSError):
                    self._file.close()
            finally:
                self._temp.unlink(missing_ok=True)
                self._tar = None


def finished_shards(out: Path, split: str, part: int, parts: int) -> dict[str, int]:
    """This part's finished shards of ``split`` with their record counts: the leading run of
    final-named files that are whole. A shard whose record table is missing or describes a
    file of another size is scanned; a damaged one (cut short, say) ends the run, so it and
    the shards after it are written again."""
    shards = {}
    local = 0
    while (shard := out / shard_name(split, global_shard_number(local, part, parts))).exists():
        table = read_records(shard)
        if table is None:
            table = scan_shard(shard)
            if table.damage is not None:
                break
        shards[shard.name] = len(table.keys)
        local += 1
    return shards


def remove_shards(out: Path, part: int, parts: int) -> None:
    """Delete this part's finished shards (``--overwrite`` of a run with other settings)."""
    for split in SPLITS:
        local = 0
        while (shard := out / shard_name(split, global_shard_number(local, part, parts))).exists():
            shard.unlink()
            records_path(shard).unlink(missing_ok=True)
            local += 1


def remove_temporaries(out: Path, part: int, parts: int, suffix: str) -> None:
    """Delete what a killed run of this part left behind (other parts may be running): unfinished
    shards (``.NAME.tar.tmp``), record tables (``.NAME.tar.records.json.*.tmp``, a kill between
    a table's temporary file and its rename), and the temporaries of this part's stats, index
    and ``.prepare/`` files (``suffix``: the part's, empty for a one-part job)."""
    out = Path(out)
    for temp in [*out.glob(".*-*.tar.tmp"), *out.glob(f".*-*.tar{RECORDS_SUFFIX}.*.tmp")]:
        number = temp.name.split(".tar", 1)[0].rsplit("-", 1)[-1]
        if number.isdigit() and int(number) % parts == part:
            temp.unlink(missing_ok=True)
    names = [f"stats{suffix}.json", f"index{suffix}.json"]
    if not suffix:
        names += [f"{split}.wids.json" for split in SPLITS]
    for name in names:
        for temp in out.glob(f".{name}.*.tmp"):
            temp.unlink(missing_ok=True)
    for temp in (out / ".prepare").glob(f".*{suffix}.*.tmp"):
        temp.unlink(missing_ok=True)
