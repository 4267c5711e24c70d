# The paper's run (MeshWeaver §4.1): ~600M parameters (24-layer 1024-wide decoder split 16/8 over the
# (16, 8) partition, sparse-voxel and point-cloud encoders), 8 GPUs x batch 4, 200K steps, AdamW with
# cosine decay 1e-4 -> 1e-5, bf16 mixed precision. Point `data.train` at your prepared shards:
#   mwl-data prepare RAW data/shards --augment 4 --workers 32
#   mwl fit -c configs/paper.yaml --data.train data/shards
# Many nodes: add --trainer.num_nodes N and launch with torchrun or srun (docs/training.md).
seed_everything: 0
trainer:
  accelerator: gpu
  devices: 8
  num_nodes: 1
  strategy: ddp
  precision: bf16-mixed
  max_steps: 200000
  gradient_clip_val: 1.0
  log_every_n_steps: 50
  val_check_interval: 5000
  check_val_every_n_epoch: null
  limit_val_batches: 64
  callbacks:
    # sampled meshes scored with CD/HD/NC at every validation (val_gen/*), 8 inputs over all ranks
    - class_path: mwl.callbacks.GenerationEval
      init_args:
        num_samples: 8
        preset: 10k
        max_steps: 4096
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: step
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: runs
      name: paper
preset: paper  # starting values of model.arch; the fields below apply on top
model:
  lr: 1.0e-4
  min_lr: 1.0e-5
  warmup_steps: 2000
  weight_decay: 0.1
  betas: [0.9, 0.95]
data:
  train: data/shards
  max_batch_size: 4
  # 4 meshes of up to 16K faces (~26K token rows each) fit the budget; longer ones are dropped.
  max_tokens: 131072
  max_length: 32768
  num_points: 8192
  bucket_size: 1024
  num_workers: 8
checkpoint:
  dirpath: runs/paper/checkpoints
  every_n_train_steps: 5000
writer:
  output_dir: predictions/paper
  temperature: 0.5
  max_faces: 16000
