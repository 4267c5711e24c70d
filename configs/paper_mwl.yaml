# The paper's model and scale (configs/paper.yaml, ~600M parameters, 128^3, the same training recipe) with
# the changes mwl measured to help, each with its evidence. All of that evidence comes from the
# 1.8M-parameter model at 32^3 on two CPU cores (docs/learning.md, BENCHMARKS.md); none has been
# measured at this scale yet, so train configs/paper.yaml beside it before trusting either.
#   - mwl traversal (the shards: prepare without --traversal paper): 8 % shorter sequences on the 107-mesh
#     benchmark (compression 0.173 vs 0.188 for the paper's traversal), so more faces per row budget.
#   - pointer head + scaffold-masked loss: level-1 accuracy 0.056 -> 0.091 at the same step (learning
#     ablation, 10-minute runs at 32^3); the one large gain we measured.
#   - 8 nearest points per voxel: level-1 accuracy 0.091 -> 0.095 at the same step, every voxel informed.
#   - no subvolume pruning: a share of 0.5 bought 12 % more steps but lost level-1 accuracy at equal
#     wall time (0.151 vs 0.164).
#   - sampling with the orientation guard and the winding repair (the mwl protocol): a third of the
#     sampled faces faced inward without the guard; NC 0.35 -> 0.63 at 1,001 steps, and the repair adds
#     +0.03 (docs/learning.md).
# The shards:
#   mwl-data prepare RAW data/shards --tokenizer-partition 16,8 --min-faces 1000 --max-faces 16000 \
#       --store-mesh --workers 32
#   mwl fit -c configs/paper_mwl.yaml --data.train data/shards
seed_everything: 0
trainer:
  accelerator: gpu
  devices: 8
  num_nodes: 1
  strategy: ddp
  precision: bf16-mixed  # OPEN: the paper names no precision; bf16 autocast is what 600M on 8 GPUs in 2 weeks implies
  # OPEN, micro-batch and accumulation: the paper's 4 meshes per GPU do not fit 80 GB at 16K faces (the
  # memory model: one 16K-face mesh ~33 GiB with both checkpointing switches), so each GPU trains one mesh
  # per batch and accumulates 4: 8 x 1 x 4 = the paper's 32 meshes per optimizer step, none padded.
  # OPEN, the loss average: each level's cross-entropy is the mean over its batch's target rows, then the 4
  # micro-batches and the 8 ranks are averaged with equal weight (Lightning's accumulation, DDP's mean).
  accumulate_grad_batches: 4
  max_steps: 200000
  gradient_clip_val: 1.0  # OPEN: the LLaMA recipe's clip at 1.0
  log_every_n_steps: 50
  val_check_interval: 20000  # training batches: every 5000 optimizer steps (4 batches each)
  check_val_every_n_epoch: null
  limit_val_batches: 64
  callbacks:
    # sampled meshes scored with CD/HD/NC at every validation (val_gen/*), 8 inputs over all ranks, under
    # mwl's protocol; max_steps null = twice the reference's rows, so no mesh of up to 16K faces is
    # cut short (val_gen/truncated counts any that were)
    - class_path: mwl.callbacks.GenerationEval
      init_args:
        num_samples: 8
        preset: 10k
        sampling:
          max_steps: null
        protocol: mwl  # the orientation guard and the winding repair (measured: NC +0.28, +0.03)
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: step
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: runs
      name: paper_mwl
preset: paper  # starting values of model.arch; the fields below apply on top
model:
  arch:
    partition: [16, 8]
    traversal: mwl  # measured: 8 % shorter sequences (the shards must be prepared with the default traversal)
    dim: 1024
    layers: [16, 8]
    # OPEN: 16 heads of 64 (LLaMA's head width at 1024); the encoders' widths (768-channel sparse encoder, 12
    # heads, 8-cell windows, 2 blocks per resolution, a 128-wide PointNet, 256 point tokens over 5 blocks, 8
    # Fourier frequencies) are ours, sized to the stated ~600M parameters in all (601M)
    heads: 16
    rope_base: 500000.0  # OPEN: "LLaMA3-style" -> LLaMA 3's RoPE base (LLaMA 2 and most ports use 10000)
    cond_tokens: 256
    vertex_repr: voxel
    cross_attention: true
    pointer_head: true  # measured: level-1 accuracy 0.056 -> 0.091 at the same step, with scaffold_loss
    scaffold_loss: true  # the loss ranks only the classes the scaffold allows
    voxel_neighbours: 8  # measured: a little better (0.091 -> 0.095), and no voxel without points
    scaffold: true
    prune_subvolumes: null  # measured: pruning half the parent cells lost level-1 accuracy at equal time
    grad_checkpointing: true  # the decoder keeps block inputs only: ~39 GiB less for a 16K-face mesh
    encoder_checkpointing: true  # so do both encoders: ~27 GiB less for a 16K-face mesh of 160K voxels
  lr: 1.0e-4
  min_lr: 1.0e-5
  warmup_steps: 2000  # OPEN: 1 % of the 200K steps, linear from 0
  weight_decay: 0.1  # OPEN: the LLaMA recipe's 0.1, on matrices only (norms, biases get none)
  betas: [0.9, 0.95]  # OPEN: the LLaMA recipe's betas
data:
  train: data/shards
  max_batch_size: 1
  max_tokens: 32768
  # the memory model's budget per GPU (GiB): the start-up log names the costliest batch; a mesh over
  # it (a 16K-face mesh with more than ~205K voxels at 128^3) trains alone and is warned about
  max_memory_gb: 70
  max_length: 32768  # ~19.5K faces; longer meshes are dropped
  # OPEN: 8192 points with normals per sample (the paper gives no count)
  num_points: 8192
  # the paper's "random scale/rotation augmentations", online so every epoch sees new copies. OPEN: a
  # rotation about the up axis (artist assets keep an up direction) and a per-axis scale in [0.75, 1.25]
  augment_rotation: up
  augment_scale: [0.75, 1.25]
  bucket_size: 1024
  num_workers: 8
checkpoint:
  dirpath: runs/paper_mwl/checkpoints
  every_n_train_steps: 5000
writer:
  output_dir: predictions/paper_mwl
  protocol: mwl
  sampling:
    temperature: 0.5
    orient: true  # the orientation guard (docs/model.md)
    max_faces: 16000
  rewind: true  # the winding repair
