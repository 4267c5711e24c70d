"""MeshTokenizer: the token format row by row, config, bad input, robustness of decode, partitions."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mwl.geometry import quantize_mesh
from mwl.tokenizer import MeshTokenizer, get_scheme
from mwl.tokenizer.levels import cells_to_levels
from mwl.tokenizer.traversal import PATCH, traverse

# A closed fan of four faces around c = (1, 1, 0), counter-clockwise seen from +z.
S, W, C, E, N = (1, 0, 0), (0, 1, 0), (1, 1, 0), (2, 1, 0), (1, 2, 0)  # canonical ids 0..4 (z, y, x order)
FAN = np.array([S, W, C, E, N])
FAN_FACES = np.array([[2, 3, 4], [2, 4, 1], [2, 1, 0], [2, 0, 3]])


def rows(tokenizer: MeshTokenizer, *cells) -> list[list[int]]:
    return cells_to_levels(np.array(cells), tokenizer.partition).tolist()


def test_closed_fan_row_by_row():
    tok = MeshTokenizer()
    bos, eos = [tok.bos, -1], [tok.eos, -1]
    # rule 8: the closed fan starts at its highest vertex N and leaves the repeat out
    expected = [bos] + rows(tok, C, N, W, S, E) + [eos]
    assert tok.encode(FAN, FAN_FACES).tolist() == expected
    assert rows(tok, C) == [[0, (1 * 8 + 1) * 8 + 0]]  # level 0 cell (0,0,0), level 1 digits (1,1,0)
    # the plain BPT rule repeats the first ring vertex instead
    seq = traverse(quantize_mesh(FAN, FAN_FACES, 128)[1], 5, improved=False)
    assert seq[:2] == [PATCH, 2] and len(seq) == 7 and seq[2] == seq[-1] and sorted(seq[2:-1]) == [0, 1, 3, 4]


def test_center_vocab_row_by_row():
    tok = MeshTokenizer(center_vocab=True)
    center = rows(tok, C)[0]
    center[0] += tok.center_offset
    assert tok.encode(FAN, FAN_FACES).tolist() == [center] + rows(tok, N, W, S, E) + [[tok.eos, -1]]


def test_open_chain_starts_at_its_open_end():
    tok = MeshTokenizer()
    faces = FAN_FACES[:3]  # drop (c, S, E): the fan around c opens between S and E
    assert tok.encode(FAN, faces).tolist() == [[tok.bos, -1]] + rows(tok, C, E, N, W, S) + [[tok.eos, -1]]


def test_center_choice_prefers_the_cheaper_patch():
    # two faces (c, N, W), (c, W, S): around c the chain N W S starts at its highest vertex and
    # would need a trailing center (rule 8); around W the chain S c N costs one row less.
    cells = np.array([S, W, C, N])
    faces = np.array([[2, 3, 1], [2, 1, 0]])
    tok = MeshTokenizer()
    assert tok.encode(cells, faces).tolist() == [[tok.bos, -1]] + rows(tok, W, S, C, N) + [[tok.eos, -1]]
    assert traverse(np.array([[0, 2, 1], [1, 2, 3]]), 4) == [PATCH, 1, 0, 2, 3]


def test_empty_mesh_is_a_lone_eos():
    for center_vocab in (False, True):
        tok = MeshTokenizer(center_vocab=center_vocab)
        tokens = tok.encode(np.zeros((0, 3)), np.zeros((0, 3), dtype=int))
        assert tokens.tolist() == [[tok.eos, -1]]
        cells, faces = tok.decode(tokens)
        assert cells.shape == (0, 3) and faces.shape == (0, 3)
    # faces that all collapse in quantisation leave an empty mesh too
    tok = MeshTokenizer()
    assert tok.encode(
        np.array([[0.0, 0, 0], [1e-4, 0, 0], [0, 1e-4, 0]]), np.array([[0, 1, 2]])
    ).tolist() == [[tok.eos, -1]]


@pytest.mark.parametrize(
    ("vertices", "faces", "match"),
    [
        (np.array([[0.0, 0, 0], [np.nan, 0, 0], [0, 0.1, 0]]), [[0, 1, 2]], "NaN"),
        (np.array([[0.0, 0, 0], [np.inf, 0, 0], [0, 0.1, 0]]), [[0, 1, 2]], "NaN or infinite"),
        (np.zeros((3, 3)), [[0, 1, 3]], r"\[0, 3\)"),
        (np.zeros((3, 3)), [[0, 1, -1]], r"\[0, 3\)"),
        (np.zeros((3, 3)), np.array([[0, 1, 1.5]]), "integers"),
        (np.zeros((3, 2)), [[0, 1, 2]], r"vertices must have shape"),
        (np.zeros((3, 3)), [[0, 1]], r"faces must have shape"),
        (np.array([[0, 0, 0], [200, 0, 0], [0, 1, 0]]), [[0, 1, 2]], r"integer vertices must lie in"),
    ],
)
def test_bad_input_raises_value_error(vertices, faces, match):
    with pytest.raises(ValueError, match=match):
        MeshTokenizer().encode(vertices, np.asarray(faces))


def test_attributes_and_config_round_trip():
    tok = MeshTokenizer((8, 4, 4))
    assert (tok.resolution, tok.n_levels, tok.bos, tok.eos, tok.center_offset) == (128, 3, 512, 513, None)
    assert tok.vocab_sizes == (514, 64, 64) and tok.pad == -1
    cv = MeshTokenizer(center_vocab=True)
    assert (cv.bos, cv.center_offset, cv.eos, cv.vocab_sizes) == (None, 4096, 8192, (8193, 512))
    for t in (tok, cv, MeshTokenizer((16, 32))):
        config = json.loads(json.dumps(t.config()))
        assert MeshTokenizer.from_config(config) == t
    assert MeshTokenizer().config() == {
        "scheme": "meshweaver",
        "partition": [16, 8],
        "resolution": 128,
        "center_vocab": False,
        "version": 1,
    }
    with pytest.raises(ValueError, match="resolution"):
        MeshTokenizer.from_config({"partition": [16, 8], "resolution": 256})
    with pytest.raises(ValueError, match="scheme"):
        MeshTokenizer.from_config({"scheme": "bpt", "partition": [16, 8]})


def test_dtype_widens_only_when_the_vocabulary_needs_it(rng):
    assert MeshTokenizer().encode(FAN, FAN_FACES).dtype == np.int16
    wide = MeshTokenizer((32, 4))  # BOS = 32768 does not fit int16
    tokens = wide.encode(FAN, FAN_FACES)
    assert tokens.dtype == np.int32
    np.testing.assert_array_equal(wide.decode(tokens)[1], quantize_mesh(FAN, FAN_FACES, 128)[1])


def _grid(n: int, resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """A wavy (n x n)-vertex grid in the normalised cube, integer cells at ``resolution``."""
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    z = (np.sin(i / 2.0) * 3 + j % 3).astype(int) + resolution // 2
    cells = np.stack([i * (resolution // n), j * (resolution // n), z], axis=-1).reshape(-1, 3)
    v = np.arange(n * n).reshape(n, n)
    a, b, c, d = v[:-1, :-1], v[1:, :-1], v[1:, 1:], v[:-1, 1:]
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return cells, faces


@pytest.mark.parametrize("partition", [(16, 8), (8, 16), (8, 4, 4), (16, 16), (16, 32), (4, 4, 4, 4, 2)])
@pytest.mark.parametrize("center_vocab", [False, True])
def test_every_partition_round_trips(partition, center_vocab):
    tok = MeshTokenizer(partition, center_vocab=center_vocab)
    cells, faces = _grid(12, tok.resolution)
    tokens = tok.encode(cells, faces)
    assert tokens.shape[1] == len(partition)
    body = tokens[:-1] if center_vocab else tokens[:-1][tokens[:-1, 0] != tok.bos]
    for level, size in enumerate(tok.vocab_sizes):
        assert tokens[:, level].max() < size
        assert (body[:, level] >= 0).all()
    expected = quantize_mesh(cells, faces, tok.resolution)
    decoded = tok.decode(tokens)
    np.testing.assert_array_equal(decoded[0], expected[0])
    np.testing.assert_array_equal(decoded[1], expected[1])


def assert_valid_mesh(cells: np.ndarray, faces: np.ndarray, resolution: int) -> None:
    assert cells.dtype == np.int64 and faces.dtype == np.int64
    assert cells.ndim == 2 and cells.shape[1] == 3 and faces.ndim == 2 and faces.shape[1] == 3
    if len(faces):
        assert faces.min() >= 0 and faces.max() < len(cells)
        assert (faces[:, 0] != faces[:, 1]).all() and (faces[:, 1] != faces[:, 2]).all()
        assert (faces[:, 0] != faces[:, 2]).all()
        assert len(np.unique(np.sort(faces, axis=1), axis=0)) == len(faces)
        assert len(np.unique(faces)) == len(cells)  # no unreferenced vertex
    assert len(np.unique(cells, axis=0)) == len(cells)
    if len(cells):
        assert cells.min() >= 0 and cells.max() < resolution


@pytest.mark.parametrize("scheme", ["meshweaver", "center_vocab"])
def test_decode_never_raises_on_random_arrays(scheme, rng):
    tok = get_scheme(scheme)
    cells, faces = _grid(10, 128)
    real = tok.encode(cells, faces).astype(np.int64)
    for trial in range(300):
        length = int(rng.integers(0, 60))
        kind = trial % 6
        if kind == 0:  # anything in range of the heads, BOS/EOS included
            tokens = np.stack([rng.integers(-1, size + 1, length) for size in tok.vocab_sizes], axis=1)
        elif kind == 1:  # garbage far out of range
            tokens = rng.integers(-(2**40), 2**40, size=(length, tok.n_levels))
        elif kind == 2:  # a real sequence, truncated (no EOS)
            tokens = real[: int(rng.integers(0, len(real)))]
        elif kind == 3:  # a real sequence with rows corrupted
            tokens = real.copy()
            hit = rng.random(len(tokens)) < 0.1
            tokens[hit] = rng.integers(-3, 5000, size=(int(hit.sum()), tok.n_levels))
        elif kind == 4:  # a real sequence, shuffled rows
            tokens = real[rng.permutation(len(real))]
        else:  # small unsigned and narrow dtypes
            tokens = rng.integers(0, 255, size=(length, tok.n_levels)).astype(np.uint8)
        assert_valid_mesh(*tok.decode(tokens), tok.resolution)


@pytest.mark.parametrize(
    "tokens",
    [
        np.zeros((0,)),
        np.zeros((5,), dtype=int),
        np.zeros((3, 3), dtype=int),
        np.zeros((2, 2, 2), dtype=int),
        np.zeros((4, 2)),
        [[1, 2], [3]],
        "text",
        None,
        np.array([[True, False]]),
        np.full((3, 2), np.iinfo(np.uint64).max, dtype=np.uint64),
    ],
)
def test_decode_of_non_token_arrays_is_empty(tokens):
    cells, faces = MeshTokenizer().decode(tokens)
    assert cells.shape == (0, 3) and faces.shape == (0, 3)


def test_decode_stops_at_the_first_eos_and_ignores_the_rest():
    tok = MeshTokenizer()
    tokens = tok.encode(FAN, FAN_FACES)
    junk = np.array([[tok.bos, -1], [0, 1], [0, 2], [0, 3]], dtype=tokens.dtype)
    decoded = tok.decode(np.concatenate([tokens, junk]))
    np.testing.assert_array_equal(decoded[1], quantize_mesh(FAN, FAN_FACES, 128)[1])
    # without its EOS the same sequence decodes the same
    np.testing.assert_array_equal(tok.decode(tokens[:-1])[1], decoded[1])


def test_paper_traversal_is_an_option_recorded_in_the_config():
    from mwl.model import ModelConfig

    default, paper = MeshTokenizer((4, 8)), MeshTokenizer((4, 8), traversal="paper")
    assert "traversal" not in default.config()  # configs and shards of the default are unchanged
    assert paper.config()["traversal"] == "paper"
    assert MeshTokenizer.from_config(paper.config()) == paper != default
    assert ModelConfig.preset("tiny", partition=(4, 8), traversal="paper").tokenizer() == paper
    with pytest.raises(ValueError, match="traversal"):
        MeshTokenizer((4, 8), traversal="bpt")


def test_paper_traversal_writes_one_patch_per_bos_and_decodes_without_implicit_closing():
    # an open fan of three faces around vertex 0 whose first ring vertex is the highest in (z, y, x)
    vertices = np.array([[0, 0, 0], [1, 1, 1], [2, 0, 0], [2, 2, 0], [0, 2, 0]], dtype=np.int64) * 10
    faces = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 4]])
    paper, ours = MeshTokenizer((4, 8), traversal="paper"), MeshTokenizer((4, 8))
    tokens = paper.encode(vertices, faces)
    cells, decoded = paper.decode(tokens)
    expected = quantize_mesh(vertices, faces, 32)
    assert np.array_equal(cells, expected[0]) and np.array_equal(decoded, expected[1])
    # read with the improved rules, the same rows would close the fan with a fourth face
    assert len(ours.decode(tokens)[1]) == len(faces) + 1
