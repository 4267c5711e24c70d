"""``python -m data_tools`` = the ``mwl-data`` command."""

import sys

from data_tools.cli import main

sys.exit(main())
