"""Multi-level voxel indices of grid cells (paper §3.2, docs/tokenizer.md).

A coordinate ``q`` in ``[0, R)`` with ``R = prod(partition)`` is written in the
mixed radix ``partition``: its level-``l`` digit is
``(q // prod(partition[l+1:])) % partition[l]``, most significant first. The three
digits of a cell at one level form that level's index ``(dx * D + dy) * D + dz``
in ``[0, D^3)``, so level ``l`` names one of the ``D_l^3`` children of the cell
chosen at level ``l - 1``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def check_partition(partition: Sequence[int]) -> tuple[int, ...]:
    """Return ``partition`` as a tuple of ints >= 2; ``ValueError`` otherwise."""
    try:
        parts = tuple(int(d) for d in partition)
    except (TypeError, ValueError):
        raise ValueError(f"partition must be a sequence of integers, got {partition!r}") from None
    if not parts or any(d < 2 for d in parts) or any(d != p for d, p in zip(parts, partition, strict=True)):
        raise ValueError(f"partition must be a non-empty sequence of integers >= 2, got {partition!r}")
    return parts


def _strides(partition: tuple[int, ...]) -> np.ndarray:
    """``prod(partition[l+1:])`` per level, int64 ``[n_levels]``."""
    return np.array([int(np.prod(partition[level + 1 :], dtype=np.int64)) for level in range(len(partition))])


def cells_to_levels(cells: np.ndarray, partition: Sequence[int]) -> np.ndarray:
    """Per-level voxel indices of grid cells: int64 ``[N, 3]`` -> int64 ``[N, n_levels]``."""
    parts = check_partition(partition)
    cells = np.asarray(cells, dtype=np.int64).reshape(-1, 3)
    levels = np.empty((len(cells), len(parts)), dtype=np.int64)
    binary = all(size & (size - 1) == 0 for size in parts)  # shifts and masks: the same digits, faster
    for level, (size, stride) in enumerate(zip(parts, _strides(parts).tolist(), strict=True)):
        if binary:  # floor division and Python modulo by powers of two, negative cells included
            digits = (cells >> (stride.bit_length() - 1)) & (size - 1)  # (N, 3)
        else:
            digits = (cells // stride) % size
        levels[:, level] = (digits[:, 0] * size + digits[:, 1]) * size + digits[:, 2]
    return levels


def levels_to_cells(levels: np.ndarray, partition: Sequence[int]) -> np.ndarray:
    """Inverse of :func:`cells_to_levels`: int ``[N, n_levels]`` -> int64 ``[N, 3]``.

    Indices must lie in ``[0, D_l^3)`` per level (the decoder checks this first).
    """
    parts = check_partition(partition)
    levels = np.asarray(levels, dtype=np.int64).reshape(-1, len(parts))
    x = y = z = np.int64(0)
    for level, size in enumerate(parts):  # Horner's rule over the levels, one coordinate at a time
        dx, rest = np.divmod(levels[:, level], size * size)
        dy, dz = np.divmod(rest, size)
        x, y, z = x * size + dx, y * size + dy, z * size + dz
    return np.stack([x, y, z], axis=1)
