# Semantic occupancy on the tiny UniSplat (CPU): the last encoder and decoder layers' patch tokens of the context views,
# projected to 32 channels and lifted ImVoxelNet-style into the synthetic set's 40 x 40 x 16 grid of 0.16 m (the batch's
# cameras), two residual 3-D blocks, 9 logits per voxel (empty + the 8 classes); EmbodiedScan's loss: unweighted
# cross-entropy (255 ignored) + MonoScene's sem_scal (the per-class balance) + geo_scal. Encoder frozen, decoder
# fine-tuned. The backbone is configs/pretrain/tiny.yaml's network, so its checkpoint loads:
#   unisplat fit  --config configs/downstream/occupancy_tiny.yaml --model.pretrained runs/pretrain_tiny/version_0/checkpoints/last.ckpt
#   unisplat test --config configs/downstream/occupancy_tiny.yaml --ckpt_path runs/downstream_occupancy_tiny/version_0/checkpoints/last.ckpt
# Without --model.pretrained the backbone is randomly initialised (the comparison row). `unisplat test` writes
# results.json / results.md (geometry IoU, mIoU, per-class IoU) into the run's log dir.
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
  default_root_dir: runs/downstream_occupancy_tiny
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger
    init_args:
      save_dir: runs
      name: downstream_occupancy_tiny
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        save_last: true
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: step
    - class_path: unisplat.callbacks.embodied_view.RerunEmbodiedView   # <log_dir>/embodied_view.rrd at each validation
model:
  class_path: unisplat.tasks.downstream.OccupancyTask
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
      class_path: unisplat.tasks.downstream.OccupancyHead
      init_args:
        num_classes: 8
        class_names: [wall, floor, ceiling, chair, table, sofa, bed, other]
        grid: {origin: [-3.2, -3.2, 0.0], voxel_size: 0.16, dims: [40, 40, 16]}   # the synthetic index.json's occupancy_grid
        volume_channels: 32
        channels: 32
        blocks: 2
        depth: none                # none (RGB only) | sensor (the labelled RGB-D variant)
    loss:
      class_path: unisplat.tasks.downstream.OccupancyLoss
      init_args:
        lambda_ce: 1.0
        lambda_sem_scal: 1.0
        lambda_geo_scal: 1.0
        class_weights: null        # EmbodiedScan's baselines: unweighted cross-entropy
    lr: 2.0e-3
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
    synthetic: {}                  # as configs/pretrain/tiny.yaml: generate data/synth when missing
