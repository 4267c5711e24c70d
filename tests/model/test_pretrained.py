"""Weights in and out without pickle: export, from_pretrained, init_weights, and clear errors."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from mwl.cli import export
from mwl.cli import main as mwl_main
from mwl.lit import MeshWeaverModule
from mwl.model import MeshWeaver, ModelConfig
from mwl.pretrained import read_pretrained, read_pretrained_config

TINY = ModelConfig.preset("tiny", partition=(4, 8), cond_tokens=4)


def _checkpoint(path: Path, module: MeshWeaverModule, steps: int) -> Path:
    """What Lightning writes, as far as these readers look (state dict, hparams, configs, step)."""
    checkpoint = {
        "state_dict": module.state_dict(),
        "hyper_parameters": dict(module.hparams),
        "global_step": steps,
    }
    module.on_save_checkpoint(checkpoint)
    torch.save(checkpoint, path)
    return path


def _logits(model: MeshWeaver, batch) -> list[torch.Tensor]:
    with torch.no_grad():
        return [logits for logits, *_ in model.eval().level_logits(batch, prune=None)]


def test_export_then_from_pretrained_gives_identical_logits(tmp_path: Path, batch_of) -> None:
    torch.manual_seed(0)
    module = MeshWeaverModule(TINY)
    ckpt = _checkpoint(tmp_path / "run.ckpt", module, steps=7)
    with pytest.raises(SystemExit) as exit_code:
        mwl_main(["export", str(ckpt), str(tmp_path / "export")])
    assert exit_code.value.code == 0
    config = json.loads((tmp_path / "export" / "config.json").read_text())
    assert config["format"] == "mwl" and config["steps"] == 7 and config["model"]["partition"] == [4, 8]
    assert config["tokenizer"] == module.tokenizer.config()
    loaded = MeshWeaver.from_pretrained(str(tmp_path / "export"))
    assert not loaded.training
    batch = batch_of(module.config)
    for ours, theirs in zip(_logits(module.model, batch), _logits(loaded, batch), strict=True):
        assert torch.equal(ours, theirs)
    # a Lightning checkpoint loads the same way
    direct = MeshWeaver.from_pretrained(str(ckpt))
    # the architecture alone, without reading the weights, from either form
    assert read_pretrained_config(ckpt) == read_pretrained_config(tmp_path / "export") == config["model"]
    assert all(torch.equal(a, b) for a, b in zip(_logits(direct, batch), _logits(loaded, batch), strict=True))


def test_init_weights_from_an_export_starts_a_run_and_counts_its_steps(tmp_path: Path, batch_of) -> None:
    torch.manual_seed(0)
    source = MeshWeaverModule(replace(TINY, dim=96))
    export(_checkpoint(tmp_path / "a.ckpt", source, steps=11), tmp_path / "export", half=True)
    # no arch given: the architecture comes from the export (not the default's dim 64)
    assert MeshWeaverModule(init_weights=str(tmp_path / "export")).config == source.config
    # a training switch on top of the source's architecture; fp16 weights cast back
    started = MeshWeaverModule(
        replace(source.config, prune_subvolumes=0.5), init_weights=str(tmp_path / "export")
    )
    assert started.config.dim == 96 and started.config.prune_subvolumes == 0.5
    assert started.hparams["init_weights"] is None and started.hparams["arch"]["dim"] == 96
    for key, value in source.model.state_dict().items():
        assert torch.equal(started.model.state_dict()[key], value.half().to(value.dtype)), key
    # a checkpoint of the new run counts the steps behind its start
    assert read_pretrained(_checkpoint(tmp_path / "b.ckpt", started, steps=3)).steps == 14
    with pytest.raises(ValueError, match="export: the architecture differs"):
        MeshWeaverModule(replace(TINY, heads=2, dim=64), init_weights=str(tmp_path / "export"))


def test_bad_starting_points_name_the_file_and_the_reason(tmp_path: Path) -> None:
    (tmp_path / "junk.ckpt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="junk.ckpt: cannot read it as a checkpoint"):
        read_pretrained(tmp_path / "junk.ckpt")
    (tmp_path / "folder").mkdir()
    with pytest.raises(ValueError, match="missing config.json"):
        read_pretrained(tmp_path / "folder")
    (tmp_path / "folder" / "config.json").write_text('{"format": "other", "version": 1}')
    (tmp_path / "folder" / "model.safetensors").write_bytes(b"x")
    with pytest.raises(ValueError, match="format 'other'"):
        read_pretrained(tmp_path / "folder")
    with pytest.raises(ValueError, match="no such file or folder"):
        read_pretrained(tmp_path / "missing.ckpt")


def test_python_dash_m_runs_both_commands(tmp_path: Path) -> None:
    for module, needle in (("mwl", "export"), ("data_tools", "prepare")):
        result = subprocess.run([sys.executable, "-m", module, "--help"], capture_output=True, text=True)
        assert result.returncode == 0 and needle in result.stdout + result.stderr, module
