"""Real collections through mwl-data prepare: geometric deduplication across formats, manifests
with per-source up axes and splits, incremental runs, the stats a user checks, no torch in the
main process."""

from __future__ import annotations

import argparse
import io
import json
import subprocess
import sys
import tarfile
from pathlib import Path

import numpy as np
import pytest
import trimesh

from benchmarks.bench_collections import shard_metas as _metas
from data_tools import merge_stats, prepare
from data_tools.shards import ShardWriter
from data_tools.sources import list_sources, part_of
from mwl.schema import FIELDS, npy_bytes

FAST = ["--points", "16", "--samples-per-shard", "2", "--min-faces", "1", "--quiet"]


def _call(module, *argv) -> int:
    parser = argparse.ArgumentParser()
    module.add_arguments(parser)
    return module.main(parser.parse_args([str(a) for a in argv]))


def _shapes() -> list[trimesh.Trimesh]:
    """Four shapes unlike each other (and with coordinates that lie on cell borders)."""
    return [
        trimesh.creation.box(extents=(1.0, 0.5, 0.25)),
        trimesh.creation.icosphere(subdivisions=2),
        trimesh.creation.cylinder(radius=0.3, height=1.0, sections=24),
        trimesh.creation.annulus(r_min=0.2, r_max=0.5, height=0.3, sections=24),
    ]


def _shuffled(mesh: trimesh.Trimesh, seed: int) -> trimesh.Trimesh:
    """The same surface with its vertices and faces in another order."""
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(mesh.vertices))
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    faces = rank[mesh.faces][rng.permutation(len(mesh.faces))]
    return trimesh.Trimesh(mesh.vertices[order], faces, process=False)


def _stats(out: Path) -> dict:
    return json.loads((out / "stats.json").read_text())


@pytest.fixture(scope="module")
def three_formats(tmp_path_factory) -> Path:
    """Each shape as OBJ (float64 text), binary STL (float32, a soup) and PLY (float64), in
    shuffled vertex and face order."""
    folder = tmp_path_factory.mktemp("formats")
    for number, shape in enumerate(_shapes()):
        for copy, suffix in enumerate(("obj", "stl", "ply")):
            mesh = _shuffled(shape, seed=10 * number + copy)
            data = mesh.export(file_type=suffix)
            (folder / f"shape{number}_{suffix}.{suffix}").write_bytes(
                data.encode() if isinstance(data, str) else data
            )
    return folder


def test_the_same_geometry_in_three_formats_is_kept_once(three_formats, tmp_path):
    out = tmp_path / "out"
    assert _call(prepare, three_formats, out, *FAST, "--val-fraction", "0.5") == 0
    stats = _stats(out)
    assert stats["sources"]["kept"] == 4 and stats["sources"]["dropped_by_reason"] == {"duplicate": 8}
    groups = {
        Path(g["kept"]).name.split("_")[0]: sorted(Path(d).name for d in g["dropped"])
        for g in stats["duplicates"]
    }
    assert sorted(groups) == ["shape0", "shape1", "shape2", "shape3"]
    assert all(
        len(dropped) == 2 and all(name.startswith(shape) for name in dropped)
        for shape, dropped in groups.items()
    )
    metas = _metas(out)
    assert len({m["geometry_hash"] for m in metas}) == 4 == len(metas)
    assert stats["samples"]["val"] > 0 and stats["samples"]["train"] > 0  # both splits used


def test_duplicates_never_straddle_splits_across_parts(three_formats, tmp_path):
    out = tmp_path / "parts"

    def run_parts() -> None:
        for part in ("0", "1", "2"):
            args = ("--val-fraction", "0.5", "--shard-index", part, "--num-shards", "3")
            assert _call(prepare, three_formats, out, *FAST, *args) == 0

    run_parts()
    parts = [json.loads(p.read_text()) for p in sorted(out.glob("stats.part-*.json"))]
    assert sum(p["sources"]["kept"] for p in parts) > 4  # some shapes kept by two parts
    assert _call(merge_stats, out) == 0
    merged, metas = _stats(out), _metas(out)
    assert merged["samples"]["total"] == 4 == len(metas) == len({m["geometry_hash"] for m in metas})
    assert sum(len(g["dropped"]) for g in merged["duplicates"]) == 8
    index = json.loads((out / "index.json").read_text())
    assert sum(n for split in index.values() for n in split.values()) == 4
    before = {p.name: p.read_bytes() for p in sorted(out.glob("*.tar"))}
    assert _call(merge_stats, out) == 0  # merging again changes nothing
    assert {p.name: p.read_bytes() for p in sorted(out.glob("*.tar"))} == before
    run_parts()  # a part re-run after the merge resumes from the merged state
    assert {p.name: p.read_bytes() for p in sorted(out.glob("*.tar"))} == before


def test_a_manifest_turns_each_source_up_and_sets_split_weight_and_tags(tmp_path):
    box = trimesh.creation.box(extents=(0.2, 0.4, 1.0))  # tallest along z: a Z-up file
    box.export(tmp_path / "z_up.obj")
    other = trimesh.creation.box(extents=(1.0, 0.4, 0.2))  # tallest along x
    other.export(tmp_path / "x_up.stl")
    manifest = tmp_path / "collection.csv"
    manifest.write_text("path,up_axis,split,weight,tags\nz_up.obj,z,val,2.5,chair;wood\nx_up.stl,x,,,\n")
    out = tmp_path / "out"
    assert _call(prepare, manifest, out, *FAST, "--store-mesh") == 0
    metas = {Path(m["source"]).name: m for m in _metas(out)}
    assert metas["z_up.obj"]["split"] == "val" and metas["z_up.obj"]["up_axis"] == "z"
    assert metas["z_up.obj"]["weight"] == 2.5 and metas["z_up.obj"]["tags"] == ["chair", "wood"]
    assert "weight" not in metas["x_up.stl"] and metas["x_up.stl"]["up_axis"] == "x"
    for shard in out.glob("*.tar"):  # both stand +Y up in the shards: their long side is y
        with tarfile.open(shard) as tar:
            for member in tar:
                if member.name.endswith("mesh_vertices.npy"):
                    vertices = np.load(io.BytesIO(tar.extractfile(member).read()))
                    assert np.argmax(np.ptp(vertices, axis=0)) == 1
    jsonl = tmp_path / "collection.jsonl"
    jsonl.write_text(json.dumps({"path": "z_up.obj", "tags": ["a"], "up_axis": "z"}) + "\n")
    assert list_sources(jsonl)[0].tags == ("a",)


def test_the_same_bytes_under_other_options_give_records_of_their_own_keys(tmp_path):
    """A file listed twice with other up axes (two records) and a row whose up axis changed
    (a new source beside the old one's records): every record keeps a key of its own, so a
    record table never merges two records' members under one key."""
    from mwl.schema import shard_table

    trimesh.creation.box(extents=(0.2, 0.4, 1.0)).export(tmp_path / "a.obj")
    (tmp_path / "b.obj").write_bytes((tmp_path / "a.obj").read_bytes())
    manifest = tmp_path / "collection.csv"
    manifest.write_text("path,up_axis\na.obj,y\nb.obj,z\n")
    out = tmp_path / "out"
    argv = [*FAST, "--val-fraction", "0"]
    assert _call(prepare, manifest, out, *argv) == 0
    manifest.write_text("path,up_axis\na.obj,x\nb.obj,z\n")  # a's row changed: a new source
    assert _call(prepare, manifest, out, *argv) == 0
    keys = [key for shard in sorted(out.glob("train-*.tar")) for key in shard_table(shard).keys]
    assert len(keys) == len(set(keys)) == sum(json.loads((out / "index.json").read_text())["train"].values())
    assert len(keys) == 3


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("path,upaxis\na.obj,z\n", "unknown column"),
        ("path,up_axis\na.obj,w\n", "up_axis 'w'"),
        ("path,split\na.obj,test\n", "split 'test'"),
        ("path,weight\na.obj,-1\n", "positive"),
        ("up_axis\nz\n", "'path' column"),
    ],
)
def test_a_bad_manifest_row_is_refused_by_file_and_row(tmp_path, text, needle):
    manifest = tmp_path / "m.csv"
    manifest.write_text(text)
    with pytest.raises(ValueError, match=needle) as error:
        list_sources(manifest)
    assert str(manifest) in str(error.value)
    assert _call(prepare, manifest, tmp_path / "out", *FAST) == 2


def test_parts_follow_the_path_so_adding_sources_moves_none():
    paths = [f"/data/{i:05d}.obj" for i in range(400)]
    before = {p: part_of(p, 4) for p in paths}
    assert set(before.values()) == {0, 1, 2, 3}
    assert all(part_of(p, 4) == before[p] for p in paths + ["/data/new.obj"] if p in before)


def test_parts_do_not_change_when_the_collection_moves():
    names = [f"sub/{i:05d}.obj" for i in range(400)]
    here = [part_of(f"/data/{n}", 4, Path("/data")) for n in names]
    moved = [part_of(f"/mnt/other/place/{n}", 4, Path("/mnt/other/place")) for n in names]
    assert here == moved
    assert here != [part_of(f"/data/{n}", 4) for n in names]  # without a root the place counts


def _grow_corpus(folder: Path, count: int) -> None:
    shapes = _shapes()
    for i in range(count):
        mesh = shapes[i % len(shapes)].copy()
        mesh.vertices = mesh.vertices * (1 + np.arange(3) * (0.1 + i / 100))  # each its own shape
        mesh.export(folder / f"m{i:03d}.obj")


def test_adding_sources_processes_only_the_new_ones(tmp_path):
    folder, out = tmp_path / "in", tmp_path / "out"
    folder.mkdir()
    _grow_corpus(folder, 7)
    args = (*FAST, "--val-fraction", "0.3")
    assert _call(prepare, folder, out, *args) == 0
    old = {p.name: p.read_bytes() for p in out.glob("*.tar")}
    old_metas = {m["key"]: m["split"] for m in _metas(out)}
    trimesh.creation.torus(0.4, 0.1).export(folder / "a_new.obj")  # sorts first: it must not shift the rest
    assert _call(prepare, folder, out, *args) == 0
    timings = json.loads((out / ".prepare" / "timings.json").read_text())
    assert timings["sources_processed"] == 1
    assert {name: (out / name).read_bytes() for name in old} == old  # old shards untouched
    metas = {m["key"]: m["split"] for m in _metas(out)}
    assert len(metas) == len(old_metas) + 1 and all(metas[k] == s for k, s in old_metas.items())
    assert _stats(out)["sources"]["total"] == 8
    index = json.loads((out / "index.json").read_text())
    assert sum(n for split in index.values() for n in split.values()) == 8
    # a removed source is reported, its samples stay; other settings still refuse
    (folder / "m003.obj").unlink()
    assert _call(prepare, folder, out, *args) == 0
    stats = _stats(out)
    assert [Path(p).name for p in stats["removed_sources"]] == ["m003.obj"] and stats["samples"]["total"] == 8
    assert _call(prepare, folder, out, *args, "--seed", "3") == 2


def test_a_grown_run_interrupted_resumes_to_the_same_bytes(tmp_path, monkeypatch):
    folder, out, uninterrupted = tmp_path / "in", tmp_path / "out", tmp_path / "plain"
    folder.mkdir()
    _grow_corpus(folder, 5)
    for target in (out, uninterrupted):
        assert _call(prepare, folder, target, *FAST) == 0
    _grow_corpus(folder, 11)  # six new sources
    assert _call(prepare, folder, uninterrupted, *FAST) == 0
    real_write, written = ShardWriter.write, []

    def interrupting_write(self, record):
        written.append(1)
        if len(written) == 3:
            raise KeyboardInterrupt
        real_write(self, record)

    monkeypatch.setattr(ShardWriter, "write", interrupting_write)
    with pytest.raises(KeyboardInterrupt):  # in-process workers: the interrupt hits the loop itself
        _call(prepare, folder, out, *FAST, "--workers", "0")
    monkeypatch.setattr(ShardWriter, "write", real_write)
    assert _call(prepare, folder, out, *FAST) == 0
    names = sorted(p.name for p in uninterrupted.iterdir() if p.suffix in (".tar", ".json"))
    assert sorted(p.name for p in out.iterdir() if p.suffix in (".tar", ".json")) == names
    assert all((out / n).read_bytes() == (uninterrupted / n).read_bytes() for n in names)


def test_stats_count_winding_zero_area_faces_flipped_parts_and_missing_materials(tmp_path):
    folder = tmp_path / "in"
    folder.mkdir()
    inside_out = trimesh.creation.icosphere(subdivisions=3)
    inside_out.faces = inside_out.faces[:, ::-1]
    inside_out.export(folder / "inside_out.obj")
    glued = trimesh.creation.icosphere(subdivisions=3)
    faces = glued.faces.copy()
    faces[: len(faces) // 3] = faces[: len(faces) // 3, ::-1]  # a third wound the other way
    trimesh.Trimesh(glued.vertices, faces, process=False).export(folder / "glued.obj")
    text = (folder / "glued.obj").read_text()
    (folder / "glued.obj").write_text("mtllib missing.mtl\n" + text)
    out = tmp_path / "out"
    assert _call(prepare, folder, out, *FAST) == 0
    stats = _stats(out)
    quality = stats["quality"]
    assert quality["flipped_parts"] == 1 and quality["sources_with_flipped_parts"] == 1
    assert quality["with_winding_disagreement"] == 1
    assert stats["missing_companions"] == [{"source": str(folder / "glued.obj"), "missing": ["missing.mtl"]}]
    metas = {Path(m["source"]).name: m for m in _metas(out)}
    assert metas["inside_out.obj"]["winding_disagreement"] == 0.0
    assert metas["glued.obj"]["winding_disagreement"] > 0.05
    for name in ("faces", "tokens"):
        assert sum(stats["histograms"][name]["counts"]) == 2


def test_shards_are_the_bytes_webdataset_writes(tmp_path):
    import webdataset as wds

    records = [
        {"__key__": f"k{i}", **{f: npy_bytes(np.arange(i + 1)) for f in FIELDS}, "meta.json": b'{"a": 1}'}
        for i in range(3)
    ]
    writer = ShardWriter(tmp_path, "train", 3, part=0, parts=1)
    for record in records:
        writer.write(record)
    writer.finish()
    reference = io.BytesIO()
    tar = wds.TarWriter(reference, encoder=False, mtime=946684800, user="mwl", group="mwl", mode=0o644)
    for record in records:
        tar.write(record)
    tar.close()
    assert (tmp_path / "train-000000.tar").read_bytes() == reference.getvalue()


def test_the_main_process_of_prepare_never_imports_torch(tmp_path):
    folder = tmp_path / "in"
    folder.mkdir()
    _grow_corpus(folder, 2)
    argv = ["prepare", str(folder), str(tmp_path / "out"), *FAST, "--workers", "1"]
    script = (  # through the mwl-data command line, which builds every sub-command's parser
        "import sys\n"
        "from data_tools.cli import main\n"
        f"code = main({argv!r})\n"
        "print(code, 'torch' in sys.modules)\n"
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
    assert result.stdout.split() == ["0", "False"], result.stderr


def test_an_aborted_shard_leaves_nothing_even_when_closing_fails(tmp_path):
    import errno

    writer = ShardWriter(tmp_path, "train", 4, part=0, parts=1)
    writer.write({"__key__": "k0", **{f: npy_bytes(np.arange(3)) for f in FIELDS}})

    def full(*_):
        raise OSError(errno.ENOSPC, "No space left on device")

    writer._file.close = full  # the flush of a full disk fails again while aborting
    writer.abort()
    assert list(tmp_path.iterdir()) == []
