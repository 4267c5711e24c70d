"""Host syncs of a training step (each one a GPU stall): a small number that does not grow with
the depth of the model.

The window partition of the sparse encoder depends on the cells alone, so the blocks of one
resolution and shift share it (``SparseTensor.cell_cache``) and the syncs that size its tables
happen once per forward, not once per block; activation checkpointing's recomputation reuses it.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from benchmarks.counters import SyncCounter, count_syncs
from mwl.batch import MeshBatch
from mwl.data import collate
from mwl.geometry import normalize
from mwl.lit import MeshWeaverModule
from mwl.model import ModelConfig
from mwl.model.encoder import nearest_points
from mwl.preprocess import prepare_sample

pytestmark = pytest.mark.filterwarnings("ignore:You are trying to `self.log\\(\\)`:UserWarning")

PARTITION = (4, 8)
# The tiny model's syncs per training step, for either encoder depth >= 2 (both shifts in use):
# the voxel encoder 21 (the input check, the k-nearest search's padded width, 3 coarsenings and 2 per
# window partition: 4 resolutions x 2 shifts), the level heads 22 (mwl/model/meshweaver.py and grid.py:
# the supervised rows, their groups and tables, boolean-mask gathers forward and backward).
ENCODER_SYNCS = 21
STEP_SYNCS = 43


@pytest.fixture(scope="module")
def batch() -> MeshBatch:
    """Two small real meshes, tokenised and voxelised by the training pipeline."""
    tokenizer = ModelConfig.preset("tiny", partition=PARTITION).tokenizer()
    rng = np.random.default_rng(0)
    samples = []
    for mesh in (trimesh.creation.icosphere(subdivisions=1), trimesh.creation.box()):
        vertices, _ = normalize(np.asarray(mesh.vertices), np.asarray(mesh.faces))
        sample = prepare_sample(vertices * 0.4, np.asarray(mesh.faces), tokenizer, 256, rng)
        samples.append({key: sample[key] for key in ("tokens", "voxels", "points")})
    return collate(samples)


def tiny(**overrides) -> MeshWeaverModule:
    torch.manual_seed(0)
    return MeshWeaverModule(ModelConfig.preset("tiny", partition=PARTITION, **overrides)).train()


def step_syncs(module: MeshWeaverModule, batch: MeshBatch) -> SyncCounter:
    """The syncs of one training step: forward, loss (and its logging), backward."""
    return count_syncs(lambda: module.training_step(batch, 0).backward())[1]


def test_training_step_syncs_do_not_grow_with_blocks(batch):
    counts = {
        name: step_syncs(tiny(**overrides), batch).by_op
        for name, overrides in {
            "encoder_depth 2": {"encoder_depth": 2},
            "encoder_depth 4": {"encoder_depth": 4},
            "decoder layers (4, 2)": {"encoder_depth": 2, "layers": (4, 2)},
            "encoder checkpointing": {"encoder_depth": 2, "encoder_checkpointing": True},
        }.items()
    }
    assert all(count == counts["encoder_depth 2"] for count in counts.values()), counts


def test_training_step_syncs_are_few(batch):
    module = tiny(encoder_depth=2)
    syncs = step_syncs(module, batch)
    assert syncs.total <= STEP_SYNCS, syncs.by_op
    module.zero_grad(set_to_none=True)

    def encoder_step() -> None:
        levels = module.model.voxel_encoder(batch.voxel_coords, batch.points)
        sum(level.feats.sum() for level in levels).backward()

    _, encoder = count_syncs(encoder_step)
    assert encoder.total <= ENCODER_SYNCS, encoder.by_op


def test_nearest_points_syncs_once_for_any_batch_and_matches_the_per_item_search():
    torch.manual_seed(0)
    xyz = torch.rand(3, 40, 3) - 0.5
    centers = torch.rand(25, 3) - 0.5
    batch = torch.tensor([2, 0, 1, 2, 2] * 5)  # unsorted, uneven items
    index, syncs = count_syncs(lambda: nearest_points(batch, centers, xyz, k=5, chunk=6))
    assert syncs.by_op == {"_local_scalar_dense": 1}  # the padded width
    for item in range(3):
        rows = (batch == item).nonzero()[:, 0]
        expected = torch.cdist(centers[rows], xyz[item]).topk(5, dim=1, largest=False).indices + item * 40
        assert torch.equal(index[rows], expected)
