"""`mwl`: the LightningCLI of MeshWeaver — ``fit``, ``validate``, ``test``, ``predict``, ``--print_config`` —
plus ``mwl export CKPT DIR`` (weights as safetensors + config.json, :mod:`mwl.pretrained`).

Two groups beside ``model``, ``data`` and ``trainer`` are always present:

- ``checkpoint``: a ``ModelCheckpoint`` with ``save_last: true``, so
  ``--ckpt_path last`` resumes (give it a fixed ``dirpath`` in the config: the
  default lies in the logger's versioned folder, which a new run does not see);
- ``writer``: the ``MeshPredictionWriter`` of ``mwl predict`` (output folder and
  sampling settings; inert in the other sub-commands).

The architecture is the typed ``model.arch`` group (every ``ModelConfig`` field,
with its docstring, in ``--help``). ``--preset tiny|small|paper`` and
``--model.init_weights`` choose its starting values; fields given in a config file or
on the command line apply on top, and ``--print_config`` prints the result. A
checkpoint's hyper-parameters (``--ckpt_path``) restore the whole ``model`` group
(architecture and optimiser); sampling settings are the writer's, so the command
line decides them.
"""

from __future__ import annotations

import importlib.util
import os
import sys
from dataclasses import asdict, replace
from pathlib import Path
from typing import Literal

import jsonargparse
import torch.distributed
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.cli import ArgsType, LightningArgumentParser, LightningCLI

from mwl.data import MeshDataModule
from mwl.lit import MeshWeaverModule
from mwl.model.config import ModelConfig
from mwl.model.memory import BatchCost
from mwl.predict import MeshPredictionWriter
from mwl.pretrained import read_pretrained, read_pretrained_config, write_pretrained

# TensorBoard when installed (the `viz` extra), else CSV files: an inference-only install stays light.
_LOGGER = "TensorBoardLogger" if importlib.util.find_spec("tensorboard") else "CSVLogger"
TRAINER_DEFAULTS = {
    "logger": {
        "class_path": f"lightning.pytorch.loggers.{_LOGGER}",
        "init_args": {"save_dir": "runs", "name": "mwl"},
    },
    "log_every_n_steps": 10,
}


# ModelConfig documents each field in a docstring under it; --help shows them.
jsonargparse.set_parsing_settings(docstring_parse_attribute_docstrings=True)


class MeshWeaverCLI(LightningCLI):
    """LightningCLI with the typed ``model.arch`` group, the checkpoint and writer groups and
    the ``--preset`` starting point of the architecture (see the module docstring)."""

    def add_core_arguments_to_parser(self, parser: LightningArgumentParser) -> None:
        """LightningCLI's trainer, model and data groups, ``model.arch`` added as the
        ``ModelConfig`` group itself (every field an option, with its docstring in ``--help``;
        default: the tiny preset), first as in the signature. The module's ``arch=None`` (the
        tiny preset or ``init_weights``' architecture) is for Python callers: here the
        architecture is always resolved (:meth:`parse_arguments`), and an optional group would
        hide its fields from ``--help``."""
        parser.add_lightning_class_args(self.trainer_class, "trainer")
        parser.set_defaults({f"trainer.{k}": v for k, v in self.trainer_defaults.items() if k != "callbacks"})
        parser.add_class_arguments(ModelConfig, "model.arch", default=ModelConfig.preset("tiny"))
        parser.add_class_arguments(
            self.model_class, "model", fail_untyped=False, sub_configs=True, skip={"arch"}
        )
        parser.add_lightning_class_args(self.datamodule_class, "data")

    def add_arguments_to_parser(self, parser: LightningArgumentParser) -> None:
        parser.add_argument(
            "--preset",
            type=Literal["tiny", "small", "paper"] | None,
            default=None,
            help="Starting values of model.arch: a named size (tiny: CPU minutes, small, paper:"
            " ~600M parameters); fields given in the config or on the command line apply on top."
            " model.init_weights, when given, replaces it with the weights' architecture."
            " Default: the tiny preset.",
        )
        parser.add_lightning_class_args(ModelCheckpoint, "checkpoint")
        parser.set_defaults({"checkpoint.save_last": True})
        parser.add_lightning_class_args(MeshPredictionWriter, "writer")

    def parse_arguments(self, parser: LightningArgumentParser, args: ArgsType) -> None:
        """Parse twice when the architecture has a starting point: the first pass finds the
        preset or ``model.init_weights``, which become the defaults of ``model.arch`` for the
        second, so explicit fields win and ``--print_config`` shows the resolved result."""
        if isinstance(args, dict | jsonargparse.Namespace):
            return super().parse_arguments(parser, args)
        argv = list(sys.argv[1:] if args is None else args)
        first = parser.parse_args([a for a in argv if not a.startswith("--print_config")])
        subcommand = first.get("subcommand")
        start = _starting_arch(first[subcommand] if subcommand else first)
        if start is not None:
            self._parser(subcommand).set_defaults({"model.arch": asdict(start)})
        return super().parse_arguments(parser, args)

    def instantiate_classes(self) -> None:
        """Build the classes, then wire them: the DataModule learns the architecture it feeds,
        the prediction writer and the memory model that prices its batches
        (``MeshDataModule.attach``); the writer hands the module its sampling settings when
        prediction starts."""
        super().instantiate_classes()
        subcommand = self.config.get("subcommand")
        init = self.config_init[subcommand] if subcommand else self.config_init
        self.datamodule.attach(self.model.config, init["writer"], cost=BatchCost)


def _starting_arch(group: jsonargparse.Namespace) -> ModelConfig | None:
    """The architecture ``model.arch`` starts from: ``--model.init_weights``'s, else
    ``--preset``'s (``None``: neither given, the signature's default stays)."""
    if source := group.get("model.init_weights"):
        try:  # the config only: the module reads the weights once, when it is built
            return ModelConfig.from_dict(read_pretrained_config(source))
        except ValueError as error:
            raise SystemExit(f"error: --model.init_weights: {error}") from error
    if (preset := group.get("preset")) is not None:
        # the partition given decides how many levels the preset's layers are spread over
        return ModelConfig.preset(preset, partition=tuple(group.get("model.arch.partition")))
    return None


def cli(args: list[str] | None = None, run: bool = True) -> MeshWeaverCLI:
    """Build (and with ``run``, execute) the CLI on ``args`` (default: ``sys.argv[1:]``)."""
    return MeshWeaverCLI(
        MeshWeaverModule,
        MeshDataModule,
        trainer_defaults=TRAINER_DEFAULTS,
        seed_everything_default=0,
        save_config_kwargs={"overwrite": True},
        args=args,
        run=run,
        parser_kwargs={
            "description": "MeshWeaver: train, evaluate and sample artist-style meshes.",
            # export is no Trainer method, so LightningCLI cannot list it above: main() routes it
            "epilog": "A fifth subcommand, export: `mwl export CKPT DIR [--half]` writes a checkpoint's"
            " weights as safetensors + config.json, no pickle (`mwl export --help`).",
        },
    )


def export(checkpoint: str | os.PathLike, folder: str | os.PathLike, half: bool = False) -> Path:
    """Write ``folder/model.safetensors`` + ``folder/config.json`` from a checkpoint (or another
    exported folder), the architecture resolved (``ModelConfig``, with its tokenizer's config);
    ``half`` stores floating-point weights as float16. Returns the folder (:mod:`mwl.pretrained`)."""
    pretrained = read_pretrained(checkpoint)
    model = ModelConfig.from_dict(pretrained.model)
    resolved = replace(pretrained, model=model.to_dict(), tokenizer=model.tokenizer().config())
    return write_pretrained(resolved, folder, half=half)


def export_main(argv: list[str]) -> int:
    """``mwl export CKPT DIR [--half]``: a checkpoint's weights in the Hub layout, no pickle."""
    import argparse

    parser = argparse.ArgumentParser(prog="mwl export", description=export_main.__doc__)
    parser.add_argument("checkpoint", help="a Lightning checkpoint (or a folder written by mwl export)")
    parser.add_argument("folder", help="output folder: model.safetensors + config.json")
    parser.add_argument("--half", action="store_true", help="store floating-point weights as float16")
    args = parser.parse_args(argv)
    try:
        folder = export(args.checkpoint, args.folder, half=args.half)
    except ValueError as error:
        parser.exit(2, f"mwl export: {error}\n")
    print(f"wrote {folder / 'model.safetensors'} and {folder / 'config.json'}")
    return 0


def main(argv: list[str] | None = None) -> None:
    """Entry point of the ``mwl`` console script (and of ``python -m mwl``)."""
    given = sys.argv[1:] if argv is None else argv
    if given[:1] == ["export"]:
        raise SystemExit(export_main(given[1:]))
    cli(argv)  # None: LightningCLI reads sys.argv itself (passing both makes it warn)
    close_process_group()


def close_process_group() -> None:
    """Destroy the default process group a finished DDP run leaves behind, if any.

    Lightning never destroys it. A process that exits with it alive lets the interpreter shut
    down under gloo's worker threads, which then abort the process (SIGABRT, "terminate called
    without an active exception") now and then, after the run itself succeeded. Called only
    after a subcommand returned: destroying it while another rank is still in a collective
    would hang that rank instead."""
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        torch.distributed.destroy_process_group()


if __name__ == "__main__":
    main()
