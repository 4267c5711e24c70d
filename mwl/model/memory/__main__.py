"""``python -m mwl.model.memory``: runs :func:`mwl.model.memory.cli.main`."""

from mwl.model.memory.cli import main

raise SystemExit(main())
