"""The pipeline's stages as a user runs them: ``mwl-data`` sub-commands and ``mwl``, one runner.

The demo (:mod:`data_tools.demo`) and the learning benchmark (``benchmarks/bench_learning.py``)
both go synth -> prepare -> fit -> predict -> render, each stage the command a user would type.
A :class:`Runner` runs one: in this process (:data:`IN_PROCESS`, the demo's: no interpreter start
per stage, torch's threads are this process's) or each in a fresh Python process started in the
repository (:data:`FRESH_PROCESS`, the benchmark's: no stage's memory or threads outlive it, and
``threads`` pins a stage's OpenMP and MKL threads); :func:`start` starts one in the background
(stages side by side). The helpers below are the steps both pipelines take the same way.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
LEARNING_CONFIG = REPO / "configs" / "learning.yaml"
PARTITION = (
    "4,8"  # the shards' partition: model.arch.partition of configs/tiny.yaml and configs/learning.yaml
)
MWL, MWL_DATA = "mwl", "mwl-data"
ENTRY_MODULES = {MWL: "mwl.cli", MWL_DATA: "data_tools.cli"}
"""The module each console script runs (``python -m MODULE`` is the script)."""
THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS")


def command(tool: str, args: Sequence[str]) -> list[str]:
    """The command line that runs ``tool args`` (``tool``: ``mwl`` or ``mwl-data``) in a fresh process."""
    if tool not in ENTRY_MODULES:
        raise ValueError(f"unknown tool {tool!r}: one of {sorted(ENTRY_MODULES)}")
    return [sys.executable, "-m", ENTRY_MODULES[tool], *args]


@dataclass(frozen=True)
class Runner:
    """Runs a stage, ``tool args`` (``mwl ...`` or ``mwl-data ...``), in this process or, with
    ``fresh_process``, in a new Python process in the repository; raises when it fails."""

    fresh_process: bool = False

    def __call__(self, tool: str, *args: str, threads: int | None = None) -> Any:
        """Run the stage. In this process ``mwl`` returns its ``LightningCLI`` (trainer, model);
        ``threads`` (OpenMP and MKL threads) is a fresh process's only: a stage in this process
        has the threads this process gave torch (``torch.set_num_threads``)."""
        argv = command(tool, args)  # (checks the tool's name)
        if self.fresh_process:
            env = None if threads is None else {**os.environ, **dict.fromkeys(THREAD_VARIABLES, str(threads))}
            subprocess.run(argv, check=True, cwd=REPO, env=env)
            return None
        if threads is not None:
            raise ValueError("threads applies to a fresh process; in this one use torch.set_num_threads")
        if tool == MWL:
            from mwl.cli import cli

            return cli(list(args))
        from data_tools.cli import main

        code = main(list(args))
        if code:
            raise RuntimeError(f"mwl-data {' '.join(args)} failed with exit code {code}")
        return None


IN_PROCESS = Runner()
FRESH_PROCESS = Runner(fresh_process=True)


def start(tool: str, *args: str) -> subprocess.Popen:
    """Start ``tool args`` in a fresh process in the repository and return at once (its
    ``wait()`` gives the exit code)."""
    return subprocess.Popen(command(tool, args), cwd=REPO)


def write_listing(path: Path, meshes: Iterable[Path]) -> Path:
    """Write the listing ``mwl-data prepare`` and ``mwl predict --data.predict`` read: one
    absolute mesh path a line."""
    path.write_text("".join(f"{p.resolve()}\n" for p in meshes))
    return path


def synth_args(folder: Path, count: int, seed: int) -> list[str]:
    """``mwl-data synth``'s arguments for the corpus both pipelines use: ``count`` procedural
    CAD-like meshes of 150-600 faces from ``seed`` into ``folder``."""
    faces = ["--min-faces", "150", "--max-faces", "600"]
    return ["synth", str(folder), "--count", str(count), "--seed", str(seed), *faces]


def synthesised(folder: Path, count: int) -> bool:
    """Whether ``folder`` holds a finished ``mwl-data synth`` corpus of ``count`` meshes."""
    index = folder / "synth.json"
    return index.is_file() and len(json.loads(index.read_text())["meshes"]) == count


def synth_meshes(folder: Path) -> list[Path]:
    """The meshes of a ``mwl-data synth`` corpus, in order."""
    return sorted(folder.glob("synth-*.obj"))


def prepare_shards(
    run: Runner, sources: Iterable[Path], listing: Path, shards: Path, partition: str, *options: str
) -> Path:
    """``mwl-data prepare`` of ``sources`` (written to ``listing``) into ``shards`` for the
    tokenizer ``partition`` (``"4,8"``), with more of its ``options``; it resumes. The shards."""
    write_listing(listing, sources)
    run(MWL_DATA, "prepare", str(listing), str(shards), "--tokenizer-partition", partition, *options)
    return shards


def predicted(predictions: Path, meshes: Iterable[Path]) -> list[Path]:
    """Those of ``meshes`` whose output ``predictions/<stem>.obj`` exists."""
    return [p for p in meshes if (predictions / f"{p.stem}.obj").is_file()]


def render_sheet(
    run: Runner, predictions: Path, meshes: Sequence[Path], sheet: Path, title: str, cell_size: int
) -> Path:
    """``mwl-data render`` of ``meshes`` (grey), each beside its output ``predictions/<stem>.obj``
    (blue), one row each, into the PNG ``sheet``."""
    outputs = [str(predictions / f"{p.stem}.obj") for p in meshes]
    argv = [*outputs, "--reference", *[str(p) for p in meshes]]
    run(MWL_DATA, "render", *argv, "--out", str(sheet), "--title", title, "--cell-size", str(cell_size))
    return sheet
