# Override config: stack it on a base pretraining config, e.g.
#   unisplat fit --config configs/pretrain/tiny.yaml --config configs/ablations/table5/wo_geo.yaml
# Table 5, row "w/o L_geo": no geometric prior (neither L_pose nor L_point).
model:
  init_args:
    objective:
      init_args:
        lambda_geo: 0.0
