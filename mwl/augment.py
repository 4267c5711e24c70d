"""Random rotation + anisotropic scale: offline copies (``mwl-data prepare --augment K``) and
online augmentation in the DataModule's workers (``--data.augment_rotation``).

Every copy is re-normalised into the unit cube and re-quantised by the caller,
so an augmented copy is a genuinely different quantised mesh, not a moved one.
Draws come from the caller's generator: per source file in ``prepare``, per
(seed, epoch, record) in the DataModule, so both are reproducible. Pure numpy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

ROTATIONS = ("none", "up", "so3")
AXES = {"x": 0, "y": 1, "z": 2}


@dataclass(frozen=True)
class Augmentation:
    """``augmented = (vertices @ rotation.T) * scale``, then re-normalised."""

    rotation: np.ndarray  # (3, 3)
    scale: np.ndarray  # (3,)

    @classmethod
    def identity(cls) -> Augmentation:
        return cls(np.eye(3), np.ones(3))

    def apply(self, vertices: np.ndarray) -> np.ndarray:
        return (np.asarray(vertices, dtype=np.float64) @ self.rotation.T) * self.scale

    def to_json(self) -> dict:
        return {"rotation": self.rotation.round(12).tolist(), "scale": self.scale.round(12).tolist()}


def up_to_y(up_axis: str) -> np.ndarray:
    """The rotation ``[3, 3]`` that turns a file whose up axis is ``up_axis`` to +Y up (the frame
    of every shard): a quarter turn about z for x-up, about x for z-up (+Z to +Y, +Y to -Z,
    the usual Z-up to Y-up conversion), the identity for y-up. A proper rotation, so winding
    and handedness are kept."""
    rotations = {
        "x": [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]],  # +X -> +Y
        "y": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        "z": [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]],  # +Z -> +Y
    }
    if up_axis not in rotations:
        raise ValueError(f"unknown up axis {up_axis!r}; choose one of {', '.join(AXES)}")
    return np.array(rotations[up_axis])


def random_rotation(rng: np.random.Generator, mode: str, up_axis: str = "y") -> np.ndarray:
    """``none``: identity; ``up``: uniform angle about the up axis; ``so3``: uniform over all rotations."""
    if mode == "none":
        return np.eye(3)
    if mode == "up":
        angle = rng.uniform(0, 2 * np.pi)
        i, j = [a for a in range(3) if a != AXES[up_axis]]
        rotation = np.eye(3)
        rotation[i, i] = rotation[j, j] = np.cos(angle)
        rotation[i, j], rotation[j, i] = -np.sin(angle), np.sin(angle)
        return rotation
    if mode == "so3":
        w, x, y, z = (q := rng.normal(size=4)) / np.linalg.norm(q)  # uniform unit quaternion
        return np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
            ]
        )
    raise ValueError(f"unknown rotation mode {mode!r}; choose one of {', '.join(ROTATIONS)}")


def draw(
    rng: np.random.Generator, rotation: str, scale_min: float, scale_max: float, up_axis: str
) -> Augmentation:
    """One random augmentation: rotation per ``rotation`` mode, per-axis scale in ``[scale_min, scale_max]``."""
    return Augmentation(random_rotation(rng, rotation, up_axis), rng.uniform(scale_min, scale_max, 3))
