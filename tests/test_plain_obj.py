"""mwl.plain_obj: the C reader of plain OBJ files gives trimesh's mesh bit for bit, and leaves
every other file to trimesh; ``load_mesh`` reads the same arrays with or without it."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from mwl import plain_obj
from mwl.io import load_mesh
from mwl.plain_obj import parse_plain_obj, read_plain_obj

native = pytest.mark.skipif(plain_obj._native is None, reason="the C OBJ reader is not built")


def _trimesh_arrays(path) -> tuple[np.ndarray, np.ndarray]:
    mesh = trimesh.load(str(path), file_type="obj", process=False, force=None)
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)


def assert_same_as_trimesh(path) -> None:
    plain = read_plain_obj(path)
    assert plain is not None, f"{path} was left to trimesh"
    vertices, faces = _trimesh_arrays(path)
    assert plain[0].dtype == np.float64 and plain[1].dtype == np.int64
    assert plain[0].tobytes() == vertices.tobytes()  # bit for bit, signed zeros included
    assert np.array_equal(plain[1], faces) and plain[1].shape == faces.shape


def _number(rng: np.random.Generator, exponents: bool = True) -> str:
    """A decimal the way exporters write them: signs, no integer or no fraction part, exponents."""
    sign = str(rng.choice(["", "-", "+"]))
    whole = "".join(rng.choice(list("0123456789"), int(rng.integers(0, 10))))
    fraction = "".join(rng.choice(list("0123456789"), int(rng.integers(0, 19))))
    text = sign + whole + ("." + fraction if fraction or rng.random() < 0.3 else "")
    if not (whole or fraction):
        text = sign + "0"
    if exponents and rng.random() < 0.3:
        text += str(rng.choice(["e", "E"])) + str(rng.choice(["", "-", "+"])) + str(int(rng.integers(0, 330)))
    return text


def _plain_text(rng: np.random.Generator, n_vertices: int, n_faces: int, exponents: bool = True) -> str:
    """A plain OBJ with comments, blank lines, v and f interleaved, unreferenced vertices."""
    lines = ["# written by a test", ""]
    for k in range(n_vertices):
        gap = " " * int(rng.integers(1, 3))
        lines.append(
            "v " + gap.join(_number(rng, exponents) for _ in range(3)) + " " * int(rng.integers(0, 2))
        )
        if rng.random() < 0.05:
            lines.append("# a comment with f 1 2 3 and v 1 2 3 in it" if k % 2 else "")
    faces = rng.integers(1, n_vertices + 1, (n_faces, 3))
    for k, face in enumerate(faces):
        lines.insert(
            len(lines) - int(rng.integers(0, 3)) if k % 7 == 0 else len(lines), "f {} {} {}".format(*face)
        )
    return "\n".join(lines) + ("\n" if rng.random() < 0.5 else "")


def test_native_reader_is_built():
    assert plain_obj._native is not None, "mwl/_obj.c was not compiled: install a C compiler"


@native
@pytest.mark.parametrize("seed", range(4))
def test_matches_trimesh_on_generated_plain_files(tmp_path, seed):
    rng = np.random.default_rng(seed)
    for trial in range(10):
        path = tmp_path / f"mesh{trial}.obj"
        path.write_text(_plain_text(rng, int(rng.integers(3, 200)), int(rng.integers(1, 300))))
        assert_same_as_trimesh(path)


@native
def test_numbers_are_the_doubles_python_reads():
    """Clinger's fast path and CPython's reader agree with float() (numpy's fromstring) on every token."""
    rng = np.random.default_rng(0)
    tokens = [_number(rng) for _ in range(3 * 20000)]
    text = "".join(f"v {a} {b} {c}\n" for a, b, c in zip(*[iter(tokens)] * 3, strict=True))
    text += "".join(f"f {k + 1} {k + 1} {k + 1}\n" for k in range(len(tokens) // 3))
    vertices, _ = parse_plain_obj(text.encode())
    assert vertices.tobytes() == np.array([float(t) for t in tokens]).tobytes()


@native
@pytest.mark.parametrize(
    "text",
    [
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2/1 3/1\n",  # texture references
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 0 1\nf 1//1 2//1 3//1\n",
        "mtllib a.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",
        "v 0 0 0\nv 1 0 0\nv 0 1 0\n# usemtl red (trimesh splits here, even in a comment)\nf 1 2 3\n",
        "o part\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",
        "v 0 0 0\nv 1 0 0\nv 0 1 0\ng group\nf 1 2 3\n",
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf 1 2 3 4\n",  # a quad
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nf -3 -2 -1\n",  # relative indices
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n",
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n",  # past the last vertex: trimesh's error
        "v 0 0 0 1 0 0\nv 1 0 0 1 0 0\nv 0 1 0 1 0 0\nf 1 2 3\n",  # vertex colours
        "v 0 0 0\nv 1 0 0\nv 0 1 0\n",  # no faces
        "v 0 0 0\r\nv 1 0 0\r\nv 0 1 0\r\nf 1 2 3\r\n",
        "v\t0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",
        "v 0 0 0\nv 1 0 0\nv 0 1 0\n f 1 2 3\n",
        "v nan 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",
        "v 1e5x 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",
        "# caf\u00e9\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",
        "v 0 0 \\\n0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",
    ],
)
def test_other_files_are_left_to_trimesh(text):
    assert parse_plain_obj(text.encode()) is None


@native
def test_load_mesh_reads_the_same_without_the_reader(tmp_path, monkeypatch):
    rng = np.random.default_rng(1)
    path = tmp_path / "mesh.obj"
    path.write_text(_plain_text(rng, 300, 500, exponents=False))  # finite: load_mesh refuses inf
    fast = load_mesh(path)
    monkeypatch.setattr(plain_obj, "_native", None)
    assert read_plain_obj(path) is None
    slow = load_mesh(path)
    assert fast[0].tobytes() == slow[0].tobytes() and np.array_equal(fast[1], slow[1])
    assert fast[0].dtype == slow[0].dtype and fast[1].dtype == slow[1].dtype


@native
@pytest.mark.slow
def test_matches_trimesh_on_shared_meshes(shared_meshes):
    for path in shared_meshes:
        assert_same_as_trimesh(path)
