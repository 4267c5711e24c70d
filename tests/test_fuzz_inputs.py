"""Fuzzing the input side (hypothesis): any bytes under any supported suffix, odd coordinates and
odd names either condition a model input or raise ``ValueError`` naming the file; nothing else."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from mwl.geometry import quantize_mesh
from mwl.io import MESH_SUFFIXES, POINT_SUFFIXES
from mwl.predict import PredictionInputs
from mwl.preprocess import SampleRejected, prepare_sample
from mwl.tokenizer import MeshTokenizer

SUFFIXES = sorted(set(MESH_SUFFIXES) | set(POINT_SUFFIXES))
FUZZ = settings(suppress_health_check=[HealthCheck.function_scoped_fixture])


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


IN_CUBE = st.one_of(st.floats(-0.5, 0.5), st.sampled_from([-0.5, 0.5, 0.0, 5e-324, -1e-300, 0.4999999999]))
FACE_BOUND = st.none() | st.integers(0, 4)
POISON = st.sampled_from([None] * 6 + [math.nan, math.inf, -math.inf])  # a third of the draws


@FUZZ
@given(
    vertices=st.lists(st.tuples(IN_CUBE, IN_CUBE, IN_CUBE), min_size=3, max_size=8),
    faces=st.lists(st.tuples(*[st.integers(0, 7)] * 3), min_size=1, max_size=8),
    poison=POISON,
    min_faces=FACE_BOUND,
    max_faces=FACE_BOUND,
)
@example([(-0.5, 0, 0), (0, 0, 0), (0.5, 0, 0)], [(0, 1, 2)], None, None, None)  # collinear: zero area
@example([(-0.5, 0, 0), (0.5, 0, 0), (0, 0.5, 0), (0, 0, 0.5)], [(0, 1, 2), (0, 1, 3)], None, None, 1)
def test_prepare_sample_rejects_or_succeeds(vertices, faces, poison, min_faces, max_faces) -> None:
    """The per-mesh step of prepare on a mesh in the normalised cube (its precondition): a valid
    sample, or ``SampleRejected`` with the reason the quantised face count implies. Outside the
    contract, NaN/inf coordinates and a surface of zero area raise ``ValueError`` saying so;
    any other outcome fails."""
    v = np.asarray(vertices, dtype=np.float64)
    if poison is not None:
        v[0, 0] = poison
    f = np.asarray([x for x in faces if max(x) < len(v)] or [[0, 1, 2]], dtype=np.int64)
    tokenizer = MeshTokenizer(partition=(4, 8))
    R = tokenizer.resolution

    def prepare() -> dict[str, np.ndarray]:
        rng = np.random.default_rng(0)
        return prepare_sample(v, f, tokenizer, 64, rng, min_faces=min_faces, max_faces=max_faces)

    if poison is not None:
        with pytest.raises(ValueError, match="NaN or infinite"):
            prepare()
        return
    cells, qfaces = quantize_mesh(v, f, R, normalized=True)
    if min_faces is not None and len(qfaces) < min_faces:
        reason = "too_few_faces"
    elif max_faces is not None and len(qfaces) > max_faces:
        reason = "too_many_faces"
    else:
        reason = "no_faces" if len(qfaces) == 0 else None
    if reason is not None:
        with pytest.raises(SampleRejected) as rejected:
            prepare()
        assert rejected.value.reason == reason
        return
    area = np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1).sum()
    if area == 0:  # every face collinear: nothing to sample points from
        with pytest.raises(ValueError, match="zero area"):
            prepare()
        return
    sample = prepare()
    assert sorted(sample) == ["faces", "points", "tokens", "vertices", "voxels"]
    tokens, voxels, points = sample["tokens"], sample["voxels"], sample["points"]
    assert tokens.dtype == tokenizer.dtype and tokens.ndim == 2 and tokens.shape[1] == tokenizer.n_levels
    assert tokens[-1, 0] == tokenizer.eos and (tokens[:-1, 0] != tokenizer.eos).all()  # one EOS, last
    for key, expected in (("vertices", cells), ("faces", qfaces)):
        assert sample[key].dtype == np.int64 and np.array_equal(sample[key], expected), key
    decoded_cells, decoded_faces = tokenizer.decode(tokens)
    assert np.array_equal(decoded_cells, cells) and np.array_equal(decoded_faces, qfaces)
    assert voxels.dtype == np.int16 and voxels.ndim == 2 and voxels.shape[1] == 3
    assert voxels.min() >= 0 and voxels.max() < R
    covered = {tuple(c) for c in voxels.tolist()}
    assert all(tuple(c) in covered for c in cells.tolist())  # the voxels hold every vertex's cell
    assert points.dtype == np.float16 and points.shape == (64, 6) and np.isfinite(points).all()


@pytest.mark.parametrize("name", ["-leading dash.obj", "with space.obj", os.fsdecode(b"bytes \xfe\xff.obj")])
def test_odd_file_names_are_read(tmp_path: Path, name: str) -> None:
    """A valid mesh under a name a shell or a decoder could trip on is read whole and conditioned."""
    from test_data import small_meshes

    from mwl.io import save_mesh

    path = tmp_path / name
    vertices, faces = small_meshes(1)[0]
    save_mesh(path, vertices, faces)
    item = PredictionInputs([path], [path.stem], [0], resolution=32, num_points=64, batch_size=1).condition(0)
    assert item.error is None and item.kind == "mesh"
    assert item.source.shape == vertices.shape and item.source_faces.shape == faces.shape
    assert item.voxels is not None and len(item.points) == 64
