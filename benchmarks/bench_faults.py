"""Fault benchmark (issue 25): kill -9, a full disk, damaged shards and junk inputs, each injected
several times at random moments, every outcome checked against an uninterrupted run.

``python -m benchmarks.bench_faults --out DIR [--trials 5] [--seed 0] [--only FAULT ...]`` writes
``DIR/faults.json``, one row per fault::

    {"fault": ..., "trials": n, "survived": s, "lost": l, "note": "..."}

``survived`` counts the trials after which the documented recovery (re-run the same command;
``--ckpt_path last`` for training) finished with the outputs of the uninterrupted run and nothing
half-written left behind; ``lost`` counts the trials where finished work was lost or an output
differs from the uninterrupted run (a torn file under its final name included). ``DIR/trials.json``
holds what every trial saw, ``DIR/run.json`` the run's seconds and settings, and a full run
(``--trials`` 5 or more, every fault) also writes ``benchmarks/results/faults.md``. What each
fault does and checks is in ``FAULTS`` below and in docs/faults.md.

Every command runs as the user runs it (``python -m data_tools prepare``, ``python -m mwl fit`` /
``predict``), in its own process group, one torch thread, ``TMPDIR`` a folder of its own (so temp
files a killed process leaves there are seen). A kill lands at a random moment: the uninterrupted
run's timeline of progress (journal lines, checkpoints, outputs) is recorded, a moment is drawn
uniformly over its working part, and the trial waits for the same progress plus the same delay
before ``SIGKILL`` goes to the whole process group (workers, DDP ranks). A full disk is a real
one: a tmpfs of a random size mounted over the output folder (root only; the rows say so where it
could not be mounted), grown back before the re-run.
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from benchmarks import REPO, RESULTS
from benchmarks.common import arguments, heading, table_lines, write_result

REPORT = RESULTS / "faults.md"
THREADS = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
POLL = 0.005  # seconds between looks at a running command's progress
PAGE = 4096
ENOSPC_TEXT = "No space left on device"

# The small job every trial repeats (a few seconds each): synth meshes of 150-600 faces, shards on
# the tiny model's 32^3 grid, 8 training steps of configs/tiny.yaml, 6 predictions of the shipped model.
CORPUS = {"count": 40, "seed": 5}
INPUTS = {"count": 6, "seed": 11}
PREPARE_FLAGS = [
    "--tokenizer-partition", "4,8", "--min-faces", "100", "--max-faces", "800", "--augment", "2",
    "--points", "1024", "--val-fraction", "0.1", "--samples-per-shard", "4", "--workers", "2",
    "--timeout", "120", "--quiet",
]  # fmt: skip
FIT_STEPS = 8
# No subvolume pruning: it draws from torch's RNG, which checkpoints do not hold (tests/test_resume.py).
ARCH = json.dumps({"partition": [4, 8], "cond_tokens": 4, "prune_subvolumes": None})
PREDICT_BATCH = 2
MESH_FORMATS = ("obj", "ply", "stl", "off", "glb", "gltf")


# ----------------------------------------------------------------------------- running commands


def python(*args: str) -> list[str]:
    return [sys.executable, *args]


def child_env(tmpdir: Path) -> dict[str, str]:
    """One torch thread, this checkout first on the path, a TMPDIR of the trial's own, wide logs."""
    tmpdir.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, **THREADS, TMPDIR=str(tmpdir), COLUMNS="400", PYTHONHASHSEED="0")
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH")) if p)
    for name in ("MASTER_ADDR", "MASTER_PORT", "WORLD_SIZE", "RANK", "LOCAL_RANK", "NODE_RANK"):
        env.pop(name, None)
    return env


@dataclass
class Run:
    """One command's run: exit code (None when killed), seconds, log, progress timeline."""

    code: int | None
    seconds: float
    log: str
    changes: list[tuple[float, int]] = field(default_factory=list)  # (seconds, progress) at each rise
    killed_at: float | None = None
    progress_at_kill: int | None = None

    @property
    def traceback(self) -> bool:
        return "Traceback (most recent call last)" in self.log


def _kill_group(pid: int) -> None:
    try:
        os.killpg(pid, signal.SIGKILL)
    except ProcessLookupError:
        pass


def launch(
    command: list[str],
    log: Path,
    env: dict[str, str],
    progress: Callable[[], int] | None = None,
    kill: tuple[int, float] | None = None,
    timeout: float = 600,
) -> Run:
    """Run ``command`` in its own process group, recording ``progress()`` as it rises. With ``kill
    = (k, delay)``, SIGKILL the whole group ``delay`` seconds after progress first reaches ``k``."""
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "wb") as handle:
        process = subprocess.Popen(
            command, cwd=REPO, env=env, stdout=handle, stderr=subprocess.STDOUT, start_new_session=True
        )
    start = time.perf_counter()
    changes: list[tuple[float, int]] = []
    last, reached, killed_at, at_kill = 0, None, None, None
    try:
        while process.poll() is None:
            now = time.perf_counter() - start
            if now > timeout:
                _kill_group(process.pid)
                process.wait()
                raise TimeoutError(f"{' '.join(command)} ran over {timeout:.0f} s (log: {log})")
            if progress is not None:
                value = progress()
                if value > last:
                    changes.append((now, value))
                    last = value
                if kill is not None and reached is None and value >= kill[0]:
                    reached = now
                if reached is not None and now >= reached + kill[1]:
                    _kill_group(process.pid)
                    killed_at, at_kill = now, progress()
                    break
            time.sleep(POLL)
        code = process.wait()
    finally:
        _kill_group(process.pid)  # workers or ranks a dead parent left behind
    return Run(
        None if killed_at is not None else code,
        time.perf_counter() - start,
        log.read_text(errors="replace"),
        changes,
        killed_at,
        at_kill,
    )


def draw_moment(baseline: Run, rng: random.Random) -> tuple[int, float]:
    """A random moment of the uninterrupted run's working part, as (progress reached, delay after it).

    The moment is uniform between one progress interval before the first rise and the last rise;
    it is expressed as progress + delay so that a slower or faster trial is still killed at the
    same point of its work."""
    times = [t for t, _ in baseline.changes]
    if not times:
        return 0, rng.uniform(0, baseline.seconds)
    gaps = [b - a for a, b in zip(times, times[1:], strict=False)] or [times[0] / 2]
    lo, hi = max(0.0, times[0] - max(gaps)), times[-1]
    moment = rng.uniform(lo, hi)
    k, since = 0, moment
    for t, value in baseline.changes:
        if t <= moment:
            k, since = value, moment - t
    return k, since


# ----------------------------------------------------------------------------- files


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def leftovers(*folders: Path) -> list[str]:
    """Files a run left half-written: ``*.tmp`` files anywhere under ``folders`` (atomic writes'
    and unfinished shards' temporaries) and any file at all in a private TMPDIR (``tmp`` folders)."""
    found = []
    for folder in folders:
        if not folder.exists():
            continue
        private = folder.name == "tmp"
        for path in folder.rglob("*"):
            if path.is_file() and (private or path.name.endswith(".tmp")):
                found.append(str(path.relative_to(folder.parent)))
    return sorted(found)


def line_count(path: Path) -> int:
    try:
        with open(path, "rb") as handle:
            return handle.read().count(b"\n")
    except FileNotFoundError:
        return 0


def outputs_of_prepare(out: Path) -> dict[str, str]:
    """sha256 of every file a prepare run leaves in OUT itself (shards, record tables, index.json,
    stats.json, wids indexes); ``.prepare/`` holds the journal and timings, not outputs. Empty
    when OUT is absent."""
    if not out.exists():
        return {}
    return {p.name: sha256(p) for p in sorted(out.iterdir()) if p.is_file() and not p.name.endswith(".tmp")}


VOLATILE = ("seconds", "batch_size", "output")  # a prediction record's wall time, batch, own path


def outputs_of_predict(out: Path) -> dict[str, str]:
    """Every prediction output by name: meshes by sha256, records by their content less the
    wall time, the batch size (a resumed run batches the rest anew; outputs do not depend on it)
    and the output's own path."""
    found = {}
    if not out.exists():
        return found
    for path in sorted(out.iterdir()):
        if not path.is_file() or path.name.startswith("."):
            continue
        if path.suffix == ".json":
            try:
                record = json.loads(path.read_text())
            except ValueError:
                found[path.name] = "unreadable json"
                continue
            for key in VOLATILE:
                record.pop(key, None)
            found[path.name] = hashlib.sha256(json.dumps(record, sort_keys=True).encode()).hexdigest()
        else:
            found[path.name] = sha256(path)
    return found


def pages(folder: Path) -> int:
    """Pages a tmpfs needs to hold every file under ``folder`` (each file rounded up to whole pages)."""
    return sum(-(-p.stat().st_size // PAGE) for p in folder.rglob("*") if p.is_file())


class Tmpfs:
    """A tmpfs of ``size`` bytes mounted over ``path`` (a real ENOSPC once it is full)."""

    def __init__(self, path: Path, size: int) -> None:
        self.path = path
        path.mkdir(parents=True, exist_ok=True)
        subprocess.run(
            ["mount", "-t", "tmpfs", "-o", f"size={size},mode=0755", "tmpfs", str(path)],
            check=True,
            capture_output=True,
        )

    def resize(self, size: int) -> None:
        subprocess.run(
            ["mount", "-o", f"remount,size={size}", str(self.path)], check=True, capture_output=True
        )

    def close(self) -> None:
        subprocess.run(["umount", "-l", str(self.path)], capture_output=True)


def tmpfs_works(folder: Path) -> str | None:
    """None when a tmpfs can be mounted here, else why not."""
    probe = folder / "tmpfs-probe"
    try:
        Tmpfs(probe, 64 * PAGE).close()
    except (OSError, subprocess.CalledProcessError) as error:
        detail = getattr(error, "stderr", b"") or b""
        return f"cannot mount a tmpfs ({error}; {detail.decode(errors='replace').strip()})"
    finally:
        shutil.rmtree(probe, ignore_errors=True)
    return None


# ----------------------------------------------------------------------------- the shared jobs


@dataclass
class Trial:
    """What one trial saw; ``survived`` and ``lost`` as the row counts them."""

    survived: bool
    lost: bool
    facts: dict

    def row(self) -> dict:
        return {"survived": self.survived, "lost": self.lost, **self.facts}


@dataclass(frozen=True)
class OutputJob:
    """A job whose outputs are the files of one folder and whose documented recovery is the same
    command again (``mwl-data prepare``, ``mwl predict``), as the faults that share a trial run it."""

    name: str  # the uninterrupted run's log (setup/NAME.log)
    folder: str  # and its OUT (setup/FOLDER)
    command: Callable[[Path], list[str]]  # OUT -> the command writing there
    progress: Callable[[Path], Callable[[], int]]  # OUT -> its progress, as the kill waits for it
    outputs: Callable[[Path], dict[str, str]]  # OUT -> its outputs, by name, as compared


class Bench:
    """The uninterrupted runs every fault compares against, made once per DIR, and the trials."""

    def __init__(self, out: Path, trials: int, seed: int) -> None:
        self.out, self.trials, self.seed = out, trials, seed
        self.setup = out / "setup"
        self._cache: dict[str, object] = {}
        self.disk_problem: str | None = None

    def env(self, folder: Path) -> dict[str, str]:
        return child_env(folder / "tmp")

    def rng(self, fault: str) -> random.Random:
        return random.Random(f"{self.seed}:{fault}")

    def fresh(self, name: str) -> Path:
        folder = self.out / "trials" / name
        if folder.exists():
            for mount in sorted(folder.rglob("*"), reverse=True):
                if mount.is_dir() and os.path.ismount(mount):
                    subprocess.run(["umount", "-l", str(mount)], capture_output=True)
            shutil.rmtree(folder)
        folder.mkdir(parents=True)
        return folder

    def once(self, key: str, make: Callable[[], object]) -> object:
        if key not in self._cache:
            self._cache[key] = make()
        return self._cache[key]

    # -- corpus and shards

    def _synth(self, folder: Path, spec: dict[str, int], log: str) -> Path:
        """``spec["count"]`` synth meshes of 150-600 faces (seed ``spec["seed"]``) in ``folder``,
        unless an earlier run of this DIR made them."""
        if not (folder / "synth.json").is_file():
            synth = ["-m", "data_tools", "synth", str(folder), "--count", str(spec["count"])]
            synth += ["--seed", str(spec["seed"]), "--min-faces", "150", "--max-faces", "600", "--quiet"]
            run = launch(python(*synth), self.setup / log, self.env(self.setup))
            if run.code != 0:
                raise RuntimeError(f"synth failed:\n{run.log[-2000:]}")
        return folder

    def meshes(self) -> Path:
        return self.once("meshes", lambda: self._synth(self.setup / "meshes", CORPUS, "synth.log"))

    def inputs(self) -> Path:
        """The prediction inputs: 6 more synth meshes (their synth.json is no prediction input)."""
        return self.once("inputs", lambda: self._synth(self.setup / "inputs", INPUTS, "inputs.log"))

    def _uninterrupted(self, what: str, command: list[str], log: Path, progress: Callable[[], int]) -> Run:
        """The run every trial of ``what`` compares against (its timeline too), in the folder of its
        ``log`` (its TMPDIR there): it must succeed."""
        run = launch(command, log, self.env(log.parent), progress=progress)
        if run.code != 0:
            raise RuntimeError(f"the uninterrupted {what} failed:\n{run.log[-3000:]}")
        return run

    def prepare_command(self, out: Path) -> list[str]:
        return python("-m", "data_tools", "prepare", str(self.meshes()), str(out), *PREPARE_FLAGS)

    @staticmethod
    def prepare_progress(out: Path) -> Callable[[], int]:
        """Sources done: the lines of the prepare journal."""
        return lambda: line_count(out / ".prepare" / "journal.jsonl")

    def baseline(self, job: OutputJob) -> tuple[Path, Run, dict[str, str]]:
        """(OUT, run, outputs) of ``job``'s uninterrupted run, made once."""

        def make():
            out = self.setup / job.folder
            shutil.rmtree(out, ignore_errors=True)
            command = job.command(out)
            run = self._uninterrupted(job.name, command, self.setup / f"{job.name}.log", job.progress(out))
            return out, run, job.outputs(out)

        return self.once(job.name, make)

    def prepare_job(self) -> OutputJob:
        return OutputJob("prepare", "shards", self.prepare_command, self.prepare_progress, outputs_of_prepare)

    def prepare_baseline(self) -> tuple[Path, Run, dict[str, str]]:
        return self.baseline(self.prepare_job())

    # -- training

    def fit_command(self, folder: Path, devices: int, resume: bool = False) -> list[str]:
        shards, _, _ = self.prepare_baseline()
        command = python(
            "-m", "mwl", "fit", "-c", str(REPO / "configs" / "tiny.yaml"),
            f"--data.train={shards}", "--data.num_workers=0", "--data.num_points=64",
            "--data.max_batch_size=2", f"--model.arch={ARCH}", "--model.warmup_steps=2",
            f"--trainer.max_steps={FIT_STEPS}", "--checkpoint.every_n_train_steps=1",
            "--trainer.limit_val_batches=0", "--trainer.enable_progress_bar=false",
            f"--trainer.logger.init_args.save_dir={folder / 'runs'}",
            f"--checkpoint.dirpath={folder / 'ckpt'}", "--trainer.accelerator=cpu",
            f"--trainer.devices={devices}",
        )  # fmt: skip
        if devices > 1:
            command.append("--trainer.strategy=ddp")
        if resume:
            command.append("--ckpt_path=last")
        return command

    @staticmethod
    def fit_progress(ckpt: Path) -> Callable[[], int]:
        """The highest step a finished checkpoint file names (``epoch=E-step=S.ckpt``)."""
        pattern = re.compile(r"step=(\d+)\.ckpt$")

        def progress() -> int:
            try:
                names = os.listdir(ckpt)
            except FileNotFoundError:
                return 0
            return max((int(m.group(1)) for n in names if (m := pattern.search(n))), default=0)

        return progress

    def fit_baseline(self, devices: int) -> tuple[Run, dict]:
        def make():
            folder = self.setup / f"fit{devices}"
            shutil.rmtree(folder, ignore_errors=True)
            command = self.fit_command(folder, devices)
            run = self._uninterrupted("fit", command, folder / "fit.log", self.fit_progress(folder / "ckpt"))
            return run, load_checkpoint(folder / "ckpt" / "last.ckpt")

        return self.once(f"fit{devices}", make)

    # -- prediction

    def predict_command(self, out: Path) -> list[str]:
        return python(
            "-m", "mwl", "predict", "-c", str(REPO / "configs" / "learning.yaml"),
            f"--ckpt_path={REPO / 'checkpoints' / 'learning.ckpt'}", f"--data.predict={self.inputs()}",
            f"--data.max_batch_size={PREDICT_BATCH}", "--data.num_workers=0", f"--writer.output_dir={out}",
            "--writer.sampling.candidates=1", "--writer.sampling.max_steps=160", "--writer.metrics=false",
            "--trainer.enable_progress_bar=false", "--trainer.logger=false",
        )  # fmt: skip

    @staticmethod
    def predict_progress(out: Path) -> Callable[[], int]:
        def progress() -> int:
            try:
                return sum(n.endswith(".json") and not n.startswith(".") for n in os.listdir(out))
            except FileNotFoundError:
                return 0

        return progress

    def predict_job(self) -> OutputJob:
        return OutputJob(
            "predict", "predictions", self.predict_command, self.predict_progress, outputs_of_predict
        )

    def predict_baseline(self) -> tuple[Path, Run, dict[str, str]]:
        return self.baseline(self.predict_job())

    # -- a kill at a random moment

    def kill(
        self,
        command: list[str],
        log: Path,
        env: dict[str, str],
        progress: Callable[[], int],
        baseline: Run,
        rng: random.Random,
        reset: Callable[[], None],
    ) -> Run:
        """Run ``command`` and SIGKILL its process group at a random moment of its work; a run that
        finished before its moment is reset and drawn again (a trial is a real interruption)."""
        for _ in range(4):
            moment = draw_moment(baseline, rng)
            run = launch(command, log, env, progress=progress, kill=moment)
            if run.killed_at is not None:
                run.changes = [(round(t, 3), v) for t, v in run.changes]
                return run
            reset()
        raise RuntimeError(f"{' '.join(command)} always finished before its kill moment")


def load_checkpoint(path: Path) -> dict:
    import torch

    checkpoint = torch.load(path, weights_only=True, map_location="cpu")
    return {"step": checkpoint["global_step"], "state": checkpoint["state_dict"]}


def compare_weights(a: dict, b: dict) -> tuple[bool, bool, float]:
    """(bit for bit equal, equal within test_resume's tolerance, largest absolute difference)."""
    import torch

    if a["state"].keys() != b["state"].keys() or a["step"] != b["step"]:
        return False, False, float("inf")
    exact, close, worst = True, True, 0.0
    for name, x in a["state"].items():
        y = b["state"][name]
        if x.shape != y.shape:
            return False, False, float("inf")
        if not torch.equal(x, y):
            exact = False
            if x.is_floating_point():
                worst = max(worst, float((x - y).abs().max()))
                close = close and bool(torch.allclose(x, y, rtol=1e-5, atol=1e-6))
            else:
                close = False
    return exact, close, worst


def readable_checkpoints(folder: Path) -> tuple[list[str], list[str]]:
    """(checkpoint files that load, those that do not: half-written)."""
    import torch

    good, bad = [], []
    for path in sorted(folder.glob("*.ckpt")) if folder.exists() else []:
        try:
            torch.load(path, weights_only=True, map_location="cpu", mmap=True)
            good.append(path.name)
        except Exception:  # a torn zip archive raises RuntimeError, EOFError, ...
            bad.append(path.name)
    return good, bad


# ----------------------------------------------------------------------------- the faults


def _differing(got: dict[str, str], expected: dict[str, str]) -> list:
    """The first outputs (name, digest) in which ``got`` and ``expected`` differ."""
    return sorted(set(got.items()) ^ set(expected.items()))[:6]


def _as_expected(found: dict[str, str], expected: dict[str, str]) -> bool:
    """Every output ``found`` is the uninterrupted run's output of its name (none half-written)."""
    return all(expected.get(name) == digest for name, digest in found.items())


@dataclass
class Interrupted:
    """A kill -9 trial of an :class:`OutputJob`: the killed run, what was there at the kill, the
    re-run, and what it left (outputs, half-written files)."""

    out: Path
    killed: Run
    at_kill: dict
    rerun: Run
    outputs: dict[str, str]
    leftovers: list[str]


def _kill_and_rerun(
    bench: Bench, job: OutputJob, fault: str, index: int, rng: random.Random, at_kill: Callable[[Path], dict]
) -> Interrupted:
    """SIGKILL ``job`` (its process group) at a random moment of its work, note ``at_kill(OUT)``, then
    run the same command again."""
    _, base_run, _ = bench.baseline(job)
    folder = bench.fresh(f"{fault}/{index}")
    out, env = folder / "out", bench.env(folder)
    command = job.command(out)

    def reset() -> None:
        shutil.rmtree(out, ignore_errors=True)

    killed = bench.kill(command, folder / "killed.log", env, job.progress(out), base_run, rng, reset)
    seen = at_kill(out)
    rerun = launch(command, folder / "rerun.log", env)
    outputs = job.outputs(out)
    return Interrupted(out, killed, seen, rerun, outputs, leftovers(out, folder / "tmp"))


def fault_prepare_kill(bench: Bench, index: int, rng: random.Random) -> Trial:
    """kill -9 of ``mwl-data prepare --workers 2`` (main process and workers), then the same command."""
    _, _, expected = bench.prepare_baseline()

    def at_kill(out: Path) -> dict:
        finished = {p.name: p.stat().st_ino for p in out.glob("*.tar")} if out.exists() else {}
        whole = all(sha256(out / n) == expected.get(n) for n in finished)  # final names are whole files
        return {"finished": finished, "whole": whole}

    trial = _kill_and_rerun(bench, bench.prepare_job(), "prepare_kill9", index, rng, at_kill)
    out, finished, whole = trial.out, trial.at_kill["finished"], trial.at_kill["whole"]
    kept = all((out / n).exists() and (out / n).stat().st_ino == ino for n, ino in finished.items())
    identical = trial.outputs == expected
    return Trial(
        trial.rerun.code == 0 and identical and not trial.leftovers and whole,
        not identical or not whole,
        {
            "sources_at_kill": trial.killed.progress_at_kill,
            "shards_at_kill": len(finished),
            "killed_after_s": round(trial.killed.killed_at, 3),
            "rerun_code": trial.rerun.code,
            "identical": identical,
            "differing": _differing(trial.outputs, expected),
            "finished_shards_kept": kept,
            "leftovers": trial.leftovers,
        },
    )


def fault_fit_kill(bench: Bench, index: int, rng: random.Random) -> Trial:
    """kill -9 of a 2-process CPU DDP ``mwl fit`` (both ranks), then the same command with
    ``--ckpt_path last``; the final weights against an uninterrupted run of the same steps."""
    base_run, expected = bench.fit_baseline(2)
    folder = bench.fresh(f"fit_ddp_kill9/{index}")
    env = bench.env(folder)
    progress = bench.fit_progress(folder / "ckpt")

    def reset() -> None:
        for name in ("ckpt", "runs"):
            shutil.rmtree(folder / name, ignore_errors=True)

    killed = bench.kill(
        bench.fit_command(folder, 2), folder / "killed.log", env, progress, base_run, rng, reset
    )
    good, bad = readable_checkpoints(folder / "ckpt")
    last = folder / "ckpt" / "last.ckpt"
    resume_step = load_checkpoint(last)["step"] if "last.ckpt" in good else 0
    rerun = launch(bench.fit_command(folder, 2, resume=True), folder / "resume.log", env)
    final = load_checkpoint(last) if rerun.code == 0 and last.is_file() else None
    exact, close, worst = compare_weights(final, expected) if final else (False, False, float("inf"))
    left = leftovers(folder / "ckpt", folder / "tmp")
    return Trial(
        rerun.code == 0 and close and not left,
        final is not None and not close,
        {
            "step_at_kill": killed.progress_at_kill,
            "killed_after_s": round(killed.killed_at, 3),
            "resumed_from_step": resume_step,
            "unreadable_checkpoints": bad,
            "resume_code": rerun.code,
            "resume_error": _last_error(rerun.log) if rerun.code else None,
            "final_step": final["step"] if final else None,
            "weights_bit_exact": exact,
            "weights_close": close,
            "max_abs_diff": worst,
            "leftovers": left,
        },
    )


def fault_predict_kill(bench: Bench, index: int, rng: random.Random) -> Trial:
    """kill -9 of ``mwl predict`` at a random moment (mostly mid-batch), then the same command."""
    _, _, expected = bench.predict_baseline()

    def at_kill(out: Path) -> dict:
        before = outputs_of_predict(out)
        stamps = {name: (out / name).stat().st_mtime_ns for name in before}
        return {"before": before, "stamps": stamps, "leftovers": leftovers(out, out.parent / "tmp")}

    trial = _kill_and_rerun(bench, bench.predict_job(), "predict_kill9", index, rng, at_kill)
    out, before, stamps = trial.out, trial.at_kill["before"], trial.at_kill["stamps"]
    whole = _as_expected(before, expected)
    kept = all((out / n).exists() and (out / n).stat().st_mtime_ns == t for n, t in stamps.items())
    identical = trial.outputs == expected
    return Trial(
        trial.rerun.code == 0 and identical and kept and whole and not trial.leftovers,
        not identical or not kept or not whole,
        {
            "outputs_at_kill": sum(name.endswith(".json") for name in before),
            "killed_after_s": round(trial.killed.killed_at, 3),
            "finished_outputs_whole": whole,
            "finished_outputs_kept": kept,
            "rerun_code": trial.rerun.code,
            "identical": identical,
            "differing": _differing(trial.outputs, expected),
            "leftovers_after_kill": trial.at_kill["leftovers"],
            "leftovers": trial.leftovers,
        },
    )


def _last_error(log: str) -> str:
    lines = [line for line in log.splitlines() if line.strip()]
    for line in reversed(lines):
        if re.match(r"^\w*(Error|Exception|error)\b|^\w+Error:|^ERROR", line.strip()):
            return line.strip()[:300]
    return lines[-1][:300] if lines else ""


def _disk_trial(
    bench: Bench,
    rng: random.Random,
    folder: Path,
    mount: Path,
    needed_pages: int,
    commands: tuple[list[str], list[str]],
    check_after_error: Callable[[], dict],
    check_after_rerun: Callable[[], dict],
) -> Trial:
    """Fill the disk: the first of ``commands`` runs with ``mount`` a tmpfs of a random size below
    what the job needs; it must fail naming ENOSPC and leave nothing half-written. Then space
    returns (the tmpfs grows) and the second (the documented re-run) must finish with the
    uninterrupted outputs."""
    first, second = commands
    size = rng.randint(1, max(1, needed_pages - 1)) * PAGE
    env = bench.env(folder)
    disk = Tmpfs(mount, size)
    try:
        failed = launch(first, folder / "full.log", env)
        after_error = check_after_error()
        left_error = leftovers(mount, folder / "tmp")
        disk.resize(max(64 * 2**20, 8 * needed_pages * PAGE))
        rerun = launch(second, folder / "rerun.log", env)
        after_rerun = check_after_rerun()
        left = leftovers(mount, folder / "tmp")
    finally:
        disk.close()
    clear = failed.code not in (0, None) and ENOSPC_TEXT in _last_error(failed.log)
    whole = after_error.pop("whole")
    identical = after_rerun.pop("identical")
    return Trial(
        clear and whole and not left_error and rerun.code == 0 and identical and not left,
        not identical or not whole,
        {
            "disk_bytes": size,
            "needed_bytes": needed_pages * PAGE,
            "exit_code": failed.code,
            "enospc_named": ENOSPC_TEXT in _last_error(failed.log),
            "traceback": failed.traceback,
            "error": _last_error(failed.log),
            "half_written_after_error": not whole,
            "leftovers_after_error": left_error,
            "rerun_code": rerun.code,
            "rerun_error": _last_error(rerun.log) if rerun.code else None,
            "identical": identical,
            "leftovers": left,
            **after_error,
            **after_rerun,
        },
    )


def _output_disk_trial(bench: Bench, job: OutputJob, fault: str, index: int, rng: random.Random) -> Trial:
    """The disk of ``job``'s output folder fills up; then space returns and the same command runs."""
    base_out, _, expected = bench.baseline(job)
    folder = bench.fresh(f"{fault}/{index}")
    out = folder / "out"
    command = job.command(out)

    def after_error() -> dict:
        present = job.outputs(out)
        return {"whole": _as_expected(present, expected), "files_after_error": len(present)}

    def after_rerun() -> dict:
        got = job.outputs(out)
        return {"identical": got == expected, "differing": _differing(got, expected)}

    return _disk_trial(bench, rng, folder, out, pages(base_out), (command, command), after_error, after_rerun)


def fault_prepare_enospc(bench: Bench, index: int, rng: random.Random) -> Trial:
    """The disk fills up during ``mwl-data prepare``; then space returns and the same command runs."""
    return _output_disk_trial(bench, bench.prepare_job(), "prepare_enospc", index, rng)


def fault_checkpoint_enospc(bench: Bench, index: int, rng: random.Random) -> Trial:
    """The disk of the checkpoint folder fills up during ``mwl fit`` (one process, a checkpoint
    every step); then space returns and the same command with ``--ckpt_path last`` finishes."""
    base_run, expected = bench.fit_baseline(1)
    folder = bench.fresh(f"checkpoint_enospc/{index}")
    ckpt = folder / "ckpt"
    size = (bench.setup / "fit1" / "ckpt" / "last.ckpt").stat().st_size
    needed = 3 * -(-size // PAGE)  # a new step's file beside the previous one and last.ckpt: never fits

    def after_error() -> dict:
        good, bad = readable_checkpoints(ckpt)
        return {"whole": not bad, "checkpoints_after_error": good, "unreadable_checkpoints": bad}

    def after_rerun() -> dict:
        last = ckpt / "last.ckpt"
        try:
            final = load_checkpoint(last)
        except Exception as error:
            return {"identical": False, "final": f"{type(error).__name__}: {error}"[:200]}
        exact, close, worst = compare_weights(final, expected)
        return {"identical": close, "weights_bit_exact": exact, "max_abs_diff": worst}

    commands = bench.fit_command(folder, 1), bench.fit_command(folder, 1, resume=True)
    return _disk_trial(bench, rng, folder, ckpt, needed, commands, after_error, after_rerun)


def fault_predict_enospc(bench: Bench, index: int, rng: random.Random) -> Trial:
    """The disk fills up during ``mwl predict``; then space returns and the same command runs."""
    return _output_disk_trial(bench, bench.predict_job(), "predict_enospc", index, rng)


SHARD_CHECK = r"""
import hashlib, json, sys, warnings
import numpy as np
from mwl.data.loading import ShardBatches
from mwl.data.shards import ShardIndex, resolve_shards

def samples(folder):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        index = ShardIndex.build(resolve_shards(folder, "train"))
    data = ShardBatches(index, max_tokens=10**9, max_batch_size=1, bucket_size=1, shuffle=False,
                        seed=0, num_points=None)
    out, errors = {}, []
    for row in range(len(index)):
        try:
            arrays = data.load(row, 0)
            out[str(index.keys[row])] = {
                k: hashlib.sha256(np.ascontiguousarray(v).tobytes()).hexdigest() for k, v in arrays.items()
            }
        except Exception as error:
            errors.append(f"{type(error).__name__}: {error}")
    return out, [str(w.message) for w in caught], errors

damaged, warned, errors = samples(sys.argv[1])
intact, _, _ = samples(sys.argv[2])
print(json.dumps({"damaged": damaged, "intact": intact, "warnings": warned, "errors": errors}))
"""


def _shard_trial(bench: Bench, fault: str, index: int, rng: random.Random, damage: Callable) -> Trial:
    """Damage one random train shard of a copy of the uninterrupted prepare's output; then
    ``mwl-data inspect --verify`` must name it, and the training loader (``ShardIndex`` and
    ``ShardBatches``, what ``mwl fit`` reads with) must warn about it or stop naming it, or read
    the very samples of the intact shard, never other data in silence."""
    base_out, _, _ = bench.prepare_baseline()
    folder = bench.fresh(f"{fault}/{index}")
    copy = folder / "shards"
    shutil.copytree(base_out, copy)
    index_json = json.loads((copy / "index.json").read_text())
    shard = copy / rng.choice(sorted(index_json["train"]))
    what = damage(shard, rng)
    env = bench.env(folder)
    verify = launch(python("-m", "data_tools", "inspect", str(copy), "--verify"), folder / "verify.log", env)
    named = verify.code == 1 and shard.name in verify.log.replace("\n", "")
    check = launch(python("-c", SHARD_CHECK, str(copy), str(base_out)), folder / "load.log", env)
    try:
        result = json.loads(check.log.strip().splitlines()[-1])
    except (ValueError, IndexError):
        result = {
            "damaged": {},
            "intact": {},
            "warnings": [],
            "errors": [f"loader check crashed: {check.log[-300:]}"],
        }
    damaged, intact = result["damaged"], result["intact"]
    loud = [m for m in result["warnings"] + result["errors"] if shard.name in m]
    wrong = sorted(k for k, v in damaged.items() if intact.get(k) != v)  # delivered, but not the data
    dropped = sorted(set(intact) - set(damaged))
    silent = bool(wrong) and not loud
    return Trial(
        named and not silent and not (dropped and not loud),
        silent,
        {
            "shard": shard.name,
            "damage": what,
            "verify_named_it": named,
            "loader_warned_or_stopped": loud[:2],
            "samples_read": len(damaged),
            "samples_dropped": len(dropped),
            "samples_wrong": len(wrong),
        },
    )


def _flip_bits(shard: Path, rng: random.Random) -> str:
    data = bytearray(shard.read_bytes())
    spots = sorted(rng.randrange(len(data)) for _ in range(rng.randint(1, 8)))
    for spot in spots:
        data[spot] ^= 1 << rng.randrange(8)
    shard.write_bytes(bytes(data))
    return f"{len(spots)} bits flipped at bytes {spots} of {len(data)}"


def _truncate(shard: Path, rng: random.Random) -> str:
    size = shard.stat().st_size
    cut = rng.randrange(1, size)
    with open(shard, "r+b") as handle:
        handle.truncate(cut)
    return f"cut to {cut} of {size} bytes"


def fault_shard_bitflip(bench: Bench, index: int, rng: random.Random) -> Trial:
    """Random bit flips in a shard (bit rot, a bad copy)."""
    return _shard_trial(bench, "shard_bitflip", index, rng, _flip_bits)


def fault_shard_truncation(bench: Bench, index: int, rng: random.Random) -> Trial:
    """A shard cut short at a random byte (an interrupted copy)."""
    return _shard_trial(bench, "shard_truncation", index, rng, _truncate)


PREDICT_READ = r"""
import json, sys
from pathlib import Path
from mwl.predict.inputs import PredictionInputs
paths = [Path(p) for p in json.loads(sys.argv[1])]
result = {}
for path in paths:
    data = PredictionInputs([path], [path.stem], [0], resolution=32, num_points=256, batch_size=1)
    try:
        item = data.condition(0)
        result[path.name] = {"error": item.error}
    except BaseException as error:
        result[path.name] = {"crash": f"{type(error).__name__}: {error}"[:300]}
print(json.dumps(result))
"""


def _junk(path: Path, valid: bytes, rng: random.Random, mode: str) -> str:
    """Write junk named ``path``: random bytes, or a valid file of the format cut short, with bytes
    overwritten, or its first bytes followed by random ones."""
    noise = lambda n: bytes(rng.getrandbits(8) for _ in range(n))  # noqa: E731
    if mode == "random":
        data = noise(rng.choice([0, 1, 3, 16, 84, 100, 512, rng.randrange(1, 20000)]))
    elif mode == "cut":
        data = valid[: rng.randrange(len(valid))]
    elif mode == "overwrite":
        data = bytearray(valid)
        for _ in range(rng.randint(1, 32)):
            start = rng.randrange(len(data))
            chunk = noise(rng.randint(1, 8))
            data[start : start + len(chunk)] = chunk
        data = bytes(data)
    else:  # a real header, then noise
        data = valid[: rng.randint(4, 128)] + noise(rng.randrange(0, 8000))
    path.write_bytes(data)
    return f"{mode} ({len(data)} bytes)"


def _valid_files(mesh: Path) -> dict[str, bytes]:
    import trimesh

    loaded = trimesh.load(str(mesh), process=False, force="mesh")
    files = {}
    for suffix in MESH_FORMATS:
        if suffix == "gltf":
            from trimesh.exchange.gltf import export_gltf

            files[suffix] = export_gltf(loaded.scene(), embed_buffers=True)["model.gltf"]
        else:
            data = loaded.export(file_type=suffix)
            files[suffix] = data.encode() if isinstance(data, str) else data
    return files


def fault_junk_inputs(bench: Bench, index: int, rng: random.Random) -> Trial:
    """Random bytes in files named like every supported mesh format, beside one good mesh: each is
    dropped by ``mwl-data prepare`` with a named reason (or read, where the damage left a valid
    mesh), and refused by name by ``mwl predict``'s input reader, never a crash."""
    meshes = sorted(bench.meshes().glob("*.obj"))
    folder = bench.fresh(f"junk_inputs/{index}")
    junk = folder / "in"
    junk.mkdir()
    shutil.copy(meshes[0], junk / "good.obj")
    valid = bench.once("valid_files", lambda: _valid_files(meshes[1]))
    made = {}
    for suffix in MESH_FORMATS:
        for mode in ("random", rng.choice(["cut", "overwrite", "header"]), rng.choice(["cut", "overwrite"])):
            name = f"junk-{len(made):02d}.{suffix}"
            made[name] = _junk(junk / name, valid[suffix], rng, mode)
    env = bench.env(folder)
    out = folder / "out"
    run = launch(
        python("-m", "data_tools", "prepare", str(junk), str(out), *PREPARE_FLAGS),
        folder / "prepare.log",
        env,
    )
    reasons: dict[str, str] = {}
    for line in (out / ".prepare" / "journal.jsonl").read_text().splitlines() if out.exists() else []:
        try:
            entry = json.loads(line)
        except ValueError:
            continue
        reasons[Path(entry["source"]).name] = entry.get("reason") or "kept"
    unaccounted = sorted(set(made) - set(reasons))
    bad_reasons = sorted(n for n in made if reasons.get(n) in ("error", "timeout"))
    read = launch(
        python("-c", PREDICT_READ, json.dumps([str(junk / n) for n in made])), folder / "read.log", env
    )
    try:
        predicted = json.loads(read.log.strip().splitlines()[-1])
    except (ValueError, IndexError):
        predicted = {n: {"crash": f"reader exited {read.code}"} for n in made}
    crashes = sorted(n for n, r in predicted.items() if "crash" in r)
    unnamed = sorted(n for n, r in predicted.items() if r.get("error") and n not in r["error"])
    survived = (
        run.code == 0 and not run.traceback and not unaccounted and not bad_reasons and not crashes
    ) and not unnamed
    return Trial(
        survived,
        reasons.get("good.obj") != "kept",
        {
            "files": made,
            "prepare_code": run.code,
            "prepare_traceback": run.traceback,
            "reasons": {n: reasons.get(n) for n in made},
            "unaccounted": unaccounted,
            "error_or_timeout": bad_reasons,
            "predict_crashes": {n: predicted[n]["crash"] for n in crashes},
            "predict_refused": sum(bool(r.get("error")) for r in predicted.values()),
            "predict_unnamed": unnamed,
        },
    )


@dataclass(frozen=True)
class Fault:
    run: Callable[[Bench, int, random.Random], Trial]
    needs_tmpfs: bool = False
    summary: Callable[[list[dict]], str] = lambda trials: ""


def _note_kill(trials: list[dict], at: str, unit: str) -> str:
    points = sorted(t[at] for t in trials if t.get(at) is not None)
    return f"killed at {unit} {points}" if points else ""


def _common(trials: list[dict]) -> list[str]:
    notes = []
    left = sorted({name for t in trials for name in t.get("leftovers", [])})
    if left:
        notes.append(
            f"files left behind after the re-run: {', '.join(left[:4])}" + (" …" if len(left) > 4 else "")
        )
    return notes


def _joined(notes: list[str]) -> str:
    """A row's note: its non-empty notes, one after the other."""
    return "; ".join(note for note in notes if note)


def _some_files(trials: list[dict], key: str, what: str) -> str:
    """``what: a, b, c``, the first three files the trials list under ``key`` ("" when none)."""
    files = sorted({name for t in trials for name in t[key]})
    return f"{what}: {', '.join(files[:3])}" if files else ""


def _first_error(trials: list[dict], key: str, what: str) -> str:
    """``what failed: ERROR``, the first error (by sort order) the trials hold under ``key`` ("" when none)."""
    errors = sorted({t[key] for t in trials if t[key]})
    return f"{what} failed: {errors[0]}" if errors else ""


def summary_prepare_kill(trials: list[dict]) -> str:
    notes = [_note_kill(trials, "sources_at_kill", "sources done")]
    notes.append(f"shards finished at the kill {sorted(t['shards_at_kill'] for t in trials)}")
    identical = sum(t["identical"] for t in trials)
    notes.append(
        f"re-run byte-identical (shards, record tables, index, stats, wids) in {identical}/{len(trials)}"
    )
    return _joined(notes + _common(trials))


def summary_fit_kill(trials: list[dict]) -> str:
    pairs = ", ".join(f"{t['step_at_kill']}→{t['resumed_from_step']}" for t in trials)
    notes = [f"killed after step → resumed from step: {pairs} (0: before the first checkpoint)"]
    exact = sum(t["weights_bit_exact"] for t in trials)
    notes.append(f"final weights bit-exact in {exact}/{len(trials)}")
    worst = max((t["max_abs_diff"] for t in trials), default=0.0)
    if exact < len(trials):
        notes.append(f"largest difference {worst:.2e} (rtol 1e-5, atol 1e-6)")
    bad = [t["unreadable_checkpoints"] for t in trials if t["unreadable_checkpoints"]]
    if bad:
        notes.append(f"unreadable checkpoints after the kill: {bad}")
    notes.append(_first_error(trials, "resume_error", "resume"))
    return _joined(notes + _common(trials))


def summary_predict_kill(trials: list[dict]) -> str:
    notes = [_note_kill(trials, "outputs_at_kill", "outputs written")]
    notes.append(f"outputs compared byte for byte (records less {', '.join(VOLATILE)})")
    notes.append(_some_files(trials, "leftovers_after_kill", "temp files the kill left"))
    return _joined(notes + _common(trials))


def summary_disk(trials: list[dict]) -> str:
    notes = ["a tmpfs of a random size over the output folder (real ENOSPC), grown before the re-run"]
    notes.append(
        f"disk {sorted(t['disk_bytes'] // 1024 for t in trials)} KiB of {trials[0]['needed_bytes'] // 1024} KiB"
    )
    named = sum(t["enospc_named"] and t["exit_code"] not in (0, None) for t in trials)
    notes.append(f"failed with ENOSPC as its last error in {named}/{len(trials)}")
    half = [t for t in trials if t["half_written_after_error"]]
    if half:
        notes.append(f"half-written files after the error in {len(half)}/{len(trials)}")
    notes.append(_some_files(trials, "leftovers_after_error", "temp files after the error"))
    notes.append(_first_error(trials, "rerun_error", "re-run"))
    return _joined(notes + _common(trials))


def summary_shards(trials: list[dict]) -> str:
    named = sum(t["verify_named_it"] for t in trials)
    notes = [f"`mwl-data inspect --verify` named the shard in {named}/{len(trials)}"]
    loud = sum(bool(t["loader_warned_or_stopped"]) for t in trials)
    notes.append(f"the training loader warned or stopped naming it in {loud}/{len(trials)}")
    wrong = [t for t in trials if t["samples_wrong"] and not t["loader_warned_or_stopped"]]
    if wrong:
        notes.append(
            f"read other data in silence in {len(wrong)}/{len(trials)} "
            f"({sum(t['samples_wrong'] for t in wrong)} samples)"
        )
    same = sum(not t["samples_wrong"] and not t["samples_dropped"] for t in trials)
    if same:
        notes.append(f"read exactly the intact samples in {same}/{len(trials)}")
    dropped = sum(t["samples_dropped"] for t in trials if t["loader_warned_or_stopped"])
    if dropped:
        notes.append(f"{dropped} damaged samples left out in all, with the warning")
    return "; ".join(notes)


def summary_junk(trials: list[dict]) -> str:
    reasons = Counter(r for t in trials for r in t["reasons"].values())
    files = sum(len(t["files"]) for t in trials)
    notes = [f"{files} files ({', '.join(MESH_FORMATS)}: random, cut, overwritten, header + noise)"]
    notes.append("prepare: " + ", ".join(f"{r} {n}" for r, n in reasons.most_common()))
    crashes = {n: c for t in trials for n, c in t["predict_crashes"].items()}
    notes.append(
        f"predict's reader refused {sum(t['predict_refused'] for t in trials)} by name, crashed on {len(crashes)}"
        + (f" (e.g. {next(iter(crashes.values()))})" if crashes else "")
    )
    return "; ".join(notes)


FAULTS: dict[str, Fault] = {
    "prepare_kill9": Fault(fault_prepare_kill, summary=summary_prepare_kill),
    "prepare_enospc": Fault(fault_prepare_enospc, needs_tmpfs=True, summary=summary_disk),
    "fit_ddp_kill9": Fault(fault_fit_kill, summary=summary_fit_kill),
    "checkpoint_enospc": Fault(fault_checkpoint_enospc, needs_tmpfs=True, summary=summary_disk),
    "predict_kill9": Fault(fault_predict_kill, summary=summary_predict_kill),
    "predict_enospc": Fault(fault_predict_enospc, needs_tmpfs=True, summary=summary_disk),
    "shard_bitflip": Fault(fault_shard_bitflip, summary=summary_shards),
    "shard_truncation": Fault(fault_shard_truncation, summary=summary_shards),
    "junk_inputs": Fault(fault_junk_inputs, summary=summary_junk),
}

DESCRIPTIONS = {
    "prepare_kill9": "kill -9 of `mwl-data prepare --workers 2` (main process and workers), re-run",
    "prepare_enospc": "disk full during `mwl-data prepare`, re-run after space returns",
    "fit_ddp_kill9": "kill -9 of 2-process CPU DDP `mwl fit`, re-run with `--ckpt_path last`",
    "checkpoint_enospc": "disk full while `mwl fit` writes checkpoints, re-run with `--ckpt_path last`",
    "predict_kill9": "kill -9 of `mwl predict`, re-run",
    "predict_enospc": "disk full during `mwl predict`, re-run after space returns",
    "shard_bitflip": "bit flips in a shard",
    "shard_truncation": "a shard cut short",
    "junk_inputs": "random bytes in .obj .ply .stl .off .glb .gltf files",
}


# Why a row misses its target, where the cause is known (printed only under a row that misses).
MISSES = {
    "prepare_kill9": "a kill while `ShardWriter._close` writes a record table leaves its"
    " `.NAME.records.json.*.tmp`, which `remove_temporaries` (data_tools/shards.py) does not delete:"
    " it removes unfinished shards (`.*-*.tar.tmp`) only",
    "prepare_enospc": "on the full disk `ShardWriter.abort` (data_tools/shards.py) fails in"
    " `self._tar.close()` (the archive's end blocks) before it unlinks the temporary, and the other"
    " split's writer is never aborted; the re-run deletes them",
    "shard_bitflip": "training trusts a record table whose `bytes` match the shard and reads the"
    " samples by offset (mwl/data/shards.py `ShardIndex.build`, mwl/data/loading.py"
    " `ShardBatches._read`): no digest is checked, so changed bytes reach the model unnoticed;"
    " only `mwl-data inspect --verify` sees them",
}


def run_fault(bench: Bench, name: str) -> tuple[dict, list[dict]]:
    fault = FAULTS[name]
    if fault.needs_tmpfs and bench.disk_problem:
        return {
            "fault": name,
            "trials": 0,
            "survived": 0,
            "lost": 0,
            "note": f"not run: {bench.disk_problem}",
        }, []
    rng = bench.rng(name)
    trials = []
    for index in range(bench.trials):
        started = time.perf_counter()
        trial = fault.run(bench, index, rng)
        trials.append({"trial": index, "seconds": round(time.perf_counter() - started, 1), **trial.row()})
        print(f"  {name} #{index}: survived={trial.survived} lost={trial.lost}", flush=True)
    row = {
        "fault": name,
        "trials": len(trials),
        "survived": sum(t["survived"] for t in trials),
        "lost": sum(t["lost"] for t in trials),
        "note": fault.summary(trials),
    }
    return row, trials


# ----------------------------------------------------------------------------- report


def markdown(rows: list[dict], command: str, seconds: float, trials: int, seed: int) -> str:
    table = []
    for row in rows:
        fault = f"{DESCRIPTIONS.get(row['fault'], row['fault'])} (`{row['fault']}`)"
        table.append([fault, row["trials"], row["survived"], row["lost"], row["note"].replace("|", "\\|")])
    lines = [
        *heading(
            "Faults: kill -9, a full disk, damaged shards, junk inputs",
            command,
            command_note=f" ({trials} trials per fault, seed {seed}, {seconds / 60:.1f} minutes in all)",
        ),
        "Each fault is injected at a random moment of a small job (40 synth meshes prepared with 2 workers;"
        f" {FIT_STEPS} steps of the tiny model on 2 gloo processes, a checkpoint every step; 6 predictions"
        " of the shipped model) and the documented recovery is run: the same command (`--ckpt_path last`"
        " for training). *survived*: the recovery finished with the outputs of an uninterrupted run and"
        " nothing half-written anywhere (temporaries included); *lost*: finished work lost or an output"
        " that differs (a torn file under its final name included). A kill is SIGKILL to the process group at a moment drawn uniformly over the"
        " uninterrupted run's working part; a full disk is a tmpfs of random size mounted over the output"
        " folder. What each guarantee means for a user: [docs/faults.md](../../docs/faults.md).",
        "",
        *table_lines("fault | trials | survived | lost | note", table, "lrrrl"),
    ]
    missed = [r for r in rows if r["survived"] < r["trials"] or r["lost"]]
    explained = [r for r in missed if r["fault"] in MISSES]
    if explained:
        lines += ["", "Why rows miss the target:", ""]
        lines += [f"- `{r['fault']}`: {MISSES[r['fault']]}." for r in explained]
    met = all(r["trials"] >= 5 and r["survived"] == r["trials"] and r["lost"] == 0 for r in rows)
    lines += [
        "",
        f"Target of issue 25 (every row: survived = trials >= 5, lost = 0): {'met' if met else 'not met'}.",
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = arguments("bench_faults", __doc__, quick="one trial per fault (what `just bench --quick` runs)")
    parser.add_argument(
        "--out", type=Path, default=REPO / "work" / "faults", help="work folder and faults.json"
    )
    parser.add_argument("--trials", type=int, default=5, help="trials per fault (default 5)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random moments and damage")
    parser.add_argument("--only", nargs="+", choices=sorted(FAULTS), help="run only these faults")
    parser.add_argument(
        "--results",
        type=Path,
        default=None,
        help=f"markdown table (default {REPORT.relative_to(REPO)} for a full run)",
    )
    args = parser.parse_args(argv)
    trials = 1 if args.quick else args.trials
    names = args.only or list(FAULTS)
    args.out.mkdir(parents=True, exist_ok=True)
    bench = Bench(args.out.resolve(), trials, args.seed)
    if any(FAULTS[n].needs_tmpfs for n in names):
        bench.disk_problem = tmpfs_works(bench.out)
    started = time.perf_counter()
    rows, details = [], {}
    for name in names:
        print(f"== {name}", flush=True)
        began = time.perf_counter()
        row, trial_rows = run_fault(bench, name)
        rows.append(row)
        details[name] = {"seconds": round(time.perf_counter() - began, 1), "trials": trial_rows}
        write_result(args.out / "faults.json", json.dumps(rows, indent=1) + "\n")
        write_result(args.out / "trials.json", json.dumps(details, indent=1, default=str) + "\n")
    seconds = time.perf_counter() - started
    run = {"seconds": seconds, "trials": trials, "seed": args.seed}
    write_result(args.out / "run.json", json.dumps(run) + "\n")
    command = "python -m benchmarks.bench_faults --out DIR" + (f" --trials {trials}" if trials != 5 else "")
    command += f" --seed {args.seed}" if args.seed else ""
    text = markdown(rows, command, seconds, trials, args.seed)
    results = args.results or (REPORT if trials >= 5 and not args.only else None)
    if results is not None:
        write_result(results, text)
    print(text)
    print(f"{seconds:.0f} s; wrote {args.out / 'faults.json'}" + (f" and {results}" if results else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
