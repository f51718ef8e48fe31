# Override config: stack it on a base pretraining config, e.g.
#   unisplat fit --config configs/pretrain/tiny.yaml --config configs/ablations/tableA4/tokens_64.yaml
# Table A4 (tab:ablation_token_num): N_g = 64 Gaussian latent tokens per view, a 8 x 8 grid of pixel cells.
model:
  init_args:
    model:
      init_args:
        encoder:
          init_args:
            gaussian_grid: [8, 8]
