# Post-training the learning model by DPO on its own samples (docs/posttraining.md): what
# `python -m benchmarks.bench_posttrain` trains. First make the pairs:
#   mwl-data pairs work/learning/shards work/posttrain/pairs --checkpoint checkpoints/learning_pretrained.ckpt
# then:  mwl fit -c configs/posttrain.yaml
# Rejection-sampling fine-tuning (the chosen samples as plain training data) on the same pairs:
#   mwl fit -c configs/posttrain.yaml --model.preference=null --data.pairs=false
# The architecture comes from model.init_weights; the writer group samples as configs/learning.yaml.
seed_everything: 0
trainer:
  accelerator: cpu
  devices: 1
  precision: 32-true
  max_steps: -1
  max_time: "00:00:20:00"
  gradient_clip_val: 1.0
  log_every_n_steps: 5
  check_val_every_n_epoch: 1
  enable_model_summary: false
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger
    init_args:
      save_dir: work/posttrain/runs
      name: dpo
model:
  init_weights: checkpoints/learning_pretrained.ckpt  # the pre-trained policy's start and, by default, the frozen reference
  lr: 1.0e-4
  min_lr: 1.0e-5
  warmup_steps: 10
  decay_steps: 300
  weight_decay: 0.01
  preference:
    beta: 0.1
    sft_weight: 0.0
    mask: false  # masked DPO: a rejected sequence counts only its seam rows (docs/posttraining.md)
data:
  train: work/posttrain/pairs
  val: work/learning/shards  # the pre-training validation split: teacher-forced loss on real meshes
  pairs: true
  max_tokens: 8192  # a pair counts 2 x max(chosen, rejected) rows
  max_batch_size: 4  # pairs per batch
  num_points: 2048
  num_workers: 1
checkpoint:
  dirpath: work/posttrain/runs/dpo/checkpoints
writer:
  output_dir: work/posttrain/predictions
  sampling:
    temperature: 0.85
    surface: true
    max_faces: 1000
