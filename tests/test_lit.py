"""MeshWeaverModule: typed preset config, optimiser and schedule, logged per-level metrics."""

from __future__ import annotations

import json
import math
from pathlib import Path

import lightning as L
import pytest
import torch
from test_data import small_meshes, write_mesh_shards
from torch import nn

from benchmarks.wrapping import flatten_like_fsdp
from mwl.data import MeshDataModule
from mwl.lit import MeshWeaverModule, decay_groups, lr_factor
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
    assert MeshWeaverModule({"dim": 32, "heads": 2}).config.dim == 32  # as load_from_checkpoint passes it
    with pytest.raises(TypeError, match="ModelConfig"):
        MeshWeaverModule("small")
    with pytest.raises(ValueError, match="min_lr"):
        MeshWeaverModule(lr=1e-5, min_lr=1e-4)


def test_checkpoint_hyper_parameters_hold_the_resolved_architecture(monkeypatch) -> None:
    from mwl.model import config as model_config

    module = MeshWeaverModule(ModelConfig.preset("tiny", dim=32, heads=2))
    saved = dict(module.hparams)
    assert saved["arch"] == module.config.to_dict()  # every field, as plain values
    # a later version changes the preset: the checkpoint still rebuilds the same model
    monkeypatch.setitem(model_config.PRESETS, "tiny", {**model_config.PRESETS["tiny"], "cond_layers": 3})
    rebuilt = MeshWeaverModule(**{k: v for k, v in saved.items() if not k.startswith("_")})
    assert rebuilt.config == module.config
    assert ModelConfig.preset("tiny", dim=32, heads=2) != module.config


def _checkpoint(path: Path, module: MeshWeaverModule, hparams: dict) -> Path:
    import lightning

    checkpoint = {
        "state_dict": module.state_dict(),
        "hyper_parameters": hparams,
        "pytorch-lightning_version": lightning.__version__,
    }
    module.on_save_checkpoint(checkpoint)
    torch.save(checkpoint, path)
    return path


def test_load_from_checkpoint_restores_the_architecture_and_the_weights(tmp_path: Path) -> None:
    module = MeshWeaverModule(ModelConfig.preset("tiny", dim=32, heads=2, partition=(4, 8)), lr=3e-4)
    path = _checkpoint(tmp_path / "run.ckpt", module, dict(module.hparams))
    loaded = MeshWeaverModule.load_from_checkpoint(path, map_location="cpu", weights_only=True)
    assert loaded.config == module.config and loaded.tokenizer.resolution == 32
    assert loaded.hparams.lr == 3e-4
    for key, value in module.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value), key


def test_a_checkpoint_without_the_typed_architecture_is_refused_clearly(tmp_path: Path) -> None:
    """The format before the typed ``arch`` (a ``preset`` name plus ``overrides``) is not read."""
    module = MeshWeaverModule(ModelConfig.preset("tiny", dim=32, heads=2, partition=(4, 8)))
    old = {"preset": "tiny", "overrides": module.config.to_dict(), "lr": 1e-4}
    path = _checkpoint(tmp_path / "old.ckpt", module, old)
    with pytest.raises(ValueError, match="hold no model arch"):
        MeshWeaverModule.load_from_checkpoint(path, map_location="cpu", weights_only=True)
    # another architecture than the module's: named as such, not as mismatched tensor shapes
    path = _checkpoint(tmp_path / "other.ckpt", module, dict(module.hparams))
    with pytest.raises(ValueError, match="architecture differs"):
        MeshWeaverModule.load_from_checkpoint(path, map_location="cpu", weights_only=True, arch=TINY)


def test_optimizer_groups_and_schedule() -> None:
    module = MeshWeaverModule(TINY, lr=1e-3, min_lr=1e-4, warmup_steps=4, decay_steps=10)
    config = module.configure_optimizers()
    optimizer, scheduler = config["optimizer"], config["lr_scheduler"]["scheduler"]
    decay, no_decay = optimizer.param_groups
    assert decay["weight_decay"] == 0.1 and no_decay["weight_decay"] == 0.0
    expected = decay_groups(module.model)
    assert [id(p) for p in decay["params"]] == [id(p) for p in expected[0]]
    assert [id(p) for p in no_decay["params"]] == [id(p) for p in expected[1]]
    n_params = sum(p.numel() for p in module.model.parameters())
    assert sum(p.numel() for g in optimizer.param_groups for p in g["params"]) == n_params
    rates = []
    for _ in range(16):
        rates.append(optimizer.param_groups[0]["lr"])
        optimizer.step()
        scheduler.step()
    assert rates[0] == pytest.approx(2.5e-4) and rates[3] == pytest.approx(1e-3)
    assert rates[14] == pytest.approx(1e-4) and min(rates) >= 1e-4 - 1e-12


def _numels(groups: tuple[list[nn.Parameter], list[nn.Parameter]]) -> tuple[int, int]:
    return sum(p.numel() for p in groups[0]), sum(p.numel() for p in groups[1])


def test_weight_decay_groups_follow_the_roles_not_the_shapes() -> None:
    model = MeshWeaverModule(TINY).model
    decay, no_decay = decay_groups(model)
    counts = _numels((decay, no_decay))
    assert counts[0] > 0 and counts[1] > 0
    assert sum(counts) == sum(p.numel() for p in model.parameters())
    layer_weights = {id(m.weight) for m in model.modules() if isinstance(m, nn.Linear | nn.Embedding)}
    assert {id(p) for p in decay} == layer_weights
    # as FSDP holds them when configure_optimizers runs: same modules and names, every one 1-D
    flatten_like_fsdp(model)
    assert sum(p.numel() for p in model.parameters() if p.ndim >= 2) == 0  # the old ndim rule: no decay
    assert _numels(decay_groups(model)) == counts


def _fsdp_wrapped(use_orig_params: bool, sharding: str) -> nn.Module:
    """A fresh tiny model wrapped by real FSDP on CPU, one unit per block as configs/fsdp.yaml
    (needs an initialised process group)."""
    from torch.distributed.fsdp import FullyShardedDataParallel, ShardingStrategy
    from torch.distributed.fsdp.wrap import ModuleWrapPolicy

    from mwl.model.encoder import SparseBlock
    from mwl.model.layers import Block

    return FullyShardedDataParallel(
        MeshWeaverModule(TINY).model,
        auto_wrap_policy=ModuleWrapPolicy({Block, SparseBlock}),
        sharding_strategy=ShardingStrategy[sharding],
        use_orig_params=use_orig_params,
        device_id=torch.device("cpu"),
    )


def test_weight_decay_groups_under_real_fsdp_in_one_process(tmp_path: Path) -> None:
    torch.distributed.init_process_group(
        "gloo", init_method=f"file://{tmp_path / 'pg'}", rank=0, world_size=1
    )
    counts = _numels(decay_groups(MeshWeaverModule(TINY).model))
    # one process: FULL_SHARD would fall back to NO_SHARD, which keeps the shapes; this checks
    # the module tree and the names FSDP leaves, and that flat parameters are refused
    assert _numels(decay_groups(_fsdp_wrapped(use_orig_params=True, sharding="NO_SHARD"))) == counts
    with pytest.raises(ValueError, match="use_orig_params: true"):
        decay_groups(_fsdp_wrapped(use_orig_params=False, sharding="NO_SHARD"))


def _fsdp_rank_groups(rank: int, init: str, folder: str) -> None:
    """One rank of a two-process FULL_SHARD group: writes what its parameters and groups look like."""
    torch.set_num_threads(1)
    torch.distributed.init_process_group("gloo", init_method=init, rank=rank, world_size=2)
    model = _fsdp_wrapped(use_orig_params=True, sharding="FULL_SHARD")
    parameters = list(model.parameters())
    decay, no_decay = decay_groups(model)
    report = {
        "ndims": sorted({p.ndim for p in parameters}),
        "tensors": [len(decay), len(no_decay)],
        "numels": list(_numels((decay, no_decay))),  # this rank's shard
    }
    (Path(folder) / f"rank{rank}.json").write_text(json.dumps(report))
    torch.distributed.destroy_process_group()


@pytest.mark.slow
def test_weight_decay_groups_under_real_fsdp_full_shard_on_two_processes(tmp_path: Path) -> None:
    import torch.multiprocessing

    plain = decay_groups(MeshWeaverModule(TINY).model)
    init = f"file://{tmp_path / 'pg'}"
    torch.multiprocessing.spawn(_fsdp_rank_groups, args=(init, str(tmp_path)), nprocs=2)
    reports = [json.loads((tmp_path / f"rank{rank}.json").read_text()) for rank in range(2)]
    assert all(r["ndims"] == [1] for r in reports)  # every parameter a 1-D shard view: ndim says nothing
    assert all(r["tensors"] == [len(plain[0]), len(plain[1])] for r in reports)
    assert [sum(r["numels"][i] for r in reports) for i in range(2)] == list(_numels(plain))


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
