"""``python -m mwl`` = the ``mwl`` command."""

from mwl.cli import main

main()
