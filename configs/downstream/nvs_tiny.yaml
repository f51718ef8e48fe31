# nvs fine-tuning on the tiny UniSplat (CPU) — novel view synthesis: the decoder and the Gaussian heads (anchor, semantic,
# appearance) fine-tuned with the photometric loss on the target views rendered at their ground-truth poses (the
# NoPoSplat fine-tuning setting); PSNR / SSIM / LPIPS of the target views overall and per overlap tag (Table A1 layout).
# The backbone is configs/pretrain/tiny.yaml's network, so its checkpoint loads:
#   unisplat fit  --config configs/downstream/nvs_tiny.yaml --model.pretrained runs/pretrain_tiny/version_0/checkpoints/last.ckpt
#   unisplat test --config configs/downstream/nvs_tiny.yaml --ckpt_path runs/downstream_nvs_tiny/version_0/checkpoints/last.ckpt
# Without --model.pretrained the network is randomly initialised (the comparison row). `unisplat test` writes
# results.json / results.md into the run's log dir; the RerunTaskView callback writes <log_dir>/task_view.rrd.
seed_everything: 0
trainer:
  accelerator: cpu
  devices: 1
  precision: 32-true
  max_steps: 200
  max_time: "00:00:04:00"
  limit_val_batches: 2
  log_every_n_steps: 10
  num_sanity_val_steps: 0
  default_root_dir: runs/downstream_nvs_tiny
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger
    init_args:
      save_dir: runs
      name: downstream_nvs_tiny
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        save_last: true
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: step
    - class_path: unisplat.callbacks.task_view.RerunTaskView
      init_args:
        every_n_steps: 50          # the prediction beside its target
model:
  class_path: unisplat.tasks.downstream.NVSTask
  init_args:
    pretrained: null               # a PretrainTask checkpoint: --model.pretrained CKPT (null = random init)
    freeze: encoder               # encoder | encoder+decoder | none
    backbone:
      class_path: unisplat.tasks.downstream.ModelBackbone
      init_args:
        heads: [gaussian_anchor, gaussian_sem, gaussian_app]   # the network's parts that train besides encoder/decoder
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
    loss:
      class_path: unisplat.tasks.downstream.NVSLoss
      init_args:
        lambda_lpips: 0.0          # LPIPS needs the VGG-16 weights (not on the CPU demo machine)
        lambda_context: 0.5        # also the context views at C_final (as in pretraining)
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
    synthetic: {}                  # as configs/pretrain/tiny.yaml: generate data/synth when missing
