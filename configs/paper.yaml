# The paper's run (MeshWeaver §4.1): ~600M parameters (24-layer 1024-wide decoder split 16/8 over the
# (16, 8) partition, sparse-voxel and point-cloud encoders), 32 meshes per optimizer step, 200K steps,
# AdamW with cosine decay 1e-4 -> 1e-5, bf16 mixed precision. The paper's 8 GPUs x 4 long meshes do not fit
# 80 GB cards here: by the memory model (`python -m mwl.model.memory --config configs/paper.yaml
# --faces 16000`) one 16K-face mesh takes ~60 GiB with decoder checkpointing (~98 GiB without), ~33 GiB
# with encoder checkpointing too, which the largest shared mesh (225K voxels: 74 GiB without it, 41 GiB
# with it) needs to fit 70 GiB; four 4K-face meshes of 50K voxels take ~72 GiB with decoder checkpointing
# alone (~38 GiB with both), and each GPU trains one mesh per batch and accumulates 4
# batches: 8 x 1 x 4 = 32 meshes per step, and no sample is padded (docs/training.md, "Memory").
# Point `data.train` at your prepared shards:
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
  accumulate_grad_batches: 4
  max_steps: 200000
  gradient_clip_val: 1.0
  log_every_n_steps: 50
  val_check_interval: 20000  # training batches: every 5000 optimizer steps (4 batches each)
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
  arch:
    grad_checkpointing: true  # the decoder keeps block inputs only: ~39 GiB less for a 16K-face mesh
    encoder_checkpointing: true  # so do both encoders: ~27 GiB less for a 16K-face mesh of 160K voxels
  lr: 1.0e-4
  min_lr: 1.0e-5
  warmup_steps: 2000
  weight_decay: 0.1
  betas: [0.9, 0.95]
data:
  train: data/shards
  max_batch_size: 1
  max_tokens: 32768
  # the memory model's budget per GPU (GiB): the start-up log names the costliest batch; a mesh over
  # it (a 16K-face mesh with more than ~205K voxels at 128^3) trains alone and is warned about
  max_memory_gb: 70
  max_length: 32768  # ~19.5K faces; longer meshes are dropped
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
