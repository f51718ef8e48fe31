# Depth fine-tuning on the tiny UniSplat (CPU): a DPT head on two encoder and two decoder layers, encoder frozen,
# decoder fine-tuned with layer-wise lr decay; scale-invariant log loss + gradient term against the synthetic
# metric depth of the context views. The backbone is configs/pretrain/tiny.yaml's network, so its checkpoint loads:
#   unisplat fit  --config configs/downstream/depth_tiny.yaml --model.pretrained runs/pretrain_tiny/version_0/checkpoints/last.ckpt
#   unisplat test --config configs/downstream/depth_tiny.yaml --ckpt_path runs/downstream_depth_tiny/version_0/checkpoints/last.ckpt
# Without --model.pretrained the backbone is randomly initialised (the comparison row). `unisplat test` writes
# results.json / results.md (Table 1 layout: rel / τ with and without median alignment) into the run's log dir.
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
  default_root_dir: runs/downstream_depth_tiny
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger
    init_args:
      save_dir: runs
      name: downstream_depth_tiny
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        save_last: true
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: step
model:
  class_path: unisplat.tasks.downstream.DepthTask
  init_args:
    pretrained: null               # a PretrainTask checkpoint: --model.pretrained CKPT (null = random init)
    freeze: encoder                # encoder | encoder+decoder | none
    backbone:
      class_path: unisplat.tasks.downstream.UniSplatBackbone
      init_args:
        encoder_layers: [1, 3]     # of the 4 encoder blocks (the last after the final norm)
        decoder_layers: [0, 1]     # of the 2 decoder blocks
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
      class_path: unisplat.tasks.downstream.DPTDepthHead
      init_args:
        features: 32
        init_depth: 2.0
    loss:
      class_path: unisplat.tasks.downstream.DepthLoss
      init_args:
        variance_focus: 0.5
        lambda_grad: 0.5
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
