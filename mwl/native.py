"""The optional C parts (``mwl/_voxels.c``, ``mwl/_obj.c``, ``mwl/tokenizer/_traverse.c``): each
has a pure-Python fallback that gives the same results, so the choice between them is about
speed only. One rule for picking: the native part where it is built, unless asked otherwise."""

from __future__ import annotations

import importlib
from types import ModuleType


def load_native(name: str) -> ModuleType | None:
    """The built C module ``name`` (``"mwl._voxels"``), or None where it was not built (no C
    compiler at install): its pure-Python fallback then gives the same results."""
    try:
        return importlib.import_module(name)
    except ImportError:
        return None


def choose_backend(
    backend: str | None, *, native: ModuleType | None, fallback: str, what: str, source: str
) -> str:
    """``backend`` checked (``"native"`` or ``fallback``), or for None the default: ``"native"``
    where ``native`` (the built module) exists, else ``fallback``.

    ``ValueError`` for an unknown name, or for ``"native"`` where ``source`` is not built;
    ``what`` names the part in the message (``"voxelizer"``, ``"traversal"``).
    """
    if backend is None:
        return fallback if native is None else "native"
    if backend not in ("native", fallback):
        raise ValueError(f"{what} backend {backend!r} is not 'native' or {fallback!r}")
    if backend == "native" and native is None:
        raise ValueError(f"the native {what} backend is not built ({source}); use {fallback!r}")
    return backend
