"""Measurement and calibration of the memory model (``mwl.model.memory``): the bytes autograd
saves in the real model on the CPU, per group (:func:`measure_saved`), on synthetic batches
(:func:`calibration_batches`) for several configs, and the non-negative least-squares fit of the
bytes per unit (:func:`calibrate`) that :mod:`mwl.model.memory.coefficients` stores.

``python -m benchmarks.memory_calibration`` reruns the fit (about 8 minutes on one CPU core) and
prints the literal to paste into ``mwl/model/memory/coefficients.py``. A tool beside the library:
the memory model itself depends on the model config, never on this measurement.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from mwl.batch import MeshBatch
from mwl.data import collate
from mwl.geometry import normalize
from mwl.model import MeshWeaver
from mwl.model.config import ModelConfig
from mwl.model.encoder import SparseBlock
from mwl.model.layers import Block
from mwl.model.memory.estimate import CHECKPOINTED_GROUPS, GROUPS, PRECISIONS, Precision, columns
from mwl.model.memory.shapes import BatchSizes, batch_shape
from mwl.preprocess import prepare_sample
from mwl.sparse import SparseTensor
from mwl.tokenizer import MeshTokenizer

_GROUP_OF_MODULE: tuple[tuple[str, str], ...] = (  # first matching prefix of the innermost module's name
    ("decoder.levels", "decoder"),
    ("decoder.level_in", "levels"),
    ("decoder.choice", "levels"),
    ("decoder.heads", "heads"),
    ("embedding", "embedding"),
    ("voxel_encoder.pointnet", "pointnet"),
    ("voxel_encoder.blocks", "windows"),
    ("voxel_encoder", "stages"),
    ("point_encoder", "points"),
)


def group_of_module(name: str) -> str:
    """The group of a module name; what MeshWeaver runs itself (gathers, logits, loss) is the heads'."""
    for prefix, group in _GROUP_OF_MODULE:
        if name.startswith(prefix):
            return group
    return "heads"


def measure_saved(
    model: torch.nn.Module, batch: MeshBatch, precision: Precision = "fp32"
) -> tuple[dict[str, int], int]:
    """One training forward of ``model`` (a ``MeshWeaver``) on ``batch``: bytes of the distinct
    storages autograd saves for the backward, per group of the module that saved them
    (parameters excluded), and the bytes of autocast's weight copies among them. The inputs of
    decoder blocks count as the decoder's, and with ``encoder_checkpointing`` those of the
    encoders' blocks as their encoder's: under checkpointing autograd saves nothing inside a
    block, but the checkpoint keeps its input (before the block runs) to recompute it. (Without
    it an encoder block's input need not be saved: under autocast its norm keeps an fp32 copy.)"""
    names = {module: name for name, module in model.named_modules()}
    encoder = model.config.encoder_checkpointing  # without it the encoders' norms save what they save
    blocks = {
        name
        for name, module in model.named_modules()
        if (name.startswith("decoder.levels.") or encoder) and isinstance(module, (Block, SparseBlock))
    }
    params = {p.untyped_storage().data_ptr() for p in model.parameters()}
    stack = [""]
    seen: dict[int, tuple[int, str]] = {}

    def enter(module: torch.nn.Module, args: tuple) -> None:
        name = names.get(module, stack[-1])
        stack.append(name)
        if name in blocks and torch.is_grad_enabled():  # a block's input, saved by its norm or its checkpoint
            for t in _block_inputs(args):
                remember(t, group_of_module(name), claim=True)

    def leave(module: torch.nn.Module, args: object, output: object) -> None:
        stack.pop()

    def remember(t: torch.Tensor, group: str, claim: bool = False) -> None:
        storage = t.untyped_storage()
        ptr = storage.data_ptr()
        if ptr not in params and (claim or ptr not in seen):
            seen[ptr] = (storage.nbytes(), group)

    def pack(t: torch.Tensor) -> torch.Tensor:
        remember(t, "copies" if _is_weight_copy(t) else group_of_module(stack[-1]))
        return t

    hooks = [
        torch.nn.modules.module.register_module_forward_pre_hook(enter),
        torch.nn.modules.module.register_module_forward_hook(leave),
    ]
    try:
        with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
                loss = model(batch)["loss"]
    finally:
        for hook in hooks:
            hook.remove()
    del loss  # what the backward would read is known now: running it would only cost time
    out = dict.fromkeys(GROUPS, 0)
    copies = 0
    for nbytes, group in seen.values():
        if group == "copies":
            copies += nbytes
        else:
            out[group] += nbytes
    return out, copies


def _block_inputs(args: tuple) -> list[torch.Tensor]:
    """The tensors a block call's arguments hold: hidden rows (a decoder block's RoPE cos/sin
    tables with them) or a sparse tensor's feature rows (its cells are the encoder's anyway)."""
    out = []
    for arg in args:
        if isinstance(arg, torch.Tensor):
            out.append(arg)
        elif isinstance(arg, SparseTensor):
            out.append(arg.feats)
        elif isinstance(arg, tuple):
            out += _block_inputs(arg)
    return out


def _is_weight_copy(t: torch.Tensor, depth: int = 4) -> bool:
    """A tensor autocast cast from a parameter, or a view of one (a linear layer saves the
    transposed copy): through view nodes its grad_fn reaches a cast of a leaf."""
    fn = t.grad_fn
    for _ in range(depth):
        if fn is None:
            return False
        parents = [nxt for nxt, _ in fn.next_functions if nxt is not None]
        if type(fn).__name__ == "ToCopyBackward0":
            return any(type(nxt).__name__ == "AccumulateGrad" for nxt in parents)
        if len(parents) != 1 or not type(fn).__name__.startswith(_VIEWS):
            return False
        fn = parents[0]
    return False


_VIEWS = ("TBackward", "ViewBackward", "TransposeBackward", "PermuteBackward", "ExpandBackward", "UnsafeView")


@dataclass
class Measurement:
    """Saved bytes per group measured for one (config, batch, precision, checkpointing of the
    decoder blocks, of the encoder blocks)."""

    config: ModelConfig
    sizes: BatchSizes
    precision: str
    checkpointing: bool
    saved: dict[str, int]
    encoder_checkpointing: bool = False


def measure(config: ModelConfig, batch: MeshBatch, precision: Precision, seed: int = 0) -> Measurement:
    """Build a model of ``config`` and measure one training step on ``batch`` (CPU)."""
    torch.manual_seed(seed)
    model = MeshWeaver(config).train()
    saved, _ = measure_saved(model, batch, precision)
    sizes = batch_shape(batch, config).sizes()
    return Measurement(
        config, sizes, precision, config.grad_checkpointing, saved, config.encoder_checkpointing
    )


def fit(measurements: Sequence[Measurement]) -> dict[str, dict[str, float]]:
    """Bytes per unit of every column: one non-negative least-squares fit of the relative error
    per group and precision on the measurements without checkpointing, and per checkpointing
    switch of the groups it changes (:data:`CHECKPOINTED_GROUPS`) on those with it."""
    table: dict[str, dict[str, float]] = {}
    for precision in sorted({m.precision for m in measurements}):
        mine = [m for m in measurements if m.precision == precision]
        plain = [m for m in mine if not (m.checkpointing or m.encoder_checkpointing)]
        if plain:
            table[precision] = _fit_groups(plain, GROUPS)
        for suffix, on in (("+ckpt", lambda m: m.checkpointing), ("+enc", lambda m: m.encoder_checkpointing)):
            subset = [m for m in mine if on(m)]
            if subset:
                table[precision + suffix] = _fit_groups(subset, CHECKPOINTED_GROUPS[suffix])
    return table


def _fit_groups(subset: Sequence[Measurement], groups: Sequence[str]) -> dict[str, float]:
    """The bytes per unit of the columns of ``groups`` fitted on ``subset``."""
    from scipy.optimize import nnls

    out: dict[str, float] = {}
    for group in groups:
        names = list(columns(subset[0].sizes, subset[0].config)[group])
        a = np.array([[columns(m.sizes, m.config)[group][n] for n in names] for m in subset], dtype=float)
        y = np.array([m.saved[group] for m in subset], dtype=float)
        scale = np.maximum(np.abs(a).max(axis=0), 1.0)  # condition the columns
        solution, _ = nnls(a / scale / y[:, None].clip(1.0), np.ones_like(y) * (y > 0))
        out.update({n: round(float(v), 3) for n, v in zip(names, solution / scale, strict=True)})
    return out


CALIBRATION_CONFIGS: tuple[tuple[str, dict], ...] = (
    ("tiny", {}),
    ("tiny", {"dim": 96, "heads": 2, "mlp_ratio": 3.0}),
    ("tiny", {"dim": 64, "heads": 8, "layers": (1, 2), "mlp_ratio": 4.0}),
    ("tiny", {"dim": 128, "heads": 4, "layers": (1, 1)}),
    ("tiny", {"dim": 32, "heads": 2, "layers": (3, 1), "mlp_ratio": 5.0}),
    ("tiny", {"encoder_dim": 48, "encoder_heads": 4, "encoder_depth": 2, "pointnet_dim": 16}),
    ("tiny", {"encoder_dim": 24, "encoder_heads": 1, "voxel_neighbours": 4, "fourier_freqs": 6}),
    ("tiny", {"cond_tokens": 24, "cond_layers": 2, "pointnet_dim": 48, "window": 4}),
    ("tiny", {"cond_layers": 3}),
    ("small", {}),
)
"""Configs :func:`calibrate` measures: the presets, and ``tiny`` with the widths of one part varied
at a time (every column must vary on its own for the fit to separate them), each on the
partitions (4, 8) and (8, 4) so that both level vocabularies vary."""
CHECKPOINTED_BATCHES = 3
"""Batches measured again with ``grad_checkpointing`` and ``encoder_checkpointing`` (they change
only the blocks' groups, :data:`CHECKPOINTED_GROUPS`, which are disjoint)."""


def calibration_batches(partition: tuple[int, ...], seed: int = 0) -> list[MeshBatch]:
    """Small batches of synthetic meshes (spheres, boxes, tori…) tokenized for ``partition``:
    one to three samples, some truncated, so rows, voxels and padding vary independently."""
    import trimesh

    tokenizer = MeshTokenizer(partition=partition)
    rng = np.random.default_rng(seed)
    meshes = [
        trimesh.creation.icosphere(subdivisions=2),
        trimesh.creation.icosphere(subdivisions=3),
        trimesh.creation.torus(0.35, 0.12, major_sections=48, minor_sections=16),
        trimesh.creation.box().subdivide().subdivide(),
        trimesh.creation.capsule(height=0.6, radius=0.2, count=[24, 24]),
        trimesh.creation.cylinder(radius=0.3, height=0.8, sections=48),
    ]
    samples = []
    for mesh in meshes:
        vertices, _ = normalize(np.asarray(mesh.vertices), np.asarray(mesh.faces))
        s = prepare_sample(vertices, np.asarray(mesh.faces), tokenizer, 512, rng)
        samples.append({k: s[k] for k in ("tokens", "voxels", "points")})
    picks = [(0,), (1,), (2, 4, 5), (3,), (4,), (5,), (0, 3), (1, 2), (3, 5)]
    batches = []
    for pick in picks:
        chosen = []
        for index in pick:
            sample = dict(samples[index])
            cut = int(rng.integers(len(sample["tokens"]) // 2, len(sample["tokens"]) + 1))
            sample["tokens"] = sample["tokens"][:cut]
            chosen.append(sample)
        batches.append(collate(chosen))
    return batches


def calibrate(
    precisions: Sequence[str] = PRECISIONS,
    configs: Sequence[tuple[str, dict]] = CALIBRATION_CONFIGS,
    progress: Callable[[str], None] | None = None,
) -> dict[str, dict[str, float]]:
    """Measure every calibration config on every calibration batch (CPU), the first
    :data:`CHECKPOINTED_BATCHES` again with decoder and encoder checkpointing, and fit
    :data:`COEFFICIENTS`."""
    measurements = []
    for partition in ((4, 8), (8, 4)):
        batches = calibration_batches(partition)
        for preset, overrides in configs:
            for precision in precisions:
                for ckpt, chosen in ((False, batches), (True, batches[:CHECKPOINTED_BATCHES])):
                    config = ModelConfig.preset(
                        preset,
                        partition=partition,
                        grad_checkpointing=ckpt,
                        encoder_checkpointing=ckpt,
                        **overrides,
                    )
                    measurements += [measure(config, batch, precision) for batch in chosen]
                if progress is not None:
                    progress(f"{preset} {overrides} partition {partition} {precision}")
    return fit(measurements)


def format_coefficients(table: dict[str, dict[str, float]]) -> str:
    """``table`` as the Python literal of :data:`COEFFICIENTS` (what ``calibrate`` prints)."""
    lines = ["COEFFICIENTS: dict[str, dict[str, float]] = {"]
    for key, values in table.items():
        lines.append(f'    "{key}": {{')
        lines += [f'        "{name}": {value!r},' for name, value in values.items()]
        lines.append("    },")
    return "\n".join(lines + ["}"])


if __name__ == "__main__":  # python -m benchmarks.memory_calibration: refit and print COEFFICIENTS
    import sys

    print(format_coefficients(calibrate(progress=lambda line: print(line, file=sys.stderr, flush=True))))
