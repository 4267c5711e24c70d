"""The shard format in one place: record fields and dtypes, the key split, file names, member
bytes, and the per-shard record table that lets training start without reading a tar.

A shard ``{split}-{number:06d}.tar`` holds records ``KEY.tokens.npy``, ``KEY.voxels.npy``,
``KEY.points.npy``, ``KEY.meta.json`` and, with ``prepare --store-mesh``, ``KEY.mesh_vertices.npy``
and ``KEY.mesh_faces.npy`` (docs/data.md). A preference pair of ``mwl-data pairs`` also holds
``KEY.rejected.npy``, the rejected sequence beside the chosen one in ``tokens.npy``
(docs/posttraining.md). Beside it, ``prepare`` writes the shard's record
table ``{shard}.records.json``: the shard's size and sha256, and per record its key, token
rows, voxel count and the byte offset, size and CRC-32 of every array member (the loader checks
each member it reads against its CRC, so bit rot is named instead of trained on). ``shard_table``
reads it when it matches the shard's size and scans the tar otherwise (older shards, or a table
that was not copied along; such records are read unchecked).
"""

from __future__ import annotations

import hashlib
import io
import json
import re
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

SPLITS = ("train", "val")
FIELDS = ("tokens.npy", "voxels.npy", "points.npy")  # every record
MESH_FIELDS = ("mesh_vertices.npy", "mesh_faces.npy")  # the normalised mesh, for online augmentation
PAIR_FIELDS = ("rejected.npy",)  # a preference pair's rejected sequence (tokens.npy is the chosen one)
ARRAY_FIELDS = FIELDS + MESH_FIELDS + PAIR_FIELDS
META_FIELD = "meta.json"
DTYPES = {  # what prepare writes, per array member
    "tokens.npy": ("int16", "int32"),
    "voxels.npy": ("int16",),
    "points.npy": ("float16",),
    "mesh_vertices.npy": ("float32",),
    "mesh_faces.npy": ("int32",),
    "rejected.npy": ("int16", "int32"),
}
INDEX_NAME, STATS_NAME = "index.json", "stats.json"
WIDS_SUFFIX = ".wids.json"  # {split}.wids.json: the same shard list for webdataset's wids
RECORDS_SUFFIX = ".records.json"
RECORDS_VERSION = 1
KEY_EXT = re.compile(r"^((?:.*/|)[^./]+)[.]([^/]*)$")  # webdataset's key / extension split
COMPRESSED = ((b"\x1f\x8b", "gzip"), (b"BZh", "bzip2"), (b"\xfd7zXZ", "xz"), (b"\x28\xb5\x2f\xfd", "zstd"))


def is_url(location: str | Path) -> bool:
    """Whether ``location`` names a remote file (``s3://``, ``gs://``, ``https://``, … through fsspec)."""
    return "://" in str(location) and not str(location).startswith("file://")


def open_binary(location: str | Path):
    """A seekable binary file for a local path or an fsspec URL (remote reads use range requests)."""
    if is_url(location):
        import fsspec

        return fsspec.open(str(location), "rb").open()
    return open(str(location).removeprefix("file://"), "rb")


def location_size(location: str | Path) -> int:
    if is_url(location):
        import fsspec

        fs, path = fsspec.core.url_to_fs(str(location))
        return int(fs.size(path))
    return Path(str(location).removeprefix("file://")).stat().st_size


def read_text(location: str | Path) -> str | None:
    """The text of a local or remote file; None when it does not exist."""
    try:
        with open_binary(location) as handle:
            return handle.read().decode("utf-8")
    except OSError:  # FileNotFoundError included, also for a URL that answers 404
        return None


def parent_of(location: str | Path) -> str | Path:
    """The folder of a shard: a Path locally, the URL up to its last ``/`` remotely."""
    return str(location).rsplit("/", 1)[0] if is_url(location) else Path(location).parent


def child_of(folder: str | Path, name: str) -> str | Path:
    return f"{str(folder).rstrip('/')}/{name}" if is_url(folder) else Path(folder) / name


def shard_name(split: str, number: int) -> str:
    return f"{split}-{number:06d}.tar"


def split_member(name: str) -> tuple[str, str] | None:
    """``(key, field)`` of a tar member name, as webdataset splits it; None when it has no field."""
    match = KEY_EXT.match(name)
    return (match.group(1), match.group(2)) if match else None


def npy_bytes(array: np.ndarray) -> bytes:
    """The ``.npy`` file of an array (no pickling possible: numeric dtypes only)."""
    if array.dtype == object:
        raise ValueError("refusing to write an object array (it would need pickle)")
    buffer = io.BytesIO()
    np.save(buffer, np.ascontiguousarray(array), allow_pickle=False)
    return buffer.getvalue()


def json_bytes(value: dict) -> bytes:
    return json.dumps(value, sort_keys=True, separators=(",", ":")).encode()


def npy_shape(handle, name: str) -> tuple[int, ...]:
    """Shape from the ``.npy`` header at the handle's position; refuses object arrays."""
    try:
        fmt = np.lib.format
        version = fmt.read_magic(handle)
        read_header = fmt.read_array_header_1_0 if version == (1, 0) else fmt.read_array_header_2_0
        shape, _, dtype = read_header(handle)
    except ValueError as error:
        raise ValueError(f"{name}: not a .npy array ({error})") from error
    if dtype.hasobject:
        raise ValueError(f"{name}: object arrays are refused (nothing is unpickled)")
    return shape


@dataclass
class ShardTable:
    """Where each record of one shard lies: what training needs to read records by offset."""

    keys: list[str]
    lengths: np.ndarray  # (n,) token rows
    voxels: np.ndarray  # (n,) occupied voxels
    offsets: np.ndarray  # (n, len(ARRAY_FIELDS)) byte offset of each member's data; -1: absent
    sizes: np.ndarray  # (n, len(ARRAY_FIELDS)) its size in bytes; -1: absent
    damage: str | None = None  # why the scan stopped early (truncated or corrupt shard)
    crc32: np.ndarray | None = None  # (n, len(ARRAY_FIELDS)) CRC-32 of each member's data; -1: absent


def scan_shard(path: str | Path) -> ShardTable:
    """Read a shard's tar headers and array headers. A truncated or corrupt shard gives the
    complete records before the damage (``damage`` says where); compressed shards are refused."""
    import tarfile

    size = location_size(path)
    members: dict[str, dict[str, tarfile.TarInfo]] = {}
    damage = None
    keys, lengths, voxels, offsets, sizes = [], [], [], [], []
    with open_binary(path) as handle:  # one handle (one connection for a URL) for the whole scan
        magic = handle.read(6)
        for prefix, kind in COMPRESSED:
            if magic.startswith(prefix):
                raise ValueError(
                    f"{path}: a {kind}-compressed shard; mwl reads samples by byte offset from"
                    " uncompressed .tar shards (decompress it, or prepare again)"
                )
        handle.seek(0)
        try:
            for member in tarfile.open(fileobj=handle, mode="r:"):
                if member.offset_data + member.size > size:
                    damage = f"member {member.name} runs past the end of the file"
                    break
                parts = split_member(member.name)
                if member.isfile() and parts and parts[1] in ARRAY_FIELDS:
                    members.setdefault(parts[0], {})[parts[1]] = member
        except tarfile.TarError as error:
            damage = str(error)
        if damage is not None:
            members = {key: fields for key, fields in members.items() if all(f in fields for f in FIELDS)}
            intact = max((m.offset_data + m.size for f in members.values() for m in f.values()), default=0)
            damage = f"truncated or corrupt after byte {intact} of {size} ({damage})"
        for key, fields in members.items():
            absent = [f for f in FIELDS if f not in fields]
            if absent:
                raise ValueError(f"{path}: sample {key!r} lacks {', '.join(absent)}")
            shapes = []
            for field in ("tokens.npy", "voxels.npy"):
                handle.seek(fields[field].offset_data)
                shapes.append(npy_shape(handle, f"{path}:{key}.{field}")[0])
            keys.append(key)
            lengths.append(shapes[0])
            voxels.append(shapes[1])
            offsets.append([fields[f].offset_data if f in fields else -1 for f in ARRAY_FIELDS])
            sizes.append([fields[f].size if f in fields else -1 for f in ARRAY_FIELDS])
    width = len(ARRAY_FIELDS)
    return ShardTable(
        keys,
        np.asarray(lengths, dtype=np.int64),
        np.asarray(voxels, dtype=np.int64),
        np.asarray(offsets, dtype=np.int64).reshape(-1, width),
        np.asarray(sizes, dtype=np.int64).reshape(-1, width),
        damage,
    )


def records_path(shard: str | Path) -> str | Path:
    return f"{shard}{RECORDS_SUFFIX}" if is_url(shard) else Path(f"{shard}{RECORDS_SUFFIX}")


def member_crc32(table: ShardTable, shard: Path) -> np.ndarray:
    """``(n, len(ARRAY_FIELDS))`` CRC-32 of every member's data in ``shard`` (-1 where absent)."""
    crc = np.full(table.offsets.shape, -1, dtype=np.int64)
    with open(shard, "rb") as handle:
        for (row, column), offset in np.ndenumerate(table.offsets):
            if offset >= 0:
                handle.seek(int(offset))
                crc[row, column] = zlib.crc32(handle.read(int(table.sizes[row, column])))
    return crc


def records_json(table: ShardTable, shard: Path) -> dict:
    """The record table file's content for ``shard`` (its size, sha256 and per-member CRC-32 included)."""
    return {
        "version": RECORDS_VERSION,
        "bytes": Path(shard).stat().st_size,
        "sha256": file_sha256(shard),
        "fields": list(ARRAY_FIELDS),
        "keys": table.keys,
        "lengths": table.lengths.tolist(),
        "voxels": table.voxels.tolist(),
        "offsets": table.offsets.tolist(),
        "sizes": table.sizes.tolist(),
        "crc32": member_crc32(table, shard).tolist(),
    }


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def wids_index(split: str, shards: dict[str, int], folder: Path) -> dict:
    """A ``wids`` shard index (``{split}.wids.json``) of the ``shards`` (name -> samples) in ``folder``;
    shard urls are relative to the index file."""
    return {
        "__kind__": "wids-shard-index-v1",
        "wids_version": 1,
        "name": f"mwl-{split}",
        "shardlist": [
            {"url": name, "nsamples": count, "filesize": (folder / name).stat().st_size}
            for name, count in shards.items()
        ],
    }


def read_records(shard: str | Path) -> ShardTable | None:
    """The shard's record table, or None when it is absent, of another version or describes a
    file of another size (so the caller scans the tar instead). A table of the same version whose
    fields are the first of today's (written before ``PAIR_FIELDS``) is read with those absent."""
    text = read_text(records_path(shard))
    try:
        data = json.loads(text) if text is not None else None
    except ValueError:
        return None
    fields = data.get("fields") if isinstance(data, dict) else None
    if (
        not isinstance(fields, list)
        or data.get("version") != RECORDS_VERSION
        or fields != list(ARRAY_FIELDS[: len(fields)])
        or data.get("bytes") != location_size(shard)
    ):
        return None
    # a table written before the later fields (PAIR_FIELDS) existed: those members are absent
    absent = np.full((len(data["keys"]), len(ARRAY_FIELDS) - len(fields)), -1, dtype=np.int64)

    def columns(name: str) -> np.ndarray:
        return np.concatenate([np.asarray(data[name], dtype=np.int64).reshape(-1, len(fields)), absent], 1)

    return ShardTable(
        list(data["keys"]),
        np.asarray(data["lengths"], dtype=np.int64),
        np.asarray(data["voxels"], dtype=np.int64),
        columns("offsets"),
        columns("sizes"),
        crc32=columns("crc32") if "crc32" in data else None,  # tables of an earlier mwl have none
    )


def shard_table(shard: str | Path) -> ShardTable:
    """The record table of ``shard``: from its ``.records.json`` when valid, else by a scan."""
    return read_records(shard) or scan_shard(shard)


# --------------------------------------------------------------------------- reading records


class DamagedRecord(ValueError):
    """A record member whose bytes no longer match the CRC-32 its record table holds."""


def check_crc32(data: bytes, expected: int, name: str) -> None:
    """Raise ``DamagedRecord`` naming ``name`` unless the CRC-32 of ``data`` is ``expected`` (-1: unknown)."""
    if expected >= 0 and zlib.crc32(data) != expected:
        raise DamagedRecord(
            f"{name}: its bytes differ from the CRC-32 recorded at prepare time (a damaged copy or bit rot;"
            " `mwl-data inspect --verify` checks every shard; restore the shard or prepare it again)"
        )


def load_npy(data: bytes, name: str) -> np.ndarray:
    """One ``.npy`` member's array (``allow_pickle=False``); ``ValueError`` naming ``name``."""
    try:
        return np.load(io.BytesIO(data), allow_pickle=False)
    except ValueError as error:
        raise ValueError(f"{name}: cannot decode .npy ({error})") from error


def decode_members(
    read, *, offsets: np.ndarray, sizes: np.ndarray, crc32: np.ndarray | None, fields, name: str
) -> dict[str, np.ndarray]:
    """The arrays ``fields`` (members of ``ARRAY_FIELDS``) of one record, by name stem: each read
    with ``read(offset, size) -> bytes`` at the record's ``offsets``/``sizes`` (its row of a record
    table), checked against its CRC-32 (-1 or no ``crc32``: unknown) and decoded."""
    arrays = {}
    for field in fields:
        column = ARRAY_FIELDS.index(field)
        data = read(int(offsets[column]), int(sizes[column]))
        check_crc32(data, -1 if crc32 is None else int(crc32[column]), f"{name}.{field}")
        arrays[field.split(".")[0]] = load_npy(data, f"{name}.{field}")
    return arrays


def read_record(
    shard: str | Path, key: str, fields, table: ShardTable | None = None
) -> dict[str, np.ndarray]:
    """The arrays ``fields`` of the record ``key`` of one shard, through its record ``table``
    (read when not given; a caller reading many records passes it) (``ValueError`` naming the
    shard when it holds no such record)."""
    table = table or shard_table(shard)
    if key not in table.keys:
        raise ValueError(f"{shard}: no record {key!r}")
    row = table.keys.index(key)
    with open_binary(shard) as handle:

        def read(offset: int, size: int) -> bytes:
            handle.seek(offset)
            return handle.read(size)

        return decode_members(
            read,
            offsets=table.offsets[row],
            sizes=table.sizes[row],
            crc32=None if table.crc32 is None else table.crc32[row],
            fields=fields,
            name=f"{shard}:{key}",
        )
