"""Mesh and point-cloud files in and out, with errors that name the file and the reason.

``load_mesh`` reads obj/ply/stl/off/glb/gltf through trimesh and flattens scenes
with their node transforms, so a multi-part asset becomes one triangle soup in
the frame it is displayed in. A file it cannot read is refused with its real
cause: a missing optional module (charset_normalizer for non-UTF-8 text,
DracoPy for Draco-compressed glTF), a truncated STL, an undecodable glTF
compression extension. ``load_points`` reads point clouds (npy/xyz/ply).
``save_mesh`` writes atomically (temp file + rename) so an interrupted batch
never leaves a half-written mesh behind; ``atomic_write`` is that rule for
every file the package writes whole. Pure numpy + trimesh, no torch.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO

import numpy as np

from mwl.geometry import validate_mesh

MESH_SUFFIXES = (".obj", ".ply", ".stl", ".off", ".glb", ".gltf")
POINT_SUFFIXES = (".npy", ".xyz", ".txt", ".pts", ".ply")
# modules trimesh imports only for some files, and the pip name of each
_PIP_NAMES = {"charset_normalizer": "charset-normalizer", "DracoPy": "DracoPy"}
# glTF geometry-compression extensions and the module that decodes each (None: trimesh has no
# decoder); trimesh leaves the geometry of an undecoded primitive as zeros and only logs it
_GLTF_COMPRESSION = {"KHR_draco_mesh_compression": "DracoPy", "EXT_meshopt_compression": None}


def _check_file(path: Path, suffixes: tuple[str, ...], max_bytes: int | None) -> str:
    """Common checks before parsing: exists, supported suffix, not empty, not gigantic."""
    if not path.is_file():
        raise ValueError(f"{path}: not a file")
    suffix = path.suffix.lower()
    if suffix not in suffixes:
        raise ValueError(
            f"{path}: unsupported format {suffix or '(no suffix)'!r}; supported: {', '.join(suffixes)}"
        )
    size = path.stat().st_size
    if size == 0:
        raise ValueError(f"{path}: empty file")
    if max_bytes is not None and size > max_bytes:
        raise ValueError(f"{path}: file too large ({size / 2**20:.1f} MiB > {max_bytes / 2**20:.1f} MiB)")
    return suffix


def _triangles_of(geometry, name: str) -> tuple[np.ndarray, np.ndarray] | None:
    """(vertices, faces) of a trimesh geometry, or None for non-surface geometry (points, paths)."""
    faces = getattr(geometry, "faces", None)
    if faces is None or len(faces) == 0:
        return None
    return np.asarray(geometry.vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64)


def _missing_module(path: Path, suffix: str, name: str, needed_for: str = "") -> ValueError:
    """The refusal of a file that trimesh could read only with the optional module ``name``."""
    purpose = f" for {needed_for}" if needed_for else ""
    return ValueError(
        f"{path}: cannot read {suffix}: needs the Python module {name}{purpose} "
        f"(pip install {_PIP_NAMES.get(name, name)})"
    )


def _stl_truncation(path: Path) -> str | None:
    """Why an STL that gave no triangles is truncated, or None when it is not.

    An ASCII STL starts with ``solid`` and has no NUL byte in its first 84 (a binary
    one has: the high byte of its triangle count); it is truncated when it lacks
    ``endsolid``. A binary STL is truncated when it is shorter than its header's
    triangle count says. trimesh reports neither: it falls back to the ASCII reader
    (which needs charset_normalizer for binary bytes) and finds no triangles.
    """
    data = path.read_bytes()
    if data[:1024].lstrip()[:5].lower() == b"solid" and b"\x00" not in data[:84]:
        return None if b"endsolid" in data.lower() else "ASCII, ends before endsolid"
    if len(data) < 84:
        return f"binary, {len(data)} bytes, shorter than the 84-byte header"
    count = int.from_bytes(data[80:84], "little")
    if len(data) < 84 + 50 * count:
        return f"binary, header says {count} triangles ({84 + 50 * count} bytes), file has {len(data)} bytes"
    return None


def _load_error(path: Path, suffix: str, error: Exception | None) -> ValueError:
    """Why trimesh raised ``error`` on a file, or read no triangles from it (``error`` None).

    A truncated STL comes first: it is the cause even where trimesh then failed on
    a missing module. Otherwise a missing module, or the parser's own error.
    """
    if suffix == ".stl" and (truncation := _stl_truncation(path)):
        return ValueError(f"{path}: truncated STL file ({truncation})")
    if error is None:
        return ValueError(f"{path}: no triangles in file")
    if isinstance(error, ImportError) and error.name:
        return _missing_module(path, suffix, error.name)
    return ValueError(f"{path}: cannot parse {suffix} file ({type(error).__name__}: {error})")


def _gltf_compression(path: Path, suffix: str) -> list[str]:
    """The geometry-compression extensions a glb/gltf declares (``extensionsUsed``/``extensionsRequired``).

    An unreadable header gives none: the parser then names what is wrong with the file.
    """
    try:
        with open(path, "rb") as handle:
            if suffix == ".glb":  # 12-byte header, then the JSON chunk: length, type, data
                head = handle.read(20)
                if len(head) < 20 or head[:4] != b"glTF" or head[16:20] != b"JSON":
                    return []
                text = handle.read(int.from_bytes(head[12:16], "little"))
            else:
                text = handle.read()
        header = json.loads(text)
    except (OSError, ValueError):  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        return []
    if not isinstance(header, dict):
        return []
    declared = [header.get("extensionsUsed"), header.get("extensionsRequired")]
    return [name for name in _GLTF_COMPRESSION if any(isinstance(d, list) and name in d for d in declared)]


def _check_decoders(path: Path, suffix: str, compression: list[str]) -> None:
    """Refuse a glTF whose compressed geometry trimesh cannot decode here (it would read as zeros)."""
    for extension in compression:
        module = _GLTF_COMPRESSION[extension]
        if module is None:
            raise ValueError(f"{path}: unsupported glTF extension {extension} (trimesh cannot decode it)")
        try:
            importlib.import_module(module)
        except ImportError as error:
            raise _missing_module(path, suffix, module, extension) from error


def load_mesh(path: str | os.PathLike, max_bytes: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Read a triangle mesh: float64 vertices ``[V, 3]`` and int64 faces ``[F, 3]``.

    Scenes (glb/gltf, multi-object obj) are flattened: every node's geometry is
    transformed by its world transform and concatenated. Raises ``ValueError``
    naming the file for missing, unsupported, empty, oversized (``max_bytes``),
    unparsable, truncated (STL), face-less or NaN-carrying files, and for files
    that need an optional module that is not installed or a glTF compression
    extension trimesh cannot decode.
    """
    from mwl.plain_obj import read_plain_obj

    path = Path(path)
    suffix = _check_file(path, MESH_SUFFIXES, max_bytes)
    compression = _gltf_compression(path, suffix) if suffix in (".glb", ".gltf") else []
    _check_decoders(path, suffix, compression)
    # a plain OBJ (only v, f, # lines): mwl.plain_obj's C reader, trimesh's mesh ~10x faster, no trimesh import
    plain = read_plain_obj(path) if suffix == ".obj" else None
    if plain is not None:
        vertices, faces = validate_mesh(*plain, name=str(path))
        return vertices.astype(np.float64), faces
    import trimesh

    try:
        loaded = trimesh.load(str(path), file_type=suffix[1:], process=False, force=None)
    except Exception as error:  # trimesh raises many types for corrupt input
        raise _load_error(path, suffix, error) from error
    geometries = list(loaded.geometry.values()) if isinstance(loaded, trimesh.Scene) else [loaded]
    if compression and any(_triangles_of(g, "") is not None and not np.any(g.vertices) for g in geometries):
        # the decoder ran and failed (corrupt data): trimesh kept its zero placeholders
        raise ValueError(f"{path}: cannot parse {suffix} file ({', '.join(compression)} data did not decode)")
    parts: list[tuple[np.ndarray, np.ndarray]] = []
    if isinstance(loaded, trimesh.Scene):
        for node in loaded.graph.nodes_geometry:
            transform, geometry_name = loaded.graph[node]
            part = _triangles_of(loaded.geometry[geometry_name], str(path))
            if part is not None:
                vertices = trimesh.transformations.transform_points(part[0], transform)
                parts.append((vertices, part[1]))
    else:
        part = _triangles_of(loaded, str(path))
        if part is not None:
            parts.append(part)
    if not parts:
        raise _load_error(path, suffix, None)
    offsets = np.cumsum([0] + [len(v) for v, _ in parts[:-1]])
    vertices = np.concatenate([v for v, _ in parts])
    faces = np.concatenate([f + o for (_, f), o in zip(parts, offsets, strict=True)])
    vertices, faces = validate_mesh(vertices, faces, name=str(path))
    return vertices.astype(np.float64), faces


def _ply_points(path: Path) -> np.ndarray:
    """xyz (+ normals when the PLY has nx, ny, nz) of a PLY point cloud or mesh."""
    import trimesh

    try:
        loaded = trimesh.load(str(path), file_type="ply", process=False)
    except Exception as error:
        raise ValueError(f"{path}: cannot parse ply file ({type(error).__name__}: {error})") from error
    xyz = np.asarray(getattr(loaded, "vertices", np.zeros((0, 3))), dtype=np.float64)
    raw = loaded.metadata.get("_ply_raw", {}).get("vertex", {}).get("data") if loaded.metadata else None
    if raw is not None and raw.dtype.names and {"nx", "ny", "nz"} <= set(raw.dtype.names):
        normals = np.stack([raw["nx"], raw["ny"], raw["nz"]], axis=1).astype(np.float64).reshape(-1, 3)
        if len(normals) == len(xyz):
            return np.concatenate([xyz, normals], axis=1)
    return xyz


def load_points(path: str | os.PathLike, max_bytes: int | None = None) -> np.ndarray:
    """Read a point cloud: float64 ``[N, 3]`` (xyz) or ``[N, 6]`` (xyz + normals).

    npy: an ``[N, 3]`` or ``[N, 6]`` array, loaded with ``allow_pickle=False``;
    xyz/txt/pts: whitespace- or comma-separated rows with 3 or 6 columns;
    ply: the vertices, with normals when the file has ``nx ny nz``.
    """
    path = Path(path)
    suffix = _check_file(path, POINT_SUFFIXES, max_bytes)
    try:
        if suffix == ".npy":
            points = np.load(path, allow_pickle=False)
        elif suffix == ".ply":
            points = _ply_points(path)
        else:
            text = path.read_text().replace(",", " ")
            points = np.loadtxt(text.splitlines(), dtype=np.float64, ndmin=2)
    except ValueError as error:
        if str(path) in str(error):
            raise
        raise ValueError(f"{path}: cannot parse {suffix} point cloud ({error})") from error
    except Exception as error:
        raise ValueError(
            f"{path}: cannot parse {suffix} point cloud ({type(error).__name__}: {error})"
        ) from error
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] not in (3, 6):
        raise ValueError(f"{path}: point cloud must have shape (N, 3) or (N, 6), got {points.shape}")
    if len(points) == 0:
        raise ValueError(f"{path}: point cloud has no points")
    if not np.issubdtype(points.dtype, np.number) or not np.isfinite(points).all():
        raise ValueError(f"{path}: point cloud has NaN, infinite or non-numeric values")
    return points.astype(np.float64)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "wb") -> Iterator[IO]:
    """Open a temp file beside ``path`` for writing; on success it replaces ``path`` in one rename.

    Readers and resumed runs never see half a file: an exception (or a killed process) leaves
    ``path`` as it was. The file gets the permissions of a normal ``open`` (0666 less the umask),
    not ``mkstemp``'s 0600, so collaborators on a shared file system can read the outputs.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    descriptor, temp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.chmod(temp, 0o666 & ~_umask())
        with os.fdopen(descriptor, mode) as handle:
            yield handle
        os.replace(temp, path)
    except BaseException:
        Path(temp).unlink(missing_ok=True)
        raise


def write_json(path: str | os.PathLike, value: dict) -> None:
    """Write ``value`` as sorted, indented JSON atomically (the same bytes for the same value)."""
    with atomic_write(path, "w") as handle:
        handle.write(json.dumps(value, indent=1, sort_keys=True) + "\n")


def write_npy(path: str | os.PathLike, array: np.ndarray) -> None:
    """Write ``array`` as ``.npy`` atomically (no pickled objects: plain dtypes only)."""
    with atomic_write(path) as handle:
        np.save(handle, np.asarray(array), allow_pickle=False)


def save_mesh(path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Write a mesh in the format its suffix names, atomically (temp file in the same folder + rename).

    glTF is written as one file with embedded buffers, so the rename stays atomic.
    """
    import trimesh

    path = Path(path)
    vertices, faces = validate_mesh(vertices, faces, name=str(path))
    mesh = trimesh.Trimesh(np.asarray(vertices, dtype=np.float64), faces, process=False)
    file_type = path.suffix.lower().lstrip(".")
    with atomic_write(path) as handle:
        if file_type == "gltf":  # one self-contained file: buffers embedded as data URIs
            handle.write(mesh.export(file_type="gltf", embed_buffers=True)["model.gltf"])
        else:
            mesh.export(handle, file_type=file_type)
