"""Host syncs of a training step (each one a GPU stall): a small number that does not grow with
the depth of the model, nor with the stages of the sparse encoder.

The sparse encoder's cells, parents and window partitions depend on the input cells alone, so
:class:`mwl.sparse.SparsePlan` builds all of them for every stage and shift up front with one host
read, and the blocks, the down-sampling and activation checkpointing's recomputation reuse them.

``tolist()`` is counted too (as ``"tolist"``): on a GPU it waits for the device like ``item()``,
but on the CPU it reads the storage without dispatching an op, so ``SyncCounter`` does not see it.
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
from mwl.model.encoder import SparseVoxelEncoder, VoxelPointNet, nearest_points
from mwl.preprocess import prepare_sample
from mwl.sparse import SparsePlan, SparseTensor, window_partition

pytestmark = pytest.mark.filterwarnings("ignore:You are trying to `self.log\\(\\)`:UserWarning")

PARTITION = (4, 8)
# The tiny model's syncs per training step, for any encoder depth: the voxel encoder 2 (the input
# check of SparseTensor.from_coords and the plan's one read: every stage's cell count, every
# partition's window count with its smallest and largest window, the cells per batch item), the
# level heads 22 (mwl/model/meshweaver.py and grid.py: the supervised rows, their groups and
# tables, boolean-mask gathers forward and backward).
ENCODER_SYNCS = 2
STEP_SYNCS = 24


def make_batch(partition: tuple[int, ...]) -> MeshBatch:
    """Two small real meshes, tokenised and voxelised by the training pipeline at ``partition``."""
    tokenizer = ModelConfig.preset("tiny", partition=partition).tokenizer()
    rng = np.random.default_rng(0)
    samples = []
    for mesh in (trimesh.creation.icosphere(subdivisions=1), trimesh.creation.box()):
        vertices, _ = normalize(np.asarray(mesh.vertices), np.asarray(mesh.faces))
        sample = prepare_sample(vertices * 0.4, np.asarray(mesh.faces), tokenizer, 256, rng)
        samples.append({key: sample[key] for key in ("tokens", "voxels", "points")})
    return collate(samples)


@pytest.fixture(scope="module")
def batch() -> MeshBatch:
    return make_batch(PARTITION)


def tiny(**overrides) -> MeshWeaverModule:
    torch.manual_seed(0)
    return MeshWeaverModule(ModelConfig.preset("tiny", partition=PARTITION, **overrides)).train()


def step_syncs(module: MeshWeaverModule, batch: MeshBatch) -> SyncCounter:
    """The syncs of one training step: forward, loss (and its logging), backward."""
    return count_syncs(lambda: module.training_step(batch, 0).backward())[1]


def encoder_step(encoder: SparseVoxelEncoder, batch: MeshBatch) -> list[SparseTensor]:
    """The voxel encoder's forward and a backward from all its levels."""
    levels = encoder(batch.voxel_coords, batch.points)
    sum((level.feats * torch.linspace(-1, 1, level.feats.shape[1])).sum() for level in levels).backward()
    return levels


def test_training_step_syncs_do_not_grow_with_blocks(batch):
    counts = {
        name: step_syncs(tiny(**overrides), batch).by_op
        for name, overrides in {
            "encoder_depth 1": {"encoder_depth": 1},
            "encoder_depth 2": {"encoder_depth": 2},
            "encoder_depth 4": {"encoder_depth": 4},
            "decoder layers (4, 2)": {"encoder_depth": 2, "layers": (4, 2)},
            "encoder checkpointing": {"encoder_depth": 2, "encoder_checkpointing": True},
            "vertex pointer": {"encoder_depth": 2, "vertex_pointer": True},
            "pointer recency": {"encoder_depth": 2, "vertex_pointer": True, "pointer_recency": True},
            "coverage bias": {"encoder_depth": 2, "coverage_bias": True},
        }.items()
    }
    assert all(count == counts["encoder_depth 2"] for count in counts.values()), counts


def test_training_step_syncs_are_few(batch):
    module = tiny(encoder_depth=2)
    syncs = step_syncs(module, batch)
    assert syncs.total <= STEP_SYNCS, syncs.by_op
    module.zero_grad(set_to_none=True)
    _, encoder = count_syncs(lambda: encoder_step(module.model.voxel_encoder, batch))
    assert encoder.total <= ENCODER_SYNCS, encoder.by_op


@pytest.mark.parametrize("neighbours", [0, 8], ids=["points inside voxels", "k nearest points"])
def test_encoder_syncs_do_not_grow_with_stages(neighbours):
    """128^3 with partition (16, 8) has 4 stages (128 ... 16), 32^3 with (16, 2) has 2 (32, 16);
    both shifts at each. Built stage by stage they made 22 and 12 syncs (points inside voxels)."""
    counts = {}
    for partition, n_stages in (((16, 8), 4), ((16, 2), 2)):
        config = ModelConfig.preset("tiny", partition=partition, encoder_depth=2, voxel_neighbours=neighbours)
        torch.manual_seed(0)
        encoder = SparseVoxelEncoder(config).train()
        assert len(encoder.stage_res) == n_stages
        batch = make_batch(partition)
        counts[partition] = count_syncs(lambda: encoder_step(encoder, batch))[1]  # noqa: B023
    assert counts[16, 8].by_op == counts[16, 2].by_op, counts
    assert counts[16, 8].total <= 4, counts[16, 8].by_op


def test_plan_reads_the_host_once_and_its_layouts_none():
    batch = make_batch(PARTITION)
    x = SparseTensor.from_coords(batch.voxel_coords, torch.zeros(len(batch.voxel_coords), 0), 32, 2)
    plan, syncs = count_syncs(lambda: SparsePlan.build(x, 4, [(8, 0), (8, 4)]))
    assert syncs.by_op == {"tolist": 1}
    for stage in plan.stages:
        for shift in (0, 4):
            partition = window_partition(stage, 8, shift)
            _, layouts = count_syncs(lambda: (partition.padded, partition.packed))  # noqa: B023
            assert layouts.total == 0, layouts.by_op


@pytest.mark.parametrize(
    "overrides",
    [{"partition": (16, 8), "voxel_neighbours": 0}, {"partition": PARTITION, "voxel_neighbours": 8}],
    ids=["128^3 points inside voxels", "32^3 k nearest points"],
)
def test_planned_encoder_computes_what_the_encoder_built_stage_by_stage_did(overrides, monkeypatch):
    """The plan against a plan of the input cells alone (every partition, parent and width then
    built where it is first used, with its syncs): bit-identical levels and gradients."""
    config = ModelConfig.preset("tiny", encoder_depth=2, **overrides)
    batch = make_batch(config.partition)
    runs = []
    for planned in (True, False):
        if not planned:
            monkeypatch.setattr(SparsePlan, "build", lambda x, n_stages, windows: SparsePlan([x], None))
        torch.manual_seed(0)
        encoder = SparseVoxelEncoder(config).train()
        levels, syncs = count_syncs(lambda: encoder_step(encoder, batch))  # noqa: B023
        grads = {name: p.grad for name, p in encoder.named_parameters()}
        runs.append((levels, grads, syncs.total))
    (planned, planned_grads, planned_syncs), (built, built_grads, built_syncs) = runs
    assert planned_syncs < built_syncs
    for a, b in zip(planned, built, strict=True):
        assert torch.equal(a.coords, b.coords) and torch.equal(a.feats, b.feats)
    for name, grad in planned_grads.items():
        assert torch.equal(grad, built_grads[name]), name


@pytest.mark.parametrize("stride", [1, 2], ids=["every point in a voxel", "half the voxels dropped"])
def test_pointnet_of_points_inside_voxels_pools_as_the_boolean_mask_did(stride):
    """No host sync, and the features of the masked pooling it replaces, bit for bit; its gradients
    too when every point lies in an occupied voxel (as the pipeline's do), else up to rounding."""
    batch = make_batch(PARTITION)
    coords = batch.voxel_coords[::stride]  # every other voxel: many points fall into empty cells
    voxels = SparseTensor.from_coords(coords, torch.zeros(len(coords), 0), 32, 2)
    torch.manual_seed(0)
    pointnet = VoxelPointNet(16, 8)
    out, syncs = count_syncs(lambda: pointnet(voxels, batch.points))
    assert syncs.total == 0, syncs.by_op
    grads = torch.autograd.grad(out.square().sum(), list(pointnet.parameters()))

    grid = (batch.points[..., :3] + 0.5) * 32
    cell = grid.floor().clamp(0, 31)
    item = torch.arange(2)[:, None, None].expand(2, batch.points.shape[1], 1)
    row = voxels.lookup(torch.cat([item, cell.long()], dim=-1)).reshape(-1)
    local = torch.cat([(grid - cell - 0.5) * 2, batch.points[..., 3:]], dim=-1).reshape(-1, 6)
    keep = row >= 0
    assert keep.all() if stride == 1 else 0.3 < keep.float().mean() < 0.9
    h = pointnet.mlp(local[keep])
    pooled = h.new_zeros(len(coords), h.shape[1])
    expected = pointnet.out(
        pooled.scatter_reduce(0, row[keep, None].expand_as(h), h, "amax", include_self=False)
    )
    assert torch.equal(out, expected)
    expected_grads = torch.autograd.grad(expected.square().sum(), list(pointnet.parameters()))
    for grad, expected_grad in zip(grads, expected_grads, strict=True):
        if stride == 1:
            assert torch.equal(grad, expected_grad)
        else:
            torch.testing.assert_close(grad, expected_grad, rtol=1e-6, atol=1e-6)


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
    given, syncs = count_syncs(lambda: nearest_points(batch, centers, xyz, k=5, chunk=6, width=15))
    assert syncs.total == 0 and torch.equal(given, index)  # the width known (SparsePlan.item_width)
