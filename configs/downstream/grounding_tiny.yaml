# 3-D visual grounding on the tiny UniSplat (CPU), labelled oracle setting: the candidates are the scene's ground-truth
# boxes. The last encoder and decoder layers' patch tokens of the context views are projected to 32 channels and lifted
# into the synthetic 40 x 40 x 16 grid (the batch's cameras); each referring expression's builtin word tokens attend to
# the volume (pooled to 8 x 8 x 4 cells) and to the candidates (volume sampled inside each box + its geometry), the
# candidates attend back, and each gets a score; loss = -log softmax mass on the target. Encoder frozen.
#   unisplat fit  --config configs/downstream/grounding_tiny.yaml --model.pretrained runs/pretrain_tiny/version_0/checkpoints/last.ckpt
#   unisplat test --config configs/downstream/grounding_tiny.yaml --ckpt_path runs/downstream_grounding_tiny/version_0/checkpoints/last.ckpt
# `unisplat test` writes results.json / results.md: accuracy @0.25/@0.5 by EmbodiedScan's top-10 rule (1 by construction
# with ground-truth candidates and <= 10 objects a room) and top-1, per Easy/Hard, View-Dep/Indep, Unique/Multiple.
seed_everything: 0
trainer:
  accelerator: cpu
  devices: 1
  precision: 32-true
  max_steps: 200
  max_time: "00:00:05:00"
  limit_val_batches: 4
  log_every_n_steps: 10
  num_sanity_val_steps: 0
  default_root_dir: runs/downstream_grounding_tiny
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger
    init_args:
      save_dir: runs
      name: downstream_grounding_tiny
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        save_last: true
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: step
    - class_path: unisplat.callbacks.embodied_view.RerunEmbodiedView   # <log_dir>/embodied_view.rrd at each validation
model:
  class_path: unisplat.tasks.downstream.GroundingTask
  init_args:
    pretrained: null               # a PretrainTask checkpoint: --model.pretrained CKPT (null = random init)
    freeze: encoder                # encoder | encoder+decoder | none
    backbone:
      class_path: unisplat.tasks.downstream.UniSplatBackbone
      init_args:
        encoder_layers: [-1]       # the last encoder block (after the final norm)
        decoder_layers: [-1]       # and the last decoder block (cross-view attention)
        model:                     # = configs/pretrain/tiny.yaml's network
          class_path: unisplat.models.UniSplat
          init_args:
            image_size: [32, 32]
            encoder:
              class_path: unisplat.models.encoder.MultiViewEncoder
              init_args:
                embed_dim: 96
                depth: 4
                num_heads: 4
                patch_size: 4
                gaussian_grid: [8, 8]
                num_registers: 2
                grad_checkpointing: false
            decoder:
              class_path: unisplat.models.decoder.MultiViewDecoder
              init_args: {embed_dim: 96, depth: 2, num_heads: 4, grad_checkpointing: false}
            camera_coarse:
              class_path: unisplat.models.heads.camera.CameraHead
              init_args: {trunk_depth: 1, iterations: 2}
            gaussian_anchor:
              class_path: unisplat.models.heads.gaussians.AnchorGaussianHead
              init_args: {sem_dim: 64}
            gaussian_sem:
              class_path: unisplat.models.heads.gaussians.ChildGaussianHead
              init_args: {children: 4}
            gaussian_app:
              class_path: unisplat.models.heads.gaussians.ChildGaussianHead
              init_args: {children: 4}
            point_head:
              class_path: unisplat.models.heads.point.DPTPointHead
              init_args: {features: 32}
            view_flow:
              class_path: unisplat.models.heads.view_flow.ViewFlowTokens
              init_args: {temperature: 0.02}
            enc_mask: random
            enc_mask_ratio: 0.5
            dec_mask: geometry
            dec_mask_ratio: 0.5
            coarse_to_fine: true
            local_gaussian_skip: true
            teacher_sem_dim: 64
            init_depth: 2.0
    head:
      class_path: unisplat.tasks.downstream.GroundingHead
      init_args:
        text_encoder: builtin      # the synthetic shards' encoder; any registered one with encode_tokens
        candidates: gt             # labelled oracle setting: the ground-truth boxes
        grid: {origin: [-3.2, -3.2, 0.0], voxel_size: 0.16, dims: [40, 40, 16]}
        volume_channels: 32
        dim: 64
        num_heads: 4
        layers: 2
        box_samples: 3
        memory_size: [8, 8, 4]
        depth: none
    loss:
      class_path: unisplat.tasks.downstream.GroundingLoss
    lr: 1.0e-3
    layer_decay: 0.75
    weight_decay: 0.05
    warmup_steps: 10
    total_steps: 200
data:
  class_path: unisplat.data.datamodule.MultiViewDataModule
  init_args:
    root: data/synth
    batch_size: 4
    image_size: [32, 32]
    n_context: 2
    n_target: 1
    synthetic: {}
