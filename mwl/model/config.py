"""Model hyper-parameters: one typed dataclass (LightningCLI prints and validates it) and
named size presets ``tiny`` (CPU minutes), ``small`` and ``paper`` (≈ 600M parameters)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any, Literal


@dataclass
class ModelConfig:
    """MeshWeaver architecture; every field can be set from a YAML config or the command line."""

    partition: tuple[int, ...] = (16, 8)
    """Space partition D_0..D_{L-1}; its product is the quantisation resolution R. Powers of two."""
    center_vocab: bool = False
    """Patch centers use a second level-0 id range instead of BOS rows (must match the shards)."""
    traversal: Literal["mwl", "paper"] = "mwl"
    """Tokenizer traversal: the improved rules or the paper's plain rule (must match the shards)."""
    dim: int = 1024
    """Decoder width (also the point-cloud encoder's width)."""
    heads: int = 16
    """Attention heads in the decoder, its cross-attention heads and the point-cloud encoder."""
    layers: tuple[int, ...] = (16, 8)
    """Decoder self-attention blocks per level (one entry per partition level)."""
    mlp_ratio: float = 4.0
    """SwiGLU hidden width as a multiple of the block width."""
    encoder_dim: int = 768
    """Channels of the sparse-voxel encoder, i.e. of every feature level F[l]."""
    encoder_heads: int = 12
    """Heads of the shifted-window sparse attention."""
    encoder_depth: int = 2
    """Window-attention blocks at each resolution R, R/2, ..., D_0 (shift alternates)."""
    window: int = 8
    """Window edge, in cells, of the sparse window attention."""
    pointnet_dim: int = 128
    """Hidden width of the per-voxel PointNet."""
    voxel_neighbours: int = 8
    """Points the per-voxel PointNet pools: the k nearest to each voxel center (every voxel is
    informed); 0 = only the points inside the voxel (empty voxels get zeros)."""
    cond_tokens: int = 256
    """Global point-cloud tokens prepended to the decoder sequence."""
    cond_layers: int = 5
    """Self-attention blocks over the point-cloud tokens (after one cross-attention to the points)."""
    fourier_freqs: int = 8
    """Frequencies of the sin/cos coordinate features in the encoders."""
    rope_base: float = 10000.0
    """RoPE base of the decoder."""
    vertex_repr: Literal["voxel", "vocab"] = "voxel"
    """Vertex input embedding: concat of F[l] at the vertex's cells (paper) or static per-level tables."""
    cross_attention: bool = True
    """Each level head cross-attends to F[l] (within the chosen parent for l > 0); off = linear head."""
    pointer_head: bool = True
    """Each level head also scores the occupied candidate cells by query . key(F[l][cell])."""
    vertex_pointer: bool = False
    """Ours (not the paper's): every level's distribution mixes the head with a pointer at the
    vertex rows already written, so a row can reuse an earlier vertex by pointing at it
    (:mod:`mwl.model.reuse`; O(T^2) per sequence in training)."""
    pointer_recency: bool = False
    """Ours, with ``vertex_pointer``: the pointer's scores gain a learned bias per level and
    power of two of how many rows back the candidate was written (:mod:`mwl.model.reuse`)."""
    coverage_bias: bool = False
    """Ours (not the paper's): every candidate cell's logit gains a learned bias from how many
    vertex rows so far lie in the cell and in its neighbours (:mod:`mwl.model.coverage`)."""
    scaffold_loss: bool = True
    """Training: the loss ranks only the classes the scaffold allows (occupied cells, BOS/EOS)."""
    scaffold: bool = True
    """Default of ``generate(scaffold=None)``: mask empty voxels at every level (inference only)."""
    prune_subvolumes: float | None = None
    """Training: level-l>0 loss only for rows in some random parent cells of each sample: a share
    in (0, 1) of the sample's parent cells that hold rows (at least one), or a count >= 1;
    null = every row (the measured default, see the learning benchmark)."""
    grad_checkpointing: bool = False
    """Recompute decoder blocks in the backward pass (less activation memory, ~30 % more time)."""
    attention: Literal["auto", "padded", "packed"] = "auto"
    """Layout of the window attention and the level heads' grouped cross-attention: ``padded``
    (every group padded to the largest, with a mask), ``packed`` (rows back to back as nested
    jagged tensors: no padded slots, fused SDPA kernels on CUDA) or ``auto`` (packed on CUDA,
    padded on CPU). Both compute the same attention (docs/model.md, "Packed attention")."""
    encoder_checkpointing: bool = False
    """Training: recompute the blocks of both encoders (sparse window attention, point-cloud
    self-attention) in the backward pass; each keeps only its input. The window tables of the
    sparse encoder are the largest saved tensors of long meshes (docs/training.md, "Memory")."""

    def __post_init__(self) -> None:
        self.partition = tuple(int(d) for d in self.partition)
        self.layers = tuple(int(n) for n in self.layers)
        if not self.partition or any(d < 2 or d & (d - 1) for d in self.partition):
            raise ValueError(f"partition entries must be powers of two >= 2, got {self.partition}")
        if len(self.layers) != len(self.partition) or any(n < 1 for n in self.layers):
            raise ValueError(
                f"layers {self.layers} must give >= 1 block for each of the {len(self.partition)} levels"
            )
        from mwl.tokenizer.meshweaver import TRAVERSALS

        if self.traversal not in TRAVERSALS:
            raise ValueError(f"traversal must be one of {TRAVERSALS}, got {self.traversal!r}")
        if self.vertex_repr not in ("voxel", "vocab"):
            raise ValueError(f"vertex_repr must be 'voxel' or 'vocab', got {self.vertex_repr!r}")
        if self.dim % self.heads or (self.dim // self.heads) % 2:
            raise ValueError(f"dim {self.dim} must split into {self.heads} heads of even width")
        if self.encoder_dim % self.encoder_heads:
            raise ValueError(f"encoder_dim {self.encoder_dim} is not divisible by {self.encoder_heads}")
        prune = self.prune_subvolumes
        if prune is not None and not (0 < prune < 1 or (prune >= 1 and float(prune).is_integer())):
            raise ValueError(
                f"prune_subvolumes must be a share in (0, 1), a whole count >= 1 or null, got {self.prune_subvolumes}"
            )
        if self.attention not in ("auto", "padded", "packed"):
            raise ValueError(f"attention must be 'auto', 'padded' or 'packed', got {self.attention!r}")
        if self.voxel_neighbours < 0:
            raise ValueError(f"voxel_neighbours must be >= 0, got {self.voxel_neighbours}")
        if self.cond_tokens < 1:
            raise ValueError("cond_tokens must be >= 1")
        if self.pointer_recency and not self.vertex_pointer:
            raise ValueError("pointer_recency biases the vertex pointer: it needs vertex_pointer true")

    @property
    def resolution(self) -> int:
        return math.prod(self.partition)

    @property
    def n_levels(self) -> int:
        return len(self.partition)

    def mlp_hidden(self, width: int) -> int:
        """SwiGLU hidden size for a block of ``width`` (rounded up to a multiple of 8)."""
        return 8 * math.ceil(self.mlp_ratio * width / 8)

    def tokenizer(self):
        """The :class:`mwl.tokenizer.MeshTokenizer` whose tokens this model reads and writes."""
        from mwl.tokenizer import MeshTokenizer

        return MeshTokenizer(
            partition=self.partition, center_vocab=self.center_vocab, traversal=self.traversal
        )

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["partition"], d["layers"] = list(self.partition), list(self.layers)
        return d

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> ModelConfig:
        """The config ``to_dict`` wrote (missing fields take today's defaults; unknown ones fail)."""
        unknown = set(values) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"unknown ModelConfig fields: {sorted(unknown)}")
        return cls(**values)

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> ModelConfig:
        """A named size (``tiny``, ``small``, ``paper``) with field overrides.

        When ``partition`` is overridden to another number of levels and ``layers`` is not,
        the preset's level-0 depth is kept and the rest is split over the finer levels.
        """
        if name not in PRESETS:
            raise ValueError(f"unknown model preset {name!r}; choose from {sorted(PRESETS)}")
        unknown = set(overrides) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"unknown ModelConfig fields: {sorted(unknown)}")
        base = PRESETS[name]
        n_levels = len(overrides.get("partition", cls.partition))
        if "layers" not in overrides and n_levels != len(base["layers"]):
            first, rest = base["layers"][0], sum(base["layers"][1:])
            overrides["layers"] = (first,) + (max(1, rest // max(1, n_levels - 1)),) * (n_levels - 1)
        return replace(cls(**base), **overrides)


PRESETS: dict[str, dict[str, Any]] = {
    "tiny": dict(
        dim=64,
        heads=4,
        layers=(2, 1),
        mlp_ratio=2.0,
        encoder_dim=32,
        encoder_heads=2,
        encoder_depth=1,
        pointnet_dim=32,
        cond_tokens=8,
        cond_layers=1,
        fourier_freqs=4,
    ),
    "small": dict(
        dim=256,
        heads=8,
        layers=(6, 3),
        mlp_ratio=3.0,
        encoder_dim=128,
        encoder_heads=4,
        encoder_depth=1,
        pointnet_dim=64,
        cond_tokens=64,
        cond_layers=2,
        fourier_freqs=6,
    ),
    "paper": dict(
        dim=1024,
        heads=16,
        layers=(16, 8),
        mlp_ratio=4.0,
        encoder_dim=768,
        encoder_heads=12,
        encoder_depth=2,
        pointnet_dim=128,
        cond_tokens=256,
        cond_layers=5,
        fourier_freqs=8,
    ),
}

TINY = ModelConfig.preset("tiny")
"""The ``tiny`` preset: the default architecture of ``MeshWeaverModule`` and of ``mwl fit``."""
