"""The one compiled part of mwl: the traversal's patch loop (everything else is in pyproject.toml).

Optional: where no C compiler is available the install still succeeds and
``mwl.tokenizer.traversal`` runs its Python loop, which gives the same tokens.
"""

from setuptools import Extension, setup

setup(ext_modules=[Extension("mwl.tokenizer._traverse", ["mwl/tokenizer/_traverse.c"], optional=True)])
