"""Fuzzing the input side (hypothesis): any bytes under any supported suffix, odd coordinates and
odd names either condition a model input or raise ``ValueError`` naming the file; nothing else."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mwl.io import MESH_SUFFIXES, POINT_SUFFIXES
from mwl.predict import PredictionInputs
from mwl.preprocess import SampleRejected, prepare_sample
from mwl.tokenizer import MeshTokenizer

SUFFIXES = sorted(set(MESH_SUFFIXES) | set(POINT_SUFFIXES))
FUZZ = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
RNG = np.random.default_rng(0)


def _condition(path: Path) -> None:
    """What predict does with one input (read, voxelize, sample): never raises; a failure is an
    error that names the file."""
    item = PredictionInputs([path], [path.stem], [0], resolution=32, num_points=64, batch_size=1).condition(0)
    if item.error is not None:
        assert str(path) in item.error
    else:
        assert item.voxels is not None and len(item.points) == 64


@FUZZ
@given(suffix=st.sampled_from(SUFFIXES), data=st.binary(min_size=0, max_size=600))
def test_random_bytes_in_every_format(tmp_path: Path, suffix: str, data: bytes) -> None:
    path = tmp_path / f"input{suffix}"
    path.write_bytes(data)
    _condition(path)


_HEADERS = {
    ".obj": lambda v, f: (
        "".join(f"v {x!r} {y!r} {z!r}\n" for x, y, z in v)
        + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in f)
    ),
    ".off": lambda v, f: (
        f"OFF\n{len(v)} {len(f)} 0\n"
        + "".join(f"{x!r} {y!r} {z!r}\n" for x, y, z in v)
        + "".join(f"3 {a} {b} {c}\n" for a, b, c in f)
    ),
}
COORDINATE = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, 1e-300, -1e-300, 1e308, -1e308, 5e-324]),
)


@FUZZ
@given(
    suffix=st.sampled_from(sorted(_HEADERS)),
    vertices=st.lists(st.tuples(COORDINATE, COORDINATE, COORDINATE), min_size=0, max_size=8),
    faces=st.lists(st.tuples(*[st.integers(0, 9)] * 3), min_size=0, max_size=8),
)
def test_odd_coordinates_and_faces(tmp_path: Path, suffix: str, vertices, faces) -> None:
    """NaN/inf, huge and tiny coordinates, degenerate, duplicate and out-of-range faces."""
    path = tmp_path / f"mesh{suffix}"
    path.write_text(_HEADERS[suffix](vertices, faces))
    _condition(path)


@FUZZ
@given(
    vertices=st.lists(st.tuples(COORDINATE, COORDINATE, COORDINATE), min_size=3, max_size=8),
    faces=st.lists(st.tuples(*[st.integers(0, 7)] * 3), min_size=1, max_size=8),
)
def test_prepare_sample_rejects_or_succeeds(vertices, faces) -> None:
    """The per-mesh step of prepare: a sample, a SampleRejected, or a ValueError, nothing else."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray([x for x in faces if max(x) < len(v)] or [[0, 1, 2]], dtype=np.int64)
    try:
        prepare_sample(v, f, MeshTokenizer(partition=(4, 8)), 64, RNG)
    except (SampleRejected, ValueError):
        pass


@pytest.mark.parametrize("name", ["-leading dash.obj", "with space.obj", os.fsdecode(b"bytes \xfe\xff.obj")])
def test_odd_file_names_are_read(tmp_path: Path, name: str) -> None:
    from test_data import small_meshes

    from mwl.io import save_mesh

    path = tmp_path / name
    save_mesh(path, *small_meshes(1)[0])
    _condition(path)
