"""Mesh tokenizers: MeshWeaver's vertex-level scheme and the reference schemes it is measured against.

``MeshTokenizer`` is what the model, the data pipeline and prediction use.
``get_scheme(name)`` gives any scheme of the tokenizer benchmark by name:
``meshweaver`` (BOS form), ``center_vocab``, ``meshweaver_paper`` (BOS form, the
paper's plain traversal), ``bpt``, ``naive``. Every scheme
has ``encode(vertices, faces)``, ``decode(tokens) -> (cells, faces)``,
``length(vertices, faces)`` and ``config()``. Pure numpy (and the optional C
patch loop of the traversal: ``backend``).
"""

from __future__ import annotations

from mwl.tokenizer.bpt import BptTokenizer
from mwl.tokenizer.meshweaver import MeshTokenizer
from mwl.tokenizer.naive import NaiveTokenizer
from mwl.tokenizer.traversal import resolve_backend

SCHEMES = ("meshweaver", "center_vocab", "meshweaver_paper", "bpt", "naive")


def get_scheme(name: str, backend: str | None = None) -> MeshTokenizer | BptTokenizer | NaiveTokenizer:
    """A tokenizer with the default settings (7 bit) of the scheme ``name`` (one of ``SCHEMES``).

    ``backend``: the traversal's patch loop (``mwl.tokenizer.traversal.resolve_backend``; None:
    native where built); checked for every scheme, used by those that traverse (not ``naive``).
    """
    backend = resolve_backend(backend)
    if name == "meshweaver":
        return MeshTokenizer(backend=backend)
    if name == "center_vocab":
        return MeshTokenizer(center_vocab=True, backend=backend)
    if name == "meshweaver_paper":
        return MeshTokenizer(traversal="paper", backend=backend)
    if name == "bpt":
        return BptTokenizer(backend=backend)
    if name == "naive":
        return NaiveTokenizer()
    raise ValueError(f"unknown tokenizer scheme {name!r}; choose one of {', '.join(SCHEMES)}")


__all__ = ["SCHEMES", "BptTokenizer", "MeshTokenizer", "NaiveTokenizer", "get_scheme"]
