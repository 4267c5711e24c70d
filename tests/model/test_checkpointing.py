"""Activation checkpointing of the encoders (``encoder_checkpointing``): the same loss and
gradients as without it, fewer bytes saved for the backward pass, and only while training."""

from __future__ import annotations

import pytest
import torch
from torch.utils.checkpoint import checkpoint

from mwl.model import MeshWeaver, ModelConfig


def saved_bytes_and_grads(
    config: ModelConfig, batch, precision: str = "fp32"
) -> tuple[torch.Tensor, dict[str, torch.Tensor], int]:
    """Loss, parameter gradients and the bytes of the distinct storages autograd saved in one
    training step of a model of ``config`` with fixed random weights."""
    torch.manual_seed(0)
    model = MeshWeaver(config).train()
    storages: dict[int, int] = {}

    def pack(t: torch.Tensor) -> torch.Tensor:
        storages[t.untyped_storage().data_ptr()] = t.untyped_storage().nbytes()
        return t

    params = {p.untyped_storage().data_ptr() for p in model.parameters()}
    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
            loss = model(batch)["loss"]
    loss.backward()
    grads = {name: p.grad for name, p in model.named_parameters() if p.grad is not None}
    return loss.detach(), grads, sum(n for ptr, n in storages.items() if ptr not in params)


@pytest.mark.parametrize("decoder", [False, True])
def test_encoder_checkpointing_keeps_loss_and_gradients_and_saves_less(batch_of, decoder):
    config = ModelConfig.preset("tiny", partition=(4, 8), grad_checkpointing=decoder)
    batch = batch_of(config)
    loss, grads, plain = saved_bytes_and_grads(config, batch)
    on = ModelConfig.preset("tiny", partition=(4, 8), grad_checkpointing=decoder, encoder_checkpointing=True)
    loss_on, grads_on, kept = saved_bytes_and_grads(on, batch)
    torch.testing.assert_close(loss_on, loss)
    assert grads_on.keys() == grads.keys()
    for name, grad in grads.items():
        torch.testing.assert_close(grads_on[name], grad, msg=name)
    assert kept < plain


def test_encoder_checkpointing_is_off_outside_training(batch_of, monkeypatch):
    from mwl.model import encoder

    calls = []

    def counted(*args, **kwargs):
        calls.append(1)
        return checkpoint(*args, **kwargs)

    monkeypatch.setattr(encoder, "checkpoint", counted)
    config = ModelConfig.preset("tiny", partition=(4, 8), encoder_checkpointing=True)
    model = MeshWeaver(config)
    batch = batch_of(config)
    model.eval()(batch)  # evaluation mode: plain blocks
    with torch.no_grad():
        model.train()(batch)  # no autograd: plain blocks
    assert not calls
    model.train()(batch)
    assert len(calls) == len(model.point_encoder.blocks) + sum(len(s) for s in model.voxel_encoder.blocks)
