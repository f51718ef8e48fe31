# Override config: stack it on a base pretraining config, e.g.
#   unisplat fit --config configs/pretrain/tiny.yaml --config configs/ablations/table8/random75_geo75.yaml
# Table 8 (tab:ablation_mask_ratio): encoder mask random (rho_e = 0.75), decoder mask geometry (rho_d = 0.75).
model:
  init_args:
    model:
      init_args:
        enc_mask: random
        enc_mask_ratio: 0.75
        dec_mask: geometry
        dec_mask_ratio: 0.75
