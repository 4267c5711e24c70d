"""`mwl`: the LightningCLI of MeshWeaver — ``fit``, ``validate``, ``test``, ``predict``, ``--print_config`` —
plus ``mwl export CKPT DIR`` (weights as safetensors + config.json, :mod:`mwl.pretrained`).

Two groups beside ``model``, ``data`` and ``trainer`` are always present:

- ``checkpoint``: a ``ModelCheckpoint`` with ``save_last: true``, so
  ``--ckpt_path last`` resumes (give it a fixed ``dirpath`` in the config: the
  default lies in the logger's versioned folder, which a new run does not see);
- ``writer``: the ``MeshPredictionWriter`` of ``mwl predict`` (output folder and
  sampling settings; inert in the other sub-commands).

A checkpoint's hyper-parameters restore the ``model`` group (architecture and
optimiser); sampling settings are the writer's, so the command line decides them.
"""

from __future__ import annotations

import importlib.util
import sys

from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.cli import LightningArgumentParser, LightningCLI

from mwl.data import MeshDataModule
from mwl.lit import MeshWeaverModule
from mwl.predict import MeshPredictionWriter

# TensorBoard when installed (the `viz` extra), else CSV files: an inference-only install stays light.
_LOGGER = "TensorBoardLogger" if importlib.util.find_spec("tensorboard") else "CSVLogger"
TRAINER_DEFAULTS = {
    "logger": {
        "class_path": f"lightning.pytorch.loggers.{_LOGGER}",
        "init_args": {"save_dir": "runs", "name": "mwl"},
    },
    "log_every_n_steps": 10,
}


class MeshWeaverCLI(LightningCLI):
    """LightningCLI with the checkpoint and writer groups (see the module docstring)."""

    def add_arguments_to_parser(self, parser: LightningArgumentParser) -> None:
        parser.add_lightning_class_args(ModelCheckpoint, "checkpoint")
        parser.set_defaults({"checkpoint.save_last": True})
        parser.add_lightning_class_args(MeshPredictionWriter, "writer")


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
            "description": "MeshWeaver: train, evaluate and sample artist-style meshes."
            " `mwl export CKPT DIR` writes a checkpoint's weights as safetensors + config.json."
        },
    )


def export_main(argv: list[str]) -> int:
    """``mwl export CKPT DIR [--half]``: a checkpoint's weights in the Hub layout, no pickle."""
    import argparse

    from mwl.pretrained import export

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


if __name__ == "__main__":
    main()
