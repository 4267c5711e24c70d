"""Prediction-time sampling helpers: each input's random stream and the progress of a long
generation (the settings themselves: :class:`mwl.model.generate.SamplingConfig`)."""

from __future__ import annotations

import hashlib
import logging
import time
from collections.abc import Sequence
from dataclasses import fields, replace

import torch

from mwl.model.generate import SamplingConfig

log = logging.getLogger("mwl.predict")


class GenerationProgress:
    """Logs a long generation's progress every ``interval`` seconds: rows decoded, rows/s, an
    estimate of the faces so far (ring rows less two per patch) and how many inputs are done."""

    def __init__(self, names: Sequence[str], bos: int | None, interval: float = 10.0) -> None:
        self.names, self.bos, self.interval = list(names), bos, interval
        self.start = self.last = time.perf_counter()

    def __call__(self, step: int, tokens: torch.Tensor, done: torch.Tensor) -> None:
        now = time.perf_counter()
        if now - self.last < self.interval:
            return
        self.last = now
        rows = (step + 1) * len(self.names)
        faces = ""
        if self.bos is not None:
            level0 = tokens[:, :, 0]
            patches = int((level0 == self.bos).sum())
            ring = int((level0 >= 0).sum()) - int((level0 >= self.bos).sum()) - patches
            faces = f", about {max(ring - patches, 0):,} faces"
        shown = ", ".join(self.names[:3]) + (
            f" and {len(self.names) - 3} more" if len(self.names) > 3 else ""
        )
        log.info(
            "generating %s: %d rows each, %.0f rows/s%s, %d of %d done",
            shown,
            step + 1,
            rows / (now - self.start),
            faces,
            int(done.sum()),
            len(self.names),
        )


def input_seed(seed: int, name: str) -> int:
    """The random stream of one input (its points and its sampling): a function of the run's
    seed and the input's name only, so an output never depends on batch size, order, ranks or
    which inputs a resumed run skips."""
    digest = hashlib.sha256(f"{seed}\0{name}".encode("utf-8", "surrogateescape")).digest()
    return int.from_bytes(digest[:8], "little") >> 1


def candidate_name(name: str, index: int) -> str:
    """The name whose stream (:func:`input_seed`) candidate ``index`` of an input samples with:
    the input's own name for the first, so best of n always contains the single-candidate
    output, and ``name#index`` for the others."""
    return name if index == 0 else f"{name}#{index}"


# How outputs are sampled and decoded under each named protocol. ``mwl``: the settings as given
# (our defaults: the orientation guard and the winding repair on). ``paper``: exactly as the
# MeshWeaver paper samples (temperature 0.5, the generation scaffold, one sample, no guard, no
# snap or stitch, no repair, no refinement, no weld), whatever else the config says. The keys that name a
# ``SamplingConfig`` field replace the ``sampling`` group; the others (rewind, refine, weld) are
# the owner's own decoding settings.
PROTOCOLS = ("mwl", "paper")
PAPER_SETTINGS = {
    "temperature": 0.5,
    "top_p": None,
    "top_k": None,
    "scaffold": True,
    "orient": False,
    "surface": False,
    "coverage": None,
    "snap": 0,
    "stitch": 0,
    "overlap": False,
    "candidates": 1,
    "rewind": False,
    "refine": False,
    "weld": False,
}
SAMPLING_FIELDS = frozenset(field.name for field in fields(SamplingConfig))


def apply_protocol(
    protocol: str, sampling: SamplingConfig, decoding: dict, owner: str
) -> tuple[SamplingConfig, dict]:
    """``sampling`` and ``decoding`` (the decoding keyword arguments of ``owner``, a writer or
    callback: rewind, refine, weld) under ``protocol``: unchanged for ``mwl``; for ``paper``
    every ``SamplingConfig`` field of ``PAPER_SETTINGS`` and every key of it that ``decoding``
    has take the paper's values (``dataclasses.replace``), and each value replaced is logged
    (``sampling.temperature 0.85 -> 0.5``, ``rewind True -> False``)."""
    if protocol not in PROTOCOLS:
        raise ValueError(f"{owner}: protocol must be one of {PROTOCOLS}, got {protocol!r}")
    if protocol == "mwl":
        return sampling, dict(decoding)
    fixed_sampling = {key: value for key, value in PAPER_SETTINGS.items() if key in SAMPLING_FIELDS}
    fixed_decoding = {key: value for key, value in PAPER_SETTINGS.items() if key in decoding}
    replaced = [
        f"sampling.{key} {getattr(sampling, key)!r} -> {value!r}"
        for key, value in fixed_sampling.items()
        if getattr(sampling, key) != value
    ]
    replaced += [
        f"{key} {decoding[key]!r} -> {value!r}"
        for key, value in fixed_decoding.items()
        if decoding[key] != value
    ]
    if replaced:
        log.info("%s: protocol paper sets %s", owner, ", ".join(replaced))
    return replace(sampling, **fixed_sampling), {**decoding, **fixed_decoding}


def writer_flag(option: str) -> str:
    """The ``mwl predict`` flag of one writer setting given as ``KEY=VALUE`` (the ``--writer``
    options of ``mwl-data pairs`` and the benchmarks): ``--writer.sampling.KEY=VALUE`` when
    ``KEY`` is a ``SamplingConfig`` field (``candidates=4``), else ``--writer.KEY=VALUE``
    (``weld=true``, or ``sampling.top_k=8`` as written)."""
    key = option.split("=", 1)[0]
    return f"--writer.sampling.{option}" if key in SAMPLING_FIELDS else f"--writer.{option}"
