"""The two condition encoders (paper §3.3, docs/model.md).

``SparseVoxelEncoder``: a per-voxel PointNet over the points inside each occupied cell at
resolution R, shifted-window sparse attention, then stride-2 down-sampling interleaved
with attention down to D_0; it returns the features F[l] at each partition level's
resolution r_l = D_0 ... D_l. ``PointCloudEncoder``: a fixed number of global tokens
(learned queries cross-attending to the points, then self-attention).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from mwl.model.config import ModelConfig
from mwl.model.layers import Block, CrossAttention, SwiGLU, cell_coordinates, fourier_features
from mwl.sparse import (
    AttentionLayout,
    SparseDownsample,
    SparsePlan,
    SparseTensor,
    SparseWindowAttention,
    group_slots,
)


class SparseBlock(nn.Module):
    """Pre-norm block on a sparse tensor: window attention then SwiGLU, both residual."""

    def __init__(
        self,
        dim: int,
        heads: int,
        window: int,
        shifted: bool,
        mlp_hidden: int,
        layout: AttentionLayout = "auto",
    ) -> None:
        super().__init__()
        self.norm1 = nn.RMSNorm(dim)
        self.attn = SparseWindowAttention(dim, heads, window, shifted, layout)
        self.norm2 = nn.RMSNorm(dim)
        self.mlp = SwiGLU(dim, mlp_hidden)

    def forward(self, x: SparseTensor) -> SparseTensor:
        h = x.feats + self.attn(x.replace(self.norm1(x.feats)))
        return x.replace(h + self.mlp(self.norm2(h)))


def recomputed(module: nn.Module, enabled: bool) -> bool:
    """Whether ``module``'s blocks run under activation checkpointing: ``enabled``
    (``encoder_checkpointing``), in training mode and with autograd recording."""
    return enabled and module.training and torch.is_grad_enabled()


def run_sparse_block(block: SparseBlock, x: SparseTensor, checkpointed: bool) -> SparseTensor:
    """``block(x)``; ``checkpointed``: autograd keeps only ``x.feats`` ``[M, C]`` and recomputes
    the block in the backward pass (the cells ``x.coords`` stay the same, so the window grouping
    comes out the same)."""
    if not checkpointed:
        return block(x)
    return x.replace(checkpoint(lambda feats: block(x.replace(feats)).feats, x.feats, use_reentrant=False))


class VoxelPointNet(nn.Module):
    """Max-pooled MLP over surface points around each occupied voxel.

    Point input: offset from the cell center (in cell units, x2) and the normal. With
    ``neighbours = k > 0`` every voxel pools its ``k`` nearest points, so every occupied
    voxel is described by the surface near it however sparse the sampling (with 4K points
    at 32^3 only about 60 % of the voxels hold a point, at 8K points and 128^3 about 20 %);
    with ``k = 0`` it pools only the points inside it and empty voxels get zeros.
    """

    def __init__(self, hidden: int, out_dim: int, neighbours: int = 0) -> None:
        super().__init__()
        self.neighbours = neighbours
        self.mlp = nn.Sequential(nn.Linear(6, hidden), nn.GELU(), nn.Linear(hidden, hidden))
        self.out = nn.Linear(hidden, out_dim)

    def forward(self, voxels: SparseTensor, points: Tensor, item_width: int | None = None) -> Tensor:
        """``points`` ``[B, P, 6]`` -> per-voxel features ``[M, out_dim]``. ``item_width``: the most
        voxels of one batch item, when known (:class:`mwl.sparse.SparsePlan`), for the k-nearest
        search's layout (which reads it on the host otherwise).

        Pooling the points inside the voxels makes no host sync: every point passes the MLP and those
        in no occupied voxel pool into a dummy row that is dropped, so no shape depends on the data.
        The features are those of pooling only the points inside voxels; so are the gradients when
        every point lies in an occupied voxel (the training pipeline samples the points on the
        surface it voxelizes), else the MLP's gradients also sum the zeros of the other points' rows,
        which can round differently in the last bit.
        """
        if self.neighbours > 0:
            return self._nearest(voxels, points, item_width)
        b, p, _ = points.shape
        m, r = voxels.coords.shape[0], voxels.resolution
        grid = (points[..., :3] + 0.5) * r  # (B, P, 3) in cell units
        cell = grid.floor().clamp(0, r - 1)
        batch = torch.arange(b, device=points.device)[:, None, None].expand(b, p, 1)
        row = voxels.lookup(torch.cat([batch, cell.long()], dim=-1)).reshape(-1)  # (B*P,), -1: no voxel
        local = torch.cat([(grid - cell - 0.5) * 2, points[..., 3:]], dim=-1).reshape(-1, 6)
        h = self.mlp(local)  # (B*P, hidden)
        target = torch.where(row >= 0, row, m)[:, None].expand_as(h)  # (B*P, hidden); M: the dummy row
        pooled = h.new_zeros(m + 1, h.shape[1]).scatter_reduce(0, target, h, "amax", include_self=False)
        return self.out(pooled[:m])  # (M, out_dim)

    def _nearest(self, voxels: SparseTensor, points: Tensor, item_width: int | None) -> Tensor:
        r = voxels.resolution
        centers = (voxels.coords[:, 1:].to(points.dtype) + 0.5) / r - 0.5  # (M, 3)
        index = nearest_points(
            voxels.coords[:, 0], centers, points[..., :3], self.neighbours, width=item_width
        )  # (M, k)
        flat = points.reshape(-1, points.shape[-1])  # (B*P, 6)
        near = flat[index]  # (M, k, 6)
        local = torch.cat([(near[..., :3] - centers[:, None]) * (2 * r), near[..., 3:]], dim=-1)
        return self.out(self.mlp(local).amax(dim=1))  # (M, out_dim)


@torch.no_grad()
def nearest_points(
    batch: Tensor, centers: Tensor, xyz: Tensor, k: int, chunk: int = 4096, width: int | None = None
) -> Tensor:
    """Rows ``[M, k]`` of ``xyz.flatten(0, 1)`` (``[B, P, 3]``) nearest to each center ``[M, 3]`` of
    batch item ``batch`` ``[M]`` (brute force, fine on CPU and GPU).

    The centers are laid out per item, padded to the largest item (``[B, n, 3]``; ``n`` is
    ``width`` when the caller knows it, else reading it is the one host sync), and a batched
    ``cdist`` compares about ``chunk`` of them at a time with their own item's points: no loop over
    items and no sync per item.
    """
    b, p, _ = xyz.shape
    k = min(k, p)
    table, slot = group_slots(batch, b, width=width)  # (B, n) center rows per item, (M,) their flat slots
    padded = centers[table.clamp(min=0)]  # (B, n, 3); padding repeats center 0 and is never read
    index = torch.empty(*table.shape, k, dtype=torch.long, device=centers.device)  # (B, n, k)
    step = max(1, chunk // b)
    for start in range(0, table.shape[1], step):
        distance = torch.cdist(padded[:, start : start + step], xyz)  # (B, c, P)
        index[:, start : start + step] = distance.topk(k, dim=2, largest=False).indices
    return index.flatten(0, 1)[slot] + batch[:, None] * p  # (M, k)


class SparseVoxelEncoder(nn.Module):
    """Voxels ``[M, 4]`` at resolution R + points -> ``[F_0, ..., F_{L-1}]`` sparse features."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        c = config.encoder_dim
        self.resolution = config.resolution
        self.level_res = [math.prod(config.partition[: lv + 1]) for lv in range(config.n_levels)]
        self.freqs = config.fourier_freqs
        self.pointnet = VoxelPointNet(config.pointnet_dim, c, config.voxel_neighbours)
        stages = []
        r = config.resolution
        while r >= self.level_res[0]:
            stages.append(r)
            r //= 2
        self.stage_res = stages  # R, R/2, ..., D_0
        hidden = config.mlp_hidden(c)
        self.pos = nn.ModuleList(nn.Linear(6 * self.freqs, c) for _ in stages)
        self.down = nn.ModuleList(SparseDownsample(c, c) for _ in stages[1:])
        self.blocks = nn.ModuleList(
            nn.ModuleList(
                SparseBlock(c, config.encoder_heads, config.window, i % 2 == 1, hidden, config.attention)
                for i in range(config.encoder_depth)
            )
            for _ in stages
        )
        self.norms = nn.ModuleList(nn.RMSNorm(c) for _ in self.level_res)
        # the (window, shift) partitions the blocks attend in: SparsePlan builds them at every stage
        self.windows = sorted(
            {(block.attn.window, block.attn.shift) for stage in self.blocks for block in stage}
        )
        self.checkpointing = config.encoder_checkpointing

    def forward(self, voxel_coords: Tensor, points: Tensor) -> list[SparseTensor]:
        """Every stage's cells and window partitions are planned up front (:class:`SparsePlan`): the
        syncs of a forward and backward are the input check and the plan's one read, however many
        stages and blocks."""
        b = points.shape[0]
        empty = points.new_zeros(voxel_coords.shape[0], 0)
        cells = SparseTensor.from_coords(voxel_coords, empty, self.resolution, b)
        plan = SparsePlan.build(cells, len(self.stage_res), self.windows)
        x = plan.stages[0]
        x = x.replace(self.pointnet(x, points, plan.item_width))  # (M, C)
        out = []
        checkpointed = recomputed(self, self.checkpointing)
        for i, r in enumerate(self.stage_res):
            if i > 0:
                x = self.down[i - 1](x)  # the cells of plan.stages[i], with their partitions
            u = cell_coordinates(x.coords[:, 1:], r)  # (M, 3) in (0, 1), float32 even under autocast
            x = x.replace(x.feats + self.pos[i](fourier_features(u, self.freqs)))
            for block in self.blocks[i]:
                x = run_sparse_block(block, x, checkpointed)
            if r in self.level_res:
                out.append((self.level_res.index(r), x))
        out.sort(key=lambda item: item[0])
        return [x.replace(self.norms[lv](x.feats)) for lv, x in out]


class PointCloudEncoder(nn.Module):
    """Points ``[B, P, 6]`` -> ``cond_tokens`` global tokens ``[B, G, dim]``."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        d = config.dim
        self.freqs = config.fourier_freqs
        self.embed = nn.Linear(6 * self.freqs + 3, d)
        self.latents = nn.Parameter(torch.randn(config.cond_tokens, d) * 0.02)
        self.norm_q = nn.RMSNorm(d)
        self.norm_kv = nn.RMSNorm(d)
        self.cross = CrossAttention(d, d, config.heads, null_slot=False)
        self.blocks = nn.ModuleList(
            Block(d, config.heads, config.mlp_hidden(d)) for _ in range(config.cond_layers)
        )
        self.norm = nn.RMSNorm(d)
        self.checkpointing = config.encoder_checkpointing

    def forward(self, points: Tensor) -> Tensor:
        b = points.shape[0]
        feats = torch.cat([fourier_features(points[..., :3] + 0.5, self.freqs), points[..., 3:]], dim=-1)
        kv = self.cross.project(self.norm_kv(self.embed(feats)))  # (B, P, 2, H, hd)
        mask = torch.ones(kv.shape[:2], dtype=torch.bool, device=points.device)
        x = self.latents.expand(b, -1, -1)  # (B, G, D)
        x = x + self.cross(self.norm_q(x), kv, mask)
        checkpointed = recomputed(self, self.checkpointing)
        for block in self.blocks:
            x = checkpoint(block, x, use_reentrant=False) if checkpointed else block(x)  # (B, G, D)
        return self.norm(x)
