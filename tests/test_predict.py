"""Prediction: inputs found and conditioned, outputs in the input's frame, bad inputs and finished outputs skipped."""

from __future__ import annotations

import json
import os
import stat
import tarfile
from collections.abc import Iterator
from dataclasses import asdict
from pathlib import Path

import lightning as L
import numpy as np
import pytest
from test_data import small_meshes

from mwl.data import MeshDataModule
from mwl.io import load_mesh, save_mesh
from mwl.lit import MeshWeaverModule
from mwl.model import ModelConfig
from mwl.model.generate import SamplingConfig
from mwl.predict import GenerationProgress, MeshPredictionWriter, find_inputs, input_names

PARTITION = [4, 8]
# a fixed umask, so the expected file modes do not depend on the machine's; not the common 022,
# so that a hard-coded 0644 shows as well as mkstemp's 0600
UMASK = 0o027


@pytest.fixture
def umask() -> Iterator[int]:
    """Run the test under ``UMASK`` and restore the process's own afterwards."""
    previous = os.umask(UMASK)
    try:
        yield UMASK
    finally:
        os.umask(previous)


def write_inputs(folder: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Two meshes in their own frames (shifted, scaled), a point cloud and two bad files."""
    folder.mkdir(parents=True, exist_ok=True)
    meshes = {}
    for i, (vertices, faces) in enumerate(small_meshes(2)):
        vertices = vertices * (3.0 + i) + np.array([10.0, -4.0, 2.0 * i])
        save_mesh(folder / f"part{i}.obj", vertices, faces)
        meshes[f"part{i}"] = (vertices, faces)
    cloud_v, cloud_f = small_meshes(3)[2]
    rng = np.random.default_rng(0)
    np.save(folder / "scan.npy", cloud_v[cloud_f].mean(axis=1) + rng.normal(0, 1e-3, (len(cloud_f), 3)))
    (folder / "empty.obj").write_text("")
    (folder / "broken.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n")
    return meshes


class EchoModule(MeshWeaverModule):
    """Generates the input mesh's own tokens: the writer must then reproduce the input exactly."""

    def __init__(self, references: dict[str, np.ndarray], **kwargs) -> None:
        super().__init__(ModelConfig.preset("tiny", partition=PARTITION, cond_tokens=4))
        self.references = references
        self.calls: list[dict] = []

    def predict_step(self, batch, batch_idx):
        def generate(voxel_coords, points, sampling, **kwargs):
            self.calls.append(asdict(sampling))
            return [self.references.get(item.name, np.zeros((0, 2), np.int64)) for item in batch.items]

        self.model.generate = generate
        return super().predict_step(batch, batch_idx)


def predict(module, inputs: Path, out: Path, **writer_args) -> MeshPredictionWriter:
    writer = MeshPredictionWriter(str(out), metrics_preset="bpt", **writer_args)
    trainer = L.Trainer(accelerator="cpu", callbacks=[writer], logger=False, enable_progress_bar=False)
    data = MeshDataModule(predict=str(inputs), max_batch_size=2, num_points=256, num_workers=0)
    data.attach(module.config, writer)
    trainer.predict(module, datamodule=data, return_predictions=False)
    return writer


def test_find_inputs_and_names(tmp_path: Path) -> None:
    write_inputs(tmp_path / "in")
    (tmp_path / "in" / "sub").mkdir()
    save_mesh(tmp_path / "in" / "sub" / "part0.ply", *small_meshes(1)[0])
    listing = tmp_path / "list.txt"
    listing.write_text("in/part0.obj\n# a comment\n\nin/scan.npy\n")
    assert [p.name for p in find_inputs(str(listing))] == ["part0.obj", "scan.npy"]
    found = find_inputs(str(tmp_path / "in"))
    assert sorted(p.name for p in found) == [
        "broken.ply",
        "empty.obj",
        "part0.obj",
        "part0.ply",
        "part1.obj",
        "scan.npy",
    ]
    names = input_names(found)
    assert len(set(names)) == len(names) and "part0_ply" in names and "part0_obj" in names
    assert input_names([Path("a/x.obj"), Path("b/x.obj"), Path("c/x.obj"), Path("y.ply")]) == [
        "x_obj_0",
        "x_obj_1",
        "x_obj_2",
        "y",
    ]


def test_names_never_repeat_and_a_run_s_outputs_are_not_its_inputs(tmp_path: Path) -> None:
    # a file whose stem is the number another input would get: each keeps an output of its own
    names = input_names([Path("x/a.obj"), Path("y/a.obj"), Path("a_obj_0.obj")])
    assert names == ["a_obj_1", "a_obj_2", "a_obj_0"]
    folder = tmp_path / "scans"
    write_inputs(folder)
    save_mesh(folder / "predictions" / "part0.obj", *small_meshes(1)[0])  # an earlier run's output
    everything = find_inputs(str(folder))
    assert "predictions" in {p.parent.name for p in everything}
    found = find_inputs(str(folder), exclude=folder / "predictions")
    assert sorted(p.name for p in found) == sorted(p.name for p in everything if p.parent == folder)
    assert find_inputs(f"{folder}/*.obj", exclude=folder / "predictions") == sorted(folder.glob("*.obj"))


def test_a_missing_input_and_a_long_ply_header_are_read_as_they_are(tmp_path: Path) -> None:
    from mwl.predict.inputs import PredictionInputs, is_point_cloud

    gone = PredictionInputs([tmp_path / "gone.ply"], ["gone"], [0], 32, 64, batch_size=1).condition(0)
    assert gone.error is not None and "gone.ply" in gone.error  # skipped with its reason, no crash
    vertices, faces = small_meshes(1)[0]
    mesh = tmp_path / "commented.ply"
    save_mesh(mesh, vertices, faces)
    text = mesh.read_bytes()
    header_end = text.index(b"\n") + 1  # after "ply": a comment longer than any fixed read
    mesh.write_bytes(text[:header_end] + b"comment " + b"x" * 5000 + b"\n" + text[header_end:])
    assert not is_point_cloud(mesh)
    item = PredictionInputs([mesh], ["commented"], [0], 32, 64, batch_size=1).condition(0)
    assert item.error is None and item.kind == "mesh"


def test_records_of_another_tokenizer_are_refused(tmp_path: Path) -> None:
    from data_tools.cli import main as mwl_data

    sources = tmp_path / "sources"
    sources.mkdir()
    save_mesh(sources / "part0.obj", *small_meshes(1)[0])
    argv = ["prepare", str(sources), str(tmp_path / "shards"), "--tokenizer-partition", "4,8"]
    argv += ["--points", "64", "--val-fraction", "0", "--min-faces", "4", "--quiet", "--workers", "0"]
    assert mwl_data(argv) == 0
    shard = str(tmp_path / "shards" / "train-000000.tar")
    for partition, refused in ((PARTITION, False), ([8, 8], True)):  # the model's grid, then another
        data = MeshDataModule(predict=shard, num_points=64, num_workers=0)
        data.attach(ModelConfig.preset("tiny", partition=partition))
        if refused:
            with pytest.raises(ValueError, match="tokenized with"):
                data.predict_dataloader()
        else:
            assert len(data.predict_dataloader().dataset.paths) == 1
    archive = tmp_path / "meshes.tar"  # an archive of meshes is no shard: said, not skipped silently
    with tarfile.open(archive, "w") as tar:
        tar.add(sources / "part0.obj", arcname="part0.obj")
    with pytest.raises(ValueError, match="no records of a prepared shard"):
        find_inputs(str(archive))


@pytest.mark.slow
def test_writer_outputs_in_input_frame_and_skips_bad_and_finished(tmp_path: Path, umask: int) -> None:
    meshes = write_inputs(tmp_path / "in")
    module = EchoModule({})
    tokenizer = module.tokenizer
    module.references = {}
    for name, (vertices, faces) in meshes.items():
        normalized = (vertices - (vertices.min(0) + vertices.max(0)) / 2) / (
            vertices.max(0) - vertices.min(0)
        ).max()
        module.references[name] = tokenizer.encode(normalized, faces).astype(np.int64)
    out = tmp_path / "out"
    writer = predict(
        module,
        tmp_path / "in",
        out,
        sampling=SamplingConfig(temperature=0.0, top_k=3, seed=7, max_steps=99, surface=True),
        save_tokens=True,
    )

    assert sorted(p.name for p in out.glob("*.obj")) == ["part0.obj", "part1.obj", "scan.obj"]
    assert len(writer.failed) == 2 and any("empty.obj" in e for e in writer.failed)
    assert all(
        call["temperature"] == 0.0 and call["top_k"] == 3 and call["max_steps"] == 99 for call in module.calls
    )
    assert all(call["surface"] and call["orient"] for call in module.calls)  # the guards reach generate
    for name, (vertices, faces) in meshes.items():
        record = json.loads((out / f"{name}.json").read_text())
        assert record["faces"] == len(faces) > 0 and record["eos"] and record["frame"] == "input"
        assert record["sampling"]["temperature"] == 0.0 and record["sampling"]["seed"] == 7
        out_vertices, out_faces = load_mesh(out / f"{name}.obj")
        # written back in the input's frame: within one grid cell of the input's vertices
        cell = (vertices.max(0) - vertices.min(0)).max() / tokenizer.resolution
        distance = np.linalg.norm(out_vertices[:, None] - vertices[None], axis=2).min(axis=1)
        assert distance.max() <= cell
        # the generated rows themselves, as the echo model produced them; readable by a collaborator
        tokens = np.load(out / f"{name}.tokens.npy", allow_pickle=False)
        assert np.array_equal(tokens, module.references[name]) and tokens.dtype == np.int64
        # a normal open's mode (0666 less the umask: 0640, the group reads), not mkstemp's 0600
        assert stat.S_IMODE((out / f"{name}.obj").stat().st_mode) == 0o666 & ~umask
        metrics = record["metrics"]
        # bpt preset (1,024 samples): a mesh against itself scores CD ~ 0.07
        assert metrics["ok"] and metrics["cd"] < 0.15 and metrics["protocol"].startswith("mwl-eval-v1/bpt")
    scan = json.loads((out / "scan.json").read_text())
    assert scan["kind"] == "points" and scan["faces"] == 0 and scan["metrics"]["ok"] is False

    # a second run skips finished outputs but retries the bad ones
    (out / "part1.json").unlink()
    module.calls.clear()
    again = predict(module, tmp_path / "in", out, sampling=SamplingConfig(temperature=0.0))
    assert [r["name"] for r in again.written] == ["part1"] and len(again.failed) == 2


def test_each_output_depends_on_the_seed_and_its_name_only(tmp_path: Path) -> None:
    """Batch size, neighbours in the batch and resumption leave every output byte-identical."""
    write_inputs(tmp_path / "in")
    for i, (vertices, faces) in enumerate(small_meshes(3, seed=5)):
        save_mesh(tmp_path / "in" / f"extra{i}.obj", vertices, faces)
    import torch

    torch.manual_seed(0)
    module = MeshWeaverModule(ModelConfig.preset("tiny", partition=PARTITION, cond_tokens=4))

    def run(out: str, batch_size: int, seed: int = 0) -> dict[str, bytes]:
        writer = MeshPredictionWriter(
            str(tmp_path / out),
            sampling=SamplingConfig(temperature=1.0, seed=seed, max_steps=40),
            metrics=False,
            save_tokens=True,
        )
        trainer = L.Trainer(accelerator="cpu", callbacks=[writer], logger=False, enable_progress_bar=False)
        data = MeshDataModule(
            predict=str(tmp_path / "in"), max_batch_size=batch_size, num_points=256, num_workers=0
        )
        data.attach(module.config, writer)
        trainer.predict(module, datamodule=data, return_predictions=False)
        return {p.name: p.read_bytes() for p in sorted((tmp_path / out).glob("*.tokens.npy"))}

    one = run("one", 1)
    assert len(one) == 6  # 5 meshes and the point cloud; the two bad files are skipped
    assert run("three", 3) == one
    (tmp_path / "three" / "extra1.json").unlink()
    (tmp_path / "three" / "extra1.tokens.npy").unlink()
    assert run("three", 3) == one  # a resumed run regenerates the missing output exactly
    assert run("other", 3, seed=1) != one


def test_each_input_is_read_once_with_metrics_and_previews(tmp_path: Path, monkeypatch) -> None:
    import mwl.predict.inputs as inputs

    meshes = write_inputs(tmp_path / "in")
    reads: list[str] = []
    for loader in ("load_mesh", "load_points"):
        original = getattr(inputs, loader)
        monkeypatch.setattr(
            inputs, loader, lambda path, _f=original: reads.append(Path(path).name) or _f(path)
        )
    module = EchoModule({name: np.zeros((0, 2), np.int64) for name in meshes})
    tokenizer = module.tokenizer
    for name, (vertices, faces) in meshes.items():
        normalized = (vertices - (vertices.min(0) + vertices.max(0)) / 2) / (
            vertices.max(0) - vertices.min(0)
        ).max()
        module.references[name] = tokenizer.encode(normalized, faces).astype(np.int64)
    writer = predict(
        module, tmp_path / "in", tmp_path / "out", sampling=SamplingConfig(temperature=0.0), preview=True
    )
    assert len(writer.written) == 3
    assert all(record["metrics"]["ok"] for record in writer.written if record["faces"] > 0)
    assert all(Path(record["preview"]).is_file() for record in writer.written)
    good = ["part0.obj", "part1.obj", "scan.npy"]
    assert sorted(name for name in reads if name in good) == good  # read once each, not per use


def test_generation_progress_reports_rows_faces_and_done(caplog) -> None:
    import torch

    bos, eos = 64, 65  # partition (4, 8): 64 coarse cells
    row = [bos, 3, 4, 5, 6, bos, 7, 8, 9]  # two patches: 3 + 2 ring rows -> 2 + 1 faces; b: 2 faces
    tokens = torch.tensor([[[t, 0] for t in row], [[t, 0] for t in row[:5]] + [[eos, -1]] + [[-1, -1]] * 3])
    progress = GenerationProgress(["a", "b"], bos, interval=0.0)
    with caplog.at_level("INFO", logger="mwl.predict"):
        progress(8, tokens, torch.tensor([False, True]))
    message = caplog.records[-1].getMessage()
    assert (
        "generating a, b: 9 rows each" in message and "about 5 faces" in message and "1 of 2 done" in message
    )


def test_writer_rewinds_faces_against_the_input_surface_unless_told_not_to(tmp_path: Path) -> None:
    """An echo model that winds every face inward: the writer's winding repair turns the faces
    outward (NC from negative to near 1), records how many it flipped, and ``rewind=False``
    writes the faces as generated."""
    import trimesh

    vertices, faces = small_meshes(1)[0]
    save_mesh(tmp_path / "in" / "part.obj", vertices, faces)
    module = EchoModule({})
    mesh = trimesh.Trimesh(vertices, faces)
    inward = (mesh.vertices - mesh.bounds.mean(0)) / mesh.extents.max(), mesh.faces[:, ::-1]
    module.references = {"part": module.tokenizer.encode(*inward).astype(np.int64)}
    records = {}
    for rewind in (True, False):
        out = tmp_path / f"out-{rewind}"
        predict(module, tmp_path / "in", out, rewind=rewind)
        records[rewind] = json.loads((out / "part.json").read_text())
        records[rewind]["mesh"] = load_mesh(out / "part.obj")
    kept, repaired = records[False], records[True]
    assert kept["rewound"] == 0 and not kept["rewind"] and kept["metrics"]["nc"] < -0.5
    assert repaired["rewind"] and repaired["rewound"] >= 0.9 * repaired["faces"]
    assert repaired["metrics"]["nc"] > 0.9 and repaired["faces"] == kept["faces"]
    changed = (repaired["mesh"][1] != kept["mesh"][1]).any(axis=1).sum()
    assert changed == repaired["rewound"]


def test_writer_refines_vertices_onto_the_input_surface(tmp_path: Path) -> None:
    """``refine`` moves the echoed mesh's grid-cell vertices onto the input surface (a subdivided
    box, so the distance is exact): off it by part of a cell before, on it after, same faces."""
    import trimesh

    half = np.array([1.0, 1.5, 2.0])
    box = trimesh.creation.box(extents=2 * half).subdivide().subdivide()

    def off_surface(vertices: np.ndarray) -> np.ndarray:
        q = np.abs(vertices - 5.0) - half  # the box's exact signed distance, absolute
        return np.abs(np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0))

    save_mesh(tmp_path / "in" / "box.obj", box.vertices + 5.0, box.faces)
    module = EchoModule({})
    module.references = {"box": module.tokenizer.encode(box.vertices / 4.0, box.faces).astype(np.int64)}
    meshes, records = {}, {}
    for refine in (False, True):
        out = tmp_path / f"out-{refine}"
        predict(module, tmp_path / "in", out, refine=refine)
        records[refine] = json.loads((out / "box.json").read_text())
        vertices, faces = load_mesh(out / "box.obj")
        meshes[refine] = off_surface(vertices), faces
    cell = 4.0 / module.tokenizer.resolution
    assert records[False]["snapped"] == 0 and meshes[False][0].max() > 0.1 * cell
    assert records[True]["refine"] and records[True]["snapped"] == records[True]["vertices"]
    assert meshes[True][0].max() < 1e-9 < 0.01 * cell < meshes[False][0].mean()
    assert np.array_equal(meshes[True][1], meshes[False][1])
    assert records[True]["metrics"]["cd"] < records[False]["metrics"]["cd"]


def test_best_of_n_samples_each_input_n_times_and_keeps_the_candidate_nearest_its_condition(
    tmp_path: Path,
) -> None:
    """``candidates=3``: the model sees every input three times (same voxels and points, its own
    stream each, the first the input's plain stream) and the writer keeps the candidate whose
    surface lies nearest the condition: here the only one that echoes the input."""
    import torch

    from mwl.predict import candidate_name, input_seed

    meshes = write_inputs(tmp_path / "in")
    module = EchoModule({})
    tokenizer = module.tokenizer
    good = {}
    for name, (vertices, faces) in meshes.items():
        normalized = (vertices - (vertices.min(0) + vertices.max(0)) / 2) / (
            vertices.max(0) - vertices.min(0)
        ).max()
        good[name] = tokenizer.encode(normalized, faces).astype(np.int64)
    far = tokenizer.encode(*small_meshes(3)[2]).astype(np.int64)  # another shape
    seen = []

    def generate(voxel_coords, points, sampling, generator=None, **kwargs):
        seen.append((voxel_coords.clone(), points.clone(), [g.initial_seed() for g in generator]))
        names = [item.name for item in module._batch.items for _ in range(sampling.candidates)]
        return [good.get(n, far) if r % sampling.candidates == 1 else far for r, n in enumerate(names)]

    class BestOf(EchoModule):
        def predict_step(self, batch, batch_idx):
            self._batch = batch
            self.model.generate = generate
            return MeshWeaverModule.predict_step(self, batch, batch_idx)

    module.__class__ = BestOf
    out = tmp_path / "out"
    predict(module, tmp_path / "in", out, sampling=SamplingConfig(candidates=3))
    coords, points, seeds = seen[0]
    names = ["part0", "part1"]  # the first batch: the two meshes (max_batch_size 2)
    assert points.shape[0] == 6 and sorted(coords[:, 0].unique().tolist()) == list(range(6))
    for b in range(2):
        copies = [coords[coords[:, 0] == b * 3 + j, 1:] for j in range(3)]
        assert all(torch.equal(c, copies[0]) for c in copies) and torch.equal(
            points[b * 3], points[b * 3 + 2]
        )
    assert seeds == [input_seed(0, candidate_name(n, j)) for n in names for j in range(3)]
    assert seeds[0] == input_seed(0, "part0")  # the first candidate is the plain output's stream
    for name, (_, faces) in meshes.items():
        record = json.loads((out / f"{name}.json").read_text())
        assert record["candidates"] == 3 and record["chosen"] == 1
        assert record["candidate_distances"][1] == min(record["candidate_distances"])
        assert record["faces"] == len(faces) and record["metrics"]["cd"] < 0.15


def test_writer_options_go_to_their_group() -> None:
    """The tools' ``--writer KEY=VALUE`` options: a SamplingConfig field to the nested
    ``writer.sampling`` group, the writer's own settings (and dotted keys) as written."""
    from mwl.predict import writer_flag

    assert writer_flag("candidates=4") == "--writer.sampling.candidates=4"
    assert writer_flag("top_p=0.9") == "--writer.sampling.top_p=0.9"
    assert writer_flag("weld=true") == "--writer.weld=true"
    assert writer_flag("sampling.top_k=8") == "--writer.sampling.top_k=8"


def test_paper_protocol_samples_and_decodes_as_the_paper(caplog):
    """--writer.protocol paper: temperature 0.5, the scaffold, one candidate, no guard, no winding
    repair, no refinement, whatever else was given (each replaced setting logged, the sampling
    fields as ``sampling.KEY``); the seed and the row limit stay; GenerationEval takes the same
    protocol; mwl keeps the settings as given."""
    from mwl.callbacks import GenerationEval
    from mwl.predict.sampling import PAPER_SETTINGS, SAMPLING_FIELDS, apply_protocol

    given = SamplingConfig(
        temperature=0.85,
        orient=True,
        surface=True,
        coverage=0.9,
        snap=1,
        stitch=2,
        overlap=True,
        candidates=4,
        top_p=0.9,
        seed=3,
        max_steps=50,
    )
    with caplog.at_level("INFO", logger="mwl.predict"):
        writer = MeshPredictionWriter("unused", sampling=given, refine=True, protocol="paper")
    sampling = writer.sampling
    assert (sampling.temperature, sampling.scaffold, sampling.candidates) == (0.5, True, 1)
    assert not (sampling.orient or sampling.surface or writer.rewind or writer.refine)
    assert (sampling.coverage, sampling.top_p, sampling.top_k, sampling.snap) == (None, None, None, 0)
    assert not sampling.overlap and sampling.stitch == 0
    assert (sampling.seed, sampling.max_steps) == (3, 50)
    assert "sampling.candidates 4 -> 1" in caplog.text and "sampling.orient True -> False" in caplog.text
    assert (
        "refine True -> False" in caplog.text and "sampling.top_k" not in caplog.text
    )  # unchanged: not logged
    plain = MeshPredictionWriter("unused", sampling=given, refine=True)
    assert plain.sampling == given and (plain.rewind, plain.refine) == (True, True)
    evaluation = GenerationEval(protocol="paper", sampling=SamplingConfig(temperature=1.0))
    assert (evaluation.sampling.temperature, evaluation.sampling.orient, evaluation.rewind) == (
        0.5,
        False,
        False,
    )
    assert evaluation.sampling.scaffold is True
    decoding = {key: value for key, value in PAPER_SETTINGS.items() if key not in SAMPLING_FIELDS}
    paper, fixed = apply_protocol("paper", SamplingConfig(), dict.fromkeys(decoding, True), "test")
    assert fixed == decoding == {"rewind": False, "refine": False, "weld": False}
    assert all(
        getattr(paper, key) == value for key, value in PAPER_SETTINGS.items() if key in SAMPLING_FIELDS
    )
    with pytest.raises(ValueError, match="protocol must be one of"):
        MeshPredictionWriter("unused", protocol="bpt")


def test_records_of_prepared_shards_are_inputs_written_in_the_prepared_frame(tmp_path: Path) -> None:
    """``SHARD.tar`` as ``--data.predict``: every record an input named by its key, conditioned on
    its stored arrays; the echo of its stored tokens comes out as those tokens decode, unmoved."""
    import trimesh

    from data_tools.cli import main as mwl_data
    from mwl.data.streaming import stream_records
    from mwl.predict.writer import decode_mesh
    from mwl.schema import FIELDS

    sources = tmp_path / "sources"
    sources.mkdir()
    for i, (vertices, faces) in enumerate(small_meshes(2, seed=3)):
        trimesh.Trimesh(vertices * 5.0 + 3.0, faces, process=False).export(sources / f"m{i}.obj")
    argv = ["prepare", str(sources), str(tmp_path / "shards"), "--tokenizer-partition", "4,8"]
    argv += ["--points", "128", "--val-fraction", "0", "--min-faces", "4", "--quiet", "--workers", "0"]
    assert mwl_data(argv) == 0
    shard = tmp_path / "shards" / "train-000000.tar"
    stored = {key: record for key, record in stream_records(str(shard), FIELDS)}
    module = EchoModule({key: r["tokens"].astype(np.int64) for key, r in stored.items()})
    out = tmp_path / "out"
    writer = predict(module, shard, out, sampling=SamplingConfig(temperature=0.0), rewind=False)
    assert sorted(r["name"] for r in writer.written) == sorted(stored) and not writer.failed
    for key, arrays in stored.items():
        record = json.loads((out / f"{key}.json").read_text())
        assert record["kind"] == "record" and record["input"] == f"{shard.resolve()}:{key}"
        expected, faces, _, _ = decode_mesh(module.tokenizer, arrays["tokens"].astype(np.int64))
        vertices, written_faces = load_mesh(out / f"{key}.obj")
        assert len(written_faces) == len(faces) > 0
        assert np.allclose(np.sort(vertices, axis=0), np.sort(expected, axis=0), atol=1e-5)
