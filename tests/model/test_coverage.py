"""The coverage bias (mwl.model.coverage): what it counts, that teacher forcing counts the earlier
rows only, that it starts at nothing, and weights without it."""

from __future__ import annotations

import pytest
import torch

from mwl.model import MeshWeaver, ModelConfig, coverage
from mwl.model.coverage import BUCKETS, count_bucket, neighbourhood_counts, teacher_counts
from mwl.model.grid import Grid
from mwl.pretrained import Pretrained, load_state


def tiny(**overrides) -> MeshWeaver:
    torch.manual_seed(0)
    return MeshWeaver(ModelConfig.preset("tiny", partition=(4, 8), **overrides)).eval()


def _counts_at(counts: torch.Tensor, d: int, cell: tuple[int, int, int]) -> tuple[int, int]:
    index = Grid.index(torch.tensor(cell), d)
    return int(counts[0, 0, index]), int(counts[0, 1, index])


def test_counts_are_the_rows_in_each_child_and_in_its_26_neighbours():
    cells = torch.tensor([[[0, 0, 0], [0, 0, 0], [1, 0, 0], [3, 3, 3], [2, 2, 2]]])
    valid = torch.tensor([[True, True, True, True, False]])  # the last row is not counted
    counts = neighbourhood_counts(cells, valid, torch.zeros(1, 3, dtype=torch.long), d=4)
    assert counts.shape == (1, 2, 64)
    assert _counts_at(counts, 4, (0, 0, 0)) == (2, 1)
    assert _counts_at(counts, 4, (1, 0, 0)) == (1, 2)
    assert _counts_at(counts, 4, (1, 1, 1)) == (0, 3)
    assert _counts_at(counts, 4, (2, 2, 2)) == (0, 1)  # its own row is invalid; (3, 3, 3) is a neighbour
    assert _counts_at(counts, 4, (3, 3, 3)) == (1, 0)
    assert _counts_at(counts, 4, (3, 0, 0)) == (0, 0)
    assert int(counts[0, 0].sum()) == 4


def test_neighbours_across_the_parent_cell_s_border_count_and_farther_rows_do_not():
    # parent (1, 0, 0) of d = 8 holds the cells 8..15 along x; 7 and 16 lie just outside, 17 farther
    cells = torch.tensor([[[7, 0, 0], [16, 0, 0], [17, 0, 0], [8, 9, 0]]])
    valid = torch.ones(1, 4, dtype=torch.bool)
    counts = neighbourhood_counts(cells, valid, torch.tensor([[1, 0, 0]]), d=8)
    assert _counts_at(counts, 8, (0, 0, 0)) == (0, 1)  # the child at x = 8 sees x = 7
    assert _counts_at(counts, 8, (7, 0, 0)) == (0, 1)  # the child at x = 15 sees x = 16
    assert _counts_at(counts, 8, (0, 7, 0)) == (0, 0)  # (8, 9, 0) lies outside: y = 9 > 8
    assert int(counts[0, 0].sum()) == 0 and int(counts.sum()) == 8  # each outside row: 4 children at its edge


def test_count_buckets_are_powers_of_two():
    counts = torch.tensor([0.0, 1, 2, 3, 4, 7, 8, 15, 16, 1000])
    assert count_bucket(counts).tolist() == [0, 1, 2, 2, 3, 3, 4, 4, 5, 5]
    assert int(count_bucket(counts).max()) == BUCKETS - 1


def test_teacher_forcing_counts_the_earlier_vertex_rows_of_the_row_s_own_sequence():
    grid = tiny().grid
    a, b = torch.tensor([3, 4, 5]), torch.tensor([3, 4, 6])  # one parent cell at level 0, fine cells apart
    tokens = torch.full((2, 5, 2), -1)
    tokens[0, 0, 0] = grid.bos
    tokens[0, 1] = grid.vertex_row(a)
    tokens[0, 2] = grid.vertex_row(b)
    tokens[0, 3] = grid.vertex_row(a)
    tokens[0, 4, 0] = grid.eos
    tokens[1, 0, 0] = grid.bos
    tokens[1, 1] = grid.vertex_row(a)  # another sequence: never a candidate of the first
    rows = torch.tensor([[0, 1], [0, 2], [0, 3], [1, 1]])
    counts = teacher_counts(grid, level=1, tokens=tokens, rows=rows)  # (4, 2, 512)
    a_class, b_class = int(grid.vertex_row(a)[1]), int(grid.vertex_row(b)[1])
    assert counts[0].sum() == 0  # the first vertex has no earlier row
    assert counts[1, :, a_class].tolist() == [1, 0] and counts[1, :, b_class].tolist() == [0, 1]
    assert counts[2, :, a_class].tolist() == [1, 1] and counts[2, :, b_class].tolist() == [1, 1]
    assert counts[3].sum() == 0
    level0 = teacher_counts(grid, level=0, tokens=tokens, rows=rows)
    assert level0[2, 0, int(grid.vertex_row(a)[0])] == 2  # a and b share their level-0 cell


def test_the_bias_starts_at_nothing_and_learns(batch_of):
    plain = tiny()
    source = Pretrained(
        model=plain.config.to_dict(), tokenizer=None, state=plain.state_dict(), steps=0, source="plain"
    )
    covered = tiny(coverage_bias=True)
    load_state(covered, source)
    batch = batch_of(plain.config)
    with torch.no_grad():
        for (ours, _, _, _), (theirs, _, _, _) in zip(
            covered.level_logits(batch, None), plain.level_logits(batch, None), strict=True
        ):
            torch.testing.assert_close(ours, theirs)
    covered.train()
    covered(batch)["loss"].backward()
    for level, linear in enumerate(covered.coverage.maps):
        assert float(linear.bias.grad.abs().sum()) > 0, level
    biased = Pretrained(
        model=covered.config.to_dict(), tokenizer=None, state=covered.state_dict(), steps=0, source="biased"
    )
    with pytest.raises(ValueError, match="biased: the architecture differs"):
        load_state(tiny(), biased)


def test_chunks_count_what_one_pass_counts(batch_of, monkeypatch):
    model = tiny(coverage_bias=True)
    batch = batch_of(model.config)
    grid, tokens = model.grid, batch.tokens
    b, t, _ = tokens.shape
    rows = torch.stack(torch.meshgrid(torch.arange(b), torch.arange(t), indexing="ij"), -1).reshape(-1, 2)
    for level in range(grid.n_levels):
        whole = teacher_counts(grid, level=level, tokens=tokens, rows=rows)
        assert whole.sum() > 0
        monkeypatch.setattr(coverage, "PAIRS_PER_CHUNK", 3 * t)  # three rows a chunk
        chunked = teacher_counts(grid, level=level, tokens=tokens, rows=rows)
        monkeypatch.undo()
        assert torch.equal(whole, chunked), level
