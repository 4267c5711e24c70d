"""How meshes are sampled at prediction time: the settings the writer owns, each input's
random stream, and the progress of a long generation."""

from __future__ import annotations

import hashlib
import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass

import torch

log = logging.getLogger("mwl.predict")


@dataclass(frozen=True)
class SamplingConfig:
    """How meshes are sampled; owned by the prediction writer (see :mod:`mwl.predict`)."""

    temperature: float = 0.5
    top_p: float | None = None
    top_k: int | None = None
    seed: int = 0
    max_faces: int = 8000
    max_steps: int | None = None
    scaffold: bool | None = None
    orient: bool = True
    surface: bool = False

    @property
    def steps_limit(self) -> int:
        """Decoding rows allowed: ``max_steps``, else ``2 * max_faces`` (a mesh needs ~1.6 rows per face)."""
        return self.max_steps if self.max_steps is not None else 2 * self.max_faces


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
