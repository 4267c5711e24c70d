"""A fast path for reading plain OBJ files: the mesh trimesh's OBJ loader gives, at C speed.

Plain OBJ is bare geometry (only ``v X Y Z``, ``f A B C`` and comment lines; the
exact dialect is in ``_obj.c``), what most converted and exported mesh collections
hold. For such a file :func:`read_plain_obj` returns the vertices and faces of the
mesh ``trimesh.load(path, process=False)`` returns (the same vertices to the bit,
the same faces: the referenced vertices in file order, the faces re-indexed to
them), about ten times faster and without importing trimesh (half a CPU-second
per process). For any other file, or where ``_obj.c`` is not built, it returns
None and the caller reads the file with trimesh. The tests compare both readers
on the shared meshes and on generated files.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from mwl.native import load_native

_native = load_native("mwl._obj")  # None where not built: the fallback gives the same results


def parse_plain_obj(text: bytes) -> tuple[np.ndarray, np.ndarray] | None:
    """Vertices float64 ``[V, 3]`` and faces int64 ``[F, 3]`` of plain OBJ ``text`` as trimesh reads it, or None."""
    if _native is None:
        return None
    rows = _native.read_plain(bytes(text))
    if rows is None:
        return None
    vertices = np.frombuffer(rows[0], dtype=np.float64).reshape(-1, 3)
    faces = np.frombuffer(rows[1], dtype=np.int64).reshape(-1, 3)
    if faces.max() >= len(vertices):
        return None  # an index past the vertices: trimesh's error message
    # trimesh (no texture or normal references): the referenced vertices, in order
    referenced = np.zeros(len(vertices), dtype=bool)
    referenced[faces] = True
    inverse = np.zeros(len(vertices), dtype=np.int64)
    inverse[referenced] = np.arange(referenced.sum())
    return vertices[referenced], inverse[faces]


def read_plain_obj(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray] | None:
    """:func:`parse_plain_obj` of a file: what ``trimesh.load(path, process=False)`` reads from a plain
    OBJ (its ``vertices`` and ``faces``), or None for any other file (or where ``_obj.c`` is not built)."""
    if _native is None:
        return None
    try:
        text = Path(path).read_bytes()
    except OSError:
        return None  # trimesh names the error
    return parse_plain_obj(text)
