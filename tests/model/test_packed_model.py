"""The whole model with packed attention rows (window attention and the level heads'
cross-attention) against the padded layout: same losses, gradients, logits and tokens."""

from __future__ import annotations

import pytest
import torch

from mwl.model import MeshWeaver, ModelConfig, SamplingConfig

pytestmark = pytest.mark.filterwarnings("ignore:The PyTorch API of nested tensors:UserWarning")


def tiny(attention: str, **overrides) -> MeshWeaver:
    torch.manual_seed(0)
    return MeshWeaver(ModelConfig.preset("tiny", attention=attention, **overrides))


def test_attention_defaults_to_auto_and_old_configs_load():
    assert ModelConfig().attention == "auto"
    old = ModelConfig.preset("tiny").to_dict()
    del old["attention"]  # a checkpoint written before the field existed
    assert ModelConfig.from_dict(old).attention == "auto"
    with pytest.raises(ValueError, match="attention"):
        ModelConfig(attention="ragged")


@pytest.mark.parametrize("overrides", [{}, {"partition": (8, 4, 4), "center_vocab": True}])
def test_packed_model_matches_padded_loss_and_gradients(batch_of, overrides):
    padded, packed = tiny("padded", **overrides), tiny("packed", **overrides)
    batch = batch_of(padded.config)
    out = {}
    for name, model in (("padded", padded), ("packed", packed)):
        model.train()
        result = model(batch)
        result["loss"].backward()
        out[name] = result
    for key in out["padded"]:
        torch.testing.assert_close(out["packed"][key], out["padded"][key])
    for (name, a), (_, b) in zip(packed.named_parameters(), padded.named_parameters(), strict=True):
        torch.testing.assert_close(a.grad, b.grad, msg=name)


def test_packed_model_matches_padded_logits_and_generated_tokens(batch_of):
    padded, packed = tiny("padded").eval(), tiny("packed").eval()
    batch = batch_of(padded.config)
    with torch.no_grad():
        for a, b in zip(packed.level_logits(batch, None), padded.level_logits(batch, None), strict=True):
            torch.testing.assert_close(a[0], b[0])
    sampling = SamplingConfig(max_steps=20, temperature=0)
    for use_cross_cache in (True, False):
        runs = [
            m.generate(batch.voxel_coords, batch.points, sampling, use_cross_cache=use_cross_cache)
            for m in (padded, packed)
        ]
        for a, b in zip(*runs, strict=True):
            assert (a == b).all()
