"""The naive reference scheme: nine coordinate tokens per face (paper eq. 1).

Faces in canonical order, each written as its three vertices' quantised
``x, y, z``; the compression ratio is 1 by definition. Used as the baseline
row of the tokenizer benchmark.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mwl.geometry import DEFAULT_RESOLUTION, quantize_mesh
from mwl.tokenizer.meshweaver import as_int_tokens, faces_from_rows


class NaiveTokenizer:
    """``encode`` -> int ``[9 F]`` coordinates; ``decode`` -> (cells, faces)."""

    scheme = "naive"
    name = "naive"

    def __init__(self, resolution: int = DEFAULT_RESOLUTION) -> None:
        if int(resolution) < 2:
            raise ValueError(f"resolution must be >= 2, got {resolution}")
        self.resolution = int(resolution)

    def config(self) -> dict[str, Any]:
        return {"scheme": self.scheme, "resolution": self.resolution, "version": 1}

    def encode(self, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
        cells, faces = quantize_mesh(vertices, faces, self.resolution, normalized=True)
        return cells[faces].reshape(-1).astype(np.int16 if self.resolution <= 32768 else np.int32)

    def decode(self, tokens: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Never raises on a 1-D integer array; out-of-range coordinates drop their face."""
        coords = as_int_tokens(tokens, None)
        if coords is None:
            coords = np.zeros(0, dtype=np.int64)
        n = len(coords) // 9
        vertex = coords[: 9 * n].reshape(n, 3, 3)  # (F, corner, xyz)
        ok = ((vertex >= 0) & (vertex < self.resolution)).all(axis=(1, 2))
        # each face as a patch of its own: center = first corner, ring = the other two
        cells = np.stack([vertex[ok, 1], vertex[ok, 2]], axis=1).reshape(-1, 3)
        centers = vertex[ok, 0]
        all_cells = np.concatenate([cells, centers])
        n_ok = int(ok.sum())
        valid = np.concatenate([np.ones(2 * n_ok, dtype=bool), np.zeros(n_ok, dtype=bool)])
        patch = np.concatenate([np.repeat(np.arange(n_ok), 2), np.full(n_ok, -1)])
        center_row = 2 * n_ok + np.arange(n_ok)
        return faces_from_rows(all_cells, valid, patch, center_row, self.resolution)

    def length(self, vertices: np.ndarray, faces: np.ndarray) -> int:
        return len(self.encode(vertices, faces))
