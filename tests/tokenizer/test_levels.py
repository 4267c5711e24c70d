"""Multi-level voxel indices: the digit formula, inverse, and partition checks."""

from __future__ import annotations

import numpy as np
import pytest

from mwl.tokenizer.levels import cells_to_levels, check_partition, levels_to_cells

PARTITIONS = [(16, 8), (8, 16), (8, 4, 4), (16, 16), (16, 32), (8, 8, 8), (2,) * 7, (128,)]


@pytest.mark.parametrize("partition", PARTITIONS)
def test_levels_round_trip_and_digit_formula(partition, rng):
    resolution = int(np.prod(partition))
    cells = rng.integers(0, resolution, size=(500, 3))
    cells[:3] = [[0, 0, 0], [resolution - 1] * 3, [0, resolution - 1, 1]]
    levels = cells_to_levels(cells, partition)
    assert levels.shape == (500, len(partition)) and levels.dtype == np.int64
    for level, size in enumerate(partition):
        stride = int(np.prod(partition[level + 1 :]))
        digit = (cells // stride) % size
        expected = (digit[:, 0] * size + digit[:, 1]) * size + digit[:, 2]
        np.testing.assert_array_equal(levels[:, level], expected)
        assert levels[:, level].min() >= 0 and levels[:, level].max() < size**3
    np.testing.assert_array_equal(levels_to_cells(levels, partition), cells)


def test_levels_of_known_cell():
    # q = (37, 5, 127) at (16, 8): level 0 digits (4, 0, 15), level 1 digits (5, 5, 7)
    levels = cells_to_levels(np.array([[37, 5, 127]]), (16, 8))
    assert levels.tolist() == [[(4 * 16 + 0) * 16 + 15, (5 * 8 + 5) * 8 + 7]]


@pytest.mark.parametrize("bad", [(), (1, 128), (16, 0), (16.5, 8), "ab", None])
def test_bad_partition_raises(bad):
    with pytest.raises(ValueError, match="partition"):
        check_partition(bad)
