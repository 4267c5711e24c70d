# lightning.pytorch==2.6.6
seed_everything: 0
trainer:
  accelerator: cpu
  strategy: ddp
  devices: '2'
  num_nodes: 1
  precision: 32-true
  logger: false
  callbacks:
  - class_path: benchmarks.bench_training.Throughput
    init_args:
      out: /tmp/tmpf6skvh3w/throughput.json
      warmup: 2
  fast_dev_run: false
  max_epochs: null
  min_epochs: null
  max_steps: 16
  min_steps: null
  max_time: null
  limit_train_batches: null
  limit_val_batches: 0
  limit_test_batches: null
  limit_predict_batches: null
  overfit_batches: 0.0
  val_check_interval: null
  check_val_every_n_epoch: 5
  num_sanity_val_steps: null
  log_every_n_steps: 5
  enable_checkpointing: null
  enable_progress_bar: false
  enable_model_summary: false
  accumulate_grad_batches: 1
  gradient_clip_val: 1.0
  gradient_clip_algorithm: null
  deterministic: null
  benchmark: null
  inference_mode: true
  use_distributed_sampler: true
  profiler: null
  detect_anomaly: false
  barebones: false
  plugins: null
  sync_batchnorm: false
  reload_dataloaders_every_n_epochs: 0
  default_root_dir: null
  enable_autolog_hparams: true
  model_registry: null
model:
  preset: tiny
  overrides:
    partition:
    - 4
    - 8
  lr: 0.003
  min_lr: 0.0003
  warmup_steps: 20
  decay_steps: null
  weight_decay: 0.01
  betas:
  - 0.9
  - 0.95
data:
  train: /work/main/work/bench/shards
  val: null
  test: null
  predict: null
  max_tokens: 3000
  max_batch_size: 4
  max_length: null
  num_points: 1024
  bucket_size: 256
  shuffle: true
  seed: 0
  num_workers: 0
checkpoint:
  dirpath: work/demo/runs/tiny/checkpoints
  filename: null
  monitor: null
  verbose: false
  save_last: false
  save_top_k: 0
  save_on_exception: false
  save_weights_only: false
  mode: min
  auto_insert_metric_name: true
  every_n_train_steps: null
  train_time_interval: null
  every_n_epochs: null
  save_on_train_epoch_end: null
  enable_version_counter: true
writer:
  output_dir: work/demo/predictions
  temperature: 0.5
  top_p: null
  top_k: null
  seed: 0
  max_faces: 1000
  max_steps: null
  scaffold: null
  metrics: true
  metrics_preset: default
  preview: false
  suffix: obj
optimizer: null
lr_scheduler: null
ckpt_path: null
weights_only: null
