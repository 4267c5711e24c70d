"""`MeshWeaverModule`: the LightningModule that trains, evaluates and samples a `MeshWeaver`.

The architecture is one typed ``ModelConfig`` (``model.arch``): every field shows in
``mwl fit --help`` with its docstring, unknown fields fail when the command line is
parsed, and ``--print_config`` prints the resolved architecture. Named sizes
(``--preset tiny|small|paper``, :mod:`mwl.cli`) only choose the fields' starting values.
Subvolume pruning is the model's ``prune_subvolumes`` switch: the loss the model returns
is already the pruned one (docs/model.md), and every per-level loss and accuracy it
reports is logged.

Sampling settings for ``predict`` are deliberately *not* hyper-parameters of
this module: LightningCLI restores a checkpoint's hyper-parameters over the
command line, so they live on the prediction writer (``mwl.predict``).
"""

from __future__ import annotations

import glob
import math
import os
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import lightning as L
import torch
from lightning.pytorch.plugins.io import TorchCheckpointIO

from mwl.batch import MeshBatch, PreferenceBatch
from mwl.io import atomic_write
from mwl.model import MeshWeaver, ModelConfig
from mwl.model.generate import DEFAULT_SAMPLING
from mwl.predict import GenerationProgress, PredictBatch, SamplingConfig, candidate_name, input_seed
from mwl.preference import PreferenceConfig, focus_rows, frozen_reference, preference_loss
from mwl.pretrained import load_state, read_pretrained


class MeshWeaverModule(L.LightningModule):
    """MeshWeaver with AdamW, linear warm-up and cosine decay (paper: 1e-4 -> 1e-5).

    Args:
        arch: The architecture; ``None``: the ``tiny`` preset, or with ``init_weights`` the
            source's architecture (on the command line it is always resolved: ``--preset``,
            ``--model.init_weights``, :mod:`mwl.cli`). From Python:
            ``MeshWeaverModule(ModelConfig.preset("small", dim=384))``.
        lr: Peak learning rate, reached after ``warmup_steps``.
        min_lr: Final learning rate of the cosine decay.
        warmup_steps: Linear warm-up steps from 0 to ``lr``.
        decay_steps: Steps of the cosine decay after warm-up; ``None``: until the end of training
            (``trainer.max_steps``, else the estimate from epochs x batches).
        weight_decay: AdamW weight decay of the Linear and Embedding weights; biases, norm scales
            and the model's own learned vectors and tokens get none (:func:`decay_groups`).
        betas: AdamW betas.
        init_weights: Weights to start from: a Lightning checkpoint, a folder written by
            ``mwl export`` or a Hub repo id (``mwl[hub]``). On the command line its
            architecture is the starting value of ``arch`` (fields given explicitly still
            apply, e.g. training switches, and must keep the parameter shapes). Optimizer,
            schedule and step count start fresh (fine-tuning, a longer schedule after a
            finished run); with ``mwl predict`` it loads exported weights without a Lightning
            checkpoint. Checkpoints of the run hold the resolved architecture and the
            weights, so they never need the source again.
        compile: Compile every transformer block of the decoder and both encoders with
            ``torch.compile(dynamic=True)`` (:func:`compile_blocks`); a training switch, not
            part of the architecture: checkpoints load with it on or off.
        preference: Post-training by DPO on preference pairs (``mwl-data pairs``, with
            ``data.pairs: true``) against a frozen reference model (``preference.reference``,
            default ``init_weights``); ``None``: maximum likelihood. Validation stays the
            teacher-forced loss of the validation shards. See docs/posttraining.md.
    """

    def __init__(
        self,
        arch: ModelConfig | None = None,
        lr: float = 1e-4,
        min_lr: float = 1e-5,
        warmup_steps: int = 1000,
        decay_steps: int | None = None,
        weight_decay: float = 0.1,
        betas: tuple[float, float] = (0.9, 0.95),
        init_weights: str | None = None,
        compile: bool = False,
        preference: PreferenceConfig | None = None,
    ) -> None:
        super().__init__()
        if not 0 <= min_lr <= lr:
            raise ValueError(f"need 0 <= min_lr <= lr, got min_lr={min_lr}, lr={lr}")
        if isinstance(arch, dict):  # Lightning's load_from_checkpoint passes the saved dicts
            arch = ModelConfig.from_dict(arch)
        if isinstance(preference, dict):
            preference = PreferenceConfig(**preference)
        if arch is not None and not isinstance(arch, ModelConfig):
            raise TypeError(f"arch must be a ModelConfig, got {type(arch).__name__}")
        if preference is not None and (preference.reference or init_weights) is None:
            raise ValueError(
                "model.preference needs a reference model: set preference.reference or init_weights"
            )
        start = read_pretrained(init_weights) if init_weights else None
        if arch is None:
            arch = ModelConfig.from_dict(start.model) if start is not None else ModelConfig.preset("tiny")
        self.save_hyperparameters()
        self.hparams["init_weights"] = None  # the weights travel in the checkpoint itself
        if preference is not None:  # a resumed run finds it again, from any working directory
            reference = preference.reference or str(init_weights)
            if Path(reference).exists():
                reference = str(Path(reference).resolve())
            preference = replace(preference, reference=reference)
        self.preference = preference
        self.hparams["preference"] = None if preference is None else asdict(preference)
        self._reference: list[torch.nn.Module] = []  # the frozen reference, built on first use
        self.init_weights_steps = start.steps if start is not None else 0
        self.sampling: SamplingConfig = DEFAULT_SAMPLING  # predict_step's; the writer hands its own over
        self.config = replace(arch)  # a copy: later changes to the caller's do not reach the model
        self.hparams["arch"] = self.config.to_dict()  # plain values: checkpoints load with weights_only
        self.tokenizer = self.config.tokenizer()  # what the model reads and writes (= the shards' stats.json)
        self.model = MeshWeaver(self.config)
        if compile:
            compile_blocks(self.model)
        if start is not None:
            load_state(self.model, start)

    def setup(self, stage: str) -> None:
        """Write checkpoints whole or not at all (:class:`AtomicCheckpointIO`), unless the
        trainer was given a checkpoint writer of its own."""
        strategy = self.trainer.strategy
        if type(strategy.checkpoint_io) is TorchCheckpointIO:
            strategy.checkpoint_io = AtomicCheckpointIO()

    # ---- training and evaluation

    def _step(self, batch: MeshBatch, stage: str) -> torch.Tensor:
        out = self.model(batch)
        train = stage == "train"
        for name, value in out.items():
            self.log(
                f"{stage}/{name}",
                value,
                batch_size=batch.batch_size,
                on_step=train,
                on_epoch=not train,
                prog_bar=name == "loss",
                sync_dist=not train,
            )
        if train:
            self.log(
                "train/tokens",
                batch.token_count(),  # a device tensor: logging it makes no host sync
                batch_size=batch.batch_size,
                on_step=True,
            )
        return out["loss"]

    def training_step(self, batch: MeshBatch | PreferenceBatch, batch_idx: int) -> torch.Tensor:
        if (self.preference is not None) != isinstance(batch, PreferenceBatch):
            raise ValueError(
                "model.preference trains on preference pairs and needs data.pairs: true (and the"
                " other way round); see docs/posttraining.md"
            )
        if isinstance(batch, PreferenceBatch):
            return self._preference_step(batch)
        return self._step(batch, "train")

    def _preference_step(self, batch: PreferenceBatch) -> torch.Tensor:
        """DPO on a batch of pairs: both halves scored by the policy and the frozen reference."""
        both = batch.both
        focus = focus_rows(self.model.grid, both.tokens, both.lengths) if self.preference.mask else None
        policy = self.model.sequence_logprobs(both, focus)  # (2B,)
        with torch.no_grad():
            reference = self.reference_model().sequence_logprobs(both, focus)  # (2B,)
        rows = both.lengths if focus is None else focus.sum(1)  # (2B,) the rows each sum covers
        out = preference_loss(policy, reference, rows, self.preference)
        for name, value in out.items():
            self.log(
                f"train/{name}", value, batch_size=batch.batch_size, on_step=True, prog_bar=name == "loss"
            )
        self.log("train/tokens", batch.token_count(), batch_size=batch.batch_size, on_step=True)
        return out["loss"]

    def reference_model(self) -> torch.nn.Module:
        """The frozen reference of ``preference`` on this module's device (built on first use;
        not a submodule, so it is in no checkpoint, optimizer or DDP wrapper)."""
        if not self._reference:
            self._reference.append(frozen_reference(self.preference.reference, self.config, self.device))
        return self._reference[0]

    def validation_step(self, batch: MeshBatch, batch_idx: int) -> torch.Tensor:
        return self._step(batch, "val")

    def test_step(self, batch: MeshBatch, batch_idx: int) -> torch.Tensor:
        return self._step(batch, "test")

    # ---- prediction

    def predict_step(self, batch: PredictBatch, batch_idx: int) -> list[dict[str, Any]]:
        """Generate token arrays for the valid inputs of ``batch`` with ``self.sampling`` (what the
        ``MeshPredictionWriter`` hands over when prediction starts; defaults without one).

        Returns one dict per valid input: ``tokens`` (int array ``[L, n_levels]``), ``candidates``
        (the ``sampling.candidates`` arrays sampled for it, ``tokens`` the first), ``steps``,
        ``seconds`` (the batch's generation time) and ``batch_size``.
        """
        if batch.batch_size == 0:
            return []
        sampling, n = self.sampling, self.sampling.candidates
        names = [candidate_name(item.name, j) for item in batch.items for j in range(n)]
        generators = [
            torch.Generator(device=self.device).manual_seed(input_seed(sampling.seed, name)) for name in names
        ]
        voxel_coords, points = batch.voxel_coords, batch.points  # (M, 4), (B, P, 6)
        if n > 1:  # each input n times: item b becomes rows b * n .. b * n + n - 1
            copies = [torch.cat([voxel_coords[:, :1] * n + j, voxel_coords[:, 1:]], 1) for j in range(n)]
            voxel_coords = torch.cat(copies)
            voxel_coords = voxel_coords[torch.argsort(voxel_coords[:, 0], stable=True)]  # (n M, 4)
            points = points.repeat_interleave(n, 0)  # (n B, P, 6)
        start = time.perf_counter()
        tokens = self.model.generate(
            voxel_coords,
            points,
            sampling,
            generator=generators,
            progress=GenerationProgress(names, self.tokenizer.bos),
        )
        seconds = time.perf_counter() - start
        return [
            {
                "tokens": tokens[i * n],
                "candidates": tokens[i * n : (i + 1) * n],
                "steps": len(tokens[i * n]),
                "seconds": seconds,
                "batch_size": batch.batch_size,
            }
            for i in range(batch.batch_size)
        ]

    # ---- optimisation

    def configure_optimizers(self):
        hp = self.hparams
        decay, no_decay = decay_groups(self.model)
        optimizer = torch.optim.AdamW(
            [{"params": decay, "weight_decay": hp.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
            lr=hp.lr,
            betas=tuple(hp.betas),
            fused=self.device.type == "cuda",
        )
        total = hp.decay_steps if hp.decay_steps is not None else self._total_steps() - hp.warmup_steps
        scheduler = torch.optim.lr_scheduler.LambdaLR(
            optimizer, lambda step: lr_factor(step, hp.warmup_steps, max(total, 1), hp.min_lr / hp.lr)
        )
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}

    def _total_steps(self) -> int:
        trainer = self._trainer
        if trainer is None:
            return self.hparams.warmup_steps + 1
        if trainer.max_steps and trainer.max_steps > 0:
            return trainer.max_steps
        estimate = trainer.estimated_stepping_batches
        return int(estimate) if math.isfinite(estimate) else self.hparams.warmup_steps + 1

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Store the resolved architecture and tokenizer beside the weights (for tools that read checkpoints)."""
        checkpoint["model_config"] = self.config.to_dict()
        checkpoint["tokenizer"] = self.tokenizer.config()
        checkpoint["init_weights_steps"] = self.init_weights_steps

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Before the weights are loaded: take the step count behind the run's start, and check
        that the checkpoint holds this module's architecture (a clear error instead of a list of
        mismatched tensor shapes)."""
        self.init_weights_steps = int(checkpoint.get("init_weights_steps", 0))
        hparams = checkpoint.get("hyper_parameters", {})
        if "arch" not in hparams:
            raise ValueError(
                "the checkpoint's hyper-parameters hold no model arch (a checkpoint written before"
                " the typed architecture, which this version does not read)"
            )
        if ModelConfig.from_dict(checkpoint.get("model_config", hparams["arch"])) != self.config:
            raise ValueError(
                "the checkpoint's architecture differs from the configured model.arch; resume with"
                " --ckpt_path PATH (which restores the checkpoint's model group) or the same config"
            )


class AtomicCheckpointIO(TorchCheckpointIO):
    """Lightning's checkpoint writer, whole or nothing on a local or mounted file system.

    Lightning's own (``TorchCheckpointIO``) writes each checkpoint to ``$TMPDIR`` and then moves
    it into place. Where the checkpoint folder lies on another file system than ``$TMPDIR`` (the
    usual cluster layout: a node-local ``/tmp``, checkpoints on a shared disk) the move is a copy,
    so a full disk or a kill during it leaves a truncated ``last.ckpt`` under its final name, which
    ``--ckpt_path last`` then cannot read; ``$TMPDIR`` must also hold a whole checkpoint. This one
    writes a temporary beside the final name (``.NAME.*.tmp``), flushes it to disk and renames it,
    removes the temporary on any error, and removes the temporaries a killed run left in the folder
    when it first writes there. URLs (``s3://`` …) still go through Lightning's writer.
    ``MeshWeaverModule`` puts it in place of Lightning's default writer (``setup``); with a plain
    ``lightning.Trainer`` and another module, pass ``plugins=[AtomicCheckpointIO()]``.
    """

    def __init__(self) -> None:
        super().__init__()
        self._swept: set[Path] = set()

    def save_checkpoint(self, checkpoint: dict[str, Any], path, storage_options: Any | None = None) -> None:
        if storage_options is not None or "://" in str(path):
            return super().save_checkpoint(checkpoint, path, storage_options)
        path = Path(path)
        if path.parent not in self._swept:  # a killed run's temporaries (.NAME.ckpt.*.tmp)
            for stale in path.parent.glob(f".*{glob.escape(path.suffix)}.*.tmp"):
                stale.unlink(missing_ok=True)
            self._swept.add(path.parent)
        try:
            with atomic_write(path) as handle:
                torch.save(checkpoint, handle)
                handle.flush()
                os.fsync(handle.fileno())
        except Exception as error:  # torch's zip writer hides a failed write behind its own error
            cause = error
            while cause is not None and not isinstance(cause, OSError):
                cause = cause.__context__
            if cause is None:
                raise
            raise OSError(
                cause.errno,
                f"{cause.strerror or cause}: cannot write the checkpoint {path} (nothing was written"
                " under that name; an earlier file of that name is kept)",
            ) from error


DECAYED_LAYERS = (torch.nn.Linear, torch.nn.Embedding, torch.nn.modules.conv._ConvNd)
"""Layers whose ``weight`` gets AdamW's weight decay (:func:`decay_groups`)."""


def decay_groups(model: torch.nn.Module) -> tuple[list[torch.nn.Parameter], list[torch.nn.Parameter]]:
    """``model``'s trainable parameters split by role into AdamW's ``(decay, no_decay)`` groups.

    Decayed: the ``weight`` of every layer in :data:`DECAYED_LAYERS` (Linear, Embedding,
    convolutions). Not decayed: their biases, norm scales (RMSNorm, LayerNorm) and every
    parameter a module holds itself (the cross-attention null slots, the empty-cell and center
    vectors, the point encoder's latent queries, gains). The role comes from the owning module's
    type and the parameter's name, never from its shape: FSDP (Lightning's ``FSDPStrategy`` wraps
    the model before ``configure_optimizers``) turns every parameter into a 1-D view of its
    shard, so a split by ``ndim`` would put them all in the no-decay group. With
    ``use_orig_params=True`` FSDP keeps the modules and the parameter names this reads; without
    it a unit's parameters are one ``_flat_param`` of mixed roles, which raises a ValueError.
    """
    decay: list[torch.nn.Parameter] = []
    no_decay: list[torch.nn.Parameter] = []
    seen: set[int] = set()
    for module_name, module in model.named_modules():
        for name, parameter in module.named_parameters(recurse=False):
            if "_flat_param" in name:
                raise ValueError(
                    f"{module_name}.{name} is an FSDP FlatParameter holding the weights, biases and norm"
                    " scales of a whole unit, which weight decay must tell apart: set use_orig_params: true"
                    " on the FSDPStrategy (as configs/fsdp.yaml does)"
                )
            if not parameter.requires_grad or id(parameter) in seen:
                continue
            seen.add(id(parameter))
            decayed = name == "weight" and isinstance(module, DECAYED_LAYERS)
            (decay if decayed else no_decay).append(parameter)
    return decay, no_decay


def compile_blocks(model: torch.nn.Module) -> int:
    """Compile the repeated blocks of ``model`` in place (``nn.Module.compile``, so parameter
    names and checkpoints stay the same) with dynamic shapes, since sequence lengths and voxel
    counts change every batch; returns how many. Decoder and point-cloud blocks compile whole;
    a sparse-voxel block's window grouping is data dependent and runs eagerly between its
    compiled pieces. Every block instance shares one compiled graph per shape class."""
    from mwl.model.encoder import SparseBlock
    from mwl.model.layers import Block

    blocks = [m for m in model.modules() if isinstance(m, Block | SparseBlock)]
    for block in blocks:
        block.compile(dynamic=True)
    return len(blocks)


def lr_factor(step: int, warmup_steps: int, decay_steps: int, floor: float) -> float:
    """Multiplier of the peak rate: linear warm-up, then cosine from 1 down to ``floor``, then ``floor``."""
    if step < warmup_steps:
        return (step + 1) / warmup_steps
    progress = min(1.0, (step - warmup_steps) / decay_steps)
    return floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * progress))
