"""Lightning callbacks: generation quality (CD, HD, NC, |NC|, success) measured during validation.

Token loss says little about whether sampled meshes look right; ``GenerationEval``
samples meshes for a few validation inputs every N epochs and scores them with
``mwl.metrics`` against the mesh decoded from the same sample's own tokens.

DDP: every rank generates for its own validation samples (``ceil(K / world)``
each), per-rank sums and counts are all-reduced once at the end of the epoch,
and every rank logs the same global means with ``sync_dist=False`` (no second
reduction). All ranks take part in the reduction, so none can hang.
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import lightning.pytorch as pl
import numpy as np
import torch
from lightning.pytorch.trainer.states import TrainerFn

from mwl.batch import MeshBatch
from mwl.geometry import dequantize
from mwl.metrics import ReferenceCache, evaluate_meshes
from mwl.model.generate import DEFAULT_SAMPLING, SamplingConfig
from mwl.predict.sampling import apply_protocol
from mwl.predict.writer import decode_mesh

LOGGED = ("cd", "hd", "nc", "abs_nc")


class GenerationEval(pl.Callback):
    """Generate meshes for ``num_samples`` validation inputs every ``every_n_epochs`` epochs and log metrics.

    Logs ``{prefix}/cd``, ``/hd``, ``/nc``, ``/abs_nc`` (means over meshes that
    could be scored; NaN when none could), ``{prefix}/success`` (share of
    generated meshes with at least one face), ``{prefix}/truncated`` (share cut at the
    ``max_steps`` row limit before their EOS: their metrics score a partial mesh) and
    ``{prefix}/count``. References
    are sampled once and cached (``preset="10k"`` by default: ~30 ms a mesh).
    The results of the last run are kept in ``self.results`` (one dict per mesh).

    Args:
        every_n_epochs: run after every n-th training epoch (never in the sanity check;
            always in a stand-alone ``validate``).
        num_samples: validation inputs to generate for, over all ranks together.
        preset: ``mwl.metrics`` preset (``default``, ``10k``, ``bpt``).
        normalize: ``each`` (protocol default) or ``reference``.
        sampling: how to sample, as ``mwl predict``'s ``--writer.sampling`` (one
            :class:`mwl.model.generate.SamplingConfig`; temperature 0 = greedy; the orientation
            guard on, the surface guard off by default), with two differences: ``max_steps``
            ``None`` (the default) bounds each batch's generation at twice its longest reference
            rather than ``2 * max_faces``, and ``seed`` (rank added) also seeds the reference
            samples, so runs are comparable. One sequence per input: ``candidates`` must be 1.
        rewind: flip each generated face whose normal opposes the condition's surface normal at
            its centroid, as ``mwl predict`` does by default (:func:`mwl.geometry.rewind_faces`).
        weld: stitch boundary edges whose ends lie within one grid cell before scoring, as
            ``mwl predict --writer.weld true`` (:func:`mwl.weld.weld_cells`; ours, not the
            paper's). Off by default.
        prefix: metric name prefix.
        protocol: ``mwl`` (the settings above as given) or ``paper``: sample and decode as the
            MeshWeaver paper does (temperature 0.5, the scaffold, no guards, no snap or stitch, no winding repair, no weld),
            as ``mwl predict --writer.protocol paper`` (``mwl.predict.sampling.PAPER_SETTINGS``: the
            ``sampling`` fields and rewind, weld).
        preview: how many of rank 0's generated meshes to draw beside their references each time
            (0: none). The sheet is written to ``<log dir>/previews/<prefix>-step<N>.png`` and
            sent to the logger where it takes images (TensorBoard ``add_image``, W&B
            ``log_image``). Needs matplotlib (the ``viz`` extra).
    """

    def __init__(
        self,
        every_n_epochs: int = 1,
        num_samples: int = 4,
        preset: str = "10k",
        normalize: str = "each",
        sampling: SamplingConfig = DEFAULT_SAMPLING,
        rewind: bool = True,
        weld: bool = False,
        prefix: str = "val_gen",
        preview: int = 0,
        protocol: str = "mwl",
    ) -> None:
        if every_n_epochs < 1 or num_samples < 1 or preview < 0:
            raise ValueError("every_n_epochs and num_samples must be at least 1, preview at least 0")
        self.every_n_epochs, self.num_samples = every_n_epochs, num_samples
        self.normalize = normalize
        self.sampling, decoding = apply_protocol(
            protocol, sampling, dict(rewind=rewind, weld=weld), "GenerationEval"
        )
        if self.sampling.candidates != 1:
            raise ValueError(
                f"GenerationEval samples one sequence per input: sampling.candidates must be 1, got "
                f"{self.sampling.candidates}"
            )
        self.protocol = protocol
        self.rewind, self.weld = decoding["rewind"], decoding["weld"]
        self.seed, self.prefix, self.preview = self.sampling.seed, prefix, preview
        self.previews: list[tuple] = []  # (reference, prediction) as (vertices, faces) pairs
        self.cache = ReferenceCache(preset=preset, seed=self.seed)
        self.results: list[dict] = []
        self._active = False
        self._generator: torch.Generator | None = None

    def _quota(self, trainer: pl.Trainer) -> int:
        return math.ceil(self.num_samples / max(trainer.world_size, 1))

    def on_validation_epoch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        due = (trainer.current_epoch + 1) % self.every_n_epochs == 0 or trainer.state.fn != TrainerFn.FITTING
        self._active = due and not trainer.sanity_checking
        self.results, self.previews = [], []
        if self._active:
            self._generator = torch.Generator(device=pl_module.device).manual_seed(
                self.seed + trainer.global_rank
            )

    def on_validation_batch_end(
        self,
        trainer: pl.Trainer,
        pl_module: pl.LightningModule,
        outputs,
        batch: MeshBatch,
        batch_idx: int,
        dataloader_idx: int = 0,
    ) -> None:
        take = min(self._quota(trainer) - len(self.results), batch.batch_size) if self._active else 0
        if take <= 0:
            return
        lengths = batch.lengths[:take].tolist()
        keep = batch.voxel_coords[:, 0] < take
        generated = pl_module.model.generate(
            batch.voxel_coords[keep],  # (M', 4) cells of the first `take` items
            batch.points[:take],  # (take, P, 6)
            replace(self.sampling, max_steps=self.sampling.max_steps or 2 * max(lengths)),
            generator=self._generator,
        )
        tokenizer = pl_module.tokenizer
        for i, tokens in enumerate(generated):
            reference = batch.tokens[i, : lengths[i]].cpu().numpy()
            tokens = tokens.cpu().numpy() if isinstance(tokens, torch.Tensor) else np.asarray(tokens)
            points = batch.points[i].cpu().numpy() if self.rewind else None  # (P, 6)
            prediction = decode_mesh(tokenizer, tokens, points, weld=self.weld)[:2]
            row = self.score(tokenizer, prediction, reference, len(tokens))
            row["truncated"] = not (len(tokens) and tokens[-1, 0] == tokenizer.eos)  # cut at the row limit
            self.results.append(row)
            if trainer.is_global_zero and len(self.previews) < self.preview:
                self.previews.append((decode_mesh(tokenizer, reference)[:2], prediction))

    def score(
        self, tokenizer, prediction: tuple[np.ndarray, np.ndarray], reference_tokens: np.ndarray, tokens: int
    ) -> dict:
        """Metrics of one generated mesh (vertices in [-0.5, 0.5], faces; decoded from ``tokens``
        rows) against the mesh of the reference tokens."""
        ref_cells, ref_faces = tokenizer.decode(reference_tokens)
        pred_vertices, pred_faces = prediction
        row = {"faces": len(pred_faces), "ref_faces": len(ref_faces), "tokens": tokens}
        if len(ref_faces) == 0:  # a sample whose own tokens hold no face cannot be a reference
            return {**row, "ok": False, "reference_ok": False}
        reference = self.cache.get(dequantize(ref_cells, tokenizer.resolution), ref_faces)
        result = evaluate_meshes(
            pred_vertices,
            pred_faces,
            reference=reference,
            normalize=self.normalize,
        )
        return {**row, **result, "reference_ok": True}

    def on_validation_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if not self._active:
            return
        rows = [row for row in self.results if row["reference_ok"]]
        ok = [row for row in rows if row["ok"]]
        # [count, with faces, truncated, scored, sum cd, sum hd, sum nc, sum abs_nc], summed over ranks.
        local = [len(rows), sum(row["faces"] > 0 for row in rows), sum(row["truncated"] for row in rows)]
        local += [len(ok)] + [sum(row[key] for row in ok) for key in LOGGED]
        # float32: float64 collectives are not supported on every backend (e.g. MPS).
        totals = torch.tensor(local, dtype=torch.float32, device=pl_module.device)
        totals = trainer.strategy.reduce(totals, reduce_op="sum").cpu().tolist()
        count, with_faces, truncated, scored = totals[:4]
        values = {
            key: (total / scored if scored else float("nan"))
            for key, total in zip(LOGGED, totals[4:], strict=True)
        }
        values["success"] = with_faces / count if count else float("nan")
        values["truncated"] = truncated / count if count else float("nan")
        values["count"] = count
        for key, value in values.items():
            pl_module.log(f"{self.prefix}/{key}", float(value), sync_dist=False, on_epoch=True, on_step=False)
        if self.previews and trainer.is_global_zero:
            self.log_preview(trainer)

    def log_preview(self, trainer: pl.Trainer) -> Path:
        """Draw the kept references beside their generations; write the PNG and hand it to the logger."""
        from mwl.render import REF_COLOR, Panel, render_sheet

        rows = [
            [
                Panel(f"reference ({len(ref[1])} faces)", *ref, REF_COLOR),
                Panel(f"generated ({len(pred[1])} faces)", *pred),
            ]
            for ref, pred in self.previews
        ]
        root = Path(trainer.log_dir or trainer.default_root_dir)
        path = root / "previews" / f"{self.prefix}-step{trainer.global_step}.png"
        render_sheet(rows, path, cell_size=160, title=f"{self.prefix} at step {trainer.global_step}")
        logger = trainer.logger
        if logger is not None and (hasattr(logger.experiment, "add_image") or hasattr(logger, "log_image")):
            from matplotlib.image import imread

            image = imread(path)[:, :, :3]  # (H, W, 3) floats in [0, 1]
            if hasattr(logger, "log_image"):  # W&B
                logger.log_image(key=f"{self.prefix}/preview", images=[image], step=trainer.global_step)
            else:  # TensorBoard
                logger.experiment.add_image(
                    f"{self.prefix}/preview", image, trainer.global_step, dataformats="HWC"
                )
        return path
