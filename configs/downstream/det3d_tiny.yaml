# 3-D detection on the tiny UniSplat (CPU): the paper's EmbodiedScan experiment at toy scale on the synthetic rooms.
# The context views' encoder + decoder features (last blocks) are lifted ImVoxelNet-style into a 20 x 20 x 8 grid of
# 0.32 m in the room frame with the clip's cameras (RGB only), a 3-D conv neck and an anchor-free voxel head predict
# class scores, centre offset, log-size and ZXY angles per voxel; focal + regression losses (Det3DLoss); class-wise
# rotated NMS at inference; EmbodiedScan's AP/AR at IoU 0.25 / 0.5. The backbone is configs/pretrain/tiny.yaml's
# network, so its checkpoint loads:
#   unisplat fit  --config configs/downstream/det3d_tiny.yaml --model.pretrained runs/pretrain_tiny/version_0/checkpoints/last.ckpt
#   unisplat test --config configs/downstream/det3d_tiny.yaml --ckpt_path runs/downstream_det3d_tiny/version_0/checkpoints/last.ckpt
# Without --model.pretrained the backbone is randomly initialised (the comparison row; tools/bench/transfer_det3d.py).
seed_everything: 0
trainer:
  accelerator: cpu
  devices: 1
  precision: 32-true
  max_steps: 300
  max_time: "00:00:08:00"
  limit_val_batches: 4
  val_check_interval: 100
  check_val_every_n_epoch: null
  log_every_n_steps: 10
  num_sanity_val_steps: 0
  default_root_dir: runs/downstream_det3d_tiny
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger
    init_args:
      save_dir: runs
      name: downstream_det3d_tiny
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        save_last: true
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: step
    - class_path: unisplat.callbacks.det3d_view.RerunDet3DView   # <log_dir>/det3d_view.rrd: boxes, views, points, Gaussians
      init_args:
        every_n_validations: 1
model:
  class_path: unisplat.tasks.downstream.det3d.Det3DTask
  init_args:
    pretrained: null               # a PretrainTask checkpoint: --model.pretrained CKPT (null = random init)
    freeze: encoder                # encoder | encoder+decoder | none
    class_set: synthetic           # box class ids 1..8 = wall ... other (the rooms' boxes use 4..8)
    backbone:
      class_path: unisplat.tasks.downstream.UniSplatBackbone
      init_args:
        encoder_layers: [3]        # the last of the 4 encoder blocks (after the final norm)
        decoder_layers: [1]        # the last of the 2 decoder blocks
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
      class_path: unisplat.tasks.downstream.det3d_head.VoxelDetectionHead
      init_args:
        num_classes: 8
        grid:                      # the room frame: x, y in [-3.2, 3.2), z in [0, 2.56)
          origin: [-3.2, -3.2, 0.0]
          voxel_size: 0.32
          dims: [20, 20, 8]
        features: 32
        neck_blocks: 2
        depth: none                # RGB only; `sensor` = the RGB-D variant (lifting weighted by sensor depth)
        score_threshold: 0.05
        pre_nms: 100
        nms_iou: 0.5
        max_detections: 50
    loss:
      class_path: unisplat.tasks.downstream.det3d_loss.Det3DLoss
      init_args:
        positives_per_box: 4
    lr: 2.0e-3
    layer_decay: 0.75
    weight_decay: 0.05
    warmup_steps: 20
    total_steps: 300
data:
  class_path: unisplat.data.datamodule.MultiViewDataModule
  init_args:
    root: data/synth
    batch_size: 4
    image_size: [32, 32]
    n_context: 4                   # all four views of a synthetic clip
    n_target: 0
    val_sampler: random            # every clip with all its views (the evaluation index lists 2 context views)
    test_sampler: random
    synthetic: {}                  # as configs/pretrain/tiny.yaml: generate data/synth when missing
