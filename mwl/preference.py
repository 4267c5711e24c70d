"""Preference optimisation on a model's own samples: the settings, the frozen reference, the loss.

``mwl-data pairs`` samples several sequences per training input with the pre-trained model,
scores them with computed mesh-quality rewards and keeps the best and the worst as a pair
(docs/posttraining.md). ``MeshWeaverModule(preference=PreferenceConfig(...))`` then trains on
those pairs with DPO (Rafailov et al. 2023, as DeepMesh and Mesh-RFT post-train mesh
generators): the policy's log-probability of the chosen sequence should rise against the
rejected one's, each measured relative to a frozen copy of the starting model, so the policy
cannot drift far from what it learned.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor


@dataclass(frozen=True)
class PreferenceConfig:
    """DPO on preference pairs (``data.pairs: true``); see docs/posttraining.md.

    Attributes:
        beta: Strength of the tie to the reference: the margin is ``beta`` times the difference
            of the chosen and rejected log-probability ratios (policy / reference). Larger keeps the
            policy closer to the reference.
        reference: The frozen reference model: a checkpoint, an ``mwl export`` folder or a Hub id;
            ``None``: ``model.init_weights`` (the usual choice: the model the pairs were sampled
            from). Kept in the checkpoint's hyper-parameters, so a resumed run finds it again.
        sft_weight: Weight of an added negative log-likelihood of the chosen sequences (per row),
            which keeps their probability from falling while the margin grows; 0: plain DPO.
    """

    beta: float = 0.1
    reference: str | None = None
    sft_weight: float = 0.0

    def __post_init__(self) -> None:
        if self.beta <= 0:
            raise ValueError(f"preference.beta must be positive, got {self.beta}")
        if self.sft_weight < 0:
            raise ValueError(f"preference.sft_weight must be >= 0, got {self.sft_weight}")


def preference_loss(
    policy: Tensor, reference: Tensor, lengths: Tensor, config: PreferenceConfig
) -> dict[str, Tensor]:
    """The DPO loss of B pairs from sequence log-probabilities ``[2B]`` (chosen first, then
    rejected) of the policy and the frozen reference, and the sequences' rows ``[2B]``.

    Returns ``loss`` and, detached, what a run logs: ``dpo`` (the preference term), ``accuracy``
    (pairs whose margin is positive), ``margin`` (mean of ``beta * (ratio_chosen -
    ratio_rejected)``), ``chosen`` / ``rejected`` (mean ``beta * log(policy / reference)`` of each
    side) and ``nll`` (the chosen sequences' negative log-likelihood per row).
    """
    pairs = policy.shape[0] // 2
    ratio = policy - reference.detach()  # (2B,) log(policy / reference)
    chosen, rejected = ratio[:pairs], ratio[pairs:]
    margin = config.beta * (chosen - rejected)  # (B,)
    dpo = -F.logsigmoid(margin).mean()
    nll = (-policy[:pairs] / lengths[:pairs].clamp(min=1)).mean()
    loss = dpo + config.sft_weight * nll if config.sft_weight else dpo
    return {
        "loss": loss,
        "dpo": dpo.detach(),
        "accuracy": (margin > 0).float().mean().detach(),
        "margin": margin.mean().detach(),
        "chosen": (config.beta * chosen).mean().detach(),
        "rejected": (config.beta * rejected).mean().detach(),
        "nll": nll.detach(),
    }


def frozen_reference(source: str, config, device: torch.device) -> torch.nn.Module:
    """The reference model of ``source`` (weights of the architecture ``config``), frozen, in
    eval mode, on ``device``; a ValueError naming the source when its architecture differs."""
    from mwl.model import MeshWeaver
    from mwl.pretrained import load_state, read_pretrained

    model = MeshWeaver(config)
    load_state(model, read_pretrained(source))
    model.requires_grad_(False)
    return model.eval().to(device)
