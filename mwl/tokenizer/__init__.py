"""Mesh tokenizers: MeshWeaver's vertex-level scheme and the reference schemes it is measured against.

``MeshTokenizer`` is what the model, the data pipeline and prediction use.
``get_scheme(name)`` gives any scheme of the tokenizer benchmark by name:
``meshweaver`` (BOS form), ``center_vocab``, ``meshweaver_paper`` (BOS form, the
paper's plain traversal), ``bpt``, ``naive``. Every scheme
has ``encode(vertices, faces)``, ``decode(tokens) -> (cells, faces)``,
``length(vertices, faces)`` and ``config()``. Pure numpy.
"""

from __future__ import annotations

from mwl.tokenizer.bpt import BptTokenizer
from mwl.tokenizer.meshweaver import MeshTokenizer
from mwl.tokenizer.naive import NaiveTokenizer

SCHEMES = ("meshweaver", "center_vocab", "meshweaver_paper", "bpt", "naive")


def get_scheme(name: str) -> MeshTokenizer | BptTokenizer | NaiveTokenizer:
    """A tokenizer with the default settings (7 bit) of the scheme ``name`` (one of ``SCHEMES``)."""
    if name == "meshweaver":
        return MeshTokenizer()
    if name == "center_vocab":
        return MeshTokenizer(center_vocab=True)
    if name == "meshweaver_paper":
        return MeshTokenizer(traversal="paper")
    if name == "bpt":
        return BptTokenizer()
    if name == "naive":
        return NaiveTokenizer()
    raise ValueError(f"unknown tokenizer scheme {name!r}; choose one of {', '.join(SCHEMES)}")


__all__ = ["SCHEMES", "BptTokenizer", "MeshTokenizer", "NaiveTokenizer", "get_scheme"]
