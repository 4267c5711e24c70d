"""A checkpoint written by the Trainer holds the model it was saved from: the same weights,
the same sampled tokens, with Lightning's EMA of the weights on and off."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from test_data import small_meshes, write_mesh_shards

from mwl.cli import cli
from mwl.model import MeshWeaver, ModelConfig, SamplingConfig
from mwl.pretrained import load_state, read_pretrained

REPO = Path(__file__).resolve().parents[1]
OVERRIDES = json.dumps({"partition": [4, 8], "cond_tokens": 4})
EMA = ["--trainer.callbacks+=EMAWeightAveraging", "--trainer.callbacks.decay=0.5"]


def _tokens(model: MeshWeaver, batch) -> list[bytes]:
    """Tokens sampled (seeded, temperature 1) for every condition of ``batch``, as bytes."""
    model.eval()
    generator = torch.Generator().manual_seed(7)
    sampling = SamplingConfig(max_steps=30, temperature=1.0)
    with torch.no_grad():
        sampled = model.generate(batch.voxel_coords, batch.points, sampling, generator=generator)
    return [t.tobytes() for t in sampled]


@pytest.mark.slow
@pytest.mark.parametrize("ema", [False, True], ids=["plain", "ema"])
def test_a_trainer_checkpoint_samples_the_tokens_of_the_model_in_memory(tmp_path: Path, ema: bool) -> None:
    meshes = small_meshes(4)
    shards = write_mesh_shards(tmp_path / "shards", {"train": [meshes[:2], meshes[2:]], "val": [meshes[:1]]})
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        fit = cli(
            [
                "fit",
                "-c",
                str(REPO / "configs" / "tiny.yaml"),
                f"--data.train={shards}",
                "--data.num_workers=0",
                "--data.num_points=64",
                f"--model.arch={OVERRIDES}",
                "--model.warmup_steps=1",
                "--trainer.max_steps=4",
                "--trainer.limit_val_batches=0",
                "--trainer.enable_progress_bar=false",
                f"--trainer.logger.init_args.save_dir={tmp_path / 'runs'}",
                f"--checkpoint.dirpath={tmp_path / 'ckpt'}",
                *(EMA if ema else []),
            ]
        )
        in_memory = fit.model.model
        batch = next(iter(fit.datamodule.train_dataloader()))
        pretrained = read_pretrained(tmp_path / "ckpt" / "last.ckpt")
        assert pretrained.steps == 4
        restored = MeshWeaver(ModelConfig.from_dict(pretrained.model))
        load_state(restored, pretrained)
        saved = in_memory.state_dict()
        assert saved.keys() == restored.state_dict().keys()
        for name, value in restored.state_dict().items():
            assert torch.equal(value, saved[name]), name
        assert _tokens(restored, batch) == _tokens(in_memory, batch)
        if ema:  # the averaged weights, not the last step's, were put in place and saved
            (averaging,) = [c for c in fit.trainer.callbacks if type(c).__name__ == "EMAWeightAveraging"]
            averaged = dict(averaging._average_model.module.named_parameters())
            assert all(torch.equal(averaged[f"model.{n}"], p) for n, p in in_memory.named_parameters())
    finally:
        torch.set_num_threads(threads)
