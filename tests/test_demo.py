"""`just demo` on the shipped checkpoint: synth -> predict -> render sheet -> summary (small and bounded),
and the stage runner it shares with the learning benchmark (``data_tools.pipeline``)."""

from __future__ import annotations

import json

import pytest

from data_tools.demo import SHIPPED, main


def test_demo_generates_with_the_shipped_checkpoint_and_renders_a_sheet(tmp_path):
    assert SHIPPED.is_file(), (
        f"the demo's checkpoint {SHIPPED} is missing (python -m benchmarks.bench_learning --ship)"
    )
    work = tmp_path / "demo"
    argv = ["--work", str(work), "--count", "3", "--holdout", "2", "--max-rows", "150", "--threads", "1"]
    assert main(argv) == 0
    summary = json.loads((work / "summary.json").read_text())
    assert summary["checkpoint"] == str(SHIPPED) and summary["training"] is None
    records = summary["predictions"]
    assert [r["name"] for r in records] == ["synth-0000-00001", "synth-0000-00002"]  # the held-back meshes
    assert all(r["steps"] <= 150 and r["faces"] > 0 for r in records)
    assert all((work / "predictions" / f"{r['name']}.obj").is_file() for r in records)
    from matplotlib.image import imread

    height, width = imread(summary["sheet"]).shape[:2]
    assert width == 2 * 3 * 220  # input and output, three views each
    assert height >= 2 * 220  # one row per held-back mesh


def test_the_pipeline_runs_a_stage_in_this_process_or_a_fresh_one(tmp_path, monkeypatch):
    """One runner for the demo (in this process) and the learning benchmark (a fresh process per
    stage, its threads pinned): the same command line either way."""
    import subprocess
    import sys

    from data_tools import pipeline

    folder = tmp_path / "meshes"
    pipeline.IN_PROCESS(pipeline.MWL_DATA, *pipeline.synth_args(folder, 1, 3), "--quiet")
    assert pipeline.synthesised(folder, 1) and not pipeline.synthesised(folder, 2)
    assert [p.name for p in pipeline.synth_meshes(folder)] == ["synth-0003-00000.obj"]
    with pytest.raises(ValueError, match="fresh process"):
        pipeline.IN_PROCESS(pipeline.MWL_DATA, "synth", "--help", threads=2)
    with pytest.raises(ValueError, match="unknown tool"):
        pipeline.command("mwl-dat", ["synth"])
    runs = []
    monkeypatch.setattr(subprocess, "run", lambda argv, **kwargs: runs.append((argv, kwargs)))
    pipeline.FRESH_PROCESS(pipeline.MWL, "fit", "-c", "x.yaml", threads=2)
    pipeline.FRESH_PROCESS(pipeline.MWL_DATA, "evaluate", "a", "b")
    (fit, fit_options), (evaluate, evaluate_options) = runs
    assert fit == [sys.executable, "-m", "mwl.cli", "fit", "-c", "x.yaml"]
    assert evaluate == [sys.executable, "-m", "data_tools.cli", "evaluate", "a", "b"]
    assert fit_options["env"]["OMP_NUM_THREADS"] == fit_options["env"]["MKL_NUM_THREADS"] == "2"
    assert evaluate_options["env"] is None and fit_options["cwd"] == evaluate_options["cwd"] == pipeline.REPO
    assert fit_options["check"] and evaluate_options["check"]
