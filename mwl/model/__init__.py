"""The MeshWeaver model: sparse-voxel and point-cloud encoders, the hierarchical
next-vertex decoder, the teacher-forced training forward and batched generation."""

from mwl.model.config import PRESETS, ModelConfig
from mwl.model.generate import SamplingConfig
from mwl.model.meshweaver import MeshWeaver

__all__ = ["PRESETS", "MeshWeaver", "ModelConfig", "SamplingConfig"]
