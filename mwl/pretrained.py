"""Weights in and out without pickle: the exported layout, and reading any starting point.

``mwl export CKPT DIR`` writes the layout of a Hugging Face Hub model repository:

- ``DIR/model.safetensors``: the ``MeshWeaver`` state dict (its own parameter names);
- ``DIR/config.json``: ``{"format": "mwl", "version": 1, "model": <resolved ModelConfig>,
  "tokenizer": <tokenizer config>, "steps": <optimizer steps behind the weights>}``.

:func:`read_pretrained` reads such a folder, a Hub repo id (through the optional
``huggingface_hub``) or a Lightning checkpoint (``weights_only=True``), so
``MeshWeaver.from_pretrained`` and ``--model.init_weights`` take any of them;
:func:`write_pretrained` writes the folder (``mwl.cli.export`` resolves the architecture first).
Pure I/O beneath the model: nothing here imports ``mwl.model``.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from mwl.io import atomic_write, write_json

CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"
FORMAT = "mwl"
FORMAT_VERSION = 1
LIGHTNING_PREFIX = "model."


@dataclass
class Pretrained:
    """A starting point read from disk or the Hub: resolved architecture, weights, provenance."""

    model: dict[str, Any]  # ModelConfig.to_dict()
    tokenizer: dict[str, Any] | None
    state: dict[str, torch.Tensor]  # MeshWeaver parameter names
    steps: int  # optimizer steps behind the weights, those of earlier starting points included
    source: str


def read_pretrained(source: str | os.PathLike) -> Pretrained:
    """Read an exported folder, a Lightning checkpoint file or a Hub repo id (``owner/name``)."""
    path = _locate(source)
    if path.is_dir():
        return _read_folder(path, str(source))
    return _read_checkpoint(path)


def read_pretrained_config(source: str | os.PathLike) -> dict[str, Any]:
    """The resolved model config (``ModelConfig.to_dict()``) of a starting point, without reading
    its weights: a folder's ``config.json``, a checkpoint memory-mapped (its tensors stay on disk)."""
    path = _locate(source)
    if path.is_dir():
        return _folder_config(path, str(source))["model"]
    return _checkpoint_model(_load_checkpoint(path, mmap=True), path)


def _locate(source: str | os.PathLike) -> Path:
    """The folder or checkpoint file ``source`` names (a Hub repo id is downloaded first)."""
    path = Path(source)
    if path.is_dir() or path.is_file():
        return path
    if str(source).count("/") == 1 and not str(source).startswith((".", "/")):
        return _download(str(source))
    raise ValueError(f"{source}: no such file or folder (nor a Hub repo id like owner/name)")


def _load_checkpoint(path: Path, mmap: bool = False) -> dict:
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True, mmap=mmap)
    except Exception as error:  # torch raises several types for a file that is no checkpoint
        raise ValueError(f"{path}: cannot read it as a checkpoint ({error})") from error
    if not isinstance(checkpoint, dict) or "state_dict" not in checkpoint:
        raise ValueError(f"{path}: no 'state_dict' (not a Lightning checkpoint)")
    return checkpoint


def _checkpoint_model(checkpoint: dict, path: Path) -> dict[str, Any]:
    model = checkpoint.get("model_config") or checkpoint.get("hyper_parameters", {}).get("arch")
    if not model:
        raise ValueError(f"{path}: the checkpoint holds no resolved model config")
    return dict(model)


def _read_checkpoint(path: Path) -> Pretrained:
    checkpoint = _load_checkpoint(path)
    model = _checkpoint_model(checkpoint, path)
    state = {
        key[len(LIGHTNING_PREFIX) :]: value
        for key, value in checkpoint["state_dict"].items()
        if key.startswith(LIGHTNING_PREFIX)
    }
    # the steps of the run's own starting point (init_weights) count too: 0 from scratch
    steps = int(checkpoint.get("global_step", 0)) + int(checkpoint.get("init_weights_steps", 0))
    return Pretrained(model, checkpoint.get("tokenizer"), state, steps, str(path))


def _folder_config(folder: Path, source: str) -> dict[str, Any]:
    """An exported folder's ``config.json``, checked (both files must be there)."""
    config_path, weights_path = folder / CONFIG_NAME, folder / WEIGHTS_NAME
    for required in (config_path, weights_path):
        if not required.is_file():
            raise ValueError(f"{source}: missing {required.name} (not a folder written by `mwl export`)")
    try:
        config = json.loads(config_path.read_text())
    except json.JSONDecodeError as error:
        raise ValueError(f"{config_path}: not JSON ({error})") from error
    if config.get("format") != FORMAT or config.get("version") != FORMAT_VERSION:
        raise ValueError(
            f"{config_path}: format {config.get('format')!r} version {config.get('version')!r}, "
            f"expected {FORMAT!r} version {FORMAT_VERSION}"
        )
    return config


def _read_folder(folder: Path, source: str) -> Pretrained:
    from safetensors.torch import load_file

    config = _folder_config(folder, source)
    weights_path = folder / WEIGHTS_NAME
    try:
        state = load_file(str(weights_path))
    except Exception as error:  # safetensors raises its own error types
        raise ValueError(f"{weights_path}: cannot read the weights ({error})") from error
    return Pretrained(config["model"], config.get("tokenizer"), state, int(config.get("steps", 0)), source)


NEW_MODULES = {"vertex_pointer": "reuse.", "pointer_recency": "reuse.recency", "coverage_bias": "coverage."}
"""Architecture switches that only add a module (parameter-name prefix): weights without it
load into a model with it, which starts that module from its initialisation (fine-tuning)."""


def load_state(model: torch.nn.Module, pretrained: Pretrained) -> None:
    """Copy ``pretrained``'s weights into ``model`` (cast to its dtypes); a ValueError naming the
    source when the architecture differs. A module that a switch of :data:`NEW_MODULES` adds and
    the source was written without keeps its initial weights; every other weight must match."""
    own = model.state_dict()
    state = {
        key: value.to(own[key].dtype) if key in own else value for key, value in pretrained.state.items()
    }
    config = getattr(model, "config", None)
    for switch, prefix in NEW_MODULES.items():
        if getattr(config, switch, False) and not pretrained.model.get(switch, False):
            state.update({key: value for key, value in own.items() if key.startswith(prefix)})
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as error:
        raise ValueError(f"{pretrained.source}: the architecture differs ({error})") from error


def _download(repo_id: str) -> Path:
    try:
        from huggingface_hub import snapshot_download
    except ImportError as error:
        raise ValueError(
            f"{repo_id}: not a local path; loading from the Hugging Face Hub needs "
            "`pip install 'mwl[hub]'` (huggingface_hub)"
        ) from error
    return Path(snapshot_download(repo_id, allow_patterns=[CONFIG_NAME, WEIGHTS_NAME]))


def write_pretrained(pretrained: Pretrained, folder: str | os.PathLike, half: bool = False) -> Path:
    """Write ``pretrained`` as ``folder/model.safetensors`` + ``folder/config.json`` (its model and
    tokenizer configs as given: ``mwl.cli.export`` resolves them first); ``half`` stores
    floating-point weights as float16. Returns the folder."""
    from safetensors.torch import save

    folder = Path(folder)
    state = {
        key: (value.half() if half and value.is_floating_point() else value).contiguous()
        for key, value in pretrained.state.items()
    }
    with atomic_write(folder / WEIGHTS_NAME) as handle:
        handle.write(save(state, metadata={"format": "pt"}))
    config = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "model": pretrained.model,
        "tokenizer": pretrained.tokenizer,
        "steps": pretrained.steps,
    }
    write_json(folder / CONFIG_NAME, config)
    return folder
