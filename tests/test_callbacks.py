"""GenerationEval with a stand-in LightningModule (``.model.generate`` + ``.tokenizer``), one process and DDP."""

from __future__ import annotations

import lightning.pytorch as pl
import numpy as np
import pytest
import torch
import trimesh

from mwl.batch import MeshBatch
from mwl.callbacks import GenerationEval
from mwl.cli import close_process_group
from mwl.geometry import dequantize
from mwl.metrics import evaluate_meshes
from mwl.model.generate import SamplingConfig
from mwl.tokenizer import MeshTokenizer

TOKENIZER = MeshTokenizer()


def sample_tokens() -> list[np.ndarray]:
    """Token arrays of two small shapes (a sphere and a box), as validation samples hold them."""
    sphere = trimesh.creation.icosphere(subdivisions=1)
    box = trimesh.creation.box(extents=(0.8, 0.5, 0.3))
    return [TOKENIZER.encode(sphere.vertices * 0.45, sphere.faces), TOKENIZER.encode(box.vertices, box.faces)]


def make_batch(tokens: list[np.ndarray], points: torch.Tensor | None = None) -> MeshBatch:
    lengths = [len(t) for t in tokens]
    grid = torch.full(
        (len(tokens), max(lengths), TOKENIZER.n_levels), -1, dtype=torch.int64
    )  # (B, T, n_levels)
    coords = []
    for b, t in enumerate(tokens):
        grid[b, : len(t)] = torch.from_numpy(t.astype(np.int64))
        cells = np.unique(TOKENIZER.decode(t)[0], axis=0)
        coords.append(np.concatenate([np.full((len(cells), 1), b), cells], axis=1))
    return MeshBatch(
        tokens=grid,
        lengths=torch.tensor(lengths),
        voxel_coords=torch.from_numpy(np.concatenate(coords)),  # (M, 4)
        points=torch.zeros(len(tokens), 8, 6) if points is None else points,  # (B, P, 6)
    )


class EchoModel(torch.nn.Module):
    """Test double of MeshWeaver: item 0 gets its reference tokens back, the others only an EOS row."""

    def __init__(self, references: list[np.ndarray]) -> None:
        super().__init__()
        self.weight = torch.nn.Parameter(torch.zeros(1))
        self.references = references
        self.calls: list[dict] = []

    def generate(self, voxel_coords, points, sampling, *, generator=None):
        self.calls.append(
            {
                "items": points.shape[0],
                "max_steps": sampling.max_steps,
                "coords_batches": voxel_coords[:, 0].unique().tolist(),
            }
        )
        eos = np.array([[TOKENIZER.eos] + [-1] * (TOKENIZER.n_levels - 1)])
        return [self.references[0] if i == 0 else eos for i in range(points.shape[0])]


class StandIn(pl.LightningModule):
    def __init__(self, references: list[np.ndarray]) -> None:
        super().__init__()
        self.model = EchoModel(references)
        self.tokenizer = TOKENIZER

    def training_step(self, batch, batch_idx):
        return (self.model.weight**2).sum() + 1.0

    def validation_step(self, batch, batch_idx):
        return None

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.1)


def loader(tokens: list[np.ndarray], points: torch.Tensor | None = None) -> torch.utils.data.DataLoader:
    return torch.utils.data.DataLoader([make_batch(tokens, points)], batch_size=None)


def fit(
    callback: GenerationEval,
    tokens: list[np.ndarray],
    references: list[np.ndarray] | None = None,
    points: torch.Tensor | None = None,
    **trainer_kwargs,
) -> tuple[pl.Trainer, StandIn]:
    module = StandIn(tokens if references is None else references)
    settings = dict(callbacks=[callback], max_epochs=2, logger=False, num_sanity_val_steps=1) | trainer_kwargs
    trainer = pl.Trainer(
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        **settings,
    )
    trainer.fit(module, loader(tokens, points), loader(tokens, points))
    return trainer, module


def expected_cd(reference: np.ndarray, preset: str) -> float:
    cells, faces = TOKENIZER.decode(reference)
    mesh = dequantize(cells, TOKENIZER.resolution)
    return evaluate_meshes(mesh, faces, mesh, faces, preset=preset)["cd"]


def test_generation_eval_logs_metrics_and_success_share():
    tokens = sample_tokens()
    callback = GenerationEval(every_n_epochs=2, num_samples=2, preset="bpt")
    trainer, module = fit(callback, tokens, accelerator="cpu", devices=1)
    # Only the second epoch runs it: not the sanity check, not epoch 1.
    assert len(module.model.calls) == 1
    assert module.model.calls[0]["items"] == 2 and module.model.calls[0]["coords_batches"] == [0, 1]
    assert module.model.calls[0]["max_steps"] == 2 * max(len(t) for t in tokens)
    metrics = {k: float(v) for k, v in trainer.callback_metrics.items()}
    assert metrics["val_gen/success"] == pytest.approx(0.5)
    assert metrics["val_gen/count"] == 2
    assert metrics["val_gen/cd"] == pytest.approx(
        expected_cd(tokens[0], "bpt"), rel=1e-6
    )  # logged as float32
    assert 0.9 < metrics["val_gen/nc"] <= metrics["val_gen/abs_nc"] <= 1
    assert [row["ok"] for row in callback.results] == [True, False]
    assert len(callback.cache) == 2  # each reference sampled once, kept for the next epochs


def test_num_samples_limits_the_generated_items():
    tokens = sample_tokens()
    callback = GenerationEval(
        every_n_epochs=1, num_samples=1, preset="bpt", sampling=SamplingConfig(max_steps=7)
    )
    trainer, module = fit(callback, tokens, accelerator="cpu", devices=1)
    assert [c["items"] for c in module.model.calls] == [1, 1]
    assert module.model.calls[0]["max_steps"] == 7
    assert float(trainer.callback_metrics["val_gen/success"]) == 1.0


def test_generated_faces_are_rewound_against_the_condition_normals():
    """An echo model that winds the sphere inward: with ``rewind`` (the default) the scored mesh
    faces outward again (NC near 1), without it NC is negative; the surface, so CD, stays."""
    sphere = trimesh.creation.icosphere(subdivisions=1)
    tokens = sample_tokens()
    inward = [TOKENIZER.encode(sphere.vertices * 0.45, sphere.faces[:, ::-1])]
    surface, index = trimesh.sample.sample_surface(sphere, 512, seed=0)
    points = torch.zeros(2, 512, 6)  # (B, P, 6): the sphere's condition points with outward normals
    points[0] = torch.from_numpy(np.hstack([surface * 0.45, sphere.face_normals[index]]))
    results = {}
    for rewind in (True, False):
        callback = GenerationEval(num_samples=1, preset="bpt", rewind=rewind)
        fit(callback, tokens, inward, points, accelerator="cpu", devices=1, max_epochs=1)
        results[rewind] = callback.results[0]
    assert results[True]["nc"] > 0.9 and results[False]["nc"] < -0.5
    assert results[True]["cd"] == pytest.approx(results[False]["cd"], rel=0.05)  # same surface, new samples


class CloseProcessGroup(pl.Callback):
    """Each spawned rank destroys its process group at the end: Lightning leaves it alive, and a
    rank exiting with it alive aborts now and then (what ``mwl.cli.main`` does for the CLI)."""

    def teardown(self, trainer, pl_module, stage) -> None:
        close_process_group()


@pytest.mark.slow
def test_generation_eval_reduces_over_ddp_ranks():
    tokens = sample_tokens()
    callback = GenerationEval(every_n_epochs=1, num_samples=4, preset="bpt")
    trainer, _ = fit(
        callback,
        tokens,
        accelerator="cpu",
        devices=2,
        strategy="ddp_spawn",
        callbacks=[callback, CloseProcessGroup()],
    )
    metrics = {k: float(v) for k, v in trainer.callback_metrics.items()}
    # Each rank sees the same two-item batch: 2 + 2 meshes, half of them empty, the same CD.
    assert metrics["val_gen/count"] == 4
    assert metrics["val_gen/success"] == pytest.approx(0.5)
    assert metrics["val_gen/cd"] == pytest.approx(
        expected_cd(tokens[0], "bpt"), rel=1e-6
    )  # logged as float32


def test_stand_alone_validate_always_runs():
    tokens = sample_tokens()
    callback = GenerationEval(every_n_epochs=10, num_samples=2, preset="bpt")
    module = StandIn(tokens)
    trainer = pl.Trainer(
        accelerator="cpu",
        devices=1,
        callbacks=[callback],
        logger=False,
        enable_progress_bar=False,
        enable_model_summary=False,
    )
    (metrics,) = trainer.validate(module, loader(tokens))
    assert len(module.model.calls) == 1 and metrics["val_gen/count"] == 2


def test_preview_sheet_is_written_and_sent_to_an_image_logger(tmp_path):
    class ImageLogger(pl.loggers.CSVLogger):
        images: list = []

        def log_image(self, key, images, step=None):
            self.images.append((key, images[0].shape, step))

    tokens = sample_tokens()
    logger = ImageLogger(tmp_path)
    callback = GenerationEval(every_n_epochs=1, num_samples=2, preset="bpt", preview=2)
    fit(callback, tokens, max_epochs=1, logger=logger, num_sanity_val_steps=0, accelerator="cpu")
    sheets = list((tmp_path / "lightning_logs").rglob("previews/val_gen-step1.png"))
    assert len(sheets) == 1 and sheets[0].stat().st_size > 1000
    # one row per kept mesh (2), reference + generation of three views each (6 cells of 160 px)
    assert logger.images == [("val_gen/preview", (2 * 160 + 28, 6 * 160, 3), 1)]


def test_sampling_is_one_nested_config():
    """The sampling settings are one ``SamplingConfig``: its seed also seeds the reference
    samples; GenerationEval samples one sequence per input, so best of n is refused."""
    callback = GenerationEval(sampling=SamplingConfig(seed=5, temperature=0.0, surface=True))
    assert callback.seed == callback.cache.seed == 5
    assert (callback.sampling.temperature, callback.sampling.surface) == (0.0, True)
    assert GenerationEval().sampling == SamplingConfig()
    with pytest.raises(ValueError, match="candidates must be 1"):
        GenerationEval(sampling=SamplingConfig(candidates=2))
