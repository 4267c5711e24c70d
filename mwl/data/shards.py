"""Finding shards and what they hold: shard specs (folders, brace patterns, URLs), the tokenizer
check against ``stats.json``, and ``ShardIndex`` (every sample's lengths and byte offsets,
from the record tables or a scan of the tars)."""

from __future__ import annotations

import json
import os
import tarfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from braceexpand import braceexpand
from lightning.pytorch.utilities import rank_zero_warn

from mwl.schema import (
    ARRAY_FIELDS,
    INDEX_NAME,
    STATS_NAME,
    child_of,
    decode_members,
    is_url,
    open_binary,
    parent_of,
    read_text,
    shard_table,
)


def _as_list(spec: str | Sequence[str]) -> list[str]:
    return [spec] if isinstance(spec, str | os.PathLike) else [str(s) for s in spec]


def _index_json(directory: Path) -> dict:
    path = directory / INDEX_NAME
    if not path.is_file():
        return {}
    return json.loads(path.read_text())


def _names_shards(url: str) -> bool:
    """A remote spec that names shards (a ``.tar`` or a brace pattern), not a folder."""
    return url.endswith(".tar") or "{" in url


def resolve_shards(spec: str | Sequence[str], split: str) -> list[Path | str]:
    """Shard locations of ``split`` ("train" or "val") named by ``spec``.

    ``spec`` is a brace pattern (``shards/train-{000000..000009}.tar``), a plain
    path, a directory (its ``index.json`` lists the split's shards, else
    ``<split>-*.tar`` inside it), or a list of these. Remote shards are fsspec URLs
    (``s3://``, ``gs://``, ``https://``, …, with the matching fsspec backend installed):
    a URL ending in ``.tar`` (brace patterns too) is a shard, any other URL a folder whose
    ``index.json`` lists them. Samples are read by byte offset (range requests), so
    ``pipe:`` streams cannot be read and are refused.
    """
    paths: list[Path | str] = []
    for item in _as_list(spec):
        text = str(item)
        if text.startswith("pipe:"):
            raise ValueError(
                f"{text}: pipe: streams cannot be read by byte offset; give the shards as paths or "
                "fsspec URLs (s3://, gs://, https://), which mwl reads with range requests"
            )
        if is_url(text):
            if _names_shards(text):
                paths += list(braceexpand(text))
                continue
            listing = read_text(child_of(text, INDEX_NAME))
            if listing is None:
                raise ValueError(
                    f"{text}: no {INDEX_NAME} there (a remote folder needs one to list its shards)"
                )
            paths += [child_of(text, name) for name in sorted(json.loads(listing).get(split, {}))]
            continue
        path = Path(item)
        if path.is_dir():
            listed = _index_json(path).get(split)
            names = (
                sorted(listed) if listed is not None else sorted(p.name for p in path.glob(f"{split}-*.tar"))
            )
            paths += [path / name for name in names]
        else:
            paths += [Path(p) for p in braceexpand(str(item))]
    missing = [str(p) for p in paths if not is_url(p) and not Path(p).is_file()]
    if missing:
        raise ValueError(
            f"{split} shards not found: {', '.join(missing[:5])}{' …' if len(missing) > 5 else ''}"
        )
    return paths


def sibling_val_spec(train: str | Sequence[str]) -> list[str]:
    """The ``val-*`` shards beside the train shards: what validation reads by default."""
    directories = set()
    for item in _as_list(train):
        if str(item).startswith("pipe:"):  # a command names no folder: no default validation
            continue
        if is_url(item):  # a remote folder, or the folder of a remote shard pattern
            directories.add(str(parent_of(item)) if _names_shards(str(item)) else str(item))
        else:
            directories.add(str(Path(item) if Path(item).is_dir() else Path(item).parent))
    return sorted(directories)


def _canonical(config: dict) -> str:
    return json.dumps(config, sort_keys=True)


def shard_tokenizer_config(directory: Path | str, first_shard: Path | str | None = None) -> dict | None:
    """The tokenizer config shards in ``directory`` were written with (stats.json, else a meta.json)."""
    stats = read_text(child_of(directory, STATS_NAME))
    if stats is not None:
        config = json.loads(stats).get("tokenizer")
        if config is not None:
            return config
    if first_shard is None:
        return None
    with open_binary(first_shard) as raw, tarfile.open(fileobj=raw, mode="r:") as tar:
        for member in tar:
            if member.name.endswith(".meta.json"):
                return json.loads(tar.extractfile(member).read()).get("tokenizer")
    return None


def check_tokenizer(shards: Sequence[Path | str], expected: dict) -> None:
    """Refuse shards whose tokenizer config differs from the model's, printing both."""
    by_directory: dict[Path | str, Path | str] = {}
    for shard in shards:
        by_directory.setdefault(parent_of(shard), shard)
    for directory, first in by_directory.items():
        found = shard_tokenizer_config(directory, first)
        if found is None:
            raise ValueError(
                f"{directory}: no tokenizer config in stats.json or meta.json; re-run `mwl-data prepare`"
            )
        if _canonical(found) != _canonical(expected):
            raise ValueError(
                f"{directory}: shards were tokenized with {_canonical(found)}, but the model's tokenizer is "
                f"{_canonical(expected)}; re-run `mwl-data prepare` with the model's partition/center_vocab "
                "or change the model config to match the shards"
            )


# --------------------------------------------------------------------------- index


@dataclass
class ShardIndex:
    """Where every sample's arrays lie inside the shards, and its token length.

    Compact numpy arrays so that worker processes get it cheaply.
    shard:   (N,) int32 index into ``paths``
    offsets: (N, 6) int64 byte offsets of the tokens/voxels/points payloads and of the optional
             mesh vertices/faces (``MESH_FIELDS``) and rejected sequence (``PAIR_FIELDS``; -1 where
             the record has none), in ``ARRAY_FIELDS`` order
    sizes:   (N, 6) int64 payload sizes
    lengths: (N,) int64 token rows L per sample
    keys:    (N,) str ``__key__`` per sample
    voxels:  (N,) int64 occupied voxels per sample (what the memory model needs besides L)
    crc32:   (N, 6) int64 CRC-32 of each payload from the record table; -1 where absent or unknown
             (a shard scanned for want of a table is read unchecked)
    """

    paths: list[str]
    shard: np.ndarray
    offsets: np.ndarray
    sizes: np.ndarray
    lengths: np.ndarray
    keys: np.ndarray
    voxels: np.ndarray
    crc32: np.ndarray

    def __len__(self) -> int:
        return len(self.lengths)

    @classmethod
    def build(cls, shards: Sequence[Path], max_length: int | None = None) -> ShardIndex:
        """Each shard's record table (``mwl.schema.shard_table``: its ``.records.json``, else a scan of
        the tar and array headers); drop samples longer than ``max_length``."""
        tables = []
        for path in shards:
            table = shard_table(path)
            if table.damage is not None:
                rank_zero_warn(
                    f"{path}: {table.damage}; using the {len(table.keys)} complete samples before it"
                )
            tables.append(table)
        width = len(ARRAY_FIELDS)
        index = cls(
            paths=[str(p) for p in shards],
            shard=np.concatenate(
                [np.full(len(t.keys), i, dtype=np.int32) for i, t in enumerate(tables)]
                or [np.zeros(0, np.int32)]
            ),
            offsets=np.concatenate([t.offsets for t in tables] or [np.zeros((0, width), np.int64)]),
            sizes=np.concatenate([t.sizes for t in tables] or [np.zeros((0, width), np.int64)]),
            lengths=np.concatenate([t.lengths for t in tables] or [np.zeros(0, np.int64)]),
            keys=np.asarray([k for t in tables for k in t.keys], dtype=str),
            voxels=np.concatenate([t.voxels for t in tables] or [np.zeros(0, np.int64)]),
            crc32=np.concatenate(
                [t.crc32 if t.crc32 is not None else np.full_like(t.offsets, -1) for t in tables]
                or [np.zeros((0, width), np.int64)]
            ),
        )
        if max_length is not None:
            keep = index.lengths <= max_length
            if not keep.all():
                rank_zero_warn(
                    f"dropping {(~keep).sum()} of {len(keep)} samples longer than max_length={max_length}"
                )
            index = index.subset(np.flatnonzero(keep))
        return index

    def subset(self, rows: np.ndarray) -> ShardIndex:
        return ShardIndex(
            self.paths,
            self.shard[rows],
            self.offsets[rows],
            self.sizes[rows],
            self.lengths[rows],
            self.keys[rows],
            self.voxels[rows],
            self.crc32[rows],
        )


class _ShardFiles:
    """Open shard files once per process (worker processes get their own handles)."""

    def __init__(self, paths: Sequence[str]) -> None:
        self.paths = list(paths)
        self._handles: dict[int, object] = {}
        self._pid = os.getpid()

    def read(self, shard: int, offset: int, size: int):
        if self._pid != os.getpid():  # forked: never share file positions with the parent
            self._handles, self._pid = {}, os.getpid()
        handle = self._handles.get(shard)
        if handle is None:
            handle = self._handles[shard] = open_binary(self.paths[shard])  # kept open on purpose
        handle.seek(offset)
        return handle.read(size)

    def __getstate__(self) -> dict:
        return {"paths": self.paths}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["paths"])


def read_arrays(
    files: _ShardFiles, index: ShardIndex, row: int, fields: Sequence[str]
) -> dict[str, np.ndarray]:
    """The arrays ``fields`` (members of ``ARRAY_FIELDS``) of sample ``row`` of ``index``, by
    name stem, each checked against its CRC-32 (``DamagedRecord`` naming it when it differs)."""
    shard = int(index.shard[row])
    return decode_members(
        lambda offset, size: files.read(shard, offset, size),
        offsets=index.offsets[row],
        sizes=index.sizes[row],
        crc32=index.crc32[row],
        fields=fields,
        name=f"{index.paths[shard]}:{index.keys[row]}",
    )
