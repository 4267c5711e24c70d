"""How distributed wrappers hold a model's parameters, imitated in one CPU process: what the
rehearsal benchmark and the tests check code that runs after the wrapping (the optimiser's
weight-decay groups, :func:`mwl.lit.decay_groups`) against, without GPUs or a process group."""

from __future__ import annotations

from torch import nn


def flatten_like_fsdp(model: nn.Module) -> nn.Module:
    """Replace every parameter of ``model``, in place, by a 1-D parameter of the same name, values
    and ``requires_grad``; returns ``model``.

    What FSDP with ``use_orig_params=True`` leaves between forward passes, and so when
    ``configure_optimizers`` runs: each unit's parameters live in one flat 1-D buffer, and each
    original parameter, still registered on its module under its name, is a 1-D view of its
    rank's shard of it. Modules and names stay; shapes (``ndim``) do not. A parameter shared by
    several modules stays one parameter.
    """
    flat: dict[int, nn.Parameter] = {}
    for module in model.modules():
        for name, parameter in list(module._parameters.items()):
            if parameter is None:
                continue
            if id(parameter) not in flat:
                flat[id(parameter)] = nn.Parameter(
                    parameter.detach().flatten(), requires_grad=parameter.requires_grad
                )
            module._parameters[name] = flat[id(parameter)]
    return model
