"""`mwl`: the LightningCLI of MeshWeaver — ``fit``, ``validate``, ``test``, ``predict``, ``--print_config``.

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

from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.cli import LightningArgumentParser, LightningCLI

from mwl.data import MeshDataModule
from mwl.lit import MeshWeaverModule
from mwl.predict import MeshPredictionWriter

TRAINER_DEFAULTS = {
    "logger": {
        "class_path": "lightning.pytorch.loggers.TensorBoardLogger",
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
        parser_kwargs={"description": "MeshWeaver: train, evaluate and sample artist-style meshes."},
    )


def main() -> None:
    """Entry point of the ``mwl`` console script."""
    cli()


if __name__ == "__main__":
    main()
