# Tiny MeshWeaver on CPU (2 cores, minutes): what `python -m data_tools.demo --train` trains.
# A 32^3 grid (partition 4x8) instead of the paper's 128^3 (16x8) keeps the sparse-voxel encoder cheap on
# CPU; the shards must be prepared with the same partition (`mwl-data prepare ... --tokenizer-partition 4,8`).
# Reads the shards `python -m data_tools.demo --train` writes (work/demo/shards), so after it
# this works as is:               mwl fit -c configs/tiny.yaml
# Resume:                         mwl fit -c configs/tiny.yaml --ckpt_path last
# Predict:                        mwl predict -c configs/tiny.yaml --ckpt_path last --data.predict MESHES_OR_DIR
seed_everything: 0
trainer:
  accelerator: cpu
  devices: 1
  precision: 32-true
  max_steps: 300
  gradient_clip_val: 1.0
  log_every_n_steps: 5
  check_val_every_n_epoch: 5
  enable_model_summary: false
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger
    init_args:
      save_dir: work/demo/runs
      name: tiny
preset: tiny  # starting values of model.arch; the fields below apply on top
model:
  arch:
    partition: [4, 8]
  lr: 3.0e-3
  min_lr: 3.0e-4
  warmup_steps: 20
  weight_decay: 0.01
data:
  train: work/demo/shards
  max_tokens: 3000
  max_batch_size: 4
  num_points: 1024
  num_workers: 1
checkpoint:
  dirpath: work/demo/runs/tiny/checkpoints
writer:
  output_dir: work/demo/predictions
  sampling:
    temperature: 0.5
    max_faces: 1000
