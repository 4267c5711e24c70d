"""MeshDataModule: shard discovery, token-budget batching, DDP-equal batch counts, resumable order."""

from __future__ import annotations

import io
import json
import re
import tarfile
from pathlib import Path

import numpy as np
import pytest
import torch
import webdataset as wds

from mwl.batch import PAD, MeshBatch
from mwl.data import MeshDataModule, ShardBatches, ShardIndex, deal_batches, pack_batches, resolve_shards
from mwl.model import ModelConfig
from mwl.model.memory import BatchCost
from mwl.schema import FIELDS
from mwl.tokenizer import MeshTokenizer

TOKENIZER = {
    "scheme": "meshweaver",
    "partition": [16, 8],
    "resolution": 128,
    "center_vocab": False,
    "version": 1,
}


def write_random_shards(
    root: Path, counts: dict[str, list[int]], seed: int = 0, tokenizer: dict = TOKENIZER
) -> Path:
    """Shards in the docs/data.md layout with random arrays (lengths 3..40), stats.json and index.json."""
    rng = np.random.default_rng(seed)
    root.mkdir(parents=True, exist_ok=True)
    index: dict[str, dict[str, int]] = {}
    for split, per_shard in counts.items():
        index[split] = {}
        for shard, count in enumerate(per_shard):
            name = f"{split}-{shard:06d}.tar"
            with wds.TarWriter(str(root / name)) as writer:
                for i in range(count):
                    length = int(rng.integers(3, 40))
                    voxels = np.unique(rng.integers(0, 128, (int(rng.integers(5, 30)), 3)), axis=0)
                    writer.write(
                        {
                            "__key__": f"{split}{shard}_{i:04d}",
                            "tokens.npy": rng.integers(0, 64, (length, 2)).astype(np.int16),
                            "voxels.npy": voxels.astype(np.int16),
                            "points.npy": rng.uniform(-0.5, 0.5, (64, 6)).astype(np.float16),
                            "meta.json": {"faces": length, "tokenizer": tokenizer},
                        }
                    )
            index[split][name] = count
    (root / "stats.json").write_text(json.dumps({"tokenizer": tokenizer}))
    (root / "index.json").write_text(json.dumps(index))
    return root


def small_meshes(count: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """Small closed meshes (12-130 faces) in the normalised cube: primitives with random proportions."""
    import trimesh

    from mwl.geometry import normalize

    rng = np.random.default_rng(seed)
    makers = [
        lambda: trimesh.creation.icosphere(1),
        lambda: trimesh.creation.cylinder(0.3, 1.0, sections=int(rng.integers(6, 16))),
        lambda: trimesh.creation.cone(0.4, 1.0, sections=int(rng.integers(6, 16))),
        lambda: trimesh.creation.box(rng.uniform(0.3, 1.0, 3)),
        lambda: trimesh.creation.annulus(0.2, 0.5, 0.3, sections=int(rng.integers(6, 14))),
    ]
    meshes = []
    for i in range(count):
        mesh = makers[i % len(makers)]()
        vertices = mesh.vertices * rng.uniform(0.6, 1.0, 3)
        meshes.append((normalize(vertices, mesh.faces)[0], np.asarray(mesh.faces)))
    return meshes


def write_mesh_shards(
    root: Path,
    splits: dict[str, list[list[tuple[np.ndarray, np.ndarray]]]],
    partition: tuple[int, ...] = (4, 8),
    n_points: int = 256,
) -> Path:
    """Real prepared samples (``mwl.preprocess.prepare_sample``) of normalised meshes, one list per shard."""
    from mwl.preprocess import prepare_sample
    from mwl.tokenizer import MeshTokenizer

    tokenizer = MeshTokenizer(partition=partition)
    rng = np.random.default_rng(0)
    root.mkdir(parents=True, exist_ok=True)
    index: dict[str, dict[str, int]] = {}
    for split, shards in splits.items():
        index[split] = {}
        for number, meshes in enumerate(shards):
            name = f"{split}-{number:06d}.tar"
            with wds.TarWriter(str(root / name)) as writer:
                for i, (vertices, faces) in enumerate(meshes):
                    sample = prepare_sample(vertices, faces, tokenizer, n_points, rng)
                    meta = {"faces": len(sample["faces"]), "tokenizer": tokenizer.config()}
                    writer.write(
                        {
                            "__key__": f"{split}{number}_{i:04d}",
                            "tokens.npy": sample["tokens"],
                            "voxels.npy": sample["voxels"],
                            "points.npy": sample["points"],
                            "meta.json": meta,
                        }
                    )
            index[split][name] = len(meshes)
    (root / "stats.json").write_text(json.dumps({"tokenizer": tokenizer.config()}))
    (root / "index.json").write_text(json.dumps(index))
    return root


@pytest.fixture
def shards(tmp_path: Path) -> Path:
    return write_random_shards(tmp_path / "shards", {"train": [7, 2, 4], "val": [3]})


def keys_of(dataset: ShardBatches, epoch: int) -> list[list[str]]:
    return [list(dataset.index.keys[rows]) for rows in dataset.rank_batches(epoch)]


def test_pack_batches_respects_budget_and_covers_every_sample_once() -> None:
    lengths = np.random.default_rng(1).integers(1, 100, 500)
    batches = pack_batches(
        lengths, max_tokens=300, max_batch_size=6, bucket_size=64, shuffle=True, seed=3, epoch=0
    )
    rows = np.concatenate(batches)
    assert np.array_equal(np.sort(rows), np.arange(500))
    for batch in batches:
        assert 1 <= len(batch) <= 6
        assert len(batch) * lengths[batch].max() <= 300 or len(batch) == 1
    # sorting inside buckets keeps padding small: most rows carry a target
    padded = sum(len(b) * lengths[b].max() for b in batches)
    assert lengths.sum() / padded > 0.8


def test_pack_batches_is_seeded_and_epoch_dependent() -> None:
    lengths = np.random.default_rng(2).integers(1, 50, 200)
    plan = dict(max_tokens=200, max_batch_size=8, bucket_size=32, shuffle=True, seed=5)
    first = pack_batches(lengths, epoch=0, **plan)
    again = pack_batches(lengths, epoch=0, **plan)
    other = pack_batches(lengths, epoch=1, **plan)
    assert all(np.array_equal(a, b) for a, b in zip(first, again, strict=True))
    assert [list(b) for b in first] != [list(b) for b in other]


def test_oversized_sample_gets_its_own_batch() -> None:
    lengths = np.array([5, 500, 5, 5])
    batches = pack_batches(
        lengths, max_tokens=20, max_batch_size=4, bucket_size=4, shuffle=False, seed=0, epoch=0
    )
    assert [sorted(b.tolist()) for b in batches] == [[0, 2, 3], [1]]


def test_pack_batches_under_a_memory_budget() -> None:
    rng = np.random.default_rng(4)
    lengths, voxels = rng.integers(100, 3000, 300), rng.integers(1000, 40000, 300)
    cost = BatchCost(ModelConfig.preset("tiny"), "fp32", points=256)
    budget = cost.bytes([(1500, 20000)] * 3)
    plan = dict(max_tokens=10**6, max_batch_size=16, bucket_size=64, shuffle=True, seed=1, epoch=0)
    batches = pack_batches(lengths, voxels=voxels, cost=cost, max_bytes=budget, **plan)
    assert np.array_equal(np.sort(np.concatenate(batches)), np.arange(300))
    costs = [cost.bytes(zip(lengths[b], voxels[b], strict=True)) for b in batches]
    assert all(c <= budget or len(b) == 1 for c, b in zip(costs, batches, strict=True))
    assert max(len(b) for b in batches) > 1  # the budget packs, it does not just split
    tokens_only = pack_batches(lengths, **plan)
    assert len(batches) > len(tokens_only)  # the memory budget is the binding one here
    again = pack_batches(lengths, voxels=voxels, cost=cost, max_bytes=budget, **plan)
    assert all(np.array_equal(a, b) for a, b in zip(batches, again, strict=True))  # same on every rank
    with pytest.raises(ValueError, match="voxel counts"):
        pack_batches(lengths, cost=cost, max_bytes=budget, **plan)


def test_memory_budget_keeps_ranks_equal_and_logs_the_costliest_batch(tmp_path: Path, caplog) -> None:
    root = write_random_shards(tmp_path / "uneven", {"train": [9, 5], "val": [1]})
    cost = BatchCost(ModelConfig.preset("tiny"), "fp32", points=64)
    with pytest.raises(ValueError, match="max_memory_gb needs the model"):
        data = MeshDataModule(root, max_memory_gb=1.0, num_workers=0)
        data.setup("fit")
        data.batches("train")
    single = max(cost.bytes([(40, 30)]), cost.bytes([(3, 30)]))
    datasets = []
    for rank in range(2):
        data = MeshDataModule(
            root,
            max_tokens=400,
            max_batch_size=8,
            max_memory_gb=1.2 * single / 2**30,
            num_points=64,
            num_workers=0,
        )
        data.attach(cost.config, cost=BatchCost)
        data.setup("fit")
        with caplog.at_level("INFO"):
            dataset = data.batches("train")
        dataset.world_size, dataset.rank = 2, rank
        dataset.per_rank = -(-len(dataset.plan(0)) // 2)
        datasets.append(dataset)
    assert "is predicted to take" in caplog.text
    index = datasets[0].index
    for epoch in range(3):
        shares = [d.rank_batches(epoch) for d in datasets]
        assert len(shares[0]) == len(shares[1]) == len(datasets[0])
        for batch in shares[0] + shares[1]:
            assert (
                len(batch) == 1
                or cost.bytes(zip(index.lengths[batch], index.voxels[batch], strict=True)) <= 1.2 * single
            )
    assert max(len(b) for b in datasets[0].plan(0)) < 8  # the token budget alone would allow more


def test_memory_cli_reports_the_costliest_batch_of_the_shards(shards: Path, capsys) -> None:
    from data_tools.cli import main as mwl_data

    argv = ["memory", str(shards), "--preset", "tiny", "--precision", "fp32", "--max-memory-gb", "0.2"]
    assert mwl_data(argv) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("13 samples in ") and "the costliest" in out[0]
    index = ShardIndex.build(resolve_shards(shards, "train"))
    cost = BatchCost(ModelConfig.preset("tiny"), "fp32")
    plan = pack_batches(
        index.lengths,
        **dict(max_tokens=8192, max_batch_size=4, bucket_size=1024, shuffle=False, seed=0, epoch=0),
        voxels=index.voxels,
        cost=cost,
        max_bytes=0.2 * 2**30,
    )
    costs = [cost.bytes(zip(index.lengths[b], index.voxels[b], strict=True)) for b in plan]
    worst = plan[int(np.argmax(costs))]
    assert out[1].strip().startswith(f"rows {index.lengths[worst].tolist()}")
    assert float(out[-1].removeprefix("peak_gib=")) == pytest.approx(max(costs) / 2**30, abs=0.01)


@pytest.mark.parametrize("n_batches, world_size", [(7, 2), (1, 2), (10, 3), (4, 4)])
def test_deal_batches_gives_every_rank_the_same_count(n_batches: int, world_size: int) -> None:
    batches = [np.array([i]) for i in range(n_batches)]
    per_rank = -(-n_batches // world_size)
    shares = [deal_batches(batches, world_size, rank, per_rank) for rank in range(world_size)]
    assert {len(s) for s in shares} == {per_rank}
    dealt = {int(b[0]) for share in shares for b in share}
    assert dealt == set(range(n_batches))


def test_resolve_shards_by_directory_pattern_and_list(shards: Path) -> None:
    by_dir = resolve_shards(shards, "train")
    assert [p.name for p in by_dir] == ["train-000000.tar", "train-000001.tar", "train-000002.tar"]
    by_pattern = resolve_shards(str(shards / "train-{000000..000002}.tar"), "train")
    assert by_pattern == by_dir
    assert resolve_shards([str(shards / "val-000000.tar")], "val") == [shards / "val-000000.tar"]
    with pytest.raises(ValueError, match="train-000009.tar"):
        resolve_shards(str(shards / "train-{000008..000009}.tar"), "train")


def test_index_reads_lengths_without_payloads(shards: Path) -> None:
    index = ShardIndex.build(resolve_shards(shards, "train"))
    assert len(index) == 13
    with open(index.paths[0], "rb") as handle:
        handle.seek(index.offsets[0, 0])
        tokens = np.load(io.BytesIO(handle.read(index.sizes[0, 0])), allow_pickle=False)
    assert index.lengths[0] == len(tokens)
    shorter = ShardIndex.build(resolve_shards(shards, "train"), max_length=20)
    assert 0 < len(shorter) < 13 and (shorter.lengths <= 20).all()


def test_record_tables_spare_the_tar_scan_and_stale_ones_are_ignored(tmp_path: Path, monkeypatch) -> None:
    import tarfile

    from mwl.io import write_json
    from mwl.schema import read_records, records_json, records_path, scan_shard

    root = write_random_shards(tmp_path / "s", {"train": [5, 4]})
    shards = resolve_shards(root, "train")
    scanned = ShardIndex.build(shards)
    for shard in shards:
        write_json(records_path(shard), records_json(scan_shard(shard), shard))

    def no_tar(*args, **kwargs):
        raise AssertionError("a tar was opened although its record table is valid")

    monkeypatch.setattr(tarfile, "open", no_tar)
    tabled = ShardIndex.build(shards)
    for field in ("shard", "offsets", "sizes", "lengths", "keys"):
        assert np.array_equal(getattr(tabled, field), getattr(scanned, field)), field
    monkeypatch.undo()
    with open(shards[1], "ab") as handle:  # the shard changed after its table was written
        handle.write(b"\0" * 1024)
    assert read_records(shards[1]) is None
    assert np.array_equal(ShardIndex.build(shards).keys, scanned.keys)


def test_a_flipped_bit_is_named_and_its_sample_left_out_of_the_batch(tmp_path: Path) -> None:
    import warnings

    from mwl.io import write_json
    from mwl.schema import ARRAY_FIELDS, DamagedRecord, records_json, records_path, scan_shard

    root = write_random_shards(tmp_path / "s", {"train": [4]})
    shard = root / "train-000000.tar"
    write_json(records_path(shard), records_json(scan_shard(shard), shard))
    index = ShardIndex.build([shard])
    assert (index.crc32[:, : len(ARRAY_FIELDS) - 3] >= 0).all()  # tokens, voxels and points of every record
    data = ShardBatches(
        index, max_tokens=10**6, max_batch_size=4, bucket_size=4, shuffle=False, seed=0, num_points=None
    )
    intact = [data.load(row, 0) for row in range(4)]
    spot = int(index.offsets[2, 2]) + int(index.sizes[2, 2]) - 3  # inside record 2's points payload
    damaged = bytearray(shard.read_bytes())
    damaged[spot] ^= 0x10
    shard.write_bytes(bytes(damaged))  # same size: the record table still matches the shard
    data = ShardBatches(
        ShardIndex.build([shard]), max_tokens=10**6, max_batch_size=4, bucket_size=4, shuffle=False, seed=0,
        num_points=None,
    )  # fmt: skip
    with pytest.raises(
        DamagedRecord, match=rf"train-000000.tar:{index.keys[2]}.points.npy: its bytes differ"
    ):
        data.load(2, 0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        (batch,) = list(data)
    assert batch.tokens.shape[0] == 3  # the damaged record left out, the batch kept
    assert any(
        f"{index.keys[2]}.points.npy" in str(w.message) and "left out" in str(w.message) for w in caught
    )
    assert all(np.array_equal(data.load(row, 0)["points"], intact[row]["points"]) for row in (0, 1, 3))
    lone = ShardBatches(
        ShardIndex.build([shard]).subset(np.array([2])), max_tokens=10**6, max_batch_size=1, bucket_size=1,
        shuffle=False, seed=0, num_points=None,
    )  # fmt: skip
    with pytest.raises(DamagedRecord, match="every sample of a batch is damaged"), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        list(lone)
    records_path(shard).unlink()  # no table: scanned, read unchecked (as shards of another tool)
    assert (ShardIndex.build([shard]).crc32 == -1).all()


class _RangeHandler:
    """An http.server handler that serves a folder with HTTP range requests (what fsspec uses)."""

    @staticmethod
    def make(folder: Path):
        import http.server

        class Handler(http.server.SimpleHTTPRequestHandler):
            def __init__(self, *args, **kwargs):
                super().__init__(*args, directory=str(folder), **kwargs)

            def log_message(self, *args):  # quiet
                pass

            def send_head(self):
                path = Path(self.translate_path(self.path))
                if not path.is_file():
                    self.send_error(404)
                    return None
                data = path.read_bytes()
                header = self.headers.get("Range")
                start, end = 0, len(data) - 1
                if header and header.startswith("bytes="):
                    first, _, last = header[6:].partition("-")
                    start = int(first) if first else len(data) - int(last)
                    end = min(int(last), len(data) - 1) if first and last else len(data) - 1
                    self.send_response(206)
                    self.send_header("Content-Range", f"bytes {start}-{end}/{len(data)}")
                else:
                    self.send_response(200)
                self.send_header("Accept-Ranges", "bytes")
                self.send_header("Content-Length", str(end - start + 1))
                self.end_headers()
                import io

                return io.BytesIO(data[start : end + 1])

        return Handler


def test_shards_over_http_match_the_local_ones_and_pipe_is_refused(tmp_path: Path) -> None:
    import http.server
    import threading

    from mwl.io import write_json
    from mwl.schema import records_json, records_path, scan_shard

    root = write_random_shards(tmp_path / "s", {"train": [5, 4], "val": [3]})
    for shard in root.glob("*.tar"):
        write_json(records_path(shard), records_json(scan_shard(shard), shard))
    (root / "train-000001.tar.records.json").unlink()  # one shard without its table: scanned remotely
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _RangeHandler.make(root))
    threading.Thread(target=server.serve_forever, daemon=True).start()
    url = f"http://127.0.0.1:{server.server_address[1]}"
    try:
        remote = MeshDataModule(url, max_tokens=100, max_batch_size=3, num_points=32, num_workers=0)
        local = MeshDataModule(str(root), max_tokens=100, max_batch_size=3, num_points=32, num_workers=0)
        for data in (remote, local):
            data.setup("fit")
        assert [str(p) for p in resolve_shards(url, "train")] == [f"{url}/train-00000{i}.tar" for i in (0, 1)]
        for split in ("train", "val"):
            ours, theirs = list(remote.batches(split)), list(local.batches(split))
            assert len(ours) == len(theirs) > 0
            for a, b in zip(ours, theirs, strict=True):
                assert torch.equal(a.tokens, b.tokens) and torch.equal(a.points, b.points)
        pattern = f"{url}/train-{{000000..000001}}.tar"
        assert np.array_equal(
            ShardIndex.build(resolve_shards(pattern, "train")).lengths, local.index("train").lengths
        )
    finally:
        server.shutdown()
    with pytest.raises(ValueError, match="pipe: streams cannot be read by byte offset"):
        resolve_shards("pipe:cat train-000000.tar", "train")


def test_truncated_shard_keeps_its_complete_samples_and_compressed_is_refused(tmp_path: Path) -> None:
    import gzip
    import warnings

    root = write_random_shards(tmp_path / "s", {"train": [6]})
    shard = root / "train-000000.tar"
    whole = ShardIndex.build([shard])
    data = shard.read_bytes()
    cut = int(whole.offsets[3, 1]) + 10  # inside sample 3's voxels
    shard.write_bytes(data[:cut])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        damaged = ShardIndex.build([shard])
    assert list(damaged.keys) == list(whole.keys[:3])
    message = " ".join(str(w.message) for w in caught)
    assert str(shard) in message and f"of {cut}" in message and "3 complete samples" in message
    shard.write_bytes(gzip.compress(data))
    with pytest.raises(ValueError, match="train-000000.tar: a gzip-compressed shard"):
        ShardIndex.build([shard])


@pytest.mark.parametrize("max_tokens", [100, 30])  # 30: shorter than some samples (3..39 rows)
def test_batches_are_padded_mesh_batches(shards: Path, max_tokens: int) -> None:
    """Every batch, single-sample ones included, is a padded ``MeshBatch`` within the budget;
    only a sample longer than the budget exceeds it, alone in its batch."""
    data = MeshDataModule(shards, max_tokens=max_tokens, max_batch_size=3, num_points=32, num_workers=0)
    data.setup("fit")
    dataset = data.batches("train")
    total = alone_over_budget = 0
    for batch in dataset:
        assert isinstance(batch, MeshBatch)
        B, T, n_levels = batch.tokens.shape
        assert n_levels == 2 and 1 <= B <= 3
        assert B * T <= max_tokens or B == 1
        alone_over_budget += B * T > max_tokens
        assert int(batch.lengths.max()) == T
        for i, length in enumerate(batch.lengths.tolist()):
            assert (batch.tokens[i, :length] >= 0).all() and (batch.tokens[i, length:] == PAD).all()
        assert batch.points.shape == (B, 32, 6) and batch.points.dtype == torch.float32
        assert set(batch.voxel_coords[:, 0].tolist()) == set(range(B))
        total += B
    assert total == 13
    assert (alone_over_budget > 0) == (max_tokens == 30)


@pytest.mark.parametrize("worker_start", ["forkserver", "spawn", "fork"])
def test_workers_keep_the_plan_order(shards: Path, worker_start: str) -> None:
    """Every start method gives the batches of the main process, in order, in every epoch (the
    forkserver's and spawn's workers get the epoch's dataset pickled, fork's inherit it)."""

    def epochs(num_workers: int) -> list[list[list[int]]]:
        data = MeshDataModule(
            shards,
            max_tokens=60,
            max_batch_size=2,
            num_points=16,
            num_workers=num_workers,
            worker_start=worker_start,
        )
        data.setup("fit")
        loader = data.train_dataloader()
        seen = []
        for epoch in range(2):
            loader._position = lambda epoch=epoch: (epoch, 0)  # (epoch, skip), as the trainer's epoch sets it
            seen.append([batch.tokens.flatten().tolist() for batch in loader])
        return seen

    alone = epochs(0)
    assert alone[0] != alone[1]  # the epochs differ, so each must reach the workers
    assert epochs(2) == alone


def test_worker_start_is_checked() -> None:
    assert MeshDataModule().worker_start == "forkserver"
    with pytest.raises(ValueError, match="worker_start must be one of"):
        MeshDataModule(worker_start="thread")


def test_ddp_ranks_get_equal_batches_with_uneven_shards(tmp_path: Path) -> None:
    root = write_random_shards(tmp_path / "uneven", {"train": [9, 1], "val": [1]})
    datasets = []
    for rank in range(2):
        data = MeshDataModule(root, max_tokens=80, max_batch_size=2, num_workers=0)
        data.setup("fit")
        dataset = data.batches("train")
        dataset.world_size, dataset.rank = 2, rank
        dataset.per_rank = -(-len(dataset.plan(0)) // 2)
        datasets.append(dataset)
    for epoch in range(3):
        shares = [keys_of(d, epoch) for d in datasets]
        assert len(shares[0]) == len(shares[1]) == len(datasets[0])
        seen = {key for share in shares for batch in share for key in batch}
        assert len(seen) >= 9  # cycling/truncating to the fixed count keeps nearly every sample
    # a single validation sample is still served to both ranks (no rank waits on another)
    val = MeshDataModule(root, num_workers=0)
    val.setup("validate")
    val_set = val.batches("val")
    assert len(val_set) == 1 and len(deal_batches(val_set.plan(0), 2, 1, 1)) == 1


def test_refuses_shards_of_another_tokenizer(tmp_path: Path) -> None:
    other = dict(TOKENIZER, partition=[8, 16])
    root = write_random_shards(tmp_path / "other", {"train": [2], "val": [1]}, tokenizer=other)
    data = MeshDataModule(root, num_workers=0)
    data.attach(ModelConfig.preset("tiny", partition=tuple(TOKENIZER["partition"])))
    with pytest.raises(ValueError) as error:
        data.setup("fit")
    assert "[8, 16]" in str(error.value) and "[16, 8]" in str(error.value)


@pytest.mark.parametrize("field", ["tokens.npy", "voxels.npy"])
def test_pickled_arrays_are_refused(tmp_path: Path, field: str) -> None:
    buffer = io.BytesIO()
    np.save(buffer, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    sample = {
        "__key__": "x",
        "tokens.npy": np.zeros((3, 2), np.int16),
        "voxels.npy": np.zeros((1, 3), np.int16),
        "points.npy": np.zeros((4, 6), np.float16),
    }
    sample[field] = buffer.getvalue()
    root = tmp_path / "evil"
    root.mkdir()
    with wds.TarWriter(str(root / "train-000000.tar")) as writer:
        writer.write(sample)
    data = MeshDataModule(str(root), num_workers=0, num_points=None)
    with pytest.raises(ValueError, match=re.escape(f"x.{field}") + ".*(object|pickle)"):
        data.setup("fit")
        next(iter(data.batches("train")))


def test_resume_position_continues_the_interrupted_epoch(shards: Path) -> None:
    data = MeshDataModule(shards, max_tokens=60, max_batch_size=2, num_workers=0)
    data.setup("fit")
    data.train_dataloader()
    n = len(data._train_batches)
    data.load_state_dict({"epoch": 2, "batches": 3, "world_size": 1, "seed": 0})
    assert data._train_position() == (2, 3)
    assert data._train_position() == (0, 0)  # consumed: later epochs follow the trainer
    data.load_state_dict({"epoch": 2, "batches": n, "world_size": 1, "seed": 0})
    assert data._train_position() == (3, 0)
    dataset = data._train_batches
    dataset.epoch, dataset.skip = 1, 2
    assert [b.lengths.tolist() for b in dataset] == [
        [int(dataset.index.lengths[r]) for r in rows] for rows in dataset.rank_batches(1)[2:]
    ]


def _prepared_with_meshes(tmp_path: Path, store_mesh: bool) -> Path:
    import trimesh

    from data_tools.cli import main as mwl_data

    sources = tmp_path / "sources"
    sources.mkdir(exist_ok=True)
    for i, (vertices, faces) in enumerate(small_meshes(6, seed=3)):
        trimesh.Trimesh(vertices, faces, process=False).export(sources / f"m{i}.obj")
    out = tmp_path / ("with_mesh" if store_mesh else "without_mesh")
    argv = ["prepare", str(sources), str(out), "--tokenizer-partition", "4,8", "--points", "128"]
    argv += ["--val-fraction", "0", "--min-faces", "4", "--quiet", "--workers", "0"]
    assert mwl_data(argv + (["--store-mesh"] if store_mesh else [])) == 0
    return out


def _epoch(module: MeshDataModule, epoch: int) -> list[MeshBatch]:
    batches = module.batches("train")
    batches.epoch = epoch
    return list(batches)


def test_online_augmentation_is_deterministic_per_epoch_and_keeps_the_plan(tmp_path):
    shards = _prepared_with_meshes(tmp_path, store_mesh=True)
    stored = MeshDataModule(
        train=str(shards), max_tokens=4096, max_batch_size=2, num_points=64, num_workers=0
    )
    online = MeshDataModule(
        train=str(shards), max_tokens=4096, max_batch_size=2, num_points=64, num_workers=0,
        augment_rotation="up", augment_scale=(0.7, 1.3),
    )  # fmt: skip
    plain, first, again = _epoch(stored, 0), _epoch(online, 0), _epoch(online, 0)
    assert len(first) == len(plain) == len(_epoch(online, 1))  # the same plan: equal steps on every rank
    for a, b in zip(first, again, strict=True):  # same (seed, epoch, record): the same samples
        assert torch.equal(a.tokens, b.tokens) and torch.equal(a.points, b.points)
        assert torch.equal(a.voxel_coords, b.voxel_coords)
    records, stored_records = online.batches("train"), stored.batches("train")
    for row in range(len(records.index)):
        epoch0, epoch1 = records.load(row, 0), records.load(row, 1)
        assert not np.array_equal(epoch0["points"], epoch1["points"])  # a new draw every epoch
        assert not np.array_equal(epoch0["points"], stored_records.load(row, 0)["points"])
    tokenizer = MeshTokenizer((4, 8))
    for batch in first:  # each augmented sample is a valid encoded mesh on its own voxels
        for i in range(batch.batch_size):
            tokens = batch.tokens[i, : batch.lengths[i]].numpy()
            cells, faces = tokenizer.decode(tokens)
            assert len(faces) > 0
            voxels = {tuple(v) for v in batch.voxel_coords[batch.voxel_coords[:, 0] == i, 1:].tolist()}
            assert all(tuple(c) in voxels for c in cells.tolist())
            assert np.abs(batch.points[i, :, :3].numpy()).max() <= 0.5 + 1e-3


def test_online_augmentation_needs_stored_meshes_and_plain_shards_have_none(tmp_path):
    shards = _prepared_with_meshes(tmp_path, store_mesh=False)
    with tarfile.open(next(shards.glob("train-*.tar"))) as tar:
        assert not any("mesh_" in name for name in tar.getnames())
    online = MeshDataModule(train=str(shards), num_workers=0, augment_rotation="so3")
    with pytest.raises(ValueError, match="--store-mesh"):
        online.batches("train")
    with pytest.raises(ValueError, match="augment_rotation"):
        MeshDataModule(train=str(shards), augment_rotation="sideways")


def _stream(shards, rank: int = 0, world_size: int = 2, **overrides):
    from mwl.data.streaming import StreamBatches

    args = dict(
        batches=7, max_tokens=100, max_batch_size=3, bucket_size=8, shuffle=True, seed=0, num_points=32
    )
    return StreamBatches(shards, world_size=world_size, rank=rank, **{**args, **overrides})


def _stored_tokens(root: Path) -> set[bytes]:
    index = ShardIndex.build(resolve_shards(root, "train"))
    dataset = ShardBatches(
        index, max_tokens=10**6, max_batch_size=1, bucket_size=1, shuffle=False, seed=0, num_points=None
    )
    return {dataset.load(row, 0)["tokens"].astype(np.int64).tobytes() for row in range(len(index))}


def _samples_of(batch: MeshBatch) -> list[bytes]:
    return [batch.tokens[i, : batch.lengths[i]].numpy().tobytes() for i in range(batch.batch_size)]


def test_streaming_gives_every_rank_the_same_batch_count_within_the_budget(tmp_path: Path) -> None:
    from mwl.data.streaming import stream_locations

    root = write_random_shards(tmp_path / "s", {"train": [9, 2, 5]})
    piped = stream_locations(f"pipe:cat {root}/train-{{000000..000002}}.tar")
    assert piped == [f"pipe:cat {root}/train-00000{i}.tar" for i in range(3)]
    stored = _stored_tokens(root)
    seen: set[bytes] = set()
    for rank in range(2):
        batches = list(_stream(piped, rank))
        assert len(batches) == 7  # uneven shards, the same count on each rank
        for batch in batches:
            assert batch.batch_size <= 3 and (batch.batch_size == 1 or batch.num_tokens() <= 100)
            assert set(_samples_of(batch)) <= stored
            seen |= set(_samples_of(batch))
        local = list(_stream(stream_locations(str(root)), rank))  # the same stream from the paths
        assert [b.tokens.tolist() for b in local] == [b.tokens.tolist() for b in batches]
    assert len(seen) == len(stored)  # 7 batches of up to 3 per rank: every record is reached
    resumed = _stream(piped, 0)
    resumed.skip = 4
    assert [b.tokens.tolist() for b in resumed] == [b.tokens.tolist() for b in list(_stream(piped, 0))[4:]]
    # more readers than shards: each reader takes every 4th record of every shard
    assert all(len(list(_stream(piped, rank, world_size=4))) == 7 for rank in range(4))


def test_streaming_over_http_and_through_the_datamodule(tmp_path: Path) -> None:
    import http.server
    import threading

    root = write_random_shards(tmp_path / "s", {"train": [6, 4], "val": [3]})
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _RangeHandler.make(root))
    threading.Thread(target=server.serve_forever, daemon=True).start()
    url = f"http://127.0.0.1:{server.server_address[1]}"
    try:
        remote = list(_stream([f"{url}/train-00000{i}.tar" for i in range(2)], 1))
    finally:
        server.shutdown()
    local = list(_stream([str(root / f"train-00000{i}.tar") for i in range(2)], 1))
    assert len(remote) == 7 and [b.tokens.tolist() for b in remote] == [b.tokens.tolist() for b in local]

    spec = f"pipe:cat {root}/train-{{000000..000001}}.tar"
    data = MeshDataModule(spec, stream=True, stream_batches=5, max_tokens=100, num_points=32, num_workers=2)
    data.attach(ModelConfig.preset("tiny", partition=tuple(TOKENIZER["partition"])))
    data.setup("fit")  # no index of the stream; a command names no folder, so no default validation
    loader = data.train_dataloader()
    assert len(loader) == 5 and len(list(loader)) == 5 and data.val_dataloader() == []
    with pytest.raises(ValueError, match="stream_batches"):
        MeshDataModule(spec, stream=True, num_workers=0).train_dataloader()
    other = MeshDataModule(spec, stream=True, stream_batches=2, num_workers=0)
    other.attach(ModelConfig.preset("tiny", partition=(8, 16)))
    with pytest.raises(ValueError, match="tokenized with"):
        list(other.train_dataloader())


def test_streaming_reads_compressed_shards_and_warns_at_a_cut(tmp_path: Path) -> None:
    import gzip

    from mwl.data.streaming import stream_records

    root = write_random_shards(tmp_path / "s", {"train": [6]})
    shard = root / "train-000000.tar"
    whole = [key for key, _ in stream_records(str(shard), FIELDS)]
    packed = tmp_path / "train-000000.tar.gz"
    packed.write_bytes(gzip.compress(shard.read_bytes()))
    assert [key for key, _ in stream_records(str(packed), FIELDS)] == whole
    cut = int(ShardIndex.build([shard]).offsets[3, 1]) + 10  # inside record 3's voxels
    shard.write_bytes(shard.read_bytes()[:cut])
    with pytest.warns(UserWarning, match="train-000000.tar"):
        assert [key for key, _ in stream_records(str(shard), FIELDS)] == whole[:3]
