# UniSplat tiny CPU pretraining (DESIGN §5 "Tiny CPU configuration"):
# 64² images, 2 context views, patch 8, width 96, 2 + 2 alternating encoder blocks, 2 decoder blocks,
# N_g = 64 (8×8), K_s = K_a = 4, batch 4, λ_LPIPS = 0. About a second per step on 2 cores; 250 steps
# (capped at 6 minutes). The synthetic set is generated under data/synth on first use.
#   unisplat fit --config configs/pretrain/tiny.yaml
seed_everything: 0
trainer:
  accelerator: cpu
  devices: 1
  precision: 32-true
  max_steps: 250
  max_time: "00:00:06:00"
  limit_val_batches: 2
  log_every_n_steps: 10
  num_sanity_val_steps: 0
  default_root_dir: runs/pretrain_tiny
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger
    init_args:
      save_dir: runs
      name: pretrain_tiny
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        save_last: true
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: step
    - class_path: unisplat.callbacks.RerunTrainingView
      init_args:
        every_n_steps: 50
model:
  class_path: unisplat.tasks.PretrainTask
  init_args:
    model:
      class_path: unisplat.models.UniSplat
      init_args:
        encoder: vit_tiny_test
        image_size: [64, 64]
        patch_size: 8
        encoder_width: 96
        encoder_depth: 4
        encoder_heads: 4
        num_registers: 2
        gaussian_grid: [8, 8]
        decoder_width: 96
        decoder_depth: 2
        decoder_heads: 4
        camera_iterations: 2
        camera_trunk_depth: 1
        sem_children: 4
        app_children: 4
        enc_mask: random
        enc_mask_ratio: 0.5
        dec_mask: geometry
        dec_mask_ratio: 0.5
        coarse_to_fine: true
        sem_dim: 64
        teacher_sem_dim: 64
        init_depth: 2.0
        point_features: 32
    objective:
      class_path: unisplat.losses.UniSplatObjective
      init_args:
        lambda_lpips: 0.0
    lr: 1.0e-3
    weight_decay: 0.05
    warmup_steps: 20
    total_steps: 250
    min_lr_ratio: 0.05
data:
  class_path: unisplat.data.datamodule.MultiViewDataModule
  init_args:
    root: data/synth
    batch_size: 4
    image_size: [64, 64]
    n_context: 2
    n_target: 1
    synthetic: {}
