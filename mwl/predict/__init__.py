"""Batch prediction: meshes or point clouds in, clean meshes (+ JSON with metrics) out.

``mwl predict`` reads every input named by ``--data.predict`` (files, folders,
globs, ``.txt`` lists), builds its condition on the fly exactly as training did
(``mwl.preprocess.condition_from_mesh`` / ``condition_from_points``: normalise,
voxelize, sample points), generates in batches and hands the tokens to
``MeshPredictionWriter``, which decodes them, maps the mesh back into the
input's own frame and writes ``OUT/<name>.obj`` + ``OUT/<name>.json``.

- Each input goes to exactly one rank (input ``i`` to rank ``i % world_size``),
  so under DDP every input is written once.
- Inputs whose ``.obj`` and ``.json`` already exist are skipped, so an
  interrupted batch job is re-run with the same command.
- A bad input (unreadable, empty, NaN) is reported with its reason and skipped.
- Sampling settings live on the writer, never on the model: a checkpoint's
  hyper-parameters cannot override them. They are one nested ``SamplingConfig``,
  ``writer.sampling`` (``--writer.sampling.temperature 0.85``); the writer's own decoding
  settings (``--writer.rewind``, ``refine``, ``weld``, ...) sit beside it.
"""

from mwl.model.generate import SamplingConfig
from mwl.predict.inputs import (
    INPUT_SUFFIXES,
    PredictBatch,
    PredictionInputs,
    PredictItem,
    collate_predictions,
    find_inputs,
    input_names,
    is_point_cloud,
    prediction_loader,
    read_input,
)
from mwl.predict.sampling import GenerationProgress, candidate_name, input_seed, writer_flag
from mwl.predict.writer import MeshPredictionWriter, input_reference

__all__ = [
    "INPUT_SUFFIXES",
    "GenerationProgress",
    "MeshPredictionWriter",
    "PredictBatch",
    "PredictItem",
    "PredictionInputs",
    "SamplingConfig",
    "candidate_name",
    "collate_predictions",
    "find_inputs",
    "input_names",
    "input_reference",
    "input_seed",
    "is_point_cloud",
    "prediction_loader",
    "read_input",
    "writer_flag",
]
