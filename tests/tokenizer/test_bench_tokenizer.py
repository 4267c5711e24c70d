"""`mwl-data bench-tokenizer`: JSON keys per scheme, failures reported and skipped, plot written."""

from __future__ import annotations

import json

import numpy as np
import trimesh

from data_tools.bench_tokenizer import add_arguments, main
from mwl.tokenizer import SCHEMES

KEYS = {
    "compression_ratio",
    "mean_ratio",
    "meshes",
    "faces",
    "tokens",
    "roundtrip_exact",
    "roundtrip_total",
    "encode_faces_per_s",
    "decode_faces_per_s",
    "failed",
    "per_mesh",
}


def run(argv: list[str]) -> int:
    import argparse

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return main(parser.parse_args(argv))


def test_bench_tokenizer_json_and_failures(tmp_path):
    trimesh.creation.icosphere(subdivisions=3).export(tmp_path / "sphere.obj")
    trimesh.creation.box().export(tmp_path / "box.ply")
    (tmp_path / "broken.obj").write_text("this is no mesh\n")
    out, plot = tmp_path / "out" / "bench.json", tmp_path / "ratios.png"
    assert run([str(tmp_path), "--json", str(out), "--plot", str(plot), "--repeats", "1"]) == 0
    results = json.loads(out.read_text())
    assert set(results) == set(SCHEMES)
    for r in results.values():
        assert KEYS <= set(r)
        assert r["meshes"] == 2 and r["roundtrip_exact"] == r["roundtrip_total"] == 2
        assert list(r["failed"]) == [str(tmp_path / "broken.obj")]
        assert r["faces"] == sum(row["faces"] for row in r["per_mesh"]) == 1280 + 12
        assert np.isclose(r["compression_ratio"], r["tokens"] / (9 * r["faces"]))
        assert r["encode_faces_per_s"] > 0 and r["decode_faces_per_s"] > 0
    assert results["naive"]["compression_ratio"] == 1.0
    assert results["center_vocab"]["tokens"] < results["meshweaver"]["tokens"] < results["bpt"]["tokens"]
    assert plot.stat().st_size > 0


def test_bench_tokenizer_single_scheme_and_list_file(tmp_path):
    trimesh.creation.icosphere(subdivisions=2).export(tmp_path / "sphere.obj")
    (tmp_path / "list.txt").write_text("sphere.obj\nmissing.obj\n")
    out = tmp_path / "bench.json"
    assert run([str(tmp_path / "list.txt"), "--scheme", "bpt", "--json", str(out), "--repeats", "1"]) == 0
    results = json.loads(out.read_text())
    assert list(results) == ["bpt"] and results["bpt"]["meshes"] == 1
    assert "missing.obj" in next(iter(results["bpt"]["failed"]))
    assert run([str(tmp_path / "nothing-here")]) == 2
