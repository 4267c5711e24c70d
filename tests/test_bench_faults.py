"""The fault benchmark's machinery (benchmarks/bench_faults.py) on one trial of two cheap faults:
a kill -9 of ``mwl-data prepare`` at a random moment with its re-run, and a damaged shard, whose
checker must see a changed sample reach the training loader."""

from __future__ import annotations

import random
from pathlib import Path

import pytest

from benchmarks import bench_faults
from benchmarks.bench_faults import Bench, Run, draw_moment


def test_a_moment_is_drawn_inside_the_working_part_of_a_run():
    baseline = Run(0, 10.0, "", changes=[(4.0, 1), (5.0, 2), (7.0, 3)])
    rng = random.Random(0)
    for _ in range(200):
        progress, delay = draw_moment(baseline, rng)
        if progress == 0:  # before the first rise: seconds from the start, at most one interval early
            assert 2.0 <= delay <= 4.0
        else:  # after rise ``progress``, within the interval that follows it
            start = dict((v, t) for t, v in baseline.changes)[progress]
            assert 0 <= delay and start + delay <= 7.0


@pytest.mark.slow
def test_one_trial_of_a_killed_prepare_and_of_damaged_shards(tmp_path: Path, monkeypatch):
    monkeypatch.setattr(bench_faults, "CORPUS", {"count": 10, "seed": 5})
    bench = Bench(tmp_path, trials=1, seed=3)
    row, trials = bench_faults.run_fault(bench, "prepare_kill9")
    assert (row["fault"], row["trials"], row["survived"], row["lost"]) == ("prepare_kill9", 1, 1, 0), trials
    (trial,) = trials
    assert trial["identical"] and trial["rerun_code"] == 0 and not trial["leftovers"]
    assert trial["killed_after_s"] > 0 and "killed at sources done" in row["note"]

    def flip_a_token(shard: Path, rng: random.Random) -> str:
        import json

        from mwl.schema import ARRAY_FIELDS

        table = json.loads(shard.with_name(shard.name + ".records.json").read_text())
        field = ARRAY_FIELDS.index("tokens.npy")
        offset, size = table["offsets"][0][field], table["sizes"][0][field]
        data = bytearray(shard.read_bytes())
        data[offset + size - 1] ^= 0x40  # the last token of the first record, past the .npy header
        shard.write_bytes(bytes(data))
        return "a token of the first record"

    flipped = bench_faults._shard_trial(bench, "token", 0, random.Random(0), flip_a_token)
    assert flipped.facts["verify_named_it"]
    # read by offset, the changed token fails its CRC-32: the loader names it, and delivers no wrong data
    assert flipped.facts["loader_warned_or_stopped"] and flipped.facts["samples_wrong"] == 0
    assert flipped.survived and not flipped.lost
