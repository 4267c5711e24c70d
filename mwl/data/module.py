"""``MeshDataModule``: the train/val/test batches and the prediction inputs, wired for
Lightning (setup, the per-epoch plan, the state that resumes the data order)."""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import TYPE_CHECKING, Literal

import lightning as L
import numpy as np
import torch
from lightning.pytorch.utilities import rank_zero_info, rank_zero_warn
from torch.utils.data import DataLoader

from mwl.augment import ROTATIONS
from mwl.data.batching import CostModel
from mwl.data.loading import (
    WORKER_STARTS,
    OnlineAugmentation,
    ShardBatches,
    _PositionedLoader,
    worker_context,
)
from mwl.data.shards import (
    ShardIndex,
    check_tokenizer,
    resolve_shards,
    shard_tokenizer_config,
    sibling_val_spec,
)
from mwl.data.streaming import StreamBatches, stream_locations
from mwl.schema import parent_of

if TYPE_CHECKING:  # annotations only: the data code runs without the model
    from mwl.model.config import ModelConfig
    from mwl.predict import MeshPredictionWriter

DEFAULT_PREDICT_POINTS = 8192  # points per input when --data.num_points is null
GIB = 2**30


class MeshDataModule(L.LightningDataModule):
    """Train/val/test batches from prepared shards, plus prediction inputs for ``mwl predict``.

    Args:
        train: Train shards: a directory holding ``index.json`` (or ``train-*.tar``), a brace
            pattern such as ``shards/train-{000000..000009}.tar``, or a list of these.
        val: Validation shards; default: the ``val-*`` shards beside the train shards.
        test: Test shards; default: the validation shards.
        predict: Prediction inputs (meshes or point clouds): files, folders, globs or a
            ``.txt`` list; read by ``mwl predict`` (see ``mwl.predict``).
        max_tokens: Token budget per batch: ``batch size * longest sequence`` stays within it.
        max_batch_size: At most this many meshes per batch.
        max_memory_gb: Memory budget per batch (GiB): the model's predicted peak of a training
            step on the batch (:mod:`mwl.model.memory`: parameters, optimizer, activations of
            this architecture and precision) stays within it, as well as ``max_tokens``. Needs
            the model and its memory model (:meth:`attach`). ``None``: tokens only. Either way,
            with a memory model the predicted cost of the costliest training batch is logged at
            start-up.
        max_length: Drop samples with more token rows than this (``None``: keep all).
        num_points: Points per sample fed to the point encoder (random subset for training;
            ``None``: all stored points).
        bucket_size: Samples sorted by length together before packing (larger: less padding,
            less randomness in batch composition).
        shuffle: Shuffle training samples (seeded by ``seed`` and the epoch).
        seed: Seed of the data order; with the epoch it fixes every batch.
        num_workers: DataLoader worker processes per rank.
        worker_start: How the training and evaluation workers start, each epoch anew.
            ``forkserver`` (the default) forks them from a small server process that has
            imported ``mwl.data`` once. ``fork`` forks them from the training process: each worker
            then keeps the pages of the process's heap as they were when it forked, while training
            overwrites them, so host memory reaches about (1 + workers) times the heap
            (docs/training.md, "Host memory"). ``spawn`` starts each one afresh.
        augment_rotation: Online augmentation of the training samples in the workers (``none``:
            off): ``up`` rotates about ``up_axis`` by a random angle, ``so3`` uniformly; each
            sample is then re-quantised, re-tokenized, re-voxelized and re-sampled, deterministic
            per (seed, epoch, record). Needs shards prepared with ``--store-mesh``.
        augment_scale: Per-axis random scale range of the online augmentation; ``(1, 1)``: none.
        up_axis: The up axis of ``augment_rotation: up``.
        stream: Read the train shards front to back instead of by byte offset
            (:mod:`mwl.data.streaming`): for ``pipe:`` commands (``pipe:aws s3 cp s3://b/train-000000.tar
            -``, brace patterns expand), stores without range reads and ``.tar.gz`` shards. Same
            budgets; no start-up index; batches packed within buffers of ``bucket_size``.
        stream_batches: Batches per rank and epoch in the streaming mode (required there): every
            rank trains on exactly this many, cycling through its shards, so DDP never waits.
        pairs: The train shards hold preference pairs (``mwl-data pairs``): training batches are
            ``PreferenceBatch``es of chosen and rejected sequences, what ``model.preference``
            (DPO) trains on; a pair counts ``2 * max(chosen, rejected)`` rows of ``max_tokens``
            and one item of ``max_batch_size``. Validation and test read their shards as usual.
            Off: the same shards train as plain samples of their chosen sequences (rejection
            sampling fine-tuning). See docs/posttraining.md.
    """

    def __init__(
        self,
        train: str | list[str] | None = None,
        val: str | list[str] | None = None,
        test: str | list[str] | None = None,
        predict: str | list[str] | None = None,
        max_tokens: int = 8192,
        max_batch_size: int = 4,
        max_memory_gb: float | None = None,
        max_length: int | None = None,
        num_points: int | None = 4096,
        bucket_size: int = 256,
        shuffle: bool = True,
        seed: int = 0,
        num_workers: int = 2,
        worker_start: Literal["forkserver", "spawn", "fork"] = "forkserver",
        augment_rotation: Literal["none", "up", "so3"] = "none",
        augment_scale: tuple[float, float] = (1.0, 1.0),
        up_axis: Literal["x", "y", "z"] = "y",
        stream: bool = False,
        stream_batches: int | None = None,
        pairs: bool = False,
    ) -> None:
        super().__init__()
        if pairs and stream:
            raise ValueError("data.pairs reads pairs by offset: it cannot be combined with data.stream")
        if pairs and max_memory_gb is not None:
            raise ValueError(
                "data.max_memory_gb does not price preference pairs (a chosen and a rejected sequence"
                " a pair, and the frozen reference's forward besides): budget them with data.max_tokens"
            )
        if augment_rotation not in ROTATIONS:
            raise ValueError(f"augment_rotation must be one of {ROTATIONS}, got {augment_rotation!r}")
        if not 0 < augment_scale[0] <= augment_scale[1]:
            raise ValueError(f"augment_scale must be (low, high) with 0 < low <= high, got {augment_scale}")
        if max_tokens < 1 or max_batch_size < 1 or bucket_size < 1:
            raise ValueError("max_tokens, max_batch_size and bucket_size must be positive")
        if max_memory_gb is not None and max_memory_gb <= 0:
            raise ValueError(f"max_memory_gb must be positive, got {max_memory_gb}")
        self.save_hyperparameters()
        self.train = train
        self.val = val
        self.test = test
        self.predict = predict
        self.max_tokens = max_tokens
        self.max_batch_size = max_batch_size
        self.max_memory_gb = max_memory_gb
        self.max_length = max_length
        self.num_points = num_points
        self.bucket_size = bucket_size
        self.shuffle = shuffle
        self.seed = seed
        if worker_start not in WORKER_STARTS:
            raise ValueError(f"worker_start must be one of {WORKER_STARTS}, got {worker_start!r}")
        self.num_workers = num_workers
        self.worker_start = worker_start
        self.augment_rotation = augment_rotation
        self.augment_scale = (float(augment_scale[0]), float(augment_scale[1]))
        self.up_axis = up_axis
        self.stream, self.stream_batches = stream, stream_batches
        self.pairs = pairs
        self.model_config: ModelConfig | None = None  # the model fed (attach)
        self.writer: MeshPredictionWriter | None = None  # the prediction writer (attach)
        self.cost: Callable[[ModelConfig, str, int, bool], CostModel] | None = None  # memory model (attach)
        # prediction deals inputs to ranks, so a rank may get none (training ranks never do)
        self.allow_zero_length_dataloader_with_multiple_devices = True
        self._indexes: dict[str, ShardIndex] = {}
        self._resume: dict | None = None
        self._train_batches: ShardBatches | None = None
        self._served = 0  # training batches of the current epoch handed to the model

    def attach(
        self,
        config: ModelConfig,
        writer: MeshPredictionWriter | None = None,
        cost: Callable[[ModelConfig, str, int, bool], CostModel] | None = None,
    ) -> None:
        """Name the model this DataModule feeds, for ``mwl predict`` the writer of its outputs,
        and the memory model that prices its batches.

        The architecture's tokenizer is checked against the shards' and drives online
        augmentation and the prediction grid; the writer's seed fixes each input's points, and
        its finished outputs are skipped. ``cost(config, precision, points, ddp)`` builds what
        prices batches for ``max_memory_gb`` (and the start-up report of the costliest one), at
        the trainer's precision and world size: ``mwl.model.memory.BatchCost`` (the data code
        takes any :class:`~mwl.data.batching.CostModel`, so that it never imports the model).
        ``mwl`` calls this; in Python call it before ``trainer.fit`` / ``predict``, e.g.
        ``data.attach(module.config, cost=BatchCost)``.
        """
        self.model_config, self.writer, self.cost = config, writer, cost

    # ---- shards

    def split_spec(self, split: str) -> str | list[str] | None:
        """What the user named for ``split``, with the defaults (val beside train, test = val)."""
        if split == "train":
            return self.train
        if split == "val":
            return (
                self.val if self.val is not None else (sibling_val_spec(self.train) if self.train else None)
            )
        return self.test if self.test is not None else self.split_spec("val")

    def _tokenizer_config(self) -> dict | None:
        return self.model_config.tokenizer().config() if self.model_config is not None else None

    def index(self, split: str) -> ShardIndex | None:
        """The (cached) index of ``split``; ``None`` when the split has no shards."""
        if split not in self._indexes:
            spec = self.split_spec(split)
            if spec is None:
                if split == "train":
                    raise ValueError("MeshDataModule: no train shards given (--data.train DIR_OR_PATTERN)")
                return None
            shards = resolve_shards(spec, "train" if split == "train" else "val")
            if not shards:
                if split == "train":
                    raise ValueError(f"no train shards in {spec}")
                return None
            expected = self._tokenizer_config()
            if expected is not None:
                check_tokenizer(shards, expected)
            self._indexes[split] = ShardIndex.build(shards, self.max_length)
            rank_zero_info(f"{split}: {len(self._indexes[split])} samples in {len(shards)} shards")
        return self._indexes[split]

    def setup(self, stage: str) -> None:
        splits = {"fit": ("train", "val"), "validate": ("val",), "test": ("test",)}.get(stage, ())
        if self.stream:
            splits = tuple(s for s in splits if s != "train")  # the stream needs no index
        if splits and self.model_config is None and self.trainer is not None:
            rank_zero_warn(
                "MeshDataModule.attach(model.config) was not called: the shards' tokenizer is not"
                " checked against the model's (mwl fit attaches it)"
            )
        for split in splits:
            self.index(split)

    # ---- loaders

    def _distributed(self) -> tuple[int, int]:
        trainer = self.trainer
        if trainer is not None:
            return trainer.world_size, trainer.global_rank
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            return torch.distributed.get_world_size(), torch.distributed.get_rank()
        return 1, 0

    def batches(self, split: str) -> ShardBatches | StreamBatches | None:
        """This rank's batch stream of ``split`` (training shuffles, evaluation does not)."""
        if split == "train" and self.stream:
            return self._stream()
        index = self.index(split)
        if index is None:
            return None
        augmentation = self._augmentation(index.paths[0]) if split == "train" else None
        cost = self._budget()
        pairs = self.pairs and split == "train"
        dataset = ShardBatches(
            index,
            shuffle=self.shuffle and split == "train",
            pairs=pairs,
            max_length=self.max_length,
            **self._loading_args(augmentation, None if pairs else cost),
        )
        if split == "train" and cost is not None and not pairs:
            self._report_memory(dataset, cost)
        return dataset

    def _stream(self) -> StreamBatches:
        """The streaming mode's training batches (:mod:`mwl.data.streaming`)."""
        if self.stream_batches is None:
            raise ValueError(
                "streaming needs --data.stream_batches: the batches every rank trains on per epoch"
                " (about samples / (world size x samples per batch))"
            )
        shards = stream_locations(self.split_spec("train"))
        rank_zero_info(
            f"train: streaming {len(shards)} shards, {self.stream_batches} batches per rank and epoch"
        )
        return StreamBatches(
            shards,
            batches=self.stream_batches,
            shuffle=self.shuffle,
            max_length=self.max_length,
            expected_tokenizer=self._tokenizer_config(),
            **self._loading_args(self._augmentation(None), self._budget()),
        )

    def _loading_args(self, augmentation: OnlineAugmentation | None, cost: CostModel | None) -> dict:
        """What both training batch streams take alike: the budgets, the points, the seed, this
        rank's place, the augmentation and the memory model."""
        world_size, rank = self._distributed()
        return dict(
            max_tokens=self.max_tokens,
            max_batch_size=self.max_batch_size,
            bucket_size=self.bucket_size,
            seed=self.seed,
            num_points=self.num_points,
            world_size=world_size,
            rank=rank,
            augmentation=augmentation,
            cost=cost,
            max_bytes=None if self.max_memory_gb is None else self.max_memory_gb * GIB,
        )

    def _augmentation(self, first_shard: str | None) -> OnlineAugmentation | None:
        """The online augmentation of training samples (``None``: off); its tokenizer is the
        model's, else that of the shards beside ``first_shard``."""
        if self.augment_rotation == "none" and self.augment_scale == (1.0, 1.0):
            return None
        tokenizer = self._tokenizer_config()
        if tokenizer is None and first_shard is not None:
            tokenizer = shard_tokenizer_config(parent_of(first_shard))
        if tokenizer is None:
            raise ValueError(
                "online augmentation needs the model's tokenizer: call attach(model.config) first"
            )
        return OnlineAugmentation(tokenizer, self.augment_rotation, self.augment_scale, self.up_axis)

    def _budget(self) -> CostModel | None:
        """The attached memory model of the architecture, at the trainer's precision and world size,
        that prices batches (None when none is attached; an error when ``max_memory_gb`` needs one)."""
        if self.model_config is None or self.cost is None:
            if self.max_memory_gb is not None:
                raise ValueError(
                    "max_memory_gb needs the model's architecture and memory model: call"
                    " attach(model.config, cost=mwl.model.memory.BatchCost) first (mwl fit does)"
                )
            return None
        world_size, _ = self._distributed()
        return self.cost(
            self.model_config, self._precision(), self.num_points or DEFAULT_PREDICT_POINTS, world_size > 1
        )

    def _precision(self) -> str:
        trainer = self.trainer
        return "bf16" if trainer is not None and str(trainer.precision).startswith("bf16") else "fp32"

    def _report_memory(self, dataset: ShardBatches, cost: CostModel) -> None:
        """Log what the costliest batch of epoch 0 will take (and warn when it exceeds the budget)."""
        index, plan, config = dataset.index, dataset.plan(0), self.model_config
        costs = [cost.bytes(zip(index.lengths[r], index.voxels[r], strict=True)) for r in plan]
        worst = int(np.argmax(costs))
        rows = plan[worst]
        message = (
            f"train: the costliest of {len(costs)} batches ({len(rows)} samples, up to "
            f"{int(index.lengths[rows].max())} rows) is predicted to take {costs[worst] / GIB:.1f} GiB per "
            f"device ({self._precision()}, grad_checkpointing {_on(config.grad_checkpointing)}, "
            f"encoder_checkpointing {_on(config.encoder_checkpointing)}; mwl.model.memory)"
        )
        if config.vertex_pointer:
            message += "; the vertex pointer's scores (samples x rows^2 per level) are not counted"
        if config.coverage_bias:
            message += "; the coverage bias's counts (rows x cells per level) are not counted"
        rank_zero_info(message)
        if self.max_memory_gb is not None and costs[worst] > self.max_memory_gb * GIB:
            over = sum(c > self.max_memory_gb * GIB for c in costs)
            rank_zero_warn(
                f"{over} single-sample batches exceed max_memory_gb={self.max_memory_gb}: lower "
                "data.max_length or turn on model.arch.grad_checkpointing / encoder_checkpointing"
            )

    def _loader(self, dataset: ShardBatches, position: Callable[[], tuple[int, int]]) -> DataLoader:
        return _PositionedLoader(
            dataset,
            position,
            num_workers=self.num_workers,
            multiprocessing_context=worker_context(self.worker_start) if self.num_workers else None,
        )

    def train_dataloader(self) -> DataLoader:
        self._train_batches = self.batches("train")
        return self._loader(self._train_batches, self._train_position)

    def val_dataloader(self) -> DataLoader | list:
        dataset = self.batches("val")
        return [] if dataset is None else self._loader(dataset, lambda: (0, 0))

    def test_dataloader(self) -> DataLoader | list:
        dataset = self.batches("test")
        return [] if dataset is None else self._loader(dataset, lambda: (0, 0))

    def predict_dataloader(self) -> DataLoader:
        from mwl.predict import prediction_loader

        if self.predict is None:
            raise ValueError("MeshDataModule: no prediction inputs given (--data.predict FILES_OR_FOLDERS)")
        if self.model_config is None:
            raise ValueError(
                "MeshDataModule: prediction needs the model: call attach(model.config, writer) first"
                " (mwl predict does; the model's grid sets the voxel resolution)"
            )
        world_size, rank = self._distributed()
        writer = self.writer  # its seed and its finished outputs
        return prediction_loader(
            self.predict,
            resolution=self.model_config.resolution,
            num_points=self.num_points or DEFAULT_PREDICT_POINTS,
            num_workers=self.num_workers,
            batch_size=self.max_batch_size,
            seed=writer.sampling.seed if writer is not None else 0,
            world_size=world_size,
            rank=rank,
            is_done=writer.is_done if writer is not None else None,
            check_shards=lambda shards: check_tokenizer(shards, self._tokenizer_config()),
            exclude=writer.output_dir if writer is not None else None,
        )

    # ---- resumable data order

    def _train_position(self) -> tuple[int, int]:
        """(epoch, batches already trained in it) for the epoch about to start."""
        trainer = self.trainer
        epoch = trainer.current_epoch if trainer is not None else 0
        resume, self._resume = self._resume, None
        position = self._resumed_position(resume) if resume is not None else (epoch, 0)
        self._served = position[1]
        return position

    def _resumed_position(self, resume: dict) -> tuple[int, int]:
        """Where the interrupted run's saved position ``resume`` (``state_dict``) continues."""
        world_size, _ = self._distributed()
        if resume["world_size"] != world_size or resume["seed"] != self.seed:
            warnings.warn(
                f"resuming with world_size={world_size}, seed={self.seed} instead of "
                f"{resume['world_size']}, {resume['seed']}: the data order differs from the interrupted run",
                stacklevel=2,
            )
        if resume["batches"] >= len(self._train_batches):
            return resume["epoch"] + 1, 0
        return resume["epoch"], resume["batches"]

    def state_dict(self) -> dict:
        """Where the training data order stands: saved in every checkpoint."""
        trainer = self.trainer
        if trainer is None or self._train_batches is None:
            return {}
        world_size, _ = self._distributed()
        return {
            "epoch": trainer.current_epoch,
            "batches": self._served,
            "world_size": world_size,
            "seed": self.seed,
        }

    def on_before_batch_transfer(self, batch, dataloader_idx: int):
        """Count the training batches the model receives (the resume position of ``state_dict``)."""
        if self.trainer is not None and self.trainer.training:
            self._served += 1
        return batch

    def load_state_dict(self, state_dict: dict) -> None:
        self._resume = dict(state_dict) if state_dict else None


def _on(switch: bool) -> str:
    return "on" if switch else "off"
