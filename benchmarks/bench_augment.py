"""Online augmentation: samples per second that one DataModule worker sustains, by mesh size.

``python -m benchmarks.bench_augment [--quick]`` writes ``benchmarks/results/augment.md``. For
meshes of about 1K, 4K and 16K faces (the shared meshes closest to those sizes, else icospheres)
it times ``mwl.data.OnlineAugmentation.sample``: a random rotation about the up axis and per-axis
scale in [0.75, 1.25], re-normalisation, 7-bit quantisation (partition 16x8), tokenization,
voxelization and 8,192 surface points, on one core. A GPU step that takes ``t`` seconds for a
batch of ``B`` meshes needs ``B / (t * rate)`` workers to be fed.
"""

from __future__ import annotations

import statistics
import sys
import time
from functools import partial

import numpy as np

from benchmarks import RESULTS, shared_meshes_dir
from benchmarks.common import arguments, command_line, machine, publish, table_lines, time_calls

TARGETS = (1000, 4000, 16000)


def meshes() -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(name, normalised vertices, faces) near each target face count."""
    from mwl.geometry import normalize
    from mwl.io import load_mesh

    folder = shared_meshes_dir()
    found = []
    for path in sorted(folder.glob("*")) if folder.is_dir() else []:
        try:
            vertices, faces = load_mesh(path)
        except (ValueError, OSError):
            continue
        found.append((path.name, vertices, faces))
    out = []
    for target in TARGETS:
        if found:
            name, vertices, faces = min(found, key=lambda m: abs(len(m[2]) - target))
        else:
            import trimesh

            level = {1000: 3, 4000: 4, 16000: 5}[target]
            sphere = trimesh.creation.icosphere(level)
            name, vertices, faces = f"icosphere({level})", sphere.vertices, sphere.faces
        out.append((name, normalize(vertices, faces)[0], np.asarray(faces)))
    return out


def main(argv: list[str] | None = None) -> int:
    args = arguments("bench_augment", __doc__, quick="fewer repeats").parse_args(argv)
    import torch

    torch.set_num_threads(1)
    from mwl.data import OnlineAugmentation
    from mwl.tokenizer import MeshTokenizer

    augmentation = OnlineAugmentation(MeshTokenizer((16, 8)).config(), "up", (0.75, 1.25), "y")
    repeats = 3 if args.quick else 10
    rows = []
    for name, vertices, faces in meshes():
        rng = np.random.default_rng(0)
        call = partial(augmentation.sample, vertices, faces, 8192, rng)
        seconds, sample = time_calls(call, repeats, warmup=1, clock=time.process_time)
        median = statistics.median(seconds)
        n_rows = len(sample["tokens"]) if sample else 0
        rows.append((name, f"{len(faces):,}", f"{n_rows:,}", f"{1000 * median:.1f}", f"{1 / median:.1f}"))
    lines = [
        "## Online augmentation (DataModule workers)",
        "",
        f"`{command_line('bench_augment', quick=args.quick)}` on {machine()}: CPU time of one",
        "`OnlineAugmentation.sample` (rotation about y, scale 0.75-1.25 per axis, 16x8 partition, 8,192 points),",
        f"median of {repeats}.",
        "",
        *table_lines("mesh | faces | token rows | ms / sample | samples / s per worker", rows, "lrrrr"),
    ]
    publish(RESULTS / "augment.md", lines)
    return 0


if __name__ == "__main__":
    sys.exit(main())
