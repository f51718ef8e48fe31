# Override config: stack it on a base pretraining config, e.g.
#   unisplat fit --config configs/pretrain/tiny.yaml --config configs/ablations/table5/full.yaml
# Table 5 (tab:ablation_core), row "Full UniSplat": the base configuration unchanged.
model:
  init_args:
    model:
      init_args:
        enc_mask: random
        dec_mask: geometry
        coarse_to_fine: true
