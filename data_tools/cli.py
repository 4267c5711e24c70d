"""`mwl-data`: one sub-command per preprocessing or evaluation stage.

Each sub-command lives in its own module of ``data_tools`` that defines
``add_arguments(parser)`` and ``main(args) -> int``; the module docstring's first
line is its help. Modules keep heavy imports (torch, matplotlib) inside ``main``
so that ``mwl-data --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys

COMMANDS: dict[str, str] = {
    "synth": "data_tools.synth",
    "prepare": "data_tools.prepare",
    "merge-stats": "data_tools.merge_stats",
    "inspect": "data_tools.inspect_shards",
    "bench-tokenizer": "data_tools.bench_tokenizer",
    "evaluate": "data_tools.evaluate",
    "baseline": "data_tools.baseline",
    "render": "data_tools.render",
    "pairs": "data_tools.pairs",
    "memory": "data_tools.memory",
}


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The ``mwl-data`` parser; with ``only`` (a command's name) that command's alone, so running
    one command imports no other command's module (``evaluate`` alone costs scipy's spatial
    package, 0.3 s, at every start)."""
    parser = argparse.ArgumentParser(prog="mwl-data", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, module_name in COMMANDS.items():
        if only is not None and name != only:
            continue
        module = importlib.import_module(module_name)
        doc = (module.__doc__ or name).strip().splitlines()[0]
        command = sub.add_parser(name, help=doc, description=module.__doc__)
        module.add_arguments(command)
        command.set_defaults(entry=module.main)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser(argv[0] if argv and argv[0] in COMMANDS else None).parse_args(argv)
    return int(args.entry(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
