"""Predicted memory of one training step: how many bytes a batch costs before it is run.

A training step holds the parameters, their gradients and the two AdamW moments (16 bytes
per parameter, 4 more for DDP's gradient buckets, 2 more for the bf16 weight copies autocast
keeps), the tensors autograd saves for the backward pass, and for a moment in the backward
pass the gradients of the largest of them. The saved tensors scale with a handful of sizes
of the batch (:class:`BatchShape`): decoder positions (every sample padded to the longest,
plus the condition tokens), the rows each level head scores, the occupied voxels of every
encoder stage, and the padded slots of the attention groups (windows of the sparse encoder,
parent cells of the level heads), which the code pads to the largest group of the batch.

Each part of the model (:data:`GROUPS`) saves ``sum(units * bytes per unit)``: the units
are products of a batch size and a width of the config (``decoder positions x blocks x
dim``, ``window slots x encoder heads``, …, see :func:`columns`) and the bytes per unit
(:data:`COEFFICIENTS`) are fitted by ``benchmarks/memory_calibration.py``, which counts the
bytes autograd saves (``torch.autograd.graph.saved_tensors_hooks``) in the real model on the
CPU for several configs and batches and solves a non-negative least-squares problem per part.
``python -m benchmarks.memory_calibration`` reruns that fit.

Sizes come either exactly from a batch (:func:`batch_shape`) or from the two counts the
shards' record tables hold per sample, token rows and voxels (:func:`estimated_sample`,
with conservative factors measured on real meshes, see ``docs/training.md``).
``mwl-data memory SHARDS --preset paper`` or ``--config configs/paper.yaml
--faces 16000`` prints what the largest batch costs.

The package, one job a module: :mod:`~mwl.model.memory.shapes` (the sizes of a batch),
:mod:`~mwl.model.memory.estimate` (bytes from sizes), :mod:`~mwl.model.memory.coefficients`
(the stored fit) and :mod:`~mwl.model.memory.cost` (:class:`BatchCost`, what batching packs
with; ``mwl.data`` takes it through its ``CostModel`` protocol and never imports this package).
It depends on the model's config and, to count parameters and to group a real batch as the
model does, on the model's modules; the measurement and the command line are tools in
``benchmarks/``. Its public names are importable from here.
"""

from mwl.model.memory.coefficients import COEFFICIENTS
from mwl.model.memory.cost import BatchCost
from mwl.model.memory.estimate import (
    GIB,
    GROUPS,
    PRECISIONS,
    MemoryEstimate,
    Precision,
    backward_bytes,
    columns,
    estimate_batch_bytes,
    estimate_bytes,
    parameter_counts,
    predicted_saved,
    static_bytes,
)
from mwl.model.memory.shapes import (
    GROUP_FILL,
    QUERY_SLOTS_PER_ROW,
    STAGE_FITS,
    VERTEX_SHARE,
    WINDOW_FILL,
    BatchShape,
    BatchSizes,
    SampleShape,
    batch_shape,
    combine,
    estimated_sample,
    level_resolutions,
    sample_shapes,
    stage_resolutions,
)

__all__ = [
    "COEFFICIENTS",
    "GIB",
    "GROUPS",
    "GROUP_FILL",
    "PRECISIONS",
    "QUERY_SLOTS_PER_ROW",
    "STAGE_FITS",
    "VERTEX_SHARE",
    "WINDOW_FILL",
    "BatchCost",
    "BatchShape",
    "BatchSizes",
    "MemoryEstimate",
    "Precision",
    "SampleShape",
    "backward_bytes",
    "batch_shape",
    "columns",
    "combine",
    "estimate_batch_bytes",
    "estimate_bytes",
    "estimated_sample",
    "level_resolutions",
    "parameter_counts",
    "predicted_saved",
    "sample_shapes",
    "stage_resolutions",
    "static_bytes",
]
