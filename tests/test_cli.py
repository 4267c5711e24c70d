"""The `mwl` LightningCLI: every shipped config loads; fit, validate, test and predict run end to end."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from test_data import small_meshes, write_mesh_shards
from test_predict import write_inputs

from mwl.cli import cli, export
from mwl.model import MeshWeaver, ModelConfig

REPO = Path(__file__).resolve().parents[1]
OVERLAYS = {"fsdp.yaml"}  # applied on top of another config
CONFIGS = sorted(p for p in (REPO / "configs").glob("*.yaml") if p.name not in OVERLAYS)
OVERRIDES = json.dumps({"partition": [4, 8], "cond_tokens": 4})


@pytest.fixture(autouse=True)
def _one_thread():
    """Training tests run on one intra-op thread: stable timings on a shared 2-core machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def printed_config(capsys, *args: str) -> dict:
    with pytest.raises(SystemExit) as done:
        cli(["fit", *args, "--print_config"])
    assert done.value.code in (None, 0)
    return yaml.safe_load(capsys.readouterr().out)


def test_shipped_configs_exist() -> None:
    assert {"tiny.yaml", "paper.yaml"} <= {p.name for p in CONFIGS}


def test_fsdp_overlay_wraps_every_block_of_the_paper_config(capsys) -> None:
    """Lightning runs FSDP on GPUs only, so on CPU: the overlay parses on top of paper.yaml and its
    wrap policy makes every decoder / encoder block an FSDP unit (and nothing it should not)."""
    from lightning.pytorch.strategies import FSDPStrategy
    from torch.distributed.fsdp.wrap import ModuleWrapPolicy

    from mwl.model.encoder import SparseBlock
    from mwl.model.layers import Block

    printed = printed_config(
        capsys, "-c", str(REPO / "configs" / "paper.yaml"), "-c", str(REPO / "configs" / "fsdp.yaml")
    )
    strategy = printed["trainer"]["strategy"]
    assert strategy["class_path"] == "lightning.pytorch.strategies.FSDPStrategy"
    names = strategy["init_args"]["auto_wrap_policy"]
    assert sorted(names) == ["mwl.model.encoder.SparseBlock", "mwl.model.layers.Block"]
    assert strategy["init_args"]["state_dict_type"] == "full"
    assert strategy["dict_kwargs"]["use_orig_params"] is True  # the decay groups need the names
    assert all("GenerationEval" not in c["class_path"] for c in printed["trainer"]["callbacks"])
    policy = FSDPStrategy(auto_wrap_policy={Block, SparseBlock}).kwargs["auto_wrap_policy"]
    assert isinstance(policy, ModuleWrapPolicy)
    model = MeshWeaver(ModelConfig.preset("tiny"))
    units = [m for m in model.modules() if isinstance(m, tuple(policy._module_classes))]
    decoder_blocks = sum(len(level) for level in model.decoder.levels)
    assert len(units) > decoder_blocks >= sum(ModelConfig.preset("tiny").layers)


@pytest.mark.parametrize("config", CONFIGS, ids=lambda p: p.name)
def test_every_shipped_config_loads(config: Path, capsys) -> None:
    printed = printed_config(capsys, "-c", str(config))
    assert printed["checkpoint"]["save_last"] is True
    assert printed["data"]["train"]
    # the paper's temperature, except the small learning model (and its post-training), measured
    # best at 0.85 with the guards
    learning = config.name in ("learning.yaml", "posttrain.yaml")
    sampling = printed["writer"]["sampling"]  # one nested SamplingConfig
    assert sampling["temperature"] == (0.85 if learning else 0.5)
    # the paper config samples under the paper's protocol (no guard, no repair); the others guard
    paper = config.name == "paper.yaml"
    assert printed["writer"]["protocol"] == ("paper" if paper else "mwl")
    assert sampling["orient"] is not paper and printed["writer"]["rewind"] is not paper
    assert sampling["surface"] == learning
    if config.name == "posttrain.yaml":  # DPO on pairs against the frozen learning model
        assert printed["model"]["preference"]["beta"] > 0 and printed["data"]["pairs"] is True
        assert printed["model"]["init_weights"] == "checkpoints/learning_pretrained.ckpt"
    model_config = ModelConfig.from_dict(printed["model"]["arch"])  # --print_config shows it resolved
    with torch.device("meta"):  # sizes without allocating the paper model
        n_params = sum(p.numel() for p in MeshWeaver(model_config).parameters())
    assert n_params > 0
    if config.name in ("paper.yaml", "paper_mwl.yaml"):
        trainer = printed["trainer"]
        assert 550e6 < n_params < 650e6
        assert (trainer["devices"], trainer["max_steps"], trainer["precision"]) == (8, 200_000, "bf16-mixed")
        # the paper's 32 meshes per optimizer step: 8 GPUs x 1 mesh x 4 accumulated batches
        data = printed["data"]
        assert trainer["devices"] * data["max_batch_size"] * trainer["accumulate_grad_batches"] == 32
        assert model_config.grad_checkpointing and data["max_memory_gb"] == 70
        assert (printed["model"]["lr"], printed["model"]["min_lr"]) == (1e-4, 1e-5)
        evaluation = [c for c in trainer["callbacks"] if c["class_path"].endswith("GenerationEval")][0]
        assert evaluation["init_args"]["protocol"] == printed["writer"]["protocol"]
        assert evaluation["init_args"]["sampling"]["max_steps"] is None  # twice each reference: 16K faces fit
        # the paper as published: its head, loss, pooling, traversal and pruning
        published = (False, False, 0, "paper", 0.5)
        chosen = (
            model_config.pointer_head,
            model_config.scaffold_loss,
            model_config.voxel_neighbours,
            model_config.traversal,
            model_config.prune_subvolumes,
        )
        assert (chosen == published) is paper


def test_command_line_overrides_the_config(capsys) -> None:
    printed = printed_config(
        capsys,
        "-c",
        str(REPO / "configs" / "tiny.yaml"),
        "--writer.sampling.temperature",
        "0.2",
        "--writer.sampling.candidates=3",
        "--model.lr",
        "0.01",
    )
    sampling = printed["writer"]["sampling"]
    assert (sampling["temperature"], sampling["candidates"], printed["model"]["lr"]) == (0.2, 3, 0.01)
    assert sampling["max_faces"] == 1000  # the config's other sampling fields stay


def test_sampling_group_merges_over_configs(capsys, tmp_path: Path) -> None:
    """A config that sets a few sampling fields under ``writer:`` (or under a GenerationEval's
    ``init_args``) changes only those: the rest of the nested group keeps the earlier config's."""
    overlay = tmp_path / "overlay.yaml"
    overlay.write_text("writer:\n  sampling: {temperature: 0.7, top_k: 8}\n")
    printed = printed_config(capsys, "-c", str(REPO / "configs" / "learning.yaml"), "-c", str(overlay))
    sampling = printed["writer"]["sampling"]
    assert (sampling["temperature"], sampling["top_k"], sampling["candidates"], sampling["surface"]) == (
        0.7,
        8,
        4,
        True,
    )
    printed = printed_config(capsys, "-c", str(REPO / "configs" / "paper.yaml"))
    evaluation = [c for c in printed["trainer"]["callbacks"] if c["class_path"].endswith("GenerationEval")][0]
    assert evaluation["init_args"]["sampling"]["orient"] is False


def test_help_documents_every_architecture_field(capsys) -> None:
    with pytest.raises(SystemExit):
        cli(["fit", "--help"])
    shown = capsys.readouterr().out
    for field in dataclasses.fields(ModelConfig):
        assert f"--model.arch.{field.name}" in shown, field.name
    assert "Points the per-voxel PointNet pools" in shown  # the field's docstring


def test_unknown_architecture_fields_fail_at_parse_time(capsys) -> None:
    with pytest.raises(SystemExit) as done:
        cli(["fit", "--model.arch.dimm=3", "--print_config"])
    assert done.value.code != 0 and "dimm" in capsys.readouterr().err


def test_preset_starts_the_architecture_and_explicit_fields_win(capsys) -> None:
    printed = printed_config(capsys, "--preset=small", "--model.arch.dim=96", "--model.arch.heads=4")
    expected = ModelConfig.preset("small", dim=96, heads=4)
    assert ModelConfig.from_dict(printed["model"]["arch"]) == expected
    assert ModelConfig.from_dict(printed_config(capsys)["model"]["arch"]) == ModelConfig.preset("tiny")
    # a three-level partition spreads the preset's finer blocks over both finer levels
    three = printed_config(capsys, "--preset=small", "--model.arch.partition=[8,4,4]")
    assert three["model"]["arch"]["layers"] == [6, 1, 1]


def test_init_weights_starts_the_architecture(tmp_path: Path, capsys) -> None:
    from mwl.lit import MeshWeaverModule

    source = MeshWeaverModule(ModelConfig.preset("tiny", dim=96, partition=(4, 8)))
    checkpoint = {"state_dict": source.state_dict(), "hyper_parameters": dict(source.hparams)}
    source.on_save_checkpoint(checkpoint)
    torch.save(checkpoint, tmp_path / "a.ckpt")
    export(tmp_path / "a.ckpt", tmp_path / "export")
    printed = printed_config(
        capsys, f"--model.init_weights={tmp_path / 'export'}", "--model.arch.prune_subvolumes=0.5"
    )
    arch = ModelConfig.from_dict(printed["model"]["arch"])
    assert arch == dataclasses.replace(source.config, prune_subvolumes=0.5)


def _saved(path: Path, hparams: dict, module) -> Path:
    """A checkpoint as far as ``--ckpt_path``'s restoring of the model group reads it."""
    checkpoint = {"state_dict": module.state_dict(), "hyper_parameters": hparams}
    module.on_save_checkpoint(checkpoint)
    torch.save(checkpoint, path)
    return path


def _parsed(monkeypatch, *args: str):
    """The config ``cli(args)`` would instantiate (after ``--ckpt_path`` restored the model group)."""
    from mwl.cli import MeshWeaverCLI

    class Parsed(Exception):
        pass

    def stop(self) -> None:
        raise Parsed(self.config)

    monkeypatch.setattr(MeshWeaverCLI, "before_instantiate_classes", stop)
    with pytest.raises(Parsed) as parsed:
        cli(list(args))
    return parsed.value.args[0]


def test_ckpt_path_restores_the_model_group(tmp_path: Path, monkeypatch) -> None:
    """LightningCLI restores the checkpoint's hyper-parameters over the config: the typed
    ``model.arch`` (not the config's preset) and the optimiser settings."""
    from mwl.lit import MeshWeaverModule

    source = MeshWeaverModule(ModelConfig.preset("tiny", dim=96, partition=(4, 8)), lr=3e-4)
    path = _saved(tmp_path / "a.ckpt", dict(source.hparams), source)
    config = _parsed(monkeypatch, "predict", "-c", str(REPO / "configs" / "tiny.yaml"), f"--ckpt_path={path}")
    model = config["predict"]["model"]
    assert ModelConfig.from_dict(model["arch"].as_dict()) == source.config and model["lr"] == 3e-4


def test_a_checkpoint_without_the_typed_architecture_is_refused_clearly(tmp_path: Path, capsys) -> None:
    """A checkpoint from before the typed ``model.arch`` (a ``preset`` plus ``overrides``) is not
    read: the error names the checkpoint's hyper-parameters and the key it does not know."""
    from mwl.lit import MeshWeaverModule

    source = MeshWeaverModule(ModelConfig.preset("tiny", partition=(4, 8)))
    old = {"preset": "tiny", "overrides": source.config.to_dict(), "lr": 1e-4}
    path = _saved(tmp_path / "old.ckpt", old, source)
    with pytest.raises(SystemExit) as done:
        cli(["predict", f"--ckpt_path={path}"])
    err = capsys.readouterr().err
    assert done.value.code != 0
    assert "Parsing of ckpt_path hyperparameters failed" in err and "model.overrides" in err


@pytest.mark.slow
def test_fit_validate_test_predict_through_the_cli(tmp_path: Path) -> None:
    meshes = small_meshes(6)
    shards = write_mesh_shards(tmp_path / "shards", {"train": [meshes[:2], meshes[2:4]], "val": [meshes[4:]]})
    inputs = tmp_path / "inputs"
    write_inputs(inputs)
    common = [
        "-c",
        str(REPO / "configs" / "tiny.yaml"),
        f"--data.train={shards}",
        "--data.num_workers=0",
        "--data.num_points=128",
        "--data.max_tokens=400",
        f"--model.arch={OVERRIDES}",
        f"--trainer.logger.init_args.save_dir={tmp_path / 'runs'}",
        f"--checkpoint.dirpath={tmp_path / 'ckpt'}",
        f"--writer.output_dir={tmp_path / 'out'}",
        "--writer.sampling.max_steps=40",
        "--writer.metrics_preset=bpt",
        "--trainer.enable_progress_bar=false",
    ]
    ema = ["--trainer.callbacks+=EMAWeightAveraging", "--trainer.callbacks.decay=0.5"]  # as docs/training.md
    fit = cli(["fit", *common, "--trainer.max_steps=3", "--trainer.check_val_every_n_epoch=1", *ema])
    assert fit.trainer.global_step == 3
    averaging = [c for c in fit.trainer.callbacks if type(c).__name__ == "EMAWeightAveraging"]
    assert len(averaging) == 1 and averaging[0]._average_model is not None
    assert "val/loss" in fit.trainer.callback_metrics
    last = tmp_path / "ckpt" / "last.ckpt"
    checkpoint = torch.load(last, weights_only=True)
    assert checkpoint["model_config"]["partition"] == [4, 8] and checkpoint["tokenizer"]["resolution"] == 32
    assert (tmp_path / "runs" / "tiny" / "version_0" / "metrics.csv").is_file()

    validate = cli(["validate", *common, f"--ckpt_path={last}"])
    assert "val/loss_l1" in validate.trainer.callback_metrics
    test = cli(["test", *common, f"--ckpt_path={last}"])
    assert "test/acc_l0" in test.trainer.callback_metrics

    cli(
        [
            "predict",
            *common,
            f"--ckpt_path={last}",
            f"--data.predict={inputs}",
            "--writer.sampling.temperature=0",
        ]
    )
    written = sorted(p.stem for p in (tmp_path / "out").glob("*.json"))
    assert written == ["part0", "part1", "scan"]
    record = json.loads((tmp_path / "out" / "part0.json").read_text())
    assert record["sampling"]["temperature"] == 0 and record["sampling"]["max_steps"] == 40
    assert record["steps"] <= 40 and set(record) >= {"faces", "vertices", "seconds", "metrics", "output"}

    # exported weights predict without a Lightning checkpoint, and give the same tokens
    export(last, tmp_path / "export")
    common_exported = [a for a in common if not a.startswith("--writer.output_dir")]
    common_exported.append(f"--writer.output_dir={tmp_path / 'out-exported'}")
    cli(
        [
            "predict",
            *common_exported,
            f"--model.init_weights={tmp_path / 'export'}",
            f"--data.predict={inputs}",
            "--writer.sampling.temperature=0",
            "--writer.save_tokens=true",
        ]
    )
    cli(
        [
            "predict",
            *common,
            f"--ckpt_path={last}",
            f"--data.predict={inputs}",
            "--writer.sampling.temperature=0",
            f"--writer.output_dir={tmp_path / 'out-ckpt'}",
            "--writer.save_tokens=true",
        ]
    )
    for name in ("part0", "part1", "scan"):
        exported = np.load(tmp_path / "out-exported" / f"{name}.tokens.npy")
        assert np.array_equal(exported, np.load(tmp_path / "out-ckpt" / f"{name}.tokens.npy")), name


def test_help_names_the_export_subcommand(capsys):
    from mwl.cli import main

    with pytest.raises(SystemExit):
        main(["--help"])
    assert "mwl export CKPT DIR" in capsys.readouterr().out


@pytest.mark.parametrize("config", CONFIGS, ids=lambda p: p.name)
def test_a_printed_config_reads_back_as_the_same_config(config: Path, capsys, tmp_path) -> None:
    """``--print_config`` of every shipped config, fed back with ``-c``, prints the same config:
    what a user saves to reproduce a run is that run."""
    printed = printed_config(capsys, "-c", str(config))
    saved = tmp_path / "printed.yaml"
    saved.write_text(yaml.safe_dump(printed))
    assert printed_config(capsys, "-c", str(saved)) == printed


def test_main_destroys_the_process_group_a_run_leaves(tmp_path: Path, monkeypatch) -> None:
    """Lightning leaves DDP's process group alive; exiting with it can abort the process after a
    successful run, so ``main`` destroys it once the subcommand has returned."""
    import mwl.cli

    def run_that_joins_a_group(argv) -> None:
        torch.distributed.init_process_group(
            "gloo", init_method=f"file://{tmp_path / 'pg'}", rank=0, world_size=1
        )

    monkeypatch.setattr(mwl.cli, "cli", run_that_joins_a_group)
    mwl.cli.main(["fit"])
    assert not torch.distributed.is_initialized()
    mwl.cli.main(["fit"])  # and it can join again: nothing stale was left
    assert not torch.distributed.is_initialized()
