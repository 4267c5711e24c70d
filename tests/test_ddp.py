"""Two-process DDP on CPU (gloo) through the real `mwl` entry point: fit and predict.

Lightning's DDP launcher re-executes the command for rank 1, so the CLI runs in a
subprocess (``python -m mwl.cli``), exactly as a user runs it.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import lightning as L
import pytest
import torch
from test_data import small_meshes, write_mesh_shards
from test_predict import write_inputs

REPO = Path(__file__).resolve().parents[1]
OVERRIDES = json.dumps({"partition": [4, 8], "cond_tokens": 4})


class ReportEnd(L.Callback):
    """Each rank writes how many training batches it ran, where it ended and a digest of its
    weights (proves both ranks finish, and hold the same model)."""

    def __init__(self, folder: str) -> None:
        self.folder = Path(folder)
        self.batches = 0

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        self.batches += 1

    def on_fit_end(self, trainer, pl_module) -> None:
        weights = hashlib.sha256()
        for name, tensor in sorted(pl_module.state_dict().items()):
            weights.update(name.encode() + tensor.detach().cpu().contiguous().numpy().tobytes())
        report = {
            "rank": trainer.global_rank,
            "step": trainer.global_step,
            "batches": self.batches,
            "weights": weights.hexdigest(),
        }
        (self.folder / f"rank{trainer.global_rank}.json").write_text(json.dumps(report))


def mwl(*args: str, timeout: int = 420) -> subprocess.CompletedProcess:
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=os.pathsep.join([str(REPO / "tests"), str(REPO)]))
    return subprocess.run(
        [sys.executable, "-m", "mwl.cli", *args],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def uneven_shards(tmp_path: Path) -> Path:
    """Train shards of 5 and 2 small meshes and one validation mesh."""
    meshes = small_meshes(8)
    return write_mesh_shards(tmp_path / "shards", {"train": [meshes[:5], meshes[5:7]], "val": [meshes[7:]]})


def ddp_args(tmp_path: Path, train: str) -> list[str]:
    """The tiny config on 2 gloo processes, one mesh per batch, logs and checkpoints in ``tmp_path``."""
    return [
        "-c",
        str(REPO / "configs" / "tiny.yaml"),
        "--trainer.accelerator=cpu",
        "--trainer.devices=2",
        "--trainer.strategy=ddp",
        "--trainer.enable_progress_bar=false",
        f"--data.train={train}",
        "--data.num_workers=0",
        "--data.num_points=64",
        "--data.max_batch_size=1",
        f"--model.arch={OVERRIDES}",
        f"--trainer.logger.init_args.save_dir={tmp_path / 'runs'}",
        f"--checkpoint.dirpath={tmp_path / 'ckpt'}",
    ]


@pytest.mark.slow
def test_ddp_fit_and_predict_on_two_cpu_processes(tmp_path: Path) -> None:
    # uneven shards: 5 + 2 samples, one per batch -> 7 batches, 4 per rank after padding
    shards = uneven_shards(tmp_path)
    common = [*ddp_args(tmp_path, str(shards)), f"--writer.output_dir={tmp_path / 'out'}"]
    fit = mwl(
        "fit",
        *common,
        "--trainer.max_steps=5",
        "--trainer.check_val_every_n_epoch=1",
        "--trainer.callbacks+=test_ddp.ReportEnd",
        f"--trainer.callbacks.folder={tmp_path}",
    )
    assert fit.returncode == 0, fit.stderr[-3000:]
    reports = [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in range(2)]
    assert [r["step"] for r in reports] == [5, 5] and reports[0]["batches"] == reports[1]["batches"] == 5
    assert reports[0]["weights"] == reports[1]["weights"]  # the ranks' models agree after training
    assert [p.name for p in (tmp_path / "runs" / "tiny").iterdir()] == ["version_0"]  # logged once
    assert sorted(p.name for p in (tmp_path / "ckpt").iterdir()) == ["epoch=1-step=5.ckpt", "last.ckpt"]
    assert torch.load(tmp_path / "ckpt" / "last.ckpt", weights_only=True)["global_step"] == 5

    inputs = tmp_path / "inputs"
    write_inputs(inputs)
    predict = mwl(
        "predict",
        *common,
        f"--ckpt_path={tmp_path / 'ckpt' / 'last.ckpt'}",
        f"--data.predict={inputs}",
        "--writer.sampling.max_steps=20",
        "--writer.metrics=false",
    )
    assert predict.returncode == 0, predict.stderr[-3000:]
    counts = [int(n) for n in re.findall(r"rank \d: wrote (\d+) meshes", predict.stderr)]
    assert len(counts) == 2 and sum(counts) == 3  # two meshes + one point cloud, each on one rank only
    assert sorted(p.stem for p in (tmp_path / "out").glob("*.json")) == ["part0", "part1", "scan"]


@pytest.mark.slow
def test_ddp_streams_pipe_shards_with_equal_batches_per_rank(tmp_path: Path) -> None:
    shards = uneven_shards(tmp_path)
    fit = mwl(
        "fit",
        *ddp_args(tmp_path, f"pipe:cat {shards}/train-{{000000..000001}}.tar"),  # 5 and 2 samples
        "--trainer.max_epochs=2",
        f"--data.val={shards}",
        "--data.stream=true",
        "--data.stream_batches=3",
        "--trainer.callbacks+=test_ddp.ReportEnd",
        f"--trainer.callbacks.folder={tmp_path}",
    )
    assert fit.returncode == 0, fit.stderr[-3000:]
    reports = [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in range(2)]
    assert [(r["step"], r["batches"]) for r in reports] == [(6, 6), (6, 6)]


def pair_shards(root: Path) -> Path:
    """Preference pairs of 4 small meshes in one shard: each mesh's own tokens chosen, their first
    half rejected (the layout ``mwl-data pairs`` writes)."""
    import numpy as np
    import webdataset as wds

    from mwl.preprocess import prepare_sample
    from mwl.tokenizer import MeshTokenizer

    tokenizer = MeshTokenizer(partition=(4, 8))
    rng = np.random.default_rng(0)
    root.mkdir(parents=True)
    with wds.TarWriter(str(root / "train-000000.tar")) as writer:
        for i, (vertices, faces) in enumerate(small_meshes(4)):
            sample = prepare_sample(vertices, faces, tokenizer, 64, rng)
            writer.write(
                {
                    "__key__": f"pair{i}",
                    "tokens.npy": sample["tokens"],
                    "rejected.npy": sample["tokens"][: len(sample["tokens"]) // 2],
                    "voxels.npy": sample["voxels"],
                    "points.npy": sample["points"],
                    "meta.json": {"tokenizer": tokenizer.config()},
                }
            )
    (root / "stats.json").write_text(json.dumps({"tokenizer": tokenizer.config()}))
    return root


@pytest.mark.slow
def test_ddp_dpo_on_two_cpu_processes(tmp_path: Path) -> None:
    """DPO (``model.preference``, ``data.pairs``) under DDP: every rank builds its own frozen
    reference and both run the same steps; the checkpoint names the reference."""
    from mwl.model import MeshWeaver, ModelConfig

    config = ModelConfig.preset("tiny", partition=(4, 8), cond_tokens=4)
    reference = tmp_path / "reference.ckpt"
    state = {f"model.{k}": v for k, v in MeshWeaver(config).state_dict().items()}
    torch.save({"state_dict": state, "model_config": config.to_dict()}, reference)
    shards = uneven_shards(tmp_path)
    args = [
        a
        for a in ddp_args(tmp_path, str(pair_shards(tmp_path / "pairs")))
        if not a.startswith("--model.arch")
    ]
    fit = mwl(
        "fit",
        *args,
        f"--model.init_weights={reference}",
        '--model.preference={"beta": 0.1}',
        "--data.pairs=true",
        f"--data.val={shards}",
        "--trainer.max_steps=2",
        "--trainer.callbacks+=test_ddp.ReportEnd",
        f"--trainer.callbacks.folder={tmp_path}",
    )
    assert fit.returncode == 0, fit.stderr[-3000:]
    reports = [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in range(2)]
    assert [r["step"] for r in reports] == [2, 2]
    hparams = torch.load(tmp_path / "ckpt" / "last.ckpt", weights_only=True)["hyper_parameters"]
    assert hparams["preference"]["reference"] == str(reference)
