# Override config: stack it on a base pretraining config, e.g.
#   unisplat fit --config configs/pretrain/tiny.yaml --config configs/ablations/table5/full.yaml
# Table 5 (tab:ablation_core), row "Full UniSplat": the paper's full method, both masks on. configs/pretrain/tiny.yaml
# turns the dual mask off (its header says why), so on the tiny base this row differs from it in the masks only.
model:
  init_args:
    model:
      init_args:
        enc_mask: random
        dec_mask: geometry
        coarse_to_fine: true
