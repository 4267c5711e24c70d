"""BPT's blocked and patchified tokenization (Weng et al. 2025), the coordinate-level reference.

Each quantised vertex is split into a block ``q // block_size`` per axis (8^3
blocks at 7 bit) and an offset ``q % block_size`` inside it (16^3 offsets).
The mesh is traversed with BPT's own patch rule (:func:`traverse` with
``improved=False``: every chain or cycle around a center is a patch of its own).
A patch opens with the center's block from a second, special block vocabulary,
then the center's offset; each ring vertex is its offset, preceded by its block
only when the block differs from the previous vertex's. One EOS ends the mesh.

Vocabulary: offsets ``[0, S^3)``, blocks ``[S^3, S^3 + N^3)``, center blocks
``[S^3 + N^3, S^3 + 2 N^3)``, EOS ``S^3 + 2 N^3`` (``S`` block size, ``N``
blocks per axis).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mwl.geometry import DEFAULT_RESOLUTION, quantize_mesh
from mwl.tokenizer.meshweaver import as_int_tokens, faces_from_rows
from mwl.tokenizer.traversal import PATCH, resolve_backend, traverse


class BptTokenizer:
    """``encode`` -> int ``[L]`` tokens; ``decode`` -> (cells, faces).

    ``backend``: the traversal's patch loop, as for ``MeshTokenizer`` (same tokens
    either way, so it is no part of :meth:`config`).
    """

    scheme = "bpt"
    name = "bpt"

    def __init__(
        self, resolution: int = DEFAULT_RESOLUTION, block_size: int = 16, backend: str | None = None
    ) -> None:
        resolution, block_size = int(resolution), int(block_size)
        if block_size < 1 or resolution < 2 or resolution % block_size:
            raise ValueError(f"block_size {block_size} must divide resolution {resolution}")
        self.backend = resolve_backend(backend)
        self.resolution = resolution
        self.block_size = block_size
        self.blocks = resolution // block_size
        self.offsets = block_size**3
        self.block_base = self.offsets
        self.center_base = self.offsets + self.blocks**3
        self.eos = self.offsets + 2 * self.blocks**3

    def config(self) -> dict[str, Any]:
        return {
            "scheme": self.scheme,
            "resolution": self.resolution,
            "block_size": self.block_size,
            "version": 1,
        }

    def _index(self, q: np.ndarray, base: int) -> np.ndarray:
        """``(x * base + y) * base + z`` of int ``[N, 3]``."""
        return (q[:, 0] * base + q[:, 1]) * base + q[:, 2]

    def encode(self, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
        cells, faces = quantize_mesh(vertices, faces, self.resolution, normalized=True)
        seq = np.asarray(traverse(faces, len(cells), improved=False, backend=self.backend), dtype=np.int64)
        marker = seq == PATCH
        center = marker[np.flatnonzero(~marker) - 1] if len(seq) else np.zeros(0, dtype=bool)
        q = cells[seq[~marker]]
        block = self._index(q // self.block_size, self.blocks)
        offset = self._index(q % self.block_size, self.block_size)
        changed = np.ones(len(block), dtype=bool)
        changed[1:] = block[1:] != block[:-1]
        with_block = center | changed
        block_token = np.where(center, self.center_base, self.block_base) + block
        count = 1 + with_block
        tokens = np.empty(int(count.sum()) + 1, dtype=np.int64)
        end = np.cumsum(count)
        tokens[end - 1] = offset
        tokens[(end - 2)[with_block]] = block_token[with_block]
        tokens[-1] = self.eos
        return tokens.astype(np.int16 if self.eos < 32768 else np.int32)

    def decode(self, tokens: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Never raises on a 1-D integer array; what cannot form a face is skipped."""
        t = as_int_tokens(tokens, None)
        if t is None:
            t = np.zeros(0, dtype=np.int64)
        eos = np.flatnonzero(t == self.eos)
        if len(eos):
            t = t[: eos[0]]
        is_offset = (t >= 0) & (t < self.offsets)
        is_center_block = (t >= self.center_base) & (t < self.eos)
        is_block = (t >= self.block_base) & (t < self.eos)
        last_block = np.maximum.accumulate(np.where(is_block, np.arange(len(t)), -1)) if len(t) else t
        patch_all = np.cumsum(is_center_block)
        # a vertex's block must have been given inside its own patch
        has_block = (last_block >= 0) & (patch_all[np.maximum(last_block, 0)] == patch_all) & (patch_all > 0)
        block_value = (t[np.maximum(last_block, 0)] - self.block_base) % (self.blocks**3)
        rows = ~is_block  # offsets and invalid tokens; block tokens only carry state
        is_vertex = (is_offset & has_block)[rows]
        after_center_block = np.zeros(len(t), dtype=bool)
        after_center_block[1:] = is_center_block[:-1]
        center_flag = (after_center_block & is_offset)[rows]
        patch = patch_all[rows]
        b = block_value[rows]
        o = t[rows] % self.offsets
        s, n = self.block_size, self.blocks
        block_q = np.stack([b // (n * n), (b // n) % n, b % n], axis=1)
        offset_q = np.stack([o // (s * s), (o // s) % s, o % s], axis=1)
        cells = block_q * s + offset_q
        center_row = np.full(int(patch_all[-1]) + 1 if len(t) else 1, -1, dtype=np.int64)
        center_rows = np.flatnonzero(center_flag & is_vertex)
        center_row[patch[center_rows]] = center_rows
        center_row[0] = -1
        return faces_from_rows(cells, is_vertex & ~center_flag, patch, center_row, self.resolution)

    def length(self, vertices: np.ndarray, faces: np.ndarray) -> int:
        return len(self.encode(vertices, faces))
