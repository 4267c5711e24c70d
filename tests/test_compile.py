"""``MeshWeaverModule(compile=True)``: the compiled blocks give eager's loss and gradients on CPU."""

from __future__ import annotations

import shutil

import pytest
import torch

from benchmarks.memory_calibration import calibration_batches
from mwl.lit import MeshWeaverModule
from mwl.model import ModelConfig

NO_COMPILER = not any(shutil.which(name) for name in ("c++", "g++", "clang++"))


def test_compile_is_a_plain_hyper_parameter_and_keeps_the_parameter_names() -> None:
    eager = MeshWeaverModule(ModelConfig.preset("tiny"))
    compiled = MeshWeaverModule(ModelConfig.preset("tiny"), compile=True)
    assert compiled.hparams["compile"] is True and eager.hparams["compile"] is False
    assert list(compiled.state_dict()) == list(eager.state_dict())  # checkpoints load either way
    blocks = [m for m in compiled.model.modules() if type(m).__name__ in ("Block", "SparseBlock")]
    assert blocks and all(getattr(m, "_compiled_call_impl", None) is not None for m in blocks)


@pytest.mark.slow
@pytest.mark.skipif(NO_COMPILER, reason="inductor needs a C++ compiler to build its CPU kernels")
def test_compiled_blocks_match_eager_loss_and_gradients() -> None:
    config = ModelConfig.preset("tiny", partition=(4, 8))
    torch.manual_seed(0)
    eager = MeshWeaverModule(config)
    compiled = MeshWeaverModule(config, compile=True)
    compiled.load_state_dict(eager.state_dict())
    for batch in calibration_batches((4, 8))[:2]:  # two shapes: the dynamic graph serves both
        losses, grads = [], []
        for module in (eager, compiled):
            module.zero_grad(set_to_none=True)
            loss = module.model(batch)["loss"]
            loss.backward()
            losses.append(loss.detach())
            grads.append(torch.cat([p.grad.flatten() for p in module.model.parameters()]))
        assert torch.allclose(losses[0], losses[1], rtol=1e-5, atol=1e-6), losses
        assert torch.allclose(grads[0], grads[1], rtol=1e-3, atol=1e-6)
