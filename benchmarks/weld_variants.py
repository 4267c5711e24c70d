"""Weld variants on saved predictions: decode each ``tokens.npy``, weld or not (the rules and
reaches of ``VARIANTS``), score against the held-out reference with ``mwl.metrics`` (preset
default), print medians per seed folder and their mean (docs/model.md, "After decoding: weld").

``OMP_NUM_THREADS=1 python -m benchmarks.weld_variants PRED_DIR [PRED_DIR ...] --heldout DIR
[--json OUT]``: prediction folders written with ``--writer.save_tokens=true`` (one per sampling
seed, e.g. ``bench_posttrain``'s ``work/posttrain/samples/before_seed0``), the held-out meshes they
were sampled from. The winding repair is redone with the writer's own condition points.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from benchmarks.common import arguments
from mwl.geometry import dequantize, rewind_faces
from mwl.io import load_mesh
from mwl.metrics import evaluate_meshes, reference_samples
from mwl.predict.sampling import input_seed
from mwl.preprocess import condition_from_mesh
from mwl.tokenizer import MeshTokenizer
from mwl.weld import weld_cells

NUM_POINTS = 2048  # configs/learning.yaml data.num_points: the writer's condition points
# name: weld_cells keywords (None: no weld). e1 is what --writer.weld does.
VARIANTS = {
    "off": None,
    "e1": dict(reach=1),
    "e2": dict(reach=2),
    "e1-nm": dict(reach=1, manifold=False),
    "v1": dict(reach=1, rule="vertices"),
    "v2": dict(reach=2, rule="vertices"),
}
MODEL_WINDING = ("off", "e1")  # also scored as the model wound the faces (no winding repair)
KEYS = (
    "nc",
    "cd",
    "boundary_edge_ratio",
    "vertices_per_face",
    "non_manifold_edge_ratio",
    "sliver_share",
    "components",
    "watertight",
)


def main(folders: list[Path], refs: Path, out: Path | None) -> None:
    rows = []
    for folder in folders:
        for tokens_path in sorted(folder.glob("*.tokens.npy")):
            name = tokens_path.name.removesuffix(".tokens.npy")
            record = json.loads((folder / f"{name}.json").read_text())
            tokenizer = MeshTokenizer.from_config(record["tokenizer"])
            ref_v, ref_f = load_mesh(refs / f"{name}.obj")
            reference = reference_samples(ref_v, ref_f, "default", 0)
            seed = record["sampling"]["seed"]
            rng = np.random.default_rng(input_seed(seed, name))
            points = condition_from_mesh(ref_v, ref_f, tokenizer.resolution, NUM_POINTS, rng).points
            cells, faces = tokenizer.decode(np.load(tokens_path))
            for variant, spec in VARIANTS.items():
                start = time.perf_counter()
                c, f, merged = (cells, faces, 0) if spec is None else weld_cells(cells, faces, **spec)
                seconds = time.perf_counter() - start
                vertices = dequantize(c, tokenizer.resolution)
                for wound in ("rewound", "model") if variant in MODEL_WINDING else ("rewound",):
                    ff, flipped = (f, 0) if wound == "model" else rewind_faces(vertices, f, points)
                    if variant == "off" and wound == "rewound" and flipped != record["rewound"]:
                        print(f"note: {folder.name}/{name} rewound {flipped} vs writer {record['rewound']}")
                    m = evaluate_meshes(vertices, ff, reference=reference)
                    rows.append(
                        {
                            "seed": folder.name,
                            "name": name,
                            "variant": variant,
                            "wound": wound,
                            "welded": merged,
                            "weld_seconds": seconds,
                            "faces_in": len(faces),
                            "faces": len(ff),
                            "vertices": len(vertices),
                            "ok": m["ok"],
                            **{k: m[k] for k in KEYS + ("completeness",)},
                        }
                    )
            print(f"{folder.name}/{name}: {len(faces)} faces", flush=True)
    if out is not None:
        out.write_text(json.dumps(rows, indent=0))
    report(rows)


def summary(rows: list[dict]) -> dict:
    out = {k: float(np.nanmedian([r[k] for r in rows])) for k in KEYS if k != "watertight"}
    out["watertight"] = float(np.nanmean([r["watertight"] for r in rows]))
    out["welded"] = float(np.median([r["welded"] for r in rows]))
    out["faces"] = float(np.median([r["faces"] for r in rows]))
    return out


def report(rows: list[dict]) -> None:
    seeds = sorted({r["seed"] for r in rows})
    head = "seed   variant wound   " + " ".join(f"{k[:10]:>10}" for k in KEYS) + "     welded  faces"
    print(head)
    for wound in ("rewound", "model"):
        for variant in VARIANTS if wound == "rewound" else MODEL_WINDING:
            per_seed = []
            for seed in seeds:
                s = summary(
                    [r for r in rows if (r["seed"], r["variant"], r["wound"]) == (seed, variant, wound)]
                )
                per_seed.append(s)
                print(
                    f"{seed:6} {variant:7} {wound:7} "
                    + " ".join(f"{s[k]:10.4f}" for k in KEYS)
                    + f" {s['welded']:10.1f} {s['faces']:6.0f}"
                )
            mean = {k: float(np.mean([s[k] for s in per_seed])) for k in per_seed[0]}
            print(
                f"{'mean':6} {variant:7} {wound:7} "
                + " ".join(f"{mean[k]:10.4f}" for k in KEYS)
                + f" {mean['welded']:10.1f} {mean['faces']:6.0f}"
            )
    timing = [r["weld_seconds"] for r in rows if r["variant"] == "e1" and r["wound"] == "rewound"]
    big = max((r for r in rows if r["variant"] == "e1"), key=lambda r: r["faces_in"])
    print(
        f"weld e1 seconds: median {np.median(timing):.4f}, max {max(timing):.4f}; largest output {big['faces_in']} faces: {big['weld_seconds']:.4f} s"
    )


if __name__ == "__main__":
    parser = arguments("weld_variants", __doc__)
    parser.add_argument("folders", type=Path, nargs="+", help="prediction folders with saved tokens")
    parser.add_argument("--heldout", type=Path, required=True, help="the reference meshes, by stem")
    parser.add_argument("--json", type=Path, default=None, help="write one row per mesh and variant here")
    args = parser.parse_args()
    main(args.folders, args.heldout, args.json)
