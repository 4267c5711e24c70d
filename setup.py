"""The compiled parts of mwl (everything else is in pyproject.toml): the traversal's patch loop, the
surface voxeliser and the plain-OBJ reader.

All optional: where no C compiler is available the install still succeeds and
``mwl.tokenizer.traversal`` runs its Python loop, ``mwl.voxels`` its numpy path and
``mwl.io`` reads every OBJ with trimesh, which give the same tokens, cells and meshes.
"""

import sys

from setuptools import Extension, setup

# The voxeliser must round like numpy, one operation at a time: no fused multiply-add (GCC contracts
# a + t * (b - a) by default where the target has FMA, e.g. aarch64). MSVC does not contract by default.
NO_FMA = [] if sys.platform == "win32" else ["-ffp-contract=off"]

setup(
    ext_modules=[
        Extension("mwl.tokenizer._traverse", ["mwl/tokenizer/_traverse.c"], optional=True),
        Extension("mwl._voxels", ["mwl/_voxels.c"], extra_compile_args=NO_FMA, optional=True),
        Extension("mwl._obj", ["mwl/_obj.c"], optional=True),
    ]
)
