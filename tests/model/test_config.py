"""Presets, validation and the paper-scale parameter count."""

from __future__ import annotations

import pytest
import torch

from mwl.model import MeshWeaver, ModelConfig
from mwl.model.grid import Grid


def test_paper_preset_has_about_600m_parameters_on_meta_device():
    with torch.device("meta"):
        model = MeshWeaver(ModelConfig.preset("paper"))
    total = sum(p.numel() for p in model.parameters())
    assert 550e6 <= total <= 650e6, total
    assert sum(len(level) for level in model.decoder.levels) == 24


@pytest.mark.parametrize("name", ["tiny", "small", "paper"])
def test_presets_build_and_round_trip_through_dict(name):
    config = ModelConfig.preset(name)
    assert ModelConfig(**config.to_dict()) == config


def test_partition_override_resplits_layers():
    assert ModelConfig.preset("paper", partition=(8, 4, 4)).layers == (16, 4, 4)
    assert ModelConfig.preset("tiny", partition=(8, 16)).layers == (2, 1)


@pytest.mark.parametrize(
    "overrides, match",
    [
        ({"partition": (12, 8)}, "powers of two"),
        ({"layers": (2,)}, "layers"),
        ({"vertex_repr": "mlp"}, "vertex_repr"),
        ({"prune_subvolumes": 0}, "prune_subvolumes"),
        ({"prune_subvolumes": 2.5}, "prune_subvolumes"),
        ({"voxel_neighbours": -1}, "voxel_neighbours"),
        ({"bogus": 1}, "unknown"),
    ],
)
def test_bad_configs_raise(overrides, match):
    with pytest.raises(ValueError, match=match):
        ModelConfig.preset("tiny", **overrides)


@pytest.mark.parametrize("partition", [(16, 8), (8, 16), (8, 4, 4)])
@pytest.mark.parametrize("center_vocab", [False, True])
def test_grid_matches_the_tokenizer(partition, center_vocab):
    from mwl.tokenizer.levels import cells_to_levels

    config = ModelConfig.preset("tiny", partition=partition, center_vocab=center_vocab)
    tokenizer = config.tokenizer()
    grid = Grid(tokenizer)
    assert grid.resolutions[-1] == grid.resolution == tokenizer.resolution
    cells = torch.randint(0, 128, (50, 3))
    rows = torch.from_numpy(cells_to_levels(cells.numpy(), partition))
    for level, xyz in enumerate(grid.cells(rows)):
        assert torch.equal(xyz, cells // (128 // grid.resolutions[level]))
