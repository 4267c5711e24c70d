"""Offline preprocessing and evaluation tools behind the `mwl-data` command."""
