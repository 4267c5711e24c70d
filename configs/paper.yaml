# MeshWeaver as published (CVPR 2026, §4.1 and §3): what the paper states, and, marked OPEN, each choice
# it leaves open with our pick and why. Our measured changes at the same scale: configs/paper_mwl.yaml.
#
# Stated by the paper: ~600M parameters, a 24-layer LLaMA3-style decoder 1024 wide with RoPE, split 16 + 8
# over the two levels of the (16, 8) partition (7-bit coordinates, 128^3); a sparse-voxel encoder (a
# PointNet over the points inside each voxel, shifted-window sparse attention, sparse down-sampling) and
# a point-cloud encoder; each level head cross-attends to its level's voxel features (within the chosen
# subvolume for level 1) and ends in a linear layer over D_l^3 classes (+ BOS, EOS at level 0); voxel
# features as the vertex representation; the generation scaffold (empty voxels masked) at inference;
# training-time subvolume pruning; BPT's patch traversal; meshes of 1K-16K faces with random
# scale/rotation augmentation; AdamW, cosine decay 1e-4 -> 1e-5; batch 4 per GPU on 8 GPUs; 200K steps;
# sampling at temperature 0.5.
#
# The shards this reads: the paper's traversal and face range, at 128^3, with each mesh stored for the
# online augmentation (prepare does not augment here; the loader workers do, see data: below):
#   mwl-data prepare RAW data/shards-paper --traversal paper --tokenizer-partition 16,8 \
#       --min-faces 1000 --max-faces 16000 --store-mesh --workers 32
#   mwl fit -c configs/paper.yaml --data.train data/shards-paper
# Many nodes: add --trainer.num_nodes N and launch with torchrun or srun (docs/training.md).
# Ablations (docs/training.md, "The paper's ablations"): w/o VF --model.arch.vertex_repr vocab;
# w/o CA --model.arch.cross_attention false; w/o GS --writer.sampling.scaffold false after training (with
# --writer.protocol mwl, since the paper protocol forces the scaffold on).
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
    # the paper's protocol; max_steps null = twice the reference's rows, so no mesh of up to 16K faces is
    # cut short (val_gen/truncated counts any that were)
    - class_path: mwl.callbacks.GenerationEval
      init_args:
        num_samples: 8
        preset: 10k
        protocol: paper  # as the writer below: also sets these
        sampling:
          max_steps: null
          temperature: 0.5
          orient: false
        rewind: false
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
    partition: [16, 8]
    traversal: paper  # BPT's heuristic, as the paper states (the shards must be prepared with --traversal paper)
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
    pointer_head: false  # the paper's head: cross-attention, then a linear layer over the classes
    scaffold_loss: false  # the paper's loss: plain cross-entropy over all classes
    voxel_neighbours: 0  # the paper's PointNet pools the points inside each voxel
    scaffold: true
    # OPEN, the share: each sample's level-1 loss covers the rows of half of its parent cells. The paper
    # prunes to cut the level-1 cross-attention of training, which a share of 0.5 halves; smaller shares
    # starve the level-1 loss (at 32^3 a share of 0.5 already cost level-1 accuracy at equal time, see
    # docs/learning.md), and the paper calls the kept set "a subset", not a small one
    prune_subvolumes: 0.5
    grad_checkpointing: true  # the decoder keeps block inputs only: ~39 GiB less for a 16K-face mesh
    encoder_checkpointing: true  # so do both encoders: ~27 GiB less for a 16K-face mesh of 160K voxels
  lr: 1.0e-4
  min_lr: 1.0e-5
  warmup_steps: 2000  # OPEN: 1 % of the 200K steps, linear from 0
  weight_decay: 0.1  # OPEN: the LLaMA recipe's 0.1, on matrices only (norms, biases get none)
  betas: [0.9, 0.95]  # OPEN: the LLaMA recipe's betas
data:
  train: data/shards-paper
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
  dirpath: runs/paper/checkpoints
  every_n_train_steps: 5000
writer:
  output_dir: predictions/paper
  protocol: paper  # temperature 0.5, the scaffold, one sample, no guards, no winding repair, no refinement
  sampling:
    temperature: 0.5
    scaffold: true
    orient: false
    max_faces: 16000
  rewind: false
