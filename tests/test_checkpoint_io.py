"""Checkpoints are written whole or not at all (``mwl.lit.AtomicCheckpointIO``): a full disk
leaves the earlier file as it was and no temporary, a killed run's temporaries are swept, and
``MeshWeaverModule`` puts the writer in place of Lightning's default."""

from __future__ import annotations

import errno
from pathlib import Path

import lightning as L
import pytest
import torch

from mwl.lit import AtomicCheckpointIO, MeshWeaverModule
from mwl.model import ModelConfig


def test_a_full_disk_keeps_the_earlier_checkpoint_and_leaves_no_temporary(tmp_path: Path, monkeypatch):
    folder = tmp_path / "ckpt"
    io = AtomicCheckpointIO()
    io.save_checkpoint({"step": 1, "w": torch.ones(3)}, folder / "last.ckpt")
    real_save = torch.save

    def full_disk(obj, handle, *args, **kwargs):
        handle.write(b"PK\x03\x04 half a checkpoint")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(torch, "save", full_disk)
    with pytest.raises(OSError, match="cannot write the checkpoint .*last.ckpt") as caught:
        io.save_checkpoint({"step": 2, "w": torch.zeros(3)}, folder / "last.ckpt")
    assert caught.value.errno == errno.ENOSPC and "No space left on device" in str(caught.value)
    monkeypatch.setattr(torch, "save", real_save)
    assert [p.name for p in folder.iterdir()] == ["last.ckpt"]
    assert torch.load(folder / "last.ckpt", weights_only=True)["step"] == 1


def test_a_killed_runs_temporaries_are_swept(tmp_path: Path):
    folder = tmp_path / "ckpt"
    folder.mkdir()
    (folder / ".epoch=0-step=3.ckpt.k1ll3d.tmp").write_bytes(b"half")
    (folder / "notes.tmp").write_text("not ours")
    AtomicCheckpointIO().save_checkpoint({"step": 4}, folder / "epoch=0-step=4.ckpt")
    assert sorted(p.name for p in folder.iterdir()) == ["epoch=0-step=4.ckpt", "notes.tmp"]


def test_the_module_installs_the_writer_unless_one_was_given(tmp_path: Path):
    module = MeshWeaverModule(ModelConfig.preset("tiny", partition=(4, 8), cond_tokens=4))
    trainer = L.Trainer(accelerator="cpu", logger=False, default_root_dir=tmp_path)
    module.trainer = trainer
    module.setup("fit")
    assert type(trainer.strategy.checkpoint_io) is AtomicCheckpointIO

    class Own(AtomicCheckpointIO):
        pass

    trainer = L.Trainer(accelerator="cpu", logger=False, default_root_dir=tmp_path, plugins=[Own()])
    module.trainer = trainer
    module.setup("fit")
    assert type(trainer.strategy.checkpoint_io) is Own
