# The learning benchmark's model (`just bench-learning`, benchmarks/bench_learning.py): a small
# MeshWeaver on a 32^3 grid (partition 4x8) that a 2-core CPU trains in about 40 minutes.
# The shards must be prepared with the same partition (`--tokenizer-partition 4,8`).
seed_everything: 0
trainer:
  accelerator: cpu
  devices: 1
  precision: 32-true
  max_steps: -1
  max_time: "00:00:40:00"
  gradient_clip_val: 1.0
  log_every_n_steps: 10
  check_val_every_n_epoch: 1
  enable_model_summary: false
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger
    init_args:
      save_dir: work/learning/runs
      name: learning
preset: tiny  # starting values of model.arch; the fields below apply on top
model:
  arch:
    partition: [4, 8]
    dim: 128
    heads: 4
    layers: [4, 2]
    encoder_dim: 64
    cond_tokens: 16
    fourier_freqs: 6
    prune_subvolumes: null
  lr: 2.0e-3
  min_lr: 2.0e-4
  warmup_steps: 50
  decay_steps: 1500
  weight_decay: 0.01
data:
  train: work/learning/shards
  max_tokens: 4096
  max_batch_size: 8
  num_points: 2048
  num_workers: 1
checkpoint:
  dirpath: work/learning/runs/learning/checkpoints
writer:
  output_dir: work/learning/predictions
  sampling:  # mwl.model.generate.SamplingConfig (--writer.sampling.temperature ... on the command line)
    temperature: 0.85  # best of 0.7, 0.85, 1.0 for the shipped model (benchmarks/results/learning_sampling.md)
    surface: true  # the surface guard (docs/model.md); the orientation guard is on by default
    candidates: 4  # best of 4: NC 0.79 -> 0.82, CD -24 % for 4x the generation (benchmarks/results/learning_sampling.md)
    max_faces: 1000
  refine: true  # vertex refinement onto the input surface (docs/model.md); the winding repair is on by default
  weld: true  # stitch seams one cell wide after decoding (docs/model.md): boundary edges 0.58 -> 0.49 (benchmarks/results/posttrain.md)
