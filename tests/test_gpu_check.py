"""``benchmarks/gpu_check.py``: the CPU interface other tools call, and the parts the GPU run uses
(training variants, generation per cache mode, the report) exercised on CPU with the tiny preset."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import pytest

from benchmarks import gpu_check

FIELDS = (
    "preset",
    "faces",
    "step_seconds",
    "tokens_per_second",
    "peak_bytes",
    "predicted_bytes",
    "syncs_per_step",
    "flops_per_token",
)


@pytest.mark.slow
def test_cpu_interface_writes_gpu_json(tmp_path: Path) -> None:
    """The CPU run measures its row whatever the machine's load: with an unbounded ``--budget``
    no part is skipped for time, and nothing here asserts speed."""
    args = ["--device", "cpu", "--preset", "tiny", "--out", str(tmp_path), "--budget", "inf"]
    assert gpu_check.main(args) == 0
    result = json.loads((tmp_path / "gpu.json").read_text())
    (row,) = result["rows"]
    assert all(row[field] is not None for field in FIELDS), row
    assert (row["preset"], row["faces"]) == ("tiny", 1000) and row["tokens_per_second"] > 0
    # the memory model's saved bytes against the ones counted during the warm-up step
    assert abs(row["predicted_saved_bytes"] / row["measured_saved_bytes"] - 1) < 0.15
    assert row["measured_saved_bytes"] < row["peak_bytes"] < row["predicted_bytes"]  # + the backward bound
    assert "| tiny | 1000 |" in (tmp_path / "gpu.md").read_text()


@pytest.mark.slow
def test_gpu_parts_run_on_cpu() -> None:
    meshes = gpu_check.pick_meshes([1000, 10**7])  # no mesh near 10M faces: that size is skipped
    assert list(meshes) == [1000]
    far = gpu_check.Deadline(math.inf)  # never out of time, however loaded the machine
    rows = gpu_check.training(["tiny"], meshes, "cpu", far, 1, [(True, False)])
    assert rows[0]["checkpointing"] and rows[0]["step_seconds"] > 0
    late = gpu_check.training(
        ["tiny"], meshes, "cpu", gpu_check.Deadline(time.perf_counter()), 1, [(False, False)]
    )
    assert late[0]["skipped"] == "out of time" and late[0]["step_seconds"] is None
    steps = {"none": 3, "self": 3, "self+cross": 3}
    generated = gpu_check.generation(meshes[1000][1], "cpu", far, steps, preset="tiny", batches=(2,))
    assert [(r["caches"], r["batch"], r["steps"]) for r in generated] == [
        ("none", 1, 3),
        ("self", 1, 3),
        ("self+cross", 1, 3),
        ("self+cross", 2, 3),
    ]
    text = gpu_check.report(rows + late, generated, "cpu", "test", 1.0)
    assert "out of time" in text and "| self+cross | 2 | 3 |" in text
    # the rehearsal's counters: syncs and FLOPs per row at batch 1, per step in training
    assert all(r["flops_per_row"] > 0 and r["syncs_per_row"] >= 0 for r in generated if r["batch"] == 1)
    assert rows[0]["flops_per_token"] > 0 and rows[0]["syncs_per_step"] >= 0
