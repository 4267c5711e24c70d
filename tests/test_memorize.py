"""The whole chain learns: tiny memorises two small meshes, then greedy generation rebuilds their faces."""

from __future__ import annotations

from pathlib import Path

import lightning as L
import numpy as np
import pytest
import torch
import trimesh
from test_data import write_mesh_shards

from mwl.data import MeshDataModule
from mwl.geometry import normalize
from mwl.lit import MeshWeaverModule
from mwl.model import ModelConfig, SamplingConfig

OVERRIDES = {"partition": [4, 8], "cond_tokens": 4}  # otherwise the defaults (pruning off)


class StopWhenMemorised(L.Callback):
    """Stop once the eval-mode token accuracy of every level over the whole set reaches ``target``
    (every token: one wrong token early in a sequence derails greedy generation after it)."""

    def __init__(self, batch, target: float = 1.0, every: int = 10) -> None:
        self.batch, self.target, self.every = batch, target, every
        self.accuracy: dict[str, float] = {}

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if trainer.global_step % self.every:
            return
        pl_module.eval()
        with torch.no_grad():
            out = pl_module.model(self.batch)
        pl_module.train()
        self.accuracy = {k: float(v) for k, v in out.items() if k.startswith("acc")}
        if min(self.accuracy.values()) >= self.target:
            trainer.should_stop = True


def face_set(cells: np.ndarray, faces: np.ndarray) -> set[tuple]:
    """Faces as rotation-invariant tuples of vertex cells (winding kept)."""
    result = set()
    for face in faces:
        corners = [tuple(int(c) for c in cells[i]) for i in face]
        start = corners.index(min(corners))
        result.add(tuple(corners[start:] + corners[:start]))
    return result


@pytest.mark.slow
@pytest.mark.parametrize("prune", [None, 0.5], ids=["default", "pruning-half"])
def test_tiny_memorises_two_meshes_and_regenerates_them(tmp_path: Path, prune: float | None) -> None:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    meshes = []
    for mesh in (trimesh.creation.cylinder(0.35, 1.0, sections=24), trimesh.creation.icosphere(2)):
        meshes.append((normalize(mesh.vertices, mesh.faces)[0], np.asarray(mesh.faces)))
    assert [len(f) for _, f in meshes] == [96, 320]
    shards = write_mesh_shards(tmp_path / "shards", {"train": [meshes]}, partition=(4, 8), n_points=128)
    data = MeshDataModule(str(shards), max_tokens=2000, max_batch_size=2, num_points=128, num_workers=0)
    data.setup("fit")
    batch = next(iter(data.batches("train")))
    assert batch.batch_size == 2
    module = MeshWeaverModule(
        ModelConfig.preset("tiny", **OVERRIDES, prune_subvolumes=prune),
        lr=3e-3,
        min_lr=3e-3,
        warmup_steps=5,
        weight_decay=0.0,
    )
    stop = StopWhenMemorised(batch)
    trainer = L.Trainer(
        accelerator="cpu",
        max_steps=600,
        callbacks=[stop],
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        limit_val_batches=0,
        gradient_clip_val=1.0,
    )
    data.attach(module.config)
    try:
        trainer.fit(module, data)
        assert min(stop.accuracy.values()) >= 0.99, stop.accuracy

        module.eval()
        settings = SamplingConfig(max_steps=int(batch.lengths.max()) + 8, temperature=0.0)
        generated = module.model.generate(batch.voxel_coords, batch.points, settings)
    finally:
        torch.set_num_threads(threads)
    tokenizer = module.tokenizer
    for i, tokens in enumerate(generated):
        reference = face_set(*tokenizer.decode(batch.tokens[i, : batch.lengths[i]].numpy()))
        produced = face_set(*tokenizer.decode(np.asarray(tokens)))
        assert len(reference & produced) >= 0.95 * len(reference), (
            i,
            len(reference & produced),
            len(reference),
        )
