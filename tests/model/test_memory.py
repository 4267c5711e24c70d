"""The memory model of a training step: predicted saved bytes against the bytes autograd really
saves, on configs and sizes the fit never saw; estimates from record counts; the fast batch cost;
the command line."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from benchmarks.memory_calibration import measure
from data_tools.cli import main as mwl_data
from mwl.data import collate
from mwl.geometry import normalize
from mwl.model import ModelConfig, memory
from mwl.preprocess import prepare_sample
from mwl.tokenizer import MeshTokenizer

TOLERANCE = 0.15  # the stated accuracy of the saved-bytes prediction on unseen sizes


def unseen_batch(partition: tuple[int, ...], count: int, seed: int) -> torch.Tensor:
    """A batch of meshes none of the calibration batches holds (cones, annuli, uv spheres)."""
    rng = np.random.default_rng(seed)
    makers = [
        lambda: trimesh.creation.uv_sphere(radius=0.5, count=[40, 40]),
        lambda: trimesh.creation.cone(0.4, 0.9, sections=64),
        lambda: trimesh.creation.annulus(0.2, 0.5, 0.4, sections=64),
    ]
    tokenizer = MeshTokenizer(partition=partition)
    samples = []
    for i in range(count):
        mesh = makers[i % len(makers)]()
        vertices, _ = normalize(np.asarray(mesh.vertices) * rng.uniform(0.6, 1.0, 3), np.asarray(mesh.faces))
        s = prepare_sample(vertices, np.asarray(mesh.faces), tokenizer, 384, rng)
        samples.append({k: s[k] for k in ("tokens", "voxels", "points")})
    return collate(samples)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("preset", "partition", "count", "precision", "checkpointing", "encoder"),
    [
        ("tiny", (16, 8), 1, "fp32", False, False),  # the paper's 128^3 grid: 10x the calibration voxels
        ("tiny", (16, 8), 2, "bf16", True, False),
        ("small", (4, 8), 3, "fp32", False, False),
        ("small", (8, 8), 1, "bf16", False, False),  # a partition the fit never saw
        ("tiny", (16, 8), 2, "bf16", True, True),  # both encoders' blocks recomputed
        ("small", (8, 8), 1, "fp32", False, True),
    ],
)
def test_predicted_saved_bytes_match_the_measured_ones_on_unseen_sizes(
    preset, partition, count, precision, checkpointing, encoder
):
    config = ModelConfig.preset(
        preset, partition=partition, grad_checkpointing=checkpointing, encoder_checkpointing=encoder
    )
    batch = unseen_batch(partition, count, seed=len(partition) + count)
    measured = measure(config, batch, precision)
    predicted = memory.predicted_saved(measured.sizes, config, precision)
    total = sum(measured.saved.values())
    assert abs(sum(predicted.values()) / total - 1) < TOLERANCE, (predicted, measured.saved)
    for group in ("decoder", "heads", "windows"):  # the parts that grow with the batch
        assert abs(predicted[group] / measured.saved[group] - 1) < TOLERANCE, group


def test_the_estimate_from_record_counts_does_not_undercut_the_exact_shapes():
    config = ModelConfig.preset("tiny", partition=(4, 8))
    for count in (1, 3):
        batch = unseen_batch((4, 8), count, seed=count)
        exact = memory.batch_shape(batch, config).sizes()
        voxels = torch.bincount(batch.voxel_coords[:, 0], minlength=count).tolist()
        estimate = memory.estimate_batch_bytes(config, batch.lengths.tolist(), voxels, "fp32", points=384)
        exact_bytes = memory.estimate_bytes(exact, config, "fp32").total
        assert exact_bytes <= estimate.total < 2.5 * exact_bytes


@pytest.mark.parametrize("encoder", [False, True])
def test_batch_cost_equals_the_full_estimate_and_grows_with_the_batch(encoder):
    config = ModelConfig.preset("small", grad_checkpointing=True, encoder_checkpointing=encoder)
    cost = memory.BatchCost(config, "bf16", points=2048, ddp=True)
    samples = [(3000, 40000), (12000, 90000), (800, 5000)]
    full = memory.estimate_batch_bytes(
        config, [r for r, _ in samples], [v for _, v in samples], "bf16", None, 2048, True
    )
    assert cost.bytes(samples) == pytest.approx(full.total, rel=1e-9)
    assert cost.bytes(samples[:1]) < cost.bytes(samples[:2]) < cost.bytes(samples)
    assert set(full.parts) >= {"weights", "grads+adamw", "bf16 copies", "backward", *memory.GROUPS}


def test_checkpointing_keeps_only_block_inputs():
    sizes = memory.estimated_sample(20000, 100000, ModelConfig.preset("paper"))
    batch = memory.combine([sizes] * 2, 8192)
    config = ModelConfig.preset("paper")
    plain = memory.predicted_saved(batch, config, "bf16", checkpointing=False)["decoder"]
    kept = memory.predicted_saved(batch, config, "bf16", checkpointing=True)["decoder"]
    positions = 2 * (config.cond_tokens + 20000)
    # level-0 inputs fp32, finer levels bf16 (the level-input projection's output), plus RoPE tables
    expected = positions * config.dim * (4 * config.layers[0] + 2 * sum(config.layers[1:]))
    assert kept == pytest.approx(expected, rel=0.02)
    assert plain > 10 * kept


def test_every_coefficient_set_covers_every_column():
    config = ModelConfig.preset("tiny")
    names = {
        name
        for units in memory.columns(
            memory.combine([memory.estimated_sample(10, 10, config)], 1), config
        ).values()
        for name in units
    }
    units = memory.columns(memory.combine([memory.estimated_sample(10, 10, config)], 1), config)
    decoder = set(units["decoder"])
    encoders = {name for group in ("windows", "points") for name in units[group]}
    for precision in memory.PRECISIONS:
        assert set(memory.COEFFICIENTS[precision]) == names
        assert set(memory.COEFFICIENTS[f"{precision}+ckpt"]) == decoder
        assert set(memory.COEFFICIENTS[f"{precision}+enc"]) == encoders


def test_encoder_checkpointing_keeps_block_inputs_and_bounds_the_recompute():
    config = ModelConfig.preset("paper", grad_checkpointing=True)
    on = ModelConfig.preset("paper", grad_checkpointing=True, encoder_checkpointing=True)
    sizes = memory.combine([memory.estimated_sample(1680, 225000, config)], 8192)
    plain, kept = memory.predicted_saved(sizes, config), memory.predicted_saved(sizes, on)
    # every sparse block keeps its bf16 input rows
    assert kept["windows"] == pytest.approx(2 * sum(sizes.voxels) * on.encoder_depth * on.encoder_dim)
    assert plain["windows"] > 30 * kept["windows"]
    recompute = memory.backward_bytes(sizes, on, "bf16", True)[2]
    assert plain["windows"] / (len(sizes.voxels) * on.encoder_depth) < recompute < plain["windows"]
    assert memory.estimate_bytes(sizes, on).total < memory.estimate_bytes(sizes, config).total


def test_cli_reports_the_paper_config_within_an_80_gb_gpu(capsys):
    assert mwl_data(["memory", "--config", "configs/paper.yaml", "--faces", "16000"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[-1].startswith("peak_gib=")
    assert 10 < float(lines[-1].split("=")[1]) < 80 * 10**9 / 2**30
