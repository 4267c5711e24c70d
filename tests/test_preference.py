"""Post-training on the model's own samples: candidates saved, pairs scored and written, pair
batches, sequence log-probabilities, the DPO loss and its training step."""

from __future__ import annotations

import io
import json
import math
import tarfile
from pathlib import Path

import lightning as L
import numpy as np
import pytest
import torch
from test_data import small_meshes

from benchmarks.counters import count_syncs
from data_tools import pairs as pairs_tool
from mwl.batch import PAD, MeshBatch, PreferenceBatch
from mwl.data import MeshDataModule
from mwl.lit import MeshWeaverModule
from mwl.model import ModelConfig
from mwl.model.grid import Grid
from mwl.predict.writer import read_candidates, stack_candidates
from mwl.preference import PreferenceConfig, focus_rows, preference_loss, seam_rows
from mwl.schema import npy_bytes

PARTITION = [4, 8]


def test_candidates_stack_and_read_back_without_padding() -> None:
    arrays = [np.arange(10).reshape(5, 2), np.arange(4).reshape(2, 2) + 100, np.zeros((0, 2), np.int64)]
    stacked = stack_candidates(arrays)
    assert stacked.shape == (3, 5, 2) and stacked.dtype == np.int64 and (stacked[1, 2:] == -1).all()
    buffer = io.BytesIO()
    np.save(buffer, stacked)
    buffer.seek(0)
    back = read_candidates(buffer)
    assert [a.tolist() for a in back] == [a.tolist() for a in arrays]


def _scores(rewards: list[float]) -> list[dict]:
    return [{"reward": r} for r in rewards]


def test_pairs_take_best_against_worst_while_the_gap_is_large_enough() -> None:
    assert pairs_tool.select_pairs(_scores([0.1, 0.9, 0.5, 0.2]), pairs=1, margin=0.05) == [(1, 0)]
    assert pairs_tool.select_pairs(_scores([0.1, 0.9, 0.5, 0.2]), pairs=2, margin=0.05) == [(1, 0), (2, 3)]
    assert pairs_tool.select_pairs(_scores([0.1, 0.9, 0.5, 0.2]), pairs=2, margin=0.35) == [(1, 0)]
    assert pairs_tool.select_pairs(_scores([0.5, 0.52]), pairs=1, margin=0.05) == []


def test_reward_prefers_closed_faithful_finished_meshes() -> None:
    good = {
        "ok": True,
        "nc": 0.9,
        "completeness": 0.95,
        "boundary_edge_ratio": 0.0,
        "non_manifold_edge_ratio": 0.0,
    }
    holey = {**good, "boundary_edge_ratio": 0.6}
    assert pairs_tool.reward(good, eos=True) == pytest.approx(0.9 + 0.95 + 2 + 1)
    assert pairs_tool.reward(holey, eos=True) == pytest.approx(0.9 + 0.95 + 2 * 0.4 + 1)
    assert pairs_tool.reward(good, eos=False) == pytest.approx(pairs_tool.reward(good, eos=True) - 1)
    assert pairs_tool.reward({"ok": False}, eos=True) == pairs_tool.FAILED_REWARD


def test_dpo_loss_is_log2_at_the_reference_and_falls_as_the_margin_grows() -> None:
    config = PreferenceConfig(beta=0.5)
    reference = torch.tensor([-10.0, -12.0, -11.0, -9.0])  # 2 pairs: chosen first, then rejected
    lengths = torch.tensor([5, 6, 5, 7])
    same = preference_loss(reference.clone(), reference, lengths, config)
    assert same["loss"].item() == pytest.approx(math.log(2)) and same["accuracy"].item() == 0.0
    better = reference + torch.tensor([1.0, 1.0, -1.0, -1.0])  # chosen up, rejected down
    out = preference_loss(better, reference, lengths, config)
    assert out["loss"].item() == pytest.approx(-math.log(1 / (1 + math.exp(-0.5 * 2))))
    assert out["accuracy"].item() == 1.0 and out["margin"].item() == pytest.approx(1.0)
    with_sft = preference_loss(better, reference, lengths, PreferenceConfig(beta=0.5, sft_weight=2.0))
    nll = ((9.0 / 5) + (11.0 / 6)) / 2
    assert with_sft["loss"].item() == pytest.approx(out["loss"].item() + 2.0 * nll)
    with pytest.raises(ValueError):
        PreferenceConfig(beta=0.0)


@pytest.fixture(scope="module")
def prepared(tmp_path_factory) -> Path:
    import trimesh

    from data_tools.cli import main as mwl_data

    root = tmp_path_factory.mktemp("pairs")
    sources = root / "sources"
    sources.mkdir()
    for i, (vertices, faces) in enumerate(small_meshes(4, seed=5)):
        trimesh.Trimesh(vertices, faces, process=False).export(sources / f"m{i}.obj")
    out = root / "shards"
    argv = ["prepare", str(sources), str(out), "--tokenizer-partition", "4,8", "--points", "128"]
    argv += ["--val-fraction", "0", "--min-faces", "4", "--quiet", "--workers", "0"]
    assert mwl_data(argv) == 0
    return out


def _broken(tokens: np.ndarray) -> np.ndarray:
    """The first half of a sequence without its EOS: an open surface that never ended."""
    return tokens[: max(len(tokens) // 2, 4)]


@pytest.fixture(scope="module")
def pair_shards(prepared: Path, tmp_path_factory) -> Path:
    """``mwl-data pairs`` with the sampling replaced: every input's candidates are its own tokens
    (closed, faithful) and a broken copy, so the chosen and rejected sequences are known."""

    out = tmp_path_factory.mktemp("pair_out") / "pairs"
    _fake_pairs(prepared, out)
    return out


def _fake_pairs(prepared: Path, out: Path, *more: str, broken=_broken) -> None:
    """``mwl-data pairs PREPARED OUT ...`` with the sampling replaced: each input's candidates are
    a ``broken`` copy of its record's own tokens and the tokens themselves (found by the input's key)."""
    from data_tools.cli import main as mwl_data
    from mwl.io import write_json, write_npy
    from mwl.predict.inputs import input_names

    records = {r.key: r for r in pairs_tool.read_records(prepared)}

    def fake_sample(args, inputs, folder):
        folder.mkdir(parents=True, exist_ok=True)
        for record, name in zip(inputs, input_names(inputs), strict=True):
            tokens = np.load(io.BytesIO(records[record.key].arrays["tokens.npy"])).astype(np.int64)
            write_npy(folder / f"{name}.candidates.npy", stack_candidates([broken(tokens), tokens]))
            write_json(folder / f"{name}.json", {"name": name})
        return 0.0

    original = pairs_tool.sample
    pairs_tool.sample = fake_sample
    try:
        argv = ["pairs", str(prepared), str(out), "--checkpoint", "none.ckpt", "--candidates", "2", "--quiet"]
        assert mwl_data([*argv, *more]) == 0
    finally:
        pairs_tool.sample = original


def test_pairs_command_writes_the_better_candidate_as_chosen(prepared: Path, pair_shards: Path) -> None:
    from mwl.schema import split_member

    stats = json.loads((pair_shards / "stats.json").read_text())
    assert stats["inputs"] == 4 and stats["pairs"] == 4 and stats["without_candidates"] == 0
    originals = {r.key: r for r in pairs_tool.read_records(prepared)}
    seen = 0
    with tarfile.open(pair_shards / "train-000000.tar") as tar:
        members = {}
        for member in tar:
            key, field = split_member(member.name)
            members.setdefault(key, {})[field] = tar.extractfile(member).read()
    for fields in members.values():
        meta = json.loads(fields["meta.json"])
        original = originals[meta["key"]]
        chosen = np.load(io.BytesIO(fields["tokens.npy"]))
        rejected = np.load(io.BytesIO(fields["rejected.npy"]))
        stored = np.load(io.BytesIO(original.arrays["tokens.npy"]))
        assert np.array_equal(chosen, stored) and np.array_equal(rejected, _broken(stored))
        assert fields["voxels.npy"] == original.arrays["voxels.npy"]
        assert meta["chosen"]["reward"] > meta["rejected"]["reward"] and meta["chosen"]["eos"]
        assert meta["chosen"]["boundary_edge_ratio"] == 0.0 and not meta["rejected"]["eos"]
        seen += 1
    assert seen == 4


def _pair_members(out: Path) -> dict[str, dict[str, bytes]]:
    """Every pair record of the shards in ``out``: key -> member name -> bytes."""
    from mwl.schema import split_member

    members: dict[str, dict[str, bytes]] = {}
    for shard in sorted(out.glob("train-*.tar")):
        with tarfile.open(shard) as tar:
            for member in tar:
                key, field = split_member(member.name)
                members.setdefault(key, {})[field] = tar.extractfile(member).read()
    return members


def test_records_are_sampled_by_key_so_parts_and_shared_stems_never_mix(tmp_path: Path) -> None:
    """Sources that share a stem (ShapeNet's model_normalized.obj) sampled in two parts into one
    samples folder: each record's candidates are named by its key, and each pair holds its own
    record's tokens. (Named by stem within each part, both parts wrote model_normalized_obj_0..1
    and the second scored the first one's candidates.)"""
    import trimesh

    from data_tools.cli import main as mwl_data

    for i, (vertices, faces) in enumerate(small_meshes(4, seed=9)):
        folder = tmp_path / "sources" / f"shape{i}"
        folder.mkdir(parents=True)
        trimesh.Trimesh(vertices, faces, process=False).export(folder / "model_normalized.obj")
    prepared = tmp_path / "shards"
    argv = ["prepare", str(tmp_path / "sources"), str(prepared), "--tokenizer-partition", "4,8"]
    argv += ["--points", "128", "--val-fraction", "0", "--min-faces", "4", "--quiet", "--workers", "0"]
    assert mwl_data(argv) == 0
    out = tmp_path / "pairs"
    for part in ("0", "1"):
        _fake_pairs(
            prepared, out, "--shard-index", part, "--num-shards", "2", "--samples", str(tmp_path / "s")
        )
    originals = {r.key: r for r in pairs_tool.read_records(prepared)}
    assert sorted(p.stem for p in (tmp_path / "s").glob("*.json")) == sorted(originals)
    members = _pair_members(out)
    assert len(members) == 4
    for fields in members.values():
        original = originals[json.loads(fields["meta.json"])["key"]]
        assert fields["tokens.npy"] == npy_bytes(
            np.load(io.BytesIO(original.arrays["tokens.npy"])).astype(np.int32)
        )
        assert fields["voxels.npy"] == original.arrays["voxels.npy"]


def test_a_run_with_fewer_pairs_leaves_none_of_the_earlier_run_s_shards(
    prepared: Path, tmp_path: Path
) -> None:
    out = tmp_path / "pairs"
    _fake_pairs(prepared, out, "--samples-per-shard", "1")
    assert len(list(out.glob("train-*.tar"))) == 4
    _fake_pairs(prepared, out, "--samples-per-shard", "1", "--limit", "1")
    assert [p.name for p in out.glob("train-*.tar")] == ["train-000000.tar"]
    assert len(_pair_members(out)) == 1


def test_pairs_refuse_the_memory_budget_and_keep_max_length_for_rejected_sequences_too(
    prepared: Path, tmp_path: Path
) -> None:
    with pytest.raises(ValueError, match="max_memory_gb does not price preference pairs"):
        MeshDataModule(train=str(prepared), pairs=True, max_memory_gb=1.0)

    def running_on(tokens: np.ndarray) -> np.ndarray:  # no EOS, and 40 rows longer
        return np.concatenate([tokens[:-1], np.repeat(tokens[1:2], 40, axis=0)])

    out = tmp_path / "long_rejected"
    _fake_pairs(prepared, out, broken=running_on)
    chosen = {
        r.key: len(np.load(io.BytesIO(r.arrays["tokens.npy"]))) for r in pairs_tool.read_records(prepared)
    }
    longest = max(chosen.values())  # every chosen sequence fits; a rejected one only if 39 rows shorter
    fitting = sum(c + 39 <= longest for c in chosen.values())
    assert fitting < len(chosen)
    for max_length, expected in ((None, len(chosen)), (longest, fitting), (longest + 39, len(chosen))):
        data = MeshDataModule(train=str(out), pairs=True, num_workers=0, max_length=max_length)
        data.setup("fit")
        kept = data.batches("train")
        assert (0 if kept is None else len(kept.index)) == expected, max_length


def test_the_sampling_list_names_each_record_and_predict_reads_its_stored_condition(
    prepared: Path, tmp_path: Path
) -> None:
    """The list ``pairs`` hands to ``mwl predict`` names records (``SHARD.tar:KEY``); predict
    conditions each on the record's stored voxels and points, the condition its pairs carry."""
    from mwl.predict.inputs import PredictionInputs, ShardRecord, find_inputs

    records = pairs_tool.read_records(prepared)
    listing = tmp_path / "list.txt"
    listing.write_text("".join(f"{record.as_input()}\n" for record in records))
    found = find_inputs(str(listing))
    assert found == [ShardRecord(r.shard.resolve(), r.key) for r in records]
    inputs = PredictionInputs(found, [r.key for r in records], range(len(found)), 32, 64, batch_size=4)
    for position, record in enumerate(records):
        item = inputs.condition(position)
        stored = {k: np.load(io.BytesIO(record.arrays[f"{k}.npy"])) for k in ("voxels", "points")}
        assert item.error is None and item.kind == "record"
        assert np.array_equal(item.voxels, stored["voxels"])
        assert np.array_equal(item.points, stored["points"][:64].astype(np.float32))
    missing = PredictionInputs([ShardRecord(records[0].shard, "nope")], ["nope"], [0], 32, 64, batch_size=1)
    error = missing.condition(0).error
    assert str(records[0].shard) in error and "'nope'" in error


def test_pair_batches_hold_chosen_then_rejected_with_one_condition(pair_shards: Path) -> None:
    data = MeshDataModule(
        train=str(pair_shards), pairs=True, num_workers=0, max_batch_size=2, max_tokens=10**6
    )
    data.setup("fit")
    batches = list(data.train_dataloader())
    assert batches and all(isinstance(b, PreferenceBatch) for b in batches)
    assert sum(b.batch_size for b in batches) == 4
    for batch in batches:
        both, n = batch.both, batch.batch_size
        for i in range(n):
            chosen_voxels = both.voxel_coords[both.voxel_coords[:, 0] == i, 1:]
            rejected_voxels = both.voxel_coords[both.voxel_coords[:, 0] == n + i, 1:]
            assert torch.equal(chosen_voxels, rejected_voxels)
            assert torch.equal(both.points[i], both.points[n + i])
            assert both.tokens[i, both.lengths[i] - 1, 0] != both.tokens[n + i, both.lengths[n + i] - 1, 0]
    plain = MeshDataModule(train=str(pair_shards), num_workers=0)
    plain.setup("fit")
    assert not isinstance(next(iter(plain.train_dataloader())), PreferenceBatch)  # RFT: chosen only


def test_pairs_mode_refuses_plain_shards(prepared: Path) -> None:
    data = MeshDataModule(train=str(prepared), pairs=True, num_workers=0)
    data.setup("fit")
    with pytest.raises(ValueError, match="no rejected sequence"):
        data.train_dataloader()


def _untrained_on_pairs(pair_shards: Path) -> tuple[MeshWeaverModule, MeshBatch]:
    """A tiny untrained module (seed 0, eval mode) and the first pair batch's sequences."""
    torch.manual_seed(0)
    module = MeshWeaverModule(ModelConfig.preset("tiny", partition=PARTITION, cond_tokens=4)).eval()
    data = MeshDataModule(
        train=str(pair_shards), pairs=True, num_workers=0, max_batch_size=4, max_tokens=10**6
    )
    data.setup("fit")
    return module, next(iter(data.train_dataloader())).both


def test_sequence_logprobs_sum_to_the_teacher_forced_loss(pair_shards: Path) -> None:
    module, both = _untrained_on_pairs(pair_shards)
    with torch.no_grad():
        logprobs = module.model.sequence_logprobs(both)
        levels = module.model.level_logits(both, None, candidates=True)
        out = module.model(both)
    rows = [len(target) for _, target, _, _ in levels]
    expected = -sum(out[f"loss_l{lv}"].item() * n for lv, n in enumerate(rows))
    assert logprobs.sum().item() == pytest.approx(expected, rel=1e-4)
    with torch.no_grad():  # each sequence's value does not depend on the others in its batch
        from mwl.data.batching import collate

        single = module.model.sequence_logprobs(collate([_item(both, 1)]))
    assert single.item() == pytest.approx(logprobs[1].item(), rel=1e-4, abs=1e-3)


def _seams_by_hand(grid, tokens: torch.Tensor, length: int) -> list[bool]:
    """The rows of one sequence that write a new vertex a cell from an earlier one, row by row."""
    seen, out = [], []
    for step in range(tokens.shape[0]):
        row = tokens[step]
        fine = tuple(grid.cells(row)[-1].tolist())
        vertex = step < length and bool(grid.is_vertex(row[0]))
        near = any(max(abs(a - b) for a, b in zip(fine, c, strict=True)) == 1 for c in seen)
        out.append(vertex and fine not in seen and near)
        if vertex:
            seen.append(fine)
    return out


def test_seam_rows_are_the_new_vertices_a_cell_from_earlier_ones():
    grid = Grid(ModelConfig.preset("tiny").tokenizer())
    cells = torch.tensor([[5, 5, 5], [8, 5, 5], [6, 5, 5], [5, 5, 5], [9, 9, 9], [6, 6, 6], [9, 8, 9]])
    rows = grid.vertex_row(cells)
    eos = torch.full((1, grid.n_levels), PAD)
    eos[0, 0] = grid.eos
    tokens = torch.cat([rows, eos])[None]  # (1, 8, n_levels)
    seams = seam_rows(grid, tokens, torch.tensor([7]))
    # [6,5,5] is a cell from [5,5,5]; the repeat of [5,5,5] reuses it; [6,6,6] is a cell from
    # [6,5,5] and [5,5,5]; [9,8,9] a cell from [9,9,9]; the EOS row writes no vertex
    assert seams[0].tolist() == [False, False, True, False, False, True, True, False]
    assert seam_rows(grid, tokens, torch.tensor([5]))[0].tolist() == [False, False, True] + [False] * 5

    generator = torch.Generator().manual_seed(3)
    batch = torch.randint(0, 6, (4, 60, 3), generator=generator) + 10  # crowded: many repeats and seams
    tokens = grid.vertex_row(batch)
    tokens[:, ::9, 0] = grid.bos  # some rows write no vertex
    lengths = torch.tensor([60, 41, 7, 0])
    seams, syncs = count_syncs(lambda: seam_rows(grid, tokens, lengths))
    assert syncs.total == 0  # tensor ops only: it runs in the training step
    for b in range(4):
        assert seams[b].tolist() == _seams_by_hand(grid, tokens[b], int(lengths[b]))
    assert seams.sum() > 10


def test_focus_rows_count_a_rejected_sequence_s_seams_and_a_chosen_one_s_other_rows(
    pair_shards: Path,
) -> None:
    module, both = _untrained_on_pairs(pair_shards)
    grid, pairs = module.model.grid, both.batch_size // 2
    focus = focus_rows(grid, both.tokens, both.lengths)
    seams = seam_rows(grid, both.tokens, both.lengths)
    assert torch.equal(focus[pairs:], seams[pairs:]) and torch.equal(focus[:pairs], ~seams[:pairs])
    with torch.no_grad():
        whole = module.model.sequence_logprobs(both)
        everything = module.model.sequence_logprobs(both, torch.ones_like(focus))
        masked = module.model.sequence_logprobs(both, focus)
        complement = module.model.sequence_logprobs(both, ~focus)
    torch.testing.assert_close(everything, whole)
    torch.testing.assert_close(masked + complement, whole)  # the two masks split every sum
    assert torch.all(masked[pairs:][seams[pairs:].sum(1) == 0] == 0)  # no seam row: nothing counted
    assert torch.all(masked >= whole - 1e-4)  # a part of a sum of log-probabilities


def _item(batch, i: int) -> dict:
    voxels = batch.voxel_coords[batch.voxel_coords[:, 0] == i, 1:].numpy()
    return {
        "tokens": batch.tokens[i, : batch.lengths[i]].numpy(),
        "voxels": voxels,
        "points": batch.points[i].numpy(),
    }


def _checkpoint(tmp_path: Path, prepared: Path) -> Path:
    """A tiny model trained one step, saved as a Lightning checkpoint (the reference)."""
    module = MeshWeaverModule(ModelConfig.preset("tiny", partition=PARTITION, cond_tokens=4), warmup_steps=1)
    trainer = L.Trainer(
        accelerator="cpu", max_steps=1, logger=False, enable_checkpointing=False, enable_progress_bar=False
    )
    data = MeshDataModule(train=str(prepared), num_workers=0, max_batch_size=2)
    data.attach(module.config)
    trainer.fit(module, datamodule=data)
    path = tmp_path / "reference.ckpt"
    trainer.save_checkpoint(path)
    return path


@pytest.mark.parametrize("mask", [False, True])
def test_dpo_training_moves_the_policy_toward_the_chosen_and_keeps_the_reference(
    tmp_path: Path, prepared: Path, pair_shards: Path, mask: bool
) -> None:
    reference_path = _checkpoint(tmp_path, prepared)
    module = MeshWeaverModule(
        init_weights=str(reference_path),
        preference=PreferenceConfig(beta=0.1, mask=mask),
        lr=3e-3,
        warmup_steps=1,
    )
    assert module.preference.reference == str(reference_path)  # resolved from init_weights, saved
    data = MeshDataModule(
        train=str(pair_shards), pairs=True, num_workers=0, max_batch_size=4, max_tokens=10**6
    )
    data.setup("fit")
    batch = next(iter(data.train_dataloader()))
    with torch.no_grad():
        start = preference_loss(
            module.model.sequence_logprobs(batch.both),
            module.reference_model().sequence_logprobs(batch.both),
            batch.both.lengths,
            module.preference,
        )
    assert start["loss"].item() == pytest.approx(math.log(2), abs=1e-5)
    frozen = {k: v.clone() for k, v in module.reference_model().state_dict().items()}
    trainer = L.Trainer(
        accelerator="cpu",
        max_steps=8,
        logger=False,
        enable_progress_bar=False,
        default_root_dir=tmp_path,
        limit_val_batches=0,
    )
    data.attach(module.config)
    trainer.fit(module, datamodule=data)
    assert trainer.callback_metrics["train/accuracy"].item() == 1.0
    assert trainer.callback_metrics["train/margin"].item() > 0
    assert all(torch.equal(frozen[k], v) for k, v in module.reference_model().state_dict().items())
    saved = tmp_path / "dpo.ckpt"
    trainer.save_checkpoint(saved)
    hparams = torch.load(saved, weights_only=True)["hyper_parameters"]
    assert hparams["preference"] == {
        "beta": 0.1,
        "reference": str(reference_path),
        "sft_weight": 0.0,
        "mask": mask,
    }
    again = MeshWeaverModule(init_weights=str(saved), preference=PreferenceConfig(**hparams["preference"]))
    assert again.preference == module.preference


def test_a_relative_reference_is_kept_as_an_absolute_path(
    tmp_path: Path, prepared: Path, monkeypatch
) -> None:
    """So that ``--ckpt_path`` resumes against the same reference from any working directory."""
    reference_path = _checkpoint(tmp_path, prepared)
    monkeypatch.chdir(reference_path.parent)
    for given in ({"init_weights": reference_path.name}, {"preference": {"reference": reference_path.name}}):
        preference = PreferenceConfig(**given.get("preference", {}))
        module = MeshWeaverModule(init_weights=given.get("init_weights"), preference=preference)
        assert module.preference.reference == str(reference_path.resolve())
        assert module.hparams["preference"]["reference"] == str(reference_path.resolve())


def test_preference_and_pairs_must_come_together(tmp_path: Path, prepared: Path, pair_shards: Path) -> None:
    with pytest.raises(ValueError, match="reference"):
        MeshWeaverModule(preference=PreferenceConfig())
    module = MeshWeaverModule(ModelConfig.preset("tiny", partition=PARTITION, cond_tokens=4))
    data = MeshDataModule(train=str(pair_shards), pairs=True, num_workers=0)
    data.setup("fit")
    with pytest.raises(ValueError, match="data.pairs"):
        module.training_step(next(iter(data.train_dataloader())), 0)


def test_record_tables_written_before_the_pair_field_are_still_read(prepared: Path, monkeypatch) -> None:
    """A ``.records.json`` of today's version without ``rejected.npy`` (written before pairs
    existed) is read, not rescanned, with that member absent."""
    import mwl.schema as schema

    shard = next(prepared.glob("train-*.tar"))
    table_path = schema.records_path(shard)
    data = json.loads(table_path.read_text())
    assert data["fields"] == list(schema.ARRAY_FIELDS)
    old = dict(data, fields=data["fields"][:-1])
    old["offsets"] = [row[:-1] for row in data["offsets"]]
    old["sizes"] = [row[:-1] for row in data["sizes"]]
    old["crc32"] = [row[:-1] for row in data["crc32"]]
    table_path.write_text(json.dumps(old))
    monkeypatch.setattr(schema, "scan_shard", lambda path: pytest.fail("rescanned"))
    try:
        table = schema.shard_table(shard)
    finally:
        table_path.write_text(json.dumps(data))
    assert table.offsets.shape[1] == len(schema.ARRAY_FIELDS)
    assert (table.offsets[:, -1] == -1).all() and (table.sizes[:, -1] == -1).all()
    assert (table.crc32[:, -1] == -1).all()
    assert np.array_equal(table.offsets[:, :-1], np.asarray(data["offsets"])[:, :-1])
    assert np.array_equal(table.crc32[:, :-1], np.asarray(data["crc32"])[:, :-1])


def _members(shard: Path) -> dict[str, dict[str, bytes]]:
    from mwl.schema import split_member

    members: dict[str, dict[str, bytes]] = {}
    with tarfile.open(shard) as tar:
        for member in tar:
            key, field = split_member(member.name)
            members.setdefault(key, {})[field] = tar.extractfile(member).read()
    return members


def test_pairs_of_the_real_sequence_reuse_the_samples_of_another_run(
    prepared: Path, pair_shards: Path, tmp_path: Path
) -> None:
    """``--chosen record --samples DIR``: each record's own sequence chosen against its worst
    sample, from the samples another run left in DIR (nothing is sampled again)."""
    from data_tools.cli import main as mwl_data

    out = tmp_path / "real"
    argv = ["pairs", str(prepared), str(out), "--checkpoint", "none.ckpt", "--candidates", "2", "--quiet"]
    argv += ["--chosen", "record", "--samples", str(pair_shards / "samples")]
    # every sample is there, so the real sampling step runs nothing (it would fail: no checkpoint)
    assert mwl_data(argv) == 0
    originals = {r.key: r for r in pairs_tool.read_records(prepared)}
    members = _members(out / "train-000000.tar")
    assert len(members) == 4
    for fields in members.values():
        meta = json.loads(fields["meta.json"])
        stored = np.load(io.BytesIO(originals[meta["key"]].arrays["tokens.npy"]))
        assert np.array_equal(np.load(io.BytesIO(fields["tokens.npy"])), stored)
        assert np.array_equal(np.load(io.BytesIO(fields["rejected.npy"])), _broken(stored))
        assert meta["chosen"]["candidate"] == "record" and meta["rejected"]["candidate"] == 0
    assert json.loads((out / "stats.json").read_text())["chosen"] == "record"
