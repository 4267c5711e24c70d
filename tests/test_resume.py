"""`--ckpt_path last` resumes step, optimizer, scheduler and the data order exactly."""

from __future__ import annotations

import json
from pathlib import Path

import lightning as L
import pytest
import torch
from test_data import small_meshes, write_mesh_shards

from mwl.cli import cli

REPO = Path(__file__).resolve().parents[1]
# No subvolume pruning: its random parent choice draws from torch's RNG, which checkpoints do not hold.
OVERRIDES = json.dumps({"partition": [4, 8], "cond_tokens": 4, "prune_subvolumes": None})


SEEN: list[tuple] = []


class Crash(RuntimeError):
    pass


class RecordBatches(L.Callback):
    """Appends (step, epoch, lengths, token checksum, lr) of every training batch to ``SEEN``;
    raises ``Crash`` before the batch of step ``crash_at`` (a killed job)."""

    def __init__(self, crash_at: int | None = None) -> None:
        self.crash_at = crash_at

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        if trainer.global_step == self.crash_at:
            raise Crash(f"killed at step {self.crash_at}")
        lr = trainer.optimizers[0].param_groups[0]["lr"]
        checksum = int(
            (batch.tokens.clamp(min=0) * torch.arange(batch.tokens.numel()).view_as(batch.tokens)).sum()
        )
        SEEN.append((trainer.global_step, trainer.current_epoch, batch.lengths.tolist(), checksum, lr))


def run(tmp_path: Path, name: str, shards: Path, *extra: str) -> tuple[L.Trainer, list[tuple]]:
    """Fit 8 steps (5 batches per epoch: crosses into epoch 1) and return the trainer and the batches seen."""
    SEEN.clear()
    args = [
        "fit",
        "-c",
        str(REPO / "configs" / "tiny.yaml"),
        f"--data.train={shards}",
        "--data.num_workers=1",
        "--data.num_points=64",
        "--data.max_batch_size=1",
        f"--model.arch={OVERRIDES}",
        "--model.warmup_steps=2",
        "--trainer.max_steps=8",
        "--checkpoint.every_n_train_steps=3",
        "--trainer.limit_val_batches=0",
        "--trainer.enable_progress_bar=false",
        f"--trainer.logger.init_args.save_dir={tmp_path / name / 'runs'}",
        f"--checkpoint.dirpath={tmp_path / name / 'ckpt'}",
        "--trainer.callbacks+=test_resume.RecordBatches",
        *extra,
    ]
    torch.set_num_threads(1)
    return cli(args).trainer, list(SEEN)


@pytest.mark.slow
def test_resume_from_last_continues_exactly(tmp_path: Path) -> None:
    threads = torch.get_num_threads()
    meshes = small_meshes(5)
    shards = write_mesh_shards(tmp_path / "shards", {"train": [meshes[:3], meshes[3:]], "val": [meshes[:1]]})
    try:
        straight, straight_seen = run(tmp_path, "straight", shards)
        with pytest.raises(Crash):
            run(tmp_path, "resumed", shards, "--trainer.callbacks.crash_at=4")
        first_seen = list(SEEN)
        resumed, resumed_seen = run(tmp_path, "resumed", shards, "--ckpt_path=last")
    finally:
        torch.set_num_threads(threads)
    assert (
        len(first_seen) == 4 and resumed.global_step == 8
    )  # the batch of step 3 came after the checkpoint: redone
    first_seen = first_seen[:3]
    assert (
        first_seen + resumed_seen == straight_seen
    )  # same batches, epochs and learning rates in the same order
    assert {epoch for _, epoch, *_ in straight_seen} == {0, 1}
    for a, b in zip(
        straight.lightning_module.parameters(), resumed.lightning_module.parameters(), strict=True
    ):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    state_a = straight.optimizers[0].state_dict()["state"]
    state_b = resumed.optimizers[0].state_dict()["state"]
    assert state_a[0]["step"] == state_b[0]["step"] == 8
    torch.testing.assert_close(state_a[0]["exp_avg_sq"], state_b[0]["exp_avg_sq"], rtol=1e-5, atol=1e-9)
