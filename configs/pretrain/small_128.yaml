# UniSplat on one GPU (issue 5 item 1): ViT-S/16 encoder at 128², 2 context views, N_g = 64 (8×8: one
# Gaussian token per 16-px patch cell, DESIGN §5.2), K_s = K_a = 10 as the paper (2·64 → 1,280 → 12,800
# Gaussians per scene), ρ_e = ρ_d = 0.5, λ_LPIPS = 0 (no VGG weights needed), bf16-mixed.
# Sized for one GPU: 50 M parameters, 4.3 GB peak memory per step at batch 8 (fp32, measured on the CPU with
# tools/bench/bench_train_step.py, which also gives step time and FLOPs; GPU figures when one is lent).
# The 128² synthetic set is generated under data/synth128 on first use.
#   unisplat fit --config configs/pretrain/small_128.yaml
# The recalibration depth term is on (lambda_recalib_depth = 0.1): without it the rendered depth drifted off the
# scene in tiny-config runs and the occlusion test of L_recalib then accepted almost no pixel.
seed_everything: 0
trainer:
  accelerator: auto
  devices: 1
  precision: bf16-mixed
  max_steps: 20000
  gradient_clip_val: 1.0
  log_every_n_steps: 50
  val_check_interval: 1000
  limit_val_batches: 8
  num_sanity_val_steps: 0
  default_root_dir: runs/pretrain_small_128
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger
    init_args:
      save_dir: runs
      name: pretrain_small_128
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        save_last: true
        every_n_train_steps: 2000
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: step
    - class_path: unisplat.callbacks.RerunTrainingView
      init_args:
        every_n_steps: 1000
model:
  class_path: unisplat.tasks.PretrainTask
  init_args:
    model:
      class_path: unisplat.models.UniSplat
      init_args:
        image_size: [128, 128]
        encoder:
          class_path: unisplat.models.encoder.MultiViewEncoder
          init_args:
            embed_dim: 384
            depth: 12
            num_heads: 6
            patch_size: 16
            gaussian_grid: [8, 8]
            num_registers: 4
        decoder:
          class_path: unisplat.models.decoder.MultiViewDecoder
          init_args:
            embed_dim: 384
            depth: 6
            num_heads: 6
        camera_coarse:            # camera_final (unset): the same head on the decoder's camera tokens
          class_path: unisplat.models.heads.camera.CameraHead
          init_args:
            trunk_depth: 2
            iterations: 4
        gaussian_anchor:
          class_path: unisplat.models.heads.gaussians.AnchorGaussianHead
          init_args:
            sem_dim: 64
        gaussian_sem:             # K_s semantic Gaussians per anchor
          class_path: unisplat.models.heads.gaussians.ChildGaussianHead
          init_args:
            children: 10
        gaussian_app:             # K_a appearance Gaussians per semantic Gaussian
          class_path: unisplat.models.heads.gaussians.ChildGaussianHead
          init_args:
            children: 10
        point_head:
          class_path: unisplat.models.heads.point.DPTPointHead
          init_args:
            features: 128
        renderer: torch           # RENDERERS name, or class_path unisplat.render.SplatRenderer with settings
        enc_mask: random
        enc_mask_ratio: 0.5
        dec_mask: geometry
        dec_mask_ratio: 0.5
        coarse_to_fine: true
        teacher_sem_dim: 64
        init_depth: 2.0
    objective:
      class_path: unisplat.losses.UniSplatObjective
      init_args:
        lambda_lpips: 0.0
        lambda_recalib_depth: 0.1
    lr: 2.0e-4
    weight_decay: 0.05
    warmup_fraction: 0.05
    total_steps: 20000
    min_lr_ratio: 0.01
data:
  class_path: unisplat.data.datamodule.MultiViewDataModule
  init_args:
    root: data/synth128
    batch_size: 8
    num_workers: 4
    image_size: [128, 128]
    n_context: 2
    n_target: 1
    synthetic:
      scenes_per_split: {train: 2000, val: 64, test: 64}
      views: 4
      res: 128
