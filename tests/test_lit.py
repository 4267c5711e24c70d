"""MeshWeaverModule: typed preset config, optimiser and schedule, logged per-level metrics."""

from __future__ import annotations

import math
from pathlib import Path

import lightning as L
import pytest
import torch
from test_data import small_meshes, write_mesh_shards

from mwl.data import MeshDataModule
from mwl.lit import MeshWeaverModule, lr_factor, upgrade_hparams
from mwl.model import ModelConfig

TINY = ModelConfig.preset("tiny", partition=(4, 8), cond_tokens=4)


def test_lr_factor_warms_up_then_decays_to_the_floor() -> None:
    factors = [lr_factor(step, 10, 100, 0.1) for step in range(130)]
    assert factors[0] == pytest.approx(0.1) and factors[9] == pytest.approx(1.0)
    assert all(a < b for a, b in zip(factors[:10], factors[1:10], strict=False))
    decay = factors[10:111]
    assert all(a >= b for a, b in zip(decay, decay[1:], strict=False))
    assert factors[60] == pytest.approx(0.1 + 0.9 * 0.5, abs=1e-9)  # half-way: cosine at pi/2
    assert factors[110] == pytest.approx(0.1) and factors[129] == pytest.approx(0.1)


def test_the_typed_architecture_builds_the_model() -> None:
    module = MeshWeaverModule(ModelConfig.preset("tiny", dim=32, heads=2, partition=(8, 8), layers=(1, 1)))
    assert module.config.dim == 32 and module.config.partition == (8, 8)
    assert module.tokenizer.config()["partition"] == [8, 8]
    assert module.hparams.arch["dim"] == 32
    assert MeshWeaverModule().config == ModelConfig.preset("tiny")  # the default architecture
    with pytest.raises(TypeError, match="ModelConfig"):
        MeshWeaverModule({"dim": 32})
    with pytest.raises(ValueError, match="min_lr"):
        MeshWeaverModule(lr=1e-5, min_lr=1e-4)


def test_checkpoint_hyper_parameters_hold_the_resolved_architecture(monkeypatch) -> None:
    from mwl.model import config as model_config

    module = MeshWeaverModule(ModelConfig.preset("tiny", dim=32, heads=2))
    saved = dict(module.hparams)
    assert saved["arch"] == module.config.to_dict()  # every field, as plain values
    # a later version changes the preset: the checkpoint still rebuilds the same model
    monkeypatch.setitem(model_config.PRESETS, "tiny", {**model_config.PRESETS["tiny"], "cond_layers": 3})
    kwargs = upgrade_hparams({k: v for k, v in saved.items() if not k.startswith("_")})
    rebuilt = MeshWeaverModule(**{**kwargs, "arch": ModelConfig.from_dict(kwargs["arch"])})
    assert rebuilt.config == module.config
    assert ModelConfig.preset("tiny", dim=32, heads=2) != module.config


def test_load_from_checkpoint_reads_a_checkpoint_from_before_the_typed_architecture(tmp_path: Path) -> None:
    import lightning

    module = MeshWeaverModule(ModelConfig.preset("tiny", dim=32, heads=2, partition=(4, 8)))
    checkpoint = {
        "state_dict": module.state_dict(),
        "hyper_parameters": {"preset": "tiny", "overrides": module.config.to_dict(), "lr": 1e-4},
        "pytorch-lightning_version": lightning.__version__,
    }
    module.on_save_checkpoint(checkpoint)
    torch.save(checkpoint, tmp_path / "old.ckpt")
    loaded = MeshWeaverModule.load_from_checkpoint(
        tmp_path / "old.ckpt", map_location="cpu", weights_only=True
    )
    assert loaded.config == module.config and loaded.tokenizer.resolution == 32
    for key, value in module.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value), key


def test_checkpoints_from_before_the_typed_architecture_are_upgraded() -> None:
    legacy = {"preset": "tiny", "overrides": {"dim": 32, "heads": 2}, "lr": 1e-3}
    upgraded = upgrade_hparams(legacy)
    assert "preset" not in upgraded and "overrides" not in upgraded and upgraded["lr"] == 1e-3
    assert upgraded["arch"] == ModelConfig.preset("tiny", dim=32, heads=2).to_dict()
    assert upgrade_hparams(upgraded) == upgraded  # today's form passes through
    with pytest.raises(ValueError, match="old.ckpt.*dimm"):
        upgrade_hparams({"preset": "tiny", "overrides": {"dimm": 3}}, source="old.ckpt")


def test_optimizer_groups_and_schedule() -> None:
    module = MeshWeaverModule(TINY, lr=1e-3, min_lr=1e-4, warmup_steps=4, decay_steps=10)
    config = module.configure_optimizers()
    optimizer, scheduler = config["optimizer"], config["lr_scheduler"]["scheduler"]
    decay, no_decay = optimizer.param_groups
    assert decay["weight_decay"] == 0.1 and no_decay["weight_decay"] == 0.0
    assert all(p.ndim >= 2 for p in decay["params"]) and all(p.ndim < 2 for p in no_decay["params"])
    n_params = sum(p.numel() for p in module.model.parameters())
    assert sum(p.numel() for g in optimizer.param_groups for p in g["params"]) == n_params
    rates = []
    for _ in range(16):
        rates.append(optimizer.param_groups[0]["lr"])
        optimizer.step()
        scheduler.step()
    assert rates[0] == pytest.approx(2.5e-4) and rates[3] == pytest.approx(1e-3)
    assert rates[14] == pytest.approx(1e-4) and min(rates) >= 1e-4 - 1e-12


@pytest.mark.slow
def test_fit_logs_per_level_losses_and_validates(tmp_path: Path) -> None:
    meshes = small_meshes(6)
    root = write_mesh_shards(tmp_path / "shards", {"train": [meshes[:2], meshes[2:4]], "val": [meshes[4:]]})
    torch.manual_seed(0)
    module = MeshWeaverModule(TINY, lr=3e-3, warmup_steps=1)
    data = MeshDataModule(str(root), max_tokens=400, max_batch_size=2, num_points=128, num_workers=0)
    trainer = L.Trainer(
        accelerator="cpu",
        max_steps=3,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        limit_val_batches=1,
        gradient_clip_val=1.0,
    )
    data.attach(module.config)
    trainer.fit(module, data)
    metrics = trainer.callback_metrics
    for key in (
        "train/loss",
        "train/loss_l0",
        "train/loss_l1",
        "train/acc_l0",
        "train/acc_l1",
        "val/loss",
        "val/acc_l1",
    ):
        assert key in metrics and math.isfinite(float(metrics[key])), key
    assert trainer.global_step == 3
    assert float(metrics["val/loss"]) == pytest.approx(
        float(metrics["val/loss_l0"]) + float(metrics["val/loss_l1"]), rel=1e-5
    )
