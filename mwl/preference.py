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
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from torch import Tensor

if TYPE_CHECKING:
    from mwl.model.grid import Grid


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
        mask: Masked DPO (after Mesh-RFT's masked DPO, with our own mask): a rejected sequence
            counts only its seam rows (:func:`seam_rows`: a new vertex written a cell from one an
            earlier row wrote, where a vertex should have been reused), a chosen one only its
            other rows (:func:`focus_rows`), so the loss lowers what leaves seams open rather
            than the whole rejected mesh, and raises the chosen mesh without its seams.
    """

    beta: float = 0.1
    reference: str | None = None
    sft_weight: float = 0.0
    mask: bool = False

    def __post_init__(self) -> None:
        if self.beta <= 0:
            raise ValueError(f"preference.beta must be positive, got {self.beta}")
        if self.sft_weight < 0:
            raise ValueError(f"preference.sft_weight must be >= 0, got {self.sft_weight}")


def preference_loss(
    policy: Tensor, reference: Tensor, lengths: Tensor, config: PreferenceConfig
) -> dict[str, Tensor]:
    """The DPO loss of B pairs from sequence log-probabilities ``[2B]`` (chosen first, then
    rejected) of the policy and the frozen reference, and the rows each log-probability sums
    over ``[2B]`` (the sequence's rows; its focus rows when the loss is masked).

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


def seam_rows(grid: Grid, tokens: Tensor, lengths: Tensor) -> Tensor:
    """Bool ``[B, T]``: the rows of ``tokens`` ``[B, T, n_levels]`` (``lengths`` ``[B]`` rows
    each) that write a vertex no earlier row wrote, within one cell (Chebyshev) of a vertex an
    earlier row did: the near-duplicates that leave a seam one cell wide open (a third of the
    learning model's boundary edges, BENCHMARKS.md). Sorts and binary searches, so no host sync
    and ``O(T log T)`` per sequence."""
    b, t, _ = tokens.shape
    steps = torch.arange(t, device=tokens.device)  # (T,)
    vertex = grid.is_vertex(tokens[..., 0]) & (steps < lengths[:, None])  # (B, T)
    cells = grid.cells(tokens)[-1]  # (B, T, 3)
    r = grid.resolution

    def key(xyz: Tensor) -> Tensor:
        return (xyz[..., 0] * r + xyz[..., 1]) * r + xyz[..., 2]

    own = torch.where(vertex, key(cells), r**3 + steps)  # rows without a vertex never match
    entries = (own * t + steps).sort(1).values  # (B, T): (key, row) in order, one per row
    first = entries.gather(1, torch.searchsorted(entries, own * t))  # first row of the same key
    new = first == own * t + steps
    near = torch.zeros_like(vertex)
    block = grid.digits(torch.arange(27, device=tokens.device), 3) - 1  # (27, 3) offsets; 13 is 0
    for offset in torch.cat([block[:13], block[14:]]):  # the 26 cells around (made on the device)
        neighbour = cells + offset  # (B, T, 3)
        inside = ((neighbour >= 0) & (neighbour < r)).all(-1)
        low = key(neighbour) * t  # the neighbour's entries lie in [low, low + T)
        hit = entries.gather(1, torch.searchsorted(entries, low).clamp(max=t - 1))
        near |= inside & (hit >= low) & (hit < low + steps)  # an earlier row wrote the neighbour
    return vertex & new & near


def focus_rows(grid: Grid, tokens: Tensor, lengths: Tensor) -> Tensor:
    """Bool ``[2B, T]``: the rows masked DPO counts in a pair batch (chosen sequences first):
    the rows of a chosen sequence that are no :func:`seam_rows`, the seam rows of a rejected
    one. The chosen samples leave about as many seams as the rejected ones (a third of their
    rows in the learning model's samples), so counting all of a chosen sequence's rows would
    raise its seams too."""
    pairs = tokens.shape[0] // 2
    focus = seam_rows(grid, tokens, lengths)
    focus[:pairs] = ~focus[:pairs]
    return focus


def frozen_reference(source: str, config, device: torch.device) -> torch.nn.Module:
    """The reference model of ``source`` (weights of the architecture ``config``), frozen, in
    eval mode, on ``device``; a ValueError naming the source when its architecture differs."""
    from mwl.model import MeshWeaver
    from mwl.pretrained import load_state, read_pretrained

    model = MeshWeaver(config)
    load_state(model, read_pretrained(source))
    model.requires_grad_(False)
    return model.eval().to(device)
