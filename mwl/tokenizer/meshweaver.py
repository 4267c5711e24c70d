"""MeshWeaver's vertex-level tokenizer: one row of multi-level voxel indices per vertex (docs/tokenizer.md).

A mesh becomes ``tokens[L, n_levels]``: the patch sequence of
:mod:`mwl.tokenizer.traversal` with each vertex written as its per-level voxel
indices (:mod:`mwl.tokenizer.levels`).

BOS form (default): ``BOS, center, ring..., BOS, center, ring..., EOS`` with
``BOS = D0^3`` and ``EOS = D0^3 + 1`` at level 0 and ``PAD = -1`` in the other
levels of those rows. ``center_vocab`` (paper §4.3): no BOS rows; a center's
level-0 index is shifted by ``D0^3`` into a second range, ``EOS = 2 D0^3``.
Inside a ring the center's own cell separates two chains around it, and the
last segment of a ring that starts at its highest vertex is closed implicitly
(traversal rules 5 and 8). ``traversal="paper"`` writes the paper's plain
sequence instead (BPT's center choice, every chain or cycle a patch of its own
with its BOS, no implicit closing): longer, for reproducing the paper.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from mwl.geometry import _first_of_each, canonical_faces, quantize_mesh
from mwl.tokenizer.levels import cells_to_levels, check_partition, levels_to_cells
from mwl.tokenizer.traversal import PATCH, resolve_backend, traverse

CONFIG_VERSION = 1
TRAVERSALS = ("mwl", "paper")  # mwl: the improved rules (default); paper: the paper's plain rule


def as_int_tokens(tokens: Any, n_columns: int | None) -> np.ndarray | None:
    """``tokens`` as int64 ``[L, n_columns]`` (``[L]`` when ``n_columns`` is None), or None
    when it is no such integer array; shared by every scheme's never-raising ``decode``."""
    try:
        array = np.asarray(tokens)
    except Exception:  # ragged lists and other objects that are no array at all
        return None
    shape_ok = array.ndim == 1 if n_columns is None else array.ndim == 2 and array.shape[1] == n_columns
    if not shape_ok or array.dtype == bool or not np.issubdtype(array.dtype, np.integer):
        return None
    if array.dtype == np.uint64:
        array = np.minimum(array, np.iinfo(np.int64).max)
    return array.astype(np.int64)


def _closing_faces(
    key: np.ndarray, ring: np.ndarray, patch: np.ndarray, center: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Implicit closing faces (traversal rule 8) and the row each one follows.

    ``key``: int64 ``[L]`` canonical (z, y, x) key of each row's cell; ``ring``:
    bool ``[L]`` ring rows that are not the center; ``center``: int64 ``[L]``
    center key per row. A patch's last segment (a run of ``ring`` rows that
    ends where the patch ends) of three rows or more whose first row has the
    highest key closes with ``(center, last, first)``.
    """
    link = ring[1:] & ring[:-1] & (patch[1:] == patch[:-1])  # rows i and i + 1 in one run
    same_next = np.append(link, False)
    same_prev = np.concatenate([[False], link])
    start = ring & ~same_prev
    end = ring & ~same_next
    patch_end = np.ones(len(ring), dtype=bool)
    patch_end[:-1] = patch[1:] != patch[:-1]
    first, last = np.flatnonzero(start), np.flatnonzero(end)
    rows = np.flatnonzero(ring)
    run_max = np.maximum.reduceat(key[rows], np.flatnonzero(start[rows])) if len(rows) else key[:0]
    close = patch_end[last] & (last - first >= 2) & (key[first] == run_max)
    first, last = first[close], last[close]
    return np.stack([center[last], key[last], key[first]], axis=1), last


def faces_from_rows(
    cells: np.ndarray,
    valid: np.ndarray,
    patch: np.ndarray,
    center_row: np.ndarray,
    resolution: int,
    close: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Faces of a decoded patch sequence, cleaned and in canonical order.

    ``cells``: int64 ``[L, 3]`` per row (anything where not ``valid``);
    ``valid``: bool ``[L]`` rows that are ring vertices; ``patch``: int64 ``[L]``
    patch id per row; ``center_row``: int64 ``[P]`` row of each patch's center
    (-1: the patch has none). Consecutive valid rows of one patch form a face
    with its center; ``close`` adds the implicit closing faces of traversal
    rule 8. Degenerate and repeated faces are dropped (the first copy is kept),
    so any input gives a valid mesh.
    """
    empty = np.zeros((0, 3), dtype=np.int64)
    if len(cells) < 2:
        return empty, empty
    row_center = center_row[patch]
    valid = valid & (row_center >= 0)
    key = (cells[:, 2] * resolution + cells[:, 1]) * resolution + cells[:, 0]  # canonical (z, y, x) order
    center = np.where(valid, key[np.maximum(row_center, 0)], -1)
    pair = np.flatnonzero(valid[1:] & valid[:-1] & (patch[1:] == patch[:-1])) + 1  # second row of each pair
    tri = np.stack([center[pair], key[pair - 1], key[pair]], axis=1)  # (F, 3) cell keys
    if close:
        extra, after = _closing_faces(key, valid & (key != center), patch, center)
        tri = np.insert(tri, np.searchsorted(pair, after, side="right"), extra, axis=0)  # each after its row
    tri = tri[(tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]) & (tri[:, 0] != tri[:, 2])]
    if len(tri) == 0:
        return empty, empty
    # vertices sorted by key are in canonical order; every vertex of a dropped repeat is in its first copy
    ids, faces = np.unique(tri, return_inverse=True)
    faces = faces.reshape(-1, 3)
    faces = faces[np.sort(_first_of_each(np.sort(faces, axis=1), len(ids)))]
    x = ids % resolution
    y = (ids // resolution) % resolution
    z = ids // (resolution * resolution)
    return np.stack([x, y, z], axis=1), canonical_faces(faces, len(ids))


class MeshTokenizer:
    """Vertex-level tokenizer with multi-level indices; see the module docstring for the format.

    ``partition``: digits per level, most significant first; their product is
    the quantisation resolution. ``center_vocab``: mark patch centers with a
    second level-0 range instead of BOS rows. ``traversal``: ``"mwl"`` (the
    improved rules, default) or ``"paper"`` (the paper's plain rule; the decoder
    then never closes a ring implicitly). ``backend``: the traversal's patch loop,
    ``"native"`` (C) or ``"python"`` (the reference), None for native where it is
    built; both write the same tokens, so it is no part of :meth:`config` or equality.
    """

    scheme = "meshweaver"
    pad = PATCH

    def __init__(
        self,
        partition: Sequence[int] = (16, 8),
        center_vocab: bool = False,
        traversal: str = "mwl",
        backend: str | None = None,
    ) -> None:
        if traversal not in TRAVERSALS:
            raise ValueError(f"traversal must be one of {TRAVERSALS}, got {traversal!r}")
        self.partition = check_partition(partition)
        self.center_vocab = bool(center_vocab)
        self.traversal = traversal
        self.backend = resolve_backend(backend)
        self.n_levels = len(self.partition)
        self.resolution = int(np.prod(self.partition))
        cells0 = self.partition[0] ** 3
        if self.center_vocab:
            self.bos = None
            self.center_offset = cells0
            self.eos = 2 * cells0
        else:
            self.bos = cells0
            self.center_offset = None
            self.eos = cells0 + 1
        self.vocab_sizes = (self.eos + 1,) + tuple(d**3 for d in self.partition[1:])
        fits16 = max(self.vocab_sizes) <= np.iinfo(np.int16).max + 1
        self.dtype = np.dtype(np.int16 if fits16 else np.int32)

    @property
    def name(self) -> str:
        name = "center_vocab" if self.center_vocab else "meshweaver"
        return name if self.traversal == "mwl" else f"{name}_paper"

    def __repr__(self) -> str:
        return (
            f"MeshTokenizer(partition={self.partition}, center_vocab={self.center_vocab}, "
            f"traversal={self.traversal!r})"
        )

    def __eq__(self, other: object) -> bool:
        return isinstance(other, MeshTokenizer) and self.config() == other.config()

    def __hash__(self) -> int:
        return hash((self.partition, self.center_vocab, self.traversal))

    def config(self) -> dict[str, Any]:
        """JSON-serialisable description; ``from_config`` rebuilds an equal tokenizer.

        ``traversal`` is only written when it is ``"paper"``, so configs (and shards) of the
        default stay exactly what earlier versions wrote."""
        config = {
            "scheme": self.scheme,
            "partition": list(self.partition),
            "resolution": self.resolution,
            "center_vocab": self.center_vocab,
            "version": CONFIG_VERSION,
        }
        if self.traversal != "mwl":
            config["traversal"] = self.traversal
        return config

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> MeshTokenizer:
        """Inverse of :meth:`config`; ``ValueError`` when the config is for another scheme or inconsistent."""
        if config.get("scheme", cls.scheme) != cls.scheme:
            raise ValueError(f"tokenizer config is for scheme {config.get('scheme')!r}, not {cls.scheme!r}")
        if config.get("version", CONFIG_VERSION) != CONFIG_VERSION:
            raise ValueError(f"tokenizer config version {config.get('version')!r} is not {CONFIG_VERSION}")
        if "partition" not in config:
            raise ValueError("tokenizer config has no 'partition'")
        tokenizer = cls(
            config["partition"], bool(config.get("center_vocab", False)), config.get("traversal", "mwl")
        )
        if config.get("resolution", tokenizer.resolution) != tokenizer.resolution:
            raise ValueError(
                f"tokenizer config resolution {config['resolution']} is not prod(partition) = {tokenizer.resolution}"
            )
        return tokenizer

    def sequence(self, vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, list[int]]:
        """Quantised cells ``[V, 3]`` and the traversal's vertex-id sequence (``PATCH`` markers)."""
        cells, faces = quantize_mesh(vertices, faces, self.resolution, normalized=True)
        return cells, traverse(faces, len(cells), improved=self.traversal == "mwl", backend=self.backend)

    def encode(self, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
        """Token rows ``[L, n_levels]`` (int16, int32 when the vocabulary needs it) of one mesh.

        ``vertices``: floats in the normalised cube or integer grid cells;
        ``faces``: integer ``[F, 3]``. A mesh without faces (also one whose
        faces all collapse in quantisation) encodes to a lone EOS row.
        ``ValueError`` for NaN/inf, bad face indices or wrong shapes.
        """
        return self.encode_quantized(*quantize_mesh(vertices, faces, self.resolution, normalized=True))

    def encode_quantized(self, cells: np.ndarray, faces: np.ndarray) -> np.ndarray:
        """:meth:`encode` of a mesh that already is ``quantize_mesh``'s output (int64 cells and faces
        in canonical order, e.g. ``prepare_sample``'s): the same tokens, without quantising again
        (``quantize_mesh`` leaves its own output as it is). Other input gives other tokens."""
        seq = traverse(faces, len(cells), improved=self.traversal == "mwl", backend=self.backend)
        seq = np.asarray(seq, dtype=np.int64)
        marker = seq == PATCH
        rows = np.full((len(seq) + 1, self.n_levels), PATCH, dtype=np.int64)
        rows[np.flatnonzero(~marker)] = cells_to_levels(cells[seq[~marker]], self.partition)
        rows[-1, 0] = self.eos
        if self.center_vocab:
            rows[np.flatnonzero(marker) + 1, 0] += self.center_offset
            rows = rows[np.append(~marker, True)]
        else:
            rows[np.flatnonzero(marker), 0] = self.bos
        return rows.astype(self.dtype)

    def decode(self, tokens: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cells int64 ``[V, 3]`` and faces int64 ``[F, 3]`` (canonical order) of a token array.

        Never raises on an integer array: rows after the first EOS are ignored,
        rows with an index out of range break the ring, patches without a valid
        center and degenerate or repeated faces are dropped. Anything that is not
        a 2-D integer array with ``n_levels`` columns decodes to an empty mesh.
        """
        grid = as_int_tokens(tokens, self.n_levels)
        empty = np.zeros((0, 3), dtype=np.int64)
        if grid is None or len(grid) == 0:
            return empty, empty
        level0 = grid[:, 0]
        eos = np.flatnonzero(level0 == self.eos)
        if len(eos):
            grid, level0 = grid[: eos[0]], level0[: eos[0]]
        cells0 = self.partition[0] ** 3
        fine_ok = np.ones(len(grid), dtype=bool)
        for level, size in enumerate(self.partition[1:], start=1):
            fine_ok &= (grid[:, level] >= 0) & (grid[:, level] < size**3)
        if self.center_vocab:
            starts = (level0 >= cells0) & (level0 < 2 * cells0)
            coarse = np.where(starts, level0 - cells0, level0)
            is_cell = fine_ok & (coarse >= 0) & (coarse < cells0)
            center_flag = starts & is_cell
        else:
            starts = level0 == self.bos
            coarse = level0
            is_cell = fine_ok & (coarse >= 0) & (coarse < cells0)
            center_flag = np.zeros(len(grid), dtype=bool)
            center_flag[1:] = starts[:-1] & is_cell[1:]
        patch = np.cumsum(starts)  # patch 0: rows before the first patch start, never decoded
        center_row = np.full(int(patch[-1]) + 1 if len(patch) else 1, -1, dtype=np.int64)
        center_rows = np.flatnonzero(center_flag)
        center_row[patch[center_rows]] = center_rows
        center_row[0] = -1
        valid = is_cell & ~center_flag
        levels = grid.copy()
        levels[:, 0] = coarse
        cells = np.zeros((len(grid), 3), dtype=np.int64)
        cells[is_cell] = levels_to_cells(levels[is_cell], self.partition)
        close = self.traversal == "mwl"
        return faces_from_rows(cells, valid, patch, center_row, self.resolution, close=close)

    def length(self, vertices: np.ndarray, faces: np.ndarray) -> int:
        """Number of token rows ``encode`` gives (EOS included)."""
        return len(self.encode(vertices, faces))
