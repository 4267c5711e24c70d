"""mwl-data synth: deterministic per seed, CAD-like meshes whose quantised face counts lie in range.

manifold3d's API differs between its majors 3 and 4 (the segment count's keyword); CI runs
these tests on both: the lock's release in the suite, the newest in the newest-versions check."""

from __future__ import annotations

import argparse
import importlib.metadata
import json

import numpy as np

from data_tools import synth
from mwl.geometry import quantize_mesh
from mwl.io import load_mesh


def _run(out, *extra: str) -> int:
    parser = argparse.ArgumentParser()
    synth.add_arguments(parser)
    return synth.main(parser.parse_args([str(out), "--quiet", *extra]))


def test_synth_is_deterministic_and_in_range(tmp_path):
    assert _run(tmp_path / "a", "--count", "3", "--seed", "5") == 0
    assert _run(tmp_path / "b", "--count", "3", "--seed", "5") == 0
    files = sorted(p.name for p in (tmp_path / "a").glob("*.obj"))
    assert len(files) == 3
    for name in files:
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
        vertices, faces = load_mesh(tmp_path / "a" / name)
        _, quantized = quantize_mesh(vertices, faces)
        assert 1000 <= len(quantized) <= 16000
    manifest = json.loads((tmp_path / "a" / "synth.json").read_text())
    assert [m["file"] for m in manifest["meshes"]] == files
    # the corpus depends on manifold3d's geometry: the manifest names the release that made it
    assert manifest["manifold3d"] == importlib.metadata.version("manifold3d")


def test_mesh_depends_only_on_seed_and_index():
    first = synth.generate(3, 7, 1000, 16000)
    again = synth.generate(3, 7, 1000, 16000)
    other = synth.generate(4, 7, 1000, 16000)
    assert np.array_equal(first[0], again[0]) and np.array_equal(first[1], again[1])
    assert first[0].shape != other[0].shape or not np.allclose(first[0], other[0])


def test_round_offset_rounds_the_corners_on_either_manifold3d_major():
    from manifold3d import CrossSection

    square = CrossSection.square((1.0, 1.0), center=True)
    rounded = synth._round_offset(synth._round_offset(square, -0.1, 256), 0.1, 256)
    # a unit square with corners of radius 0.1: 1 - (4 - pi) r^2
    assert abs(rounded.area() - (1 - (4 - np.pi) * 0.01)) < 1e-4
    coarse = synth._round_offset(synth._round_offset(square, -0.1, 8), 0.1, 8)
    assert coarse.num_vert() < rounded.num_vert()  # the segment count reached manifold3d
