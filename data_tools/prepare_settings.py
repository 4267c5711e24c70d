"""The settings of ``mwl-data prepare``, declared once: each field's type, default and help
drive the command line, the run's signature (what an earlier run in OUT must match to be
resumed or grown) and what the workers receive.

A field is either *content* (it changes what the shards hold: part of the signature and of
``stats.json``'s ``arguments``) or *runtime* (how the run executes: worker count, timeout,
progress bar, ``--overwrite``). Validation is in :meth:`PrepareSettings.check`.
"""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mwl.augment import AXES, ROTATIONS
from mwl.tokenizer.meshweaver import TRAVERSALS

GROUPS = ("filtering and repair", "augmentation", "sample content", "output and execution")


def _setting(default: Any, group: str, help: str, *, runtime: bool = False, **argparse: Any) -> Any:
    """A settings field: its argparse group and help, whether it is runtime-only, and further
    ``add_argument`` keywords (``choices``, ``metavar``)."""
    return field(default=default, metadata={"group": group, "help": help, "runtime": runtime, **argparse})


@dataclass(frozen=True)
class PrepareSettings:
    """Everything but the input and output paths of one ``mwl-data prepare`` run (docs/data.md)."""

    min_faces: int = _setting(1000, GROUPS[0], "drop copies with fewer faces after quantising")
    max_faces: int = _setting(16000, GROUPS[0], "drop copies with more faces after quantising")
    decimate_above: int | None = _setting(
        None,
        GROUPS[0],
        "simplify sources with more than F faces to about F (fast-simplification) instead of "
        "dropping them (off by default)",
        metavar="F",
    )
    repair: bool = _setting(
        False, GROUPS[0], "union overlapping closed parts with manifold3d (removes hidden interior faces)"
    )
    max_file_mb: float = _setting(512.0, GROUPS[0], "skip larger files (default 512)")
    max_input_faces: int = _setting(5_000_000, GROUPS[0], "skip files with more faces")
    augment: int = _setting(1, GROUPS[1], "copies per source (default 1)", metavar="K")
    keep_original: bool = _setting(True, GROUPS[1], "copy 0 is the source unaugmented (default on)")
    rotation: str = _setting("up", GROUPS[1], "random rotation of augmented copies", choices=ROTATIONS)
    up_axis: str = _setting(
        "y",
        GROUPS[1],
        "the sources' up axis (a manifest row may give its own): turned to +Y in the shards, "
        "and --rotation up turns about it (default y)",
        choices=tuple(AXES),
    )
    scale_min: float = _setting(0.75, GROUPS[1], "per-axis scale range of augmented copies: low end")
    scale_max: float = _setting(1.25, GROUPS[1], "per-axis scale range of augmented copies: high end")
    tokenizer_partition: str = _setting("16,8", GROUPS[2], "space partition, e.g. 16,8 or 8,4,4")
    center_vocab: bool = _setting(False, GROUPS[2], "center-vocabulary token form instead of BOS rows")
    traversal: str = _setting(
        "mwl",
        GROUPS[2],
        "tokenizer traversal: the improved rules (default) or the paper's plain rule",
        choices=TRAVERSALS,
    )
    points: int = _setting(8192, GROUPS[2], "surface points per sample (default 8192)")
    store_mesh: bool = _setting(
        False,
        GROUPS[2],
        "also store each copy's normalised mesh (mesh_vertices.npy, mesh_faces.npy): needed for "
        "online augmentation while training (--data.augment_rotation / --data.augment_scale)",
    )
    val_fraction: float = _setting(0.02, GROUPS[3], "fraction of sources for validation")
    samples_per_shard: int = _setting(1000, GROUPS[3], "records per shard (last one fewer)")
    seed: int = _setting(0, GROUPS[3], "augmentation/sampling seed (with each file's hash)")
    shard_index: int = _setting(0, GROUPS[3], "this part of a multi-node job (0-based)")
    num_shards: int = _setting(1, GROUPS[3], "parts of a multi-node job (SLURM array size)")
    workers: int = _setting(
        1, GROUPS[3], "worker processes (default 1; 0 = in this process, for debugging)", runtime=True
    )
    timeout: float = _setting(
        600.0, GROUPS[3], "seconds per file before it is dropped (default 600)", runtime=True
    )
    overwrite: bool = _setting(
        False, GROUPS[3], "discard an earlier run in OUT with other settings", runtime=True
    )
    quiet: bool = _setting(False, GROUPS[3], "no progress bar", runtime=True)

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        """One ``--flag`` per field, in its group, with its type, default, choices and help."""
        groups = {name: parser.add_argument_group(name) for name in GROUPS}
        for item in dataclasses.fields(cls):
            meta = dict(item.metadata)
            group, help_text = groups[meta.pop("group")], meta.pop("help")
            meta.pop("runtime")
            flag = "--" + item.name.replace("_", "-")
            if item.type == "bool":
                action = argparse.BooleanOptionalAction if item.default else "store_true"
                group.add_argument(flag, action=action, default=item.default, help=help_text)
            else:
                kind = {"int": int, "int | None": int, "float": float, "str": str}[item.type]
                group.add_argument(flag, type=kind, default=item.default, help=help_text, **meta)

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> PrepareSettings:
        return cls(**{item.name: getattr(args, item.name) for item in dataclasses.fields(cls)})

    def check(self) -> None:
        """``ValueError`` naming the flag for a setting out of range."""
        if not 0 <= self.shard_index < self.num_shards:
            raise ValueError(
                f"--shard-index {self.shard_index} must lie in [0, --num-shards {self.num_shards})"
            )
        if self.augment < 1 or self.samples_per_shard < 1 or self.workers < 0 or self.points < 1:
            raise ValueError("--augment, --samples-per-shard and --points must be >= 1, --workers >= 0")
        if not 0 <= self.val_fraction <= 1:
            raise ValueError("--val-fraction must lie in [0, 1]")
        if not 0 < self.scale_min <= self.scale_max:
            raise ValueError("need 0 < --scale-min <= --scale-max")

    def content(self) -> dict:
        """The content settings (the signature's and ``stats.json``'s ``arguments``)."""
        return {
            item.name: getattr(self, item.name)
            for item in dataclasses.fields(self)
            if not item.metadata["runtime"]
        }

    def part_suffix(self) -> str:
        """The suffix of this part's files: empty for a one-part job."""
        if self.num_shards == 1:
            return ""
        return f".part-{self.shard_index:05d}-of-{self.num_shards:05d}"

    def worker_config(self) -> dict:
        """What every worker needs: the content settings, the tokenizer's config and the mwl
        version (a file's records depend on nothing else)."""
        from mwl import __version__
        from mwl.tokenizer import MeshTokenizer

        partition = tuple(int(d) for d in str(self.tokenizer_partition).split(","))
        tokenizer = MeshTokenizer(partition, center_vocab=self.center_vocab, traversal=self.traversal)
        layout = ("tokenizer_partition", "center_vocab", "traversal", "max_file_mb", "samples_per_shard")
        config = {k: v for k, v in self.content().items() if k not in (*layout, "shard_index", "num_shards")}
        return {
            **config,
            "tokenizer": tokenizer.config(),
            "version": __version__,
            "max_file_bytes": int(self.max_file_mb * 2**20),
        }


def signature(settings: PrepareSettings, input_path: Path) -> dict:
    """What an earlier run in OUT must match to be resumed or grown: the input, the content
    settings and the workers' config."""
    return {"arguments": {"input": str(input_path), **settings.content()}, "config": settings.worker_config()}
