"""The reference schemes of the benchmark: BPT's blocked patches and the naive nine tokens per face."""

from __future__ import annotations

import numpy as np
import pytest

from mwl.geometry import quantize_mesh
from mwl.tokenizer import BptTokenizer, NaiveTokenizer, get_scheme

# A closed fan around (17, 1, 0) whose ring crosses from block (1, 0, 0) into block (0, 0, 0).
CELLS = np.array([[17, 0, 0], [15, 1, 0], [17, 1, 0], [18, 1, 0], [17, 2, 0]])
FACES = np.array([[2, 3, 4], [2, 4, 1], [2, 1, 0], [2, 0, 3]])


def test_bpt_tokens_by_hand():
    bpt = BptTokenizer()
    assert (bpt.offsets, bpt.block_base, bpt.center_base, bpt.eos) == (4096, 4096, 4608, 5120)

    def block(q):
        return ((q[0] // 16) * 8 + q[1] // 16) * 8 + q[2] // 16

    def offset(q):
        return ((q[0] % 16) * 16 + q[1] % 16) * 16 + q[2] % 16

    tokens = bpt.encode(CELLS, FACES).tolist()
    assert tokens[0] == bpt.center_base + block((17, 1, 0)) and tokens[1] == offset((17, 1, 0))
    assert tokens[-1] == bpt.eos
    # one patch: the ring in winding order with its first vertex repeated (5 offsets), a block
    # token only where the block differs from the previous vertex's (never a redundant one)
    ring = tokens[2:-1]
    offsets = [t for t in ring if t < bpt.offsets]
    assert len(offsets) == 5 and offsets[0] == offsets[-1]
    current = block((17, 1, 0))
    changes = 0
    for t in ring:
        if t >= bpt.block_base:
            assert t - bpt.block_base != current
            current = t - bpt.block_base
            changes += 1
    assert changes >= 2 and len(ring) == 5 + changes
    cells, faces = bpt.decode(np.array(tokens))
    expected = quantize_mesh(CELLS, FACES, 128)
    np.testing.assert_array_equal(cells, expected[0])
    np.testing.assert_array_equal(faces, expected[1])


def test_naive_is_nine_coordinates_per_face():
    naive = NaiveTokenizer()
    cells, faces = quantize_mesh(CELLS, FACES, 128)
    tokens = naive.encode(CELLS, FACES)
    assert len(tokens) == 9 * len(faces)
    np.testing.assert_array_equal(tokens.reshape(-1, 3, 3), cells[faces])


@pytest.mark.parametrize("scheme", ["bpt", "naive"])
def test_reference_decode_never_raises(scheme, rng):
    tokenizer = get_scheme(scheme)
    real = tokenizer.encode(CELLS, FACES).astype(np.int64)
    top = getattr(tokenizer, "eos", tokenizer.resolution) + 2
    for trial in range(200):
        if trial % 3 == 0:
            tokens = rng.integers(-2, top, size=int(rng.integers(0, 80)))
        elif trial % 3 == 1:
            tokens = real[: int(rng.integers(0, len(real) + 1))]
        else:
            tokens = rng.integers(-(2**40), 2**40, size=int(rng.integers(0, 30)))
        cells, faces = tokenizer.decode(tokens)
        if len(faces):
            assert faces.min() >= 0 and faces.max() < len(cells)
            assert (np.sort(faces, axis=1)[:, :-1] != np.sort(faces, axis=1)[:, 1:]).all()
            assert cells.min() >= 0 and cells.max() < tokenizer.resolution
    for bad in (np.zeros((2, 2), dtype=int), np.zeros(3), "x"):
        assert tokenizer.decode(bad)[1].shape == (0, 3)


def test_empty_and_bad_parameters():
    assert BptTokenizer().encode(np.zeros((0, 3)), np.zeros((0, 3), dtype=int)).tolist() == [5120]
    assert NaiveTokenizer().encode(np.zeros((0, 3)), np.zeros((0, 3), dtype=int)).tolist() == []
    with pytest.raises(ValueError, match="divide"):
        BptTokenizer(resolution=128, block_size=12)
    with pytest.raises(ValueError, match="unknown tokenizer scheme"):
        get_scheme("edgerunner")
