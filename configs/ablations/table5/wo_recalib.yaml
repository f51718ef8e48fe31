# Override config: stack it on a base pretraining config, e.g.
#   unisplat fit --config configs/pretrain/tiny.yaml --config configs/ablations/table5/wo_recalib.yaml
# Table 5, row "w/o L_recalib": no geometric or semantic recalibration term.
model:
  init_args:
    objective:
      init_args:
        lambda_recalib_geo: 0.0
        lambda_recalib_sem: 0.0
