"""The paper rehearsal's interface and its counts, on the tiny config (the full size runs in the benchmark)."""

from __future__ import annotations

import json
import math

import pytest

from benchmarks import REPO, paper_rehearsal

KEYS = (
    "parameters",
    "faces",
    "rows",
    "voxels",
    "loss",
    "grad_norm",
    "fourier_max_error",
    "decay_groups",
    "syncs_per_train_step",
    "syncs_per_generated_row",
    "train_flops_per_token",
    "gen_flops_per_row",
    "ideal_train_flops_per_token",
    "ideal_gen_flops_per_row",
    "step_seconds",
    "rows_per_second",
    "peak_rss_bytes",
)


@pytest.mark.slow
def test_rehearsal_writes_every_figure(tmp_path):
    markdown = tmp_path / "rehearsal.md"
    argv = ["--out", str(tmp_path), "--config", str(REPO / "configs" / "tiny.yaml"), "--rows", "16"]
    assert paper_rehearsal.main([*argv, "--threads", "1", "--markdown", str(markdown)]) == 0
    record = json.loads((tmp_path / "rehearsal.json").read_text())
    assert all(key in record for key in KEYS), set(KEYS) - set(record)
    assert math.isfinite(record["loss"]) and math.isfinite(record["grad_norm"]) and record["grad_norm"] > 0
    assert record["fourier_max_error"] <= 1e-3
    (ddp_decay, ddp_none), (fsdp_decay, fsdp_none) = (
        record["decay_groups"]["ddp"],
        record["decay_groups"]["fsdp"],
    )
    assert ddp_decay > 0 and (ddp_decay, ddp_none) == (fsdp_decay, fsdp_none)
    assert ddp_decay + ddp_none == record["parameters"]
    # a generated row costs what the analytic count says: the pointer keys and the cross-attention
    # keys are cached, nothing is projected again per row
    assert 0.9 < record["gen_flops_per_row"] / record["ideal_gen_flops_per_row"] < 1.2
    assert record["syncs_per_generated_row"] <= 2
    assert 1.0 < record["train_flops_per_token"] / record["ideal_train_flops_per_token"] < 2.5
    assert "| syncs per generated row |" in markdown.read_text()


def test_window_pairs_count_the_occupied_cells_of_each_window():
    import numpy as np

    cells = np.array([[0, 0, 0], [1, 0, 0], [7, 7, 7], [8, 0, 0]])
    assert paper_rehearsal.window_pairs(cells, 8, shifted=False) == 3**2 + 1  # 3 in window 0, 1 in the next
    assert paper_rehearsal.window_pairs(cells, 8, shifted=True) == 2**2 + 1 + 1  # shifted by 4: 2, 1, 1
