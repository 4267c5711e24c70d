"""The sources of a prepare run: a folder, a list file or a manifest, and which part of a
multi-node job each source belongs to.

- a **folder** is searched recursively; every file that is not a companion (materials,
  textures, buffers, notes) and not under a hidden folder is a source;
- a **list file** (any other name) holds one path per line, ``#`` comments and blank lines
  ignored;
- a **manifest** (``.csv`` with a header row, or ``.jsonl`` with one object per line) holds a
  ``path`` per row and optionally, per source: ``up_axis`` (``x``, ``y`` or ``z``: the axis
  that is up in that file; it is turned to +Y in the shards), ``split`` (``train`` or
  ``val``: overrides the split drawn from the geometry), ``weight`` (a positive number,
  carried into each record's ``meta.json``) and ``tags`` (a list in JSONL, ``;``-separated
  in CSV, carried into ``meta.json``). Any other column is refused, so a misspelt one is
  not silently ignored.

Relative paths in list files and manifests are relative to the file's folder. A source's
part of a ``--num-shards`` job is a hash of its path, so adding or removing sources never
moves the others between parts (which an incremental run relies on).
"""

from __future__ import annotations

import csv
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

from mwl.augment import AXES
from mwl.schema import SPLITS

# Files that sit beside meshes (materials, textures, buffers, docs) and are not sources.
COMPANION_SUFFIXES = {
    ".mtl",
    ".png",
    ".jpg",
    ".jpeg",
    ".tga",
    ".bmp",
    ".webp",
    ".ktx2",
    ".bin",
    ".json",
    ".md",
    ".txt",
    ".gif",
    ".tif",
    ".tiff",
    ".exr",
    ".hdr",
    ".dds",
}
MANIFEST_SUFFIXES = (".csv", ".jsonl")
MANIFEST_COLUMNS = ("path", "up_axis", "split", "weight", "tags")


@dataclass(frozen=True)
class Source:
    """One input file and the options its manifest row gives (None/empty: the run's defaults)."""

    path: str
    up_axis: str | None = None
    split: str | None = None
    weight: float | None = None
    tags: tuple[str, ...] = field(default=())

    def options(self) -> dict:
        """The options that are set, JSON-ready (what the journal stores beside the path)."""
        out = {"up_axis": self.up_axis, "split": self.split, "weight": self.weight, "tags": list(self.tags)}
        return {key: value for key, value in out.items() if value not in (None, [])}

    @classmethod
    def from_options(cls, path: str, options: dict) -> Source:
        return cls(path, **{**options, "tags": tuple(options.get("tags", ()))})


def _check_row(row: dict, where: str, folder: Path) -> Source:
    """A manifest row as a ``Source``; ``ValueError`` naming the file and row for a bad one."""
    unknown = sorted(set(row) - set(MANIFEST_COLUMNS))
    if unknown:
        raise ValueError(
            f"{where}: unknown column(s) {unknown}; a manifest may hold {list(MANIFEST_COLUMNS)}"
        )
    path = str(row.get("path") or "").strip()
    if not path:
        raise ValueError(f"{where}: no path")
    up_axis = row.get("up_axis") or None
    if up_axis is not None and up_axis not in AXES:
        raise ValueError(f"{where}: up_axis {up_axis!r} must be one of {', '.join(AXES)}")
    split = row.get("split") or None
    if split is not None and split not in SPLITS:
        raise ValueError(f"{where}: split {split!r} must be one of {', '.join(SPLITS)}")
    weight = row.get("weight")
    if weight in (None, ""):
        weight = None
    else:
        try:
            weight = float(weight)
        except (TypeError, ValueError):
            raise ValueError(f"{where}: weight {weight!r} is not a number") from None
        if not weight > 0 or weight == float("inf"):
            raise ValueError(f"{where}: weight {weight!r} must be a positive, finite number")
    tags = row.get("tags") or ()
    if isinstance(tags, str):
        tags = [tag.strip() for tag in tags.split(";") if tag.strip()]
    if not isinstance(tags, (list, tuple)) or not all(isinstance(tag, str) for tag in tags):
        raise ValueError(f"{where}: tags must be a list of strings")
    resolved = path if Path(path).is_absolute() else str(folder / path)
    return Source(resolved, up_axis, split, weight, tuple(tags))


def _manifest_rows(manifest: Path) -> list[tuple[str, dict]]:
    """(where, row) per data row of a CSV or JSONL manifest."""
    if manifest.suffix.lower() == ".csv":
        with open(manifest, newline="", encoding="utf-8") as handle:
            reader = csv.DictReader(handle)
            if reader.fieldnames is None or "path" not in reader.fieldnames:
                raise ValueError(f"{manifest}: a CSV manifest needs a header row with a 'path' column")
            return [(f"{manifest}:{n + 2}", dict(row)) for n, row in enumerate(reader)]
    rows = []
    for number, line in enumerate(manifest.read_text(encoding="utf-8").splitlines(), start=1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as error:
            raise ValueError(f"{manifest}:{number}: not a JSON object ({error})") from None
        if not isinstance(row, dict):
            raise ValueError(f"{manifest}:{number}: not a JSON object")
        rows.append((f"{manifest}:{number}", row))
    return rows


def list_sources(input_path: Path) -> list[Source]:
    """The sources of ``input_path`` (a folder, a list file or a manifest), sorted by path.

    Raises ``ValueError`` naming the file (and row) for an input that is neither, a bad
    manifest row, or a path listed twice.
    """
    input_path = Path(input_path)
    if input_path.is_dir():
        files = [
            p
            for p in input_path.rglob("*")
            if p.is_file()
            and not any(part.startswith(".") for part in p.relative_to(input_path).parts)
            and p.suffix.lower() not in COMPANION_SUFFIXES
        ]
        sources = [Source(str(p)) for p in files]
    elif input_path.is_file() and input_path.suffix.lower() in MANIFEST_SUFFIXES:
        sources = [_check_row(row, where, input_path.parent) for where, row in _manifest_rows(input_path)]
    elif input_path.is_file():
        lines = [line.strip() for line in input_path.read_text().splitlines()]
        paths = [line for line in lines if line and not line.startswith("#")]
        sources = [Source(p if Path(p).is_absolute() else str(input_path.parent / p)) for p in paths]
    else:
        raise ValueError(f"{input_path}: input is neither a folder nor a list file or manifest")
    sources.sort(key=lambda source: source.path)
    for first, second in zip(sources, sources[1:], strict=False):
        if first.path == second.path:
            raise ValueError(f"{input_path}: {first.path} is listed twice")
    return sources


def input_root(input_path: Path) -> Path:
    """The folder that the source paths of ``input_path`` are taken relative to for parts."""
    input_path = Path(input_path)
    return input_path if input_path.is_dir() else input_path.parent


def part_of(path: str, parts: int, root: Path | None = None) -> int:
    """The part (0-based) of a ``parts``-part job that prepares ``path``: a hash of the path.

    The path hashed is relative to ``root`` (the input folder, or the folder of a list
    file or manifest) when it lies under it, so the parts do not change when a
    collection is moved or mounted elsewhere.
    """
    if parts == 1:
        return 0
    key = Path(path)
    if root is not None and key.is_relative_to(root):
        key = key.relative_to(root)
    digest = hashlib.sha1(key.as_posix().encode("utf-8", "surrogateescape")).digest()
    return int.from_bytes(digest[:8], "big") % parts
