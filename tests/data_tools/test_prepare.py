"""mwl-data prepare / merge-stats / inspect: shards as docs/data.md says, bad files skipped, byte-identical resume."""

from __future__ import annotations

import argparse
import io
import json
import os
import tarfile
from pathlib import Path

import numpy as np
import pytest
import webdataset as wds

from data_tools import inspect_shards, merge_stats, prepare, prepare_worker, synth
from data_tools.shards import ShardWriter
from data_tools.sources import list_sources
from mwl.tokenizer import MeshTokenizer
from mwl.tokenizer.levels import levels_to_cells

FAST = ["--points", "32", "--samples-per-shard", "3", "--val-fraction", "0.3", "--augment", "2", "--quiet"]
BROKEN = {
    "corrupt.ply": "parse_error",
    "truncated.glb": "parse_error",
    "model.fbx": "unsupported_format",
    "empty.obj": "empty_file",
    "nan.obj": "nan_or_inf",
    "gigantic.stl": "file_too_large",
    "zz-huge.obj": "huge_coordinates",
}


def _call(module, *argv: str) -> int:
    parser = argparse.ArgumentParser()
    module.add_arguments(parser)
    return module.main(parser.parse_args([str(a) for a in argv]))


def _write_broken(folder: Path, good: Path) -> None:
    (folder / "corrupt.ply").write_bytes(
        b"ply\nformat binary_little_endian 1.0\nelement vertex 9\n\x00\xff" * 3
    )
    import trimesh

    box = trimesh.creation.box()
    (folder / "truncated.glb").write_bytes(box.export(file_type="glb")[:200])
    (folder / "model.fbx").write_bytes(b"Kaydara FBX Binary  \x00")
    (folder / "empty.obj").write_bytes(b"")
    (folder / "nan.obj").write_text("v nan 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    with open(folder / "gigantic.stl", "wb") as handle:  # sparse 3 MiB file, over --max-file-mb 2
        handle.truncate(3 * 2**20)
    (folder / "zz-huge.obj").write_text(
        "v 1e308 0 0\nv -1e308 1 0\nv 0 1e308 1\nf 1 2 3\n"
    )  # extent overflows
    (folder / "copy.obj").write_bytes(good.read_bytes())  # exact duplicate of a source
    # a valid source whose name is not UTF-8 (POSIX allows any bytes): prepared like any other.
    # Both sort last, so the parts of the multi-part test keep each duplicate with its original.
    odd = trimesh.load(good, process=False)  # a shape of its own (a stretched copy is no duplicate)
    odd.vertices[:, 0] *= 1.7
    (folder / os.fsdecode(b"zz odd \xff name.obj")).write_bytes(odd.export(file_type="obj").encode())
    (folder / "notes.txt").write_text("companion files are ignored")


@pytest.fixture(scope="module")
def corpus(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("corpus")
    assert _call(synth, folder / "meshes", "--count", "5", "--seed", "1", "--quiet") == 0
    _write_broken(folder, next(iter(sorted((folder / "meshes").glob("*.obj")))))
    return folder


@pytest.fixture(scope="module")
def baseline(corpus, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("baseline")
    assert _call(prepare, corpus, out, "--max-file-mb", "2", *FAST) == 0
    return out


def _outputs(out: Path) -> dict[str, bytes]:
    names = [p for p in out.iterdir() if p.suffix in (".tar", ".json")]
    return {p.name: p.read_bytes() for p in sorted(names)}


def _records(out: Path, split: str) -> list[dict]:
    index = json.loads((out / "index.json").read_text())
    urls = [str(out / name) for name in index[split]]
    return list(wds.WebDataset(urls, shardshuffle=False).decode()) if urls else []


def test_bad_files_are_skipped_with_reasons(baseline):
    stats = json.loads((baseline / "stats.json").read_text())
    reasons = stats["sources"]["dropped_by_reason"]
    for reason in set(BROKEN.values()):
        assert reasons.get(reason, 0) >= 1, (reason, reasons)
    assert reasons.get("duplicate") == 1
    failed = {Path(f["source"]).name for f in stats["failures"]}
    assert set(BROKEN) <= failed
    assert stats["sources"]["kept"] == 6 and stats["samples"]["total"] <= 12
    assert stats["tokenizer"] == MeshTokenizer().config()
    assert not any("notes.txt" in f["source"] for f in stats["failures"])


def test_shards_have_design_keys_dtypes_and_consistent_content(baseline):
    index = json.loads((baseline / "index.json").read_text())
    tokenizer = MeshTokenizer()
    total = 0
    for split in ("train", "val"):
        records = _records(baseline, split)
        assert len(records) == sum(index[split].values())
        total += len(records)
        for record in records:
            assert {"__key__", "tokens.npy", "voxels.npy", "points.npy", "meta.json"} <= set(record)
            tokens, voxels, points, meta = (
                record[k] for k in ("tokens.npy", "voxels.npy", "points.npy", "meta.json")
            )
            assert tokens.dtype == np.int16 and tokens.shape[1] == 2
            assert voxels.dtype == np.int16 and voxels.shape[1] == 3
            assert points.dtype == np.float16 and points.shape == (32, 6)
            assert np.array_equal(voxels, np.unique(voxels, axis=0))
            assert meta["split"] == split and meta["tokenizer"] == tokenizer.config()
            assert {"source", "faces", "vertices", "augmentation", "version"} <= set(meta)
            assert 1000 <= meta["faces"] <= 16000
            rows = tokens[(tokens[:, 1:] >= 0).all(axis=1)].astype(np.int64)
            occupied = {tuple(c) for c in voxels.tolist()}
            assert all(tuple(c) in occupied for c in levels_to_cells(rows, tokenizer.partition).tolist())
            assert len(tokenizer.decode(tokens)[1]) == meta["faces"]
    stats = json.loads((baseline / "stats.json").read_text())
    assert total == stats["samples"]["total"] > 0


def test_every_shard_has_its_record_table(baseline):
    from mwl.schema import read_records, records_path, scan_shard

    shards = sorted(baseline.glob("*.tar"))
    assert shards and all(records_path(shard).is_file() for shard in shards)
    for shard in shards:
        table, scanned = read_records(shard), scan_shard(shard)
        assert table is not None and table.keys == scanned.keys
        assert np.array_equal(table.offsets, scanned.offsets) and np.array_equal(table.voxels, scanned.voxels)


def test_wids_index_and_verify_catch_a_changed_shard(baseline, tmp_path, capsys):
    import shutil

    index = json.loads((baseline / "index.json").read_text())
    wids = json.loads((baseline / "train.wids.json").read_text())
    assert wids["wids_version"] == 1 and wids["__kind__"] == "wids-shard-index-v1"
    assert [(s["url"], s["nsamples"]) for s in wids["shardlist"]] == list(index["train"].items())
    copy = tmp_path / "copy"
    shutil.copytree(baseline, copy)
    assert _call(inspect_shards, copy, "--verify") == 0
    shard = copy / next(iter(index["train"]))
    table = json.loads((copy / f"{shard.name}.records.json").read_text())
    data = bytearray(shard.read_bytes())
    data[table["offsets"][0][0] + table["sizes"][0][0] - 1] ^= 0xFF  # the first record's last token byte
    shard.write_bytes(bytes(data))
    assert _call(inspect_shards, copy, "--verify") == 1
    first = table["keys"][0]
    message = "".join(capsys.readouterr().out.split())  # rich wraps lines
    assert "sha256differs" in message
    assert f"recordsfailingtheirCRC-32(trainingleavesthemout):{first}" in message


def test_only_npy_and_json_members(baseline):
    for shard in baseline.glob("*.tar"):
        with tarfile.open(shard) as tar:
            for member in tar:
                assert member.name.endswith((".npy", ".json")), member.name
                if member.name.endswith(".npy"):
                    np.load(io.BytesIO(tar.extractfile(member).read()), allow_pickle=False)


def test_train_and_val_are_disjoint_by_source(baseline):
    train = {r["meta.json"]["source_hash"] for r in _records(baseline, "train")}
    val = {r["meta.json"]["source_hash"] for r in _records(baseline, "val")}
    assert train and val and not train & val


@pytest.mark.slow
def test_interrupted_run_resumes_byte_identical(corpus, baseline, tmp_path, monkeypatch):
    out = tmp_path / "out"
    real_write = ShardWriter.write

    def interrupting_write(self, record):
        # half-way: after one full shard, inside a started one (whatever the meshes' sizes)
        if list(self.out.glob("*.tar")) and self._in_shard >= 1:
            raise KeyboardInterrupt
        real_write(self, record)

    monkeypatch.setattr(ShardWriter, "write", interrupting_write)
    with pytest.raises(KeyboardInterrupt):
        _call(prepare, corpus, out, "--max-file-mb", "2", *FAST)
    monkeypatch.setattr(ShardWriter, "write", real_write)
    assert not (out / "stats.json").exists() and list(out.glob("*.tar"))
    assert not list(out.glob(".*.tmp"))
    with open(out / ".prepare" / "journal.jsonl", "a") as journal:
        journal.write('{"index": 99, "torn')  # a line cut by a hard kill
    (out / ".train-000009.tar.tmp").write_bytes(b"partial")
    (out / ".train-000001.tar.records.json.k3x9.tmp").write_text("{")  # killed before its rename
    assert _call(prepare, corpus, out, "--max-file-mb", "2", *FAST) == 0
    assert _outputs(out) == _outputs(baseline)
    assert not list(out.glob(".*.tmp"))
    # a finished run re-run is a no-op with the same result; other settings are refused
    assert _call(prepare, corpus, out, "--max-file-mb", "2", *FAST) == 0
    assert _outputs(out) == _outputs(baseline)
    assert _call(prepare, corpus, out, "--max-file-mb", "2", *FAST, "--seed", "9") == 2
    assert _call(prepare, corpus, out, "--max-file-mb", "2", *FAST, "--seed", "9", "--overwrite") == 0
    reseeded = _outputs(out)
    assert reseeded.keys() == _outputs(baseline).keys() and reseeded != _outputs(baseline)


def test_a_shard_cut_short_is_written_again(corpus, baseline, tmp_path):
    import shutil

    out = tmp_path / "cut"
    shutil.copytree(baseline, out)
    first = out / "train-000000.tar"
    with open(first, "r+b") as handle:  # a copy cut short, its record table still beside it
        handle.truncate(first.stat().st_size // 2)
    (out / ".stats.json.x1y2.tmp").write_text("{")  # a kill before a rename
    (out / ".prepare" / ".journal.jsonl.a1b2.tmp").write_text("")
    assert _call(prepare, corpus, out, "--max-file-mb", "2", *FAST) == 0
    assert _outputs(out) == _outputs(baseline)
    assert not list(out.glob(".*.tmp")) and not list((out / ".prepare").glob(".*.tmp"))


def test_a_run_of_an_earlier_mwl_is_refused_not_mixed(corpus, baseline, tmp_path, caplog):
    out = tmp_path / "old"
    assert _call(prepare, corpus, out, "--max-file-mb", "2", *FAST) == 0
    signature_path = out / ".prepare" / "signature.json"
    signature = json.loads(signature_path.read_text())
    signature["sources"] = "0" * 40  # what an mwl before geometric splits wrote
    signature_path.write_text(json.dumps(signature))
    assert _call(prepare, corpus, out, "--max-file-mb", "2", *FAST) == 2
    assert "other settings (or of an earlier mwl)" in caplog.text
    assert _call(prepare, corpus, out, "--max-file-mb", "2", *FAST, "--overwrite") == 0
    assert _outputs(out) == _outputs(baseline)


@pytest.mark.slow
def test_two_workers_and_two_parts_match_one_run(corpus, baseline, tmp_path):
    assert _call(prepare, corpus, tmp_path / "w2", "--max-file-mb", "2", *FAST, "--workers", "2") == 0
    assert _outputs(tmp_path / "w2") == _outputs(baseline)
    parts = tmp_path / "parts"
    parts.mkdir()
    other = parts / ".train-000001.tar.tmp"  # part 1 busy writing its first shard
    other.write_bytes(b"in progress")
    for part in ("0", "1"):
        code = _call(
            prepare, corpus, parts, "--max-file-mb", "2", *FAST, "--shard-index", part, "--num-shards", "2"
        )
        assert code == 0
        assert other.exists() == (part == "0")  # part 0 leaves part 1's temporaries alone
    assert _call(merge_stats, parts) == 0
    merged = json.loads((parts / "stats.json").read_text())
    single = json.loads((baseline / "stats.json").read_text())
    assert merged["samples"]["total"] == single["samples"]["total"]
    assert merged["histograms"]["faces"]["counts"] == single["histograms"]["faces"]["counts"]
    index = json.loads((parts / "index.json").read_text())
    names = [name for split in index.values() for name in split]
    assert len(names) == len(set(names)) and all((parts / name).exists() for name in names)
    assert sum(n for split in index.values() for n in split.values()) == merged["samples"]["total"]


def test_nothing_written_exits_non_zero(tmp_path, caplog):
    folder = tmp_path / "bad"
    folder.mkdir()
    (folder / "empty.obj").write_bytes(b"")
    (folder / "nan.obj").write_text("v nan 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    assert _call(prepare, folder, tmp_path / "out", "--quiet") == 1
    assert "no samples written" in caplog.text
    assert "skip" in caplog.text and "empty.obj" in caplog.text


def test_list_file_with_shared_meshes_and_options(shared_meshes, tmp_path):
    listing = tmp_path / "list.txt"
    listing.write_text("# two real meshes\n" + "\n".join(str(p) for p in shared_meshes[:2]) + "\n")
    out = tmp_path / "out"
    args = [
        "--points",
        "16",
        "--min-faces",
        "1",
        "--max-faces",
        "100000",
        "--tokenizer-partition",
        "8,4,4",
        "--center-vocab",
        "--val-fraction",
        "0",
        "--quiet",
        "--repair",
    ]
    assert _call(prepare, listing, out, *args) == 0
    stats = json.loads((out / "stats.json").read_text())
    assert stats["tokenizer"] == MeshTokenizer((8, 4, 4), center_vocab=True).config()
    records = _records(out, "train")
    assert len(records) == stats["samples"]["train"] == 2
    assert records[0]["tokens.npy"].shape[1] == 3


def test_inspect_prints_summary(baseline, capsys):
    assert _call(inspect_shards, baseline, "--sample") == 0
    printed = capsys.readouterr().out
    assert "sources" in printed and "file_too_large" in printed and "tokens.npy" in printed
    assert _call(inspect_shards, baseline, "--json") == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["samples"]["total"] > 0


def test_repair_unions_overlapping_closed_parts():
    import trimesh

    from data_tools.mesh_repair import repair
    from mwl.topology import surface_report

    a = trimesh.creation.box()
    b = trimesh.creation.box()
    b.apply_translation([0.5, 0.5, 0.5])
    vertices = np.concatenate([a.vertices, b.vertices])
    faces = np.concatenate([a.faces, b.faces + len(a.vertices)])
    repaired_vertices, repaired_faces, changed = repair(vertices, faces)
    assert changed
    union = trimesh.Trimesh(repaired_vertices, repaired_faces)
    assert union.is_watertight and np.isclose(union.volume, 2 - 0.125)
    report = surface_report(repaired_vertices, repaired_faces)
    assert (report["boundary_edges"], report["non_manifold_edges"]) == (0, 0)
    single, single_faces, changed = repair(np.asarray(a.vertices), np.asarray(a.faces))
    assert not changed and np.array_equal(single_faces, a.faces)
    fan = surface_report(np.eye(5, 3), np.array([[0, 1, 2], [0, 1, 3], [0, 1, 4]]))
    assert fan["non_manifold_edges"] == 1


def test_repair_keeps_parts_that_are_not_solids():
    """An open part is no solid: manifold3d 3.x says so in its status, 4.x raises; either way
    the part is kept as it was and the closed parts are still united."""
    import trimesh

    from data_tools.mesh_repair import repair

    a = trimesh.creation.box()
    b = trimesh.creation.box()
    b.apply_translation([0.5, 0.5, 0.5])
    sheet = np.array([[3.0, 0, 0], [4, 0, 0], [3, 1, 0]])  # one open triangle, far from both
    vertices = np.concatenate([a.vertices, b.vertices, sheet])
    offset = len(a.vertices) + len(b.vertices)
    faces = np.concatenate([a.faces, b.faces + len(a.vertices), [[offset, offset + 1, offset + 2]]])
    repaired_vertices, repaired_faces, changed = repair(vertices, faces)
    assert changed
    kept = repaired_vertices[repaired_faces[-1]]
    assert np.array_equal(kept, sheet)
    union = trimesh.Trimesh(repaired_vertices, repaired_faces[:-1])
    assert union.is_watertight and np.isclose(union.volume, 2 - 0.125)


def test_decimate_brings_large_meshes_into_range(tmp_path):
    import trimesh

    from mwl.io import save_mesh

    folder = tmp_path / "big"
    sphere = trimesh.creation.icosphere(subdivisions=5)  # 20480 faces
    save_mesh(folder / "sphere.obj", sphere.vertices, sphere.faces)
    common = ["--points", "16", "--val-fraction", "0", "--quiet", "--max-faces", "16000"]
    assert _call(prepare, folder, tmp_path / "dropped", *common) == 1
    dropped = json.loads((tmp_path / "dropped" / "stats.json").read_text())
    assert dropped["sources"]["dropped_by_reason"] == {"too_many_faces": 1}
    assert _call(prepare, folder, tmp_path / "kept", *common, "--decimate-above", "6000") == 0
    kept = json.loads((tmp_path / "kept" / "stats.json").read_text())
    assert kept["quality"]["decimated_sources"] == 1
    assert 1000 <= kept["totals"]["faces"] <= 6000


@pytest.mark.slow
def test_a_crashing_worker_costs_only_its_file(corpus, tmp_path, monkeypatch):
    import os
    import shutil

    folder = tmp_path / "in"
    folder.mkdir()
    mesh = next(iter(sorted((corpus / "meshes").glob("*.obj"))))
    shutil.copy(mesh, folder / "good.obj")
    (folder / "crash.obj").write_text("# different bytes\n" + mesh.read_text())
    real = prepare_worker.process_source

    def crashing(index, source):
        if source.path.endswith("crash.obj"):
            os._exit(1)  # like a segfault or an out-of-memory kill
        return real(index, source)

    monkeypatch.setattr(prepare_worker, "process_source", crashing)
    assert _call(prepare, folder, tmp_path / "out", "--points", "16", "--timeout", "3", "--quiet") == 0
    stats = json.loads((tmp_path / "out" / "stats.json").read_text())
    assert stats["sources"]["dropped_by_reason"] == {"timeout": 1} and stats["samples"]["total"] == 1


def test_list_sources_and_merge_refuses_missing_parts(tmp_path):
    (tmp_path / "in" / "sub").mkdir(parents=True)
    (tmp_path / "in" / ".cache").mkdir()
    for name in ("b.obj", "sub/a.GLB", "sub/a.bin", "a.mtl", ".cache/x.obj", "c.fbx"):
        (tmp_path / "in" / name).write_text("x")
    (tmp_path / "in" / "sub" / "loop").symlink_to("..")  # a symlink loop is not followed forever
    (tmp_path / "in" / "dangling.obj").symlink_to("nowhere.obj")  # nor is a dangling link a source
    (tmp_path / "in" / "empty").mkdir()
    found = [Path(s.path).relative_to(tmp_path / "in").as_posix() for s in list_sources(tmp_path / "in")]
    assert found == ["b.obj", "c.fbx", "sub/a.GLB"]
    listing = tmp_path / "in" / "list.txt"
    listing.write_text("# comment\n\nsub/a.GLB\n/abs/path.obj\n")
    assert [s.path for s in list_sources(listing)] == ["/abs/path.obj", str(tmp_path / "in" / "sub/a.GLB")]
    out = tmp_path / "out"
    out.mkdir()
    (out / "stats.part-00001-of-00002.json").write_text("{}")
    assert _call(merge_stats, out) == 1  # part 0 missing


def test_a_hanging_file_costs_only_itself(corpus, tmp_path, monkeypatch):
    """A worker stuck on one file (it never returns): the files queued behind it in the same
    worker are not timed out with it (they were, all of them, before the pool was restarted)."""
    import shutil
    import time

    folder = tmp_path / "in"
    folder.mkdir()
    for mesh in sorted((corpus / "meshes").glob("*.obj"))[:3]:
        shutil.copy(mesh, folder / mesh.name)
    first = sorted(folder.glob("*.obj"))[0].name
    real = prepare_worker.process_source

    def hanging(index, source):
        if source.path.endswith(first):
            time.sleep(600)
        return real(index, source)

    monkeypatch.setattr(prepare_worker, "process_source", hanging)
    argv = ["--points", "16", "--timeout", "3", "--workers", "1", "--val-fraction", "0", "--quiet"]
    assert _call(prepare, folder, tmp_path / "out", *argv) == 0
    stats = json.loads((tmp_path / "out" / "stats.json").read_text())
    assert stats["sources"]["dropped_by_reason"] == {"timeout": 1} and stats["samples"]["total"] == 2


def test_overwrite_rebuilds_and_another_part_layout_is_refused(corpus, tmp_path, caplog):
    import shutil

    folder = tmp_path / "in"
    folder.mkdir()
    meshes = sorted((corpus / "meshes").glob("*.obj"))[:3]
    for mesh in meshes:
        shutil.copy(mesh, folder / mesh.name)
    out = tmp_path / "out"
    argv = ["--points", "16", "--val-fraction", "0", "--quiet"]
    assert _call(prepare, folder, out, *argv) == 0
    (folder / meshes[0].name).unlink()  # e.g. withdrawn for its licence
    assert _call(prepare, folder, out, *argv) == 0  # kept, and reported
    assert json.loads((out / "stats.json").read_text())["samples"]["total"] == 3
    assert _call(prepare, folder, out, *argv, "--overwrite") == 0  # the same settings: rebuilt all the same
    stats = json.loads((out / "stats.json").read_text())
    assert stats["samples"]["total"] == 2 and not stats.get("removed_sources")
    # a two-part job into the same OUT would take the one-part run's shards for its own
    assert _call(prepare, folder, out, *argv, "--shard-index", "0", "--num-shards", "2") == 2
    assert "another number of parts (1 part)" in caplog.text


def test_a_source_that_leaves_after_a_kill_leaves_no_record_and_costs_no_other(tmp_path, monkeypatch):
    """Killed with sources journaled past the resume point, one of them with its record in a
    finished shard of the other split, then those removed from the input: the resumed run holds
    exactly the records of the sources journaled ok (before the fix a later val source's record
    was skipped as if written, and the removed one's stayed)."""
    from data_tools.journal import resume_point
    from data_tools.shards import finished_shards
    from mwl.schema import SPLITS

    folder = tmp_path / "in"  # 12 solids: the splits interleave so that the kill below comes
    assert _call(synth, folder, "--count", "12", "--seed", "1", "--quiet") == 0
    argv = ["--points", "16", "--samples-per-shard", "2", "--val-fraction", "0.5", "--quiet"]
    out = tmp_path / "out"
    real_write = ShardWriter.write
    opened_with = {}  # val shards finished when the open train shard was started

    def interrupting_write(self, record):  # in a train shard begun before the last val shard finished
        finished_val = len(list(out.glob("val-*.tar")))
        if self.split == "train" and self._in_shard == 0:
            opened_with["val"] = finished_val
        elif self.split == "train" and finished_val > opened_with["val"]:
            raise KeyboardInterrupt
        real_write(self, record)

    monkeypatch.setattr(ShardWriter, "write", interrupting_write)
    with pytest.raises(KeyboardInterrupt):
        _call(prepare, folder, out, *argv)
    monkeypatch.setattr(ShardWriter, "write", real_write)
    journal = [json.loads(line) for line in (out / ".prepare" / "journal.jsonl").read_text().splitlines()]
    done = {s: sum(finished_shards(out, s, 0, 1).values()) for s in SPLITS}
    point = resume_point(journal, done)
    redone = [Path(e["source"]) for e in journal[point:] if e["status"] == "ok"]
    assert redone and done["val"] > 0
    for source in redone:
        source.unlink()
    assert _call(prepare, folder, out, *argv) == 0
    journal = [json.loads(line) for line in (out / ".prepare" / "journal.jsonl").read_text().splitlines()]
    expected = sorted(s["key"] for e in journal if e["status"] == "ok" for s in e["samples"])
    stored = sorted(r["__key__"] for split in SPLITS for r in _records(out, split))
    assert stored == expected
