"""The fast predicted cost of a batch that batching packs under a memory budget
(:class:`BatchCost`, what ``mwl.data`` takes as its ``CostModel``): the full estimate's affine
forms read off once."""

from __future__ import annotations

from collections.abc import Iterable

from mwl.model.config import ModelConfig
from mwl.model.memory.estimate import (
    Precision,
    backward_bytes,
    parameter_counts,
    predicted_saved,
    static_bytes,
)
from mwl.model.memory.shapes import BatchSizes, SampleShape, combine, estimated_sample


class BatchCost:
    """The predicted bytes of batches of estimated samples, fast enough to pack every epoch's
    batches under a budget (~10 µs a batch): the saved bytes and every backward candidate are
    affine in :meth:`BatchSizes.vector`, so their weights are read off :func:`columns` once, on
    unit records, and each batch costs a dot product per form."""

    def __init__(
        self,
        config: ModelConfig,
        precision: Precision = "bf16",
        points: int = 4096,
        ddp: bool = False,
    ) -> None:
        self.config, self.precision, self.points, self.ddp = config, precision, points, ddp
        self.params = parameter_counts(config)
        self.static = sum(static_bytes(self.params, precision, ddp).values())
        self._samples: dict[tuple[int, int], SampleShape] = {}
        like = combine([estimated_sample(1, 1, config)], points)
        forms = []
        candidates = len(backward_bytes(like, config, precision, config.grad_checkpointing))
        for part in (
            lambda z: sum(predicted_saved(z, config, precision).values()),
            *(
                lambda z, k=k: backward_bytes(z, config, precision, config.grad_checkpointing)[k]
                for k in range(candidates)
            ),
        ):
            base = part(BatchSizes.unit(like, None))
            weights = [part(BatchSizes.unit(like, i)) - base for i in range(len(like.vector()))]
            forms.append((base, weights))
        self._forms = forms

    def sample(self, rows: int, voxels: int) -> SampleShape:
        """The estimated shape of a sample of ``rows`` token rows and ``voxels`` voxels (cached)."""
        key = (int(rows), int(voxels))
        if key not in self._samples:
            self._samples[key] = estimated_sample(key[0], key[1], self.config)
        return self._samples[key]

    def bytes(self, samples: Iterable[tuple[int, int]]) -> float:
        """Predicted peak bytes of one training step on a batch of (rows, voxels) samples."""
        vector = combine([self.sample(r, v) for r, v in samples], self.points).vector()
        saved, *backward = (
            base + sum(w * x for w, x in zip(weights, vector, strict=True)) for base, weights in self._forms
        )
        return self.static + saved + max(backward)
