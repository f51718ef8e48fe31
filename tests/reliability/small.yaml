# Shrinks configs/pretrain/tiny.yaml for the reliability tests (applied after it with a second --config):
# 32² images at patch 8, a 4×4 Gaussian grid, narrow widths, batch 1, a few steps. Everything else (callbacks, logger,
# objective, optimiser) is the tiny config's, so the tests run what a user runs.
trainer:
  max_steps: 4
  max_time: null
  limit_val_batches: 1
  log_every_n_steps: 1
  enable_progress_bar: false
  enable_model_summary: false
model:
  init_args:
    model:
      init_args:
        image_size: [32, 32]
        encoder:
          init_args:
            patch_size: 8
            gaussian_grid: [4, 4]
            embed_dim: 32
            depth: 2
            num_heads: 2
        decoder:
          init_args:
            embed_dim: 32
            depth: 1
            num_heads: 2
        camera_coarse:
          init_args:
            iterations: 1
        gaussian_sem:
          init_args:
            children: 2
        gaussian_app:
          init_args:
            children: 2
        point_head:
          init_args:
            features: 8
    warmup_steps: 2
    total_steps: 20
data:
  init_args:
    batch_size: 1
    eval_batch_size: 1
    image_size: [32, 32]
    batches_per_epoch: 2
    synthetic:
      scenes_per_split: {train: 2, val: 1, test: 2}
      views: 3
      res: 32
