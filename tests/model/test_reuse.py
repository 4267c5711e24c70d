"""The vertex pointer (mwl.model.reuse): which earlier rows a row may point at, the class mass it
gives them, the mixture with the head, and weights without it."""

from __future__ import annotations

import math

import pytest
import torch

from mwl.model import MeshWeaver, ModelConfig
from mwl.model.reuse import (
    NO_MASS,
    RECENCY_BUCKETS,
    RECENCY_GAIN,
    class_log_mass,
    gap_bucket,
    teacher_log_mass,
)
from mwl.pretrained import Pretrained, load_state


def tiny(**overrides) -> MeshWeaver:
    torch.manual_seed(0)
    return MeshWeaver(ModelConfig.preset("tiny", partition=(4, 8), **overrides)).eval()


def test_class_log_mass_is_the_softmax_over_valid_candidates_summed_per_class():
    scores = torch.tensor([[1.0, 2.0, 0.5, 3.0]])
    valid = torch.tensor([[True, True, True, False]])
    classes = torch.tensor([[2, 0, 2, 1]])
    mass = class_log_mass(scores, valid, classes, vocab=4)
    total = math.exp(1.0) + math.exp(2.0) + math.exp(0.5)  # candidate 3 is not valid
    expected = [
        math.log(math.exp(2.0) / total),
        NO_MASS,
        math.log((math.exp(1.0) + math.exp(0.5)) / total),
        NO_MASS,
    ]
    torch.testing.assert_close(mass[0], torch.tensor(expected))
    none = class_log_mass(scores, torch.zeros_like(valid), classes, vocab=4)
    assert torch.equal(none, torch.full((1, 4), NO_MASS))


def _tokens(grid, cells: list[list[int] | str]) -> torch.Tensor:
    """A sequence ``[1, T, n_levels]`` of BOS / EOS markers and fine cells."""
    rows = []
    for cell in cells:
        if cell == "BOS":
            rows.append([grid.bos] + [-1] * (grid.n_levels - 1))
        elif cell == "EOS":
            rows.append([grid.eos] + [-1] * (grid.n_levels - 1))
        else:
            rows.append(grid.vertex_row(torch.tensor(cell)).tolist())
    return torch.tensor(rows)[None]


def test_gap_buckets_are_powers_of_two_of_the_rows_back():
    gaps = torch.tensor([1, 2, 3, 4, 7, 8, 100, 2**15 - 1, 2**15, 10**6])
    assert gap_bucket(gaps).tolist() == [0, 1, 1, 2, 2, 3, 6, 14, 15, 15]
    assert RECENCY_BUCKETS == 16


@pytest.mark.parametrize("recency", [False, True])
def test_teacher_candidates_are_the_earlier_vertex_rows_in_the_target_s_parent_cell(recency):
    model = tiny(vertex_pointer=True, pointer_recency=recency)
    grid, reuse = model.grid, model.reuse
    for query in reuse.queries:  # every score 0: the pointer spreads its mass evenly over the candidates
        torch.nn.init.zeros_(query.weight)
    if recency:  # ... weighted by exp(bias of the gap's bucket)
        with torch.no_grad():
            reuse.recency.copy_(torch.randn(grid.n_levels, RECENCY_BUCKETS) / RECENCY_GAIN)
    # 32^3 grid, partition (4, 8): level-0 cells of 8 fine cells; (0,0,0)-(7,7,7) share one
    cells = ["BOS", [1, 1, 1], [2, 2, 2], [9, 1, 1], [1, 1, 1], "BOS", [2, 2, 2], [3, 3, 3], "EOS"]
    tokens = _tokens(grid, cells)
    t = tokens.shape[1]
    h = torch.randn(1, t, model.config.dim)
    keys = reuse.row_keys(torch.randn(1, t - 1, model.config.dim))
    for level in range(grid.n_levels):
        mass = teacher_log_mass(reuse, grid, level=level, h=h, keys=keys[level], tokens=tokens)[0]
        for row in range(t):
            if level > 0 and cells[row] in ("BOS", "EOS"):
                continue  # no finer level is supervised on such a row
            target = tokens[0, row]
            counts = torch.zeros(grid.vocab_sizes[level])
            for earlier in range(row):
                if cells[earlier] in ("BOS", "EOS"):
                    continue
                same_parent = level == 0 or torch.equal(tokens[0, earlier, :level], target[:level])
                if same_parent:
                    weight = (
                        math.exp(RECENCY_GAIN * float(reuse.recency[level, int(math.log2(row - earlier))]))
                        if recency
                        else 1.0
                    )
                    counts[
                        tokens[0, earlier, level] % grid.cells0 if level == 0 else tokens[0, earlier, level]
                    ] += weight
            expected = torch.where(counts > 0, torch.log(counts / counts.sum().clamp(min=1e-30)), NO_MASS)
            torch.testing.assert_close(mass[row], expected, msg=f"level {level}, row {row}")


def test_the_mixture_is_a_distribution_that_the_gate_moves_between_head_and_pointer():
    model = tiny(vertex_pointer=True)
    reuse = model.reuse
    logits = torch.randn(3, 10)
    h = torch.randn(3, model.config.dim)
    log_mass = class_log_mass(
        torch.randn(3, 5), torch.ones(3, 5, dtype=torch.bool), torch.randint(0, 10, (3, 5)), 10
    )
    mixed = reuse.combine(0, logits=logits, h=h, log_mass=log_mass)
    torch.testing.assert_close(mixed.exp().sum(-1), torch.ones(3))
    gate = reuse.gates[0]
    torch.nn.init.zeros_(gate.weight)
    for bias, expected in ((-50.0, torch.log_softmax(logits, -1)), (50.0, log_mass)):
        torch.nn.init.constant_(gate.bias, bias)
        mixed = reuse.combine(0, logits=logits, h=h, log_mass=log_mass)
        torch.testing.assert_close(mixed.exp(), expected.exp(), atol=1e-6, rtol=1e-5)


def test_the_pointer_starts_with_a_small_share_and_every_gradient_is_finite(batch_of):
    model = tiny(vertex_pointer=True).train()
    share = torch.sigmoid(model.reuse.gates[0](torch.zeros(1, model.config.dim)))
    assert 0 < float(share) < 0.1
    batch = batch_of(model.config)
    model(batch)["loss"].backward()
    grads = {name: p.grad for name, p in model.reuse.named_parameters()}
    assert all(g is not None and torch.isfinite(g).all() for g in grads.values()), grads.keys()
    assert all(float(grads[f"queries.{lv}.weight"].abs().sum()) > 0 for lv in range(model.grid.n_levels))


def test_weights_without_the_pointer_load_into_a_model_with_it_and_not_the_other_way():
    plain = tiny()
    source = Pretrained(
        model=plain.config.to_dict(), tokenizer=None, state=plain.state_dict(), steps=0, source="plain"
    )
    with_pointer = tiny(vertex_pointer=True)
    fresh = {key: value.clone() for key, value in with_pointer.reuse.state_dict().items()}
    load_state(with_pointer, source)
    for key, value in plain.state_dict().items():
        assert torch.equal(with_pointer.state_dict()[key], value), key
    for key, value in with_pointer.reuse.state_dict().items():
        assert torch.equal(value, fresh[key]), key  # the new module keeps its initialisation
    pointed = Pretrained(
        model=with_pointer.config.to_dict(),
        tokenizer=None,
        state=with_pointer.state_dict(),
        steps=0,
        source="pointed",
    )
    with pytest.raises(ValueError, match="pointed: the architecture differs"):
        load_state(tiny(), pointed)


def test_pointer_weights_without_the_recency_bias_load_with_it_at_zero():
    pointer = tiny(vertex_pointer=True)
    source = Pretrained(
        model=pointer.config.to_dict(), tokenizer=None, state=pointer.state_dict(), steps=0, source="pointer"
    )
    recent = tiny(vertex_pointer=True, pointer_recency=True)
    load_state(recent, source)
    for key, value in pointer.state_dict().items():
        assert torch.equal(recent.state_dict()[key], value), key
    assert torch.equal(recent.reuse.recency, torch.zeros(recent.grid.n_levels, RECENCY_BUCKETS))


def test_the_recency_bias_needs_the_pointer():
    with pytest.raises(ValueError, match="pointer_recency .* needs vertex_pointer"):
        ModelConfig.preset("tiny", pointer_recency=True)
