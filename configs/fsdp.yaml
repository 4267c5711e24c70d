# FSDP instead of DDP, on top of a GPU config: `mwl fit -c configs/paper.yaml -c configs/fsdp.yaml`.
# Each GPU keeps a shard of the parameters, gradients and AdamW state instead of a full copy: for the
# paper preset (~600M parameters, bf16-mixed: fp32 weights, gradients and two moments, DDP's buckets and
# the bf16 copies) 11.9 GiB per GPU under DDP, ~1.5 GiB on 8 GPUs. Activations do not shrink; the decoder
# blocks and the sparse-voxel encoder's blocks are the units that are gathered, computed and freed
# one at a time. docs/training.md, "Strategies".
trainer:
  callbacks:  # replaces paper.yaml's list: GenerationEval samples outside the model's forward, where
    # FSDP's parameters are sharded; score checkpoints with `mwl predict` (DDP) instead
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: step
  strategy:
    class_path: lightning.pytorch.strategies.FSDPStrategy
    init_args:
      auto_wrap_policy:  # one FSDP unit per transformer block (decoder) and per sparse block (encoder)
        - mwl.model.layers.Block
        - mwl.model.encoder.SparseBlock
      sharding_strategy: FULL_SHARD
      state_dict_type: full  # one last.ckpt that mwl predict, export and init_weights read as usual
    dict_kwargs:  # FSDPStrategy's **kwargs, passed to FullyShardedDataParallel
      # Lightning's default, set here: AdamW's weight-decay groups (mwl.lit.decay_groups) tell weights from
      # biases and norm scales by module and parameter name, which flat parameters (false) do not keep
      use_orig_params: true
