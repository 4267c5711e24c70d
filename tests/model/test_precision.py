"""Mixed precision: the positional Fourier features stay float32 under bf16 autocast."""

from __future__ import annotations

import torch

from mwl.model import ModelConfig
from mwl.model.encoder import SparseVoxelEncoder
from mwl.model.layers import fourier_features, positional_feature_error

PAPER_FREQS = ModelConfig.preset("paper").fourier_freqs  # 8


def test_positional_features_keep_float32_accuracy_under_bf16_autocast() -> None:
    # in bf16 the two highest frequencies of a 128^3 grid are off by up to 0.37 and 0.78
    assert positional_feature_error(128, PAPER_FREQS) < 1e-3


def test_the_sparse_encoder_computes_its_positional_features_in_float32_under_autocast() -> None:
    config = ModelConfig.preset("tiny", partition=(16, 8), fourier_freqs=PAPER_FREQS)  # R = 128
    encoder = SparseVoxelEncoder(config).eval()
    r = config.resolution
    cells = torch.arange(r)[:, None].expand(-1, 3)  # (R, 3): every index of every axis
    voxel_coords = torch.cat([torch.zeros(r, 1, dtype=torch.long), cells], dim=1)  # (R, 4)
    points = torch.rand(1, 64, 6, generator=torch.Generator().manual_seed(0)) - 0.5  # (1, P, 6)
    seen: list[torch.Tensor] = []
    # the input of the first stage's positional Linear: the features of the cells at resolution R
    encoder.pos[0].register_forward_pre_hook(lambda module, args: seen.append(args[0]))
    with torch.no_grad():
        encoder(voxel_coords, points)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            encoder(voxel_coords, points)
    reference, mixed = seen
    assert reference.shape == (r, 6 * PAPER_FREQS)
    assert mixed.dtype == torch.float32
    assert (mixed - reference).abs().max().item() < 1e-3


def test_fourier_features_are_float32_for_low_precision_input() -> None:
    u = torch.linspace(0, 1, 129)[:, None]  # (129, 1)
    features = fourier_features(u.bfloat16(), PAPER_FREQS)
    assert features.dtype == torch.float32 and features.shape == (129, 2 * PAPER_FREQS)
