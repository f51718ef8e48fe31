# Linear segmentation probe on the tiny UniSplat: frozen encoder, one 1×1 convolution of the last encoder layer's patch
# tokens to logits of the 8 LSM classes (upsampled bilinearly), cross-entropy (label 0 ignored); mIoU / Acc. from the
# OVSS protocol's confusion matrix. Same backbone as configs/pretrain/tiny.yaml:
#   unisplat fit  --config configs/downstream/probe_seg_tiny.yaml --model.pretrained runs/pretrain_tiny/version_0/checkpoints/last.ckpt
#   unisplat test --config configs/downstream/probe_seg_tiny.yaml --ckpt_path runs/downstream_probe_seg_tiny/version_0/checkpoints/last.ckpt
seed_everything: 0
trainer:
  accelerator: cpu
  devices: 1
  precision: 32-true
  max_steps: 200
  max_time: "00:00:03:00"
  limit_val_batches: 2
  log_every_n_steps: 10
  num_sanity_val_steps: 0
  default_root_dir: runs/downstream_probe_seg_tiny
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger
    init_args:
      save_dir: runs
      name: downstream_probe_seg_tiny
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        save_last: true
model:
  class_path: unisplat.tasks.downstream.SegmentationTask
  init_args:
    pretrained: null
    freeze: encoder
    backbone:
      class_path: unisplat.tasks.downstream.UniSplatBackbone
      init_args:
        encoder_layers: [-1]
        model:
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
      class_path: unisplat.tasks.downstream.LinearSegmentationHead
      init_args:
        num_classes: 8             # wall, floor, ceiling, chair, table, sofa, bed, other
    loss:
      class_path: unisplat.tasks.downstream.SegmentationLoss
    lr: 1.0e-2
    layer_decay: 1.0
    weight_decay: 0.0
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
