"""mwl: an open, trainable implementation of MeshWeaver (CVPR 2026)."""

__version__ = "0.1.0"
