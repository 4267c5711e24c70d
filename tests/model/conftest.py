"""Small real token sequences for the model tests: two primitives, tokenized by
``mwl.tokenizer``, with their surface voxels and point samples."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from mwl.batch import MeshBatch
from mwl.geometry import quantize
from mwl.model import ModelConfig


def _meshes() -> list[trimesh.Trimesh]:
    sphere = trimesh.creation.icosphere(subdivisions=1, radius=0.07)
    sphere.apply_translation([-0.1, 0.05, 0.0])
    cylinder = trimesh.creation.cylinder(radius=0.05, height=0.12, sections=10)
    cylinder.apply_translation([0.15, -0.1, 0.1])
    return [sphere, cylinder]


def make_batch(config: ModelConfig, n_points: int = 256, seed: int = 0) -> MeshBatch:
    """A ``MeshBatch`` of two meshes tokenized with ``config.tokenizer()``."""
    tokenizer = config.tokenizer()
    rng = np.random.default_rng(seed)
    tokens, coords, points = [], [], []
    for b, mesh in enumerate(_meshes()):
        tokens.append(torch.from_numpy(tokenizer.encode(mesh.vertices, mesh.faces).astype(np.int64)))
        dense, _ = trimesh.sample.sample_surface(mesh, 8000, seed=int(rng.integers(1 << 30)))
        cells = np.concatenate(
            [quantize(dense, config.resolution), quantize(mesh.vertices, config.resolution)]
        )
        cells = np.unique(cells, axis=0)
        coords.append(np.concatenate([np.full((len(cells), 1), b), cells], axis=1))
        xyz, face = trimesh.sample.sample_surface(mesh, n_points, seed=int(rng.integers(1 << 30)))
        points.append(np.concatenate([xyz, mesh.face_normals[face]], axis=1))
    lengths = torch.tensor([len(t) for t in tokens])
    padded = torch.full((len(tokens), int(lengths.max()), config.n_levels), -1, dtype=torch.long)
    for b, t in enumerate(tokens):
        padded[b, : len(t)] = t
    return MeshBatch(
        tokens=padded,
        lengths=lengths,
        voxel_coords=torch.from_numpy(np.concatenate(coords)).long(),
        points=torch.from_numpy(np.stack(points)).float(),
    )


@pytest.fixture
def batch_of():
    """``batch_of(config)`` -> a two-mesh ``MeshBatch`` matching the config's tokenizer."""
    return make_batch


@pytest.fixture(autouse=True)
def _one_thread():
    """Tiny models are overhead-bound: on a shared 2-core runner, intra-op threads only spin."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
