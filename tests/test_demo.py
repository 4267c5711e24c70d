"""`just demo` on the shipped checkpoint: synth -> predict -> render sheet -> summary (small and bounded)."""

from __future__ import annotations

import json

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
