"""`MeshDataModule`: token-budget batches of prepared samples from webdataset shards (docs/data.md).

Why random access by default: every rank must see the same number of
batches per epoch (or DDP deadlocks in the gradient all-reduce), batches are
bounded by a token budget, and ``--ckpt_path last`` must resume the data order
exactly. All three need the per-sample sequence lengths before the epoch starts,
so the shards are indexed once (tar headers + the 128-byte ``tokens.npy`` header
of every sample, no payload is read; or their record tables) and then read by
offset, from a file system or an fsspec URL. Sources that can only be read front to
back (``pipe:``, ``.tar.gz``) take the streaming mode (:mod:`mwl.data.streaming`:
``stream=True``), which keeps the budgets and the equal batch counts but packs within
buffers.

Per epoch, every rank computes the same global plan from ``(seed, epoch)``:
shuffle, sort by length inside buffers of ``bucket_size`` samples, pack greedily
into batches whose padded size ``B * max(L)`` stays within ``max_tokens`` (and
``B <= max_batch_size``, and with ``max_memory_gb`` whose predicted training-step
memory stays within it: a :class:`CostModel` such as ``mwl.model.memory.BatchCost``, attached by
``mwl fit``; this package never imports the model), shuffle the batches, cycle or truncate the list to a
fixed ``world_size * batches_per_rank`` and deal batch ``i`` to rank
``i % world_size``. Worker ``w`` of a rank loads that rank's batches ``w, w +
num_workers, …``; the DataLoader's round-robin over workers keeps the plan order.
"""

from mwl.data.batching import CostModel, collate, deal_batches, pack_batches
from mwl.data.loading import OnlineAugmentation, ShardBatches
from mwl.data.module import MeshDataModule
from mwl.data.shards import (
    ShardIndex,
    check_tokenizer,
    resolve_shards,
    shard_tokenizer_config,
    sibling_val_spec,
)
from mwl.data.streaming import StreamBatches, stream_locations

__all__ = [
    "resolve_shards",
    "sibling_val_spec",
    "shard_tokenizer_config",
    "check_tokenizer",
    "ShardIndex",
    "CostModel",
    "pack_batches",
    "deal_batches",
    "collate",
    "OnlineAugmentation",
    "ShardBatches",
    "StreamBatches",
    "stream_locations",
    "MeshDataModule",
]
