# Override config: stack it on a base pretraining config and the full row (the grid's --base pair), e.g.
#   unisplat fit --config configs/pretrain/tiny.yaml --config configs/ablations/table5/full.yaml \
#     --config configs/ablations/table5/wo_geo.yaml
# (on tiny.yaml alone the row would also lose the dual mask, which tiny.yaml turns off and full.yaml back on).
# Table 5, row "w/o L_geo": no geometric prior (neither L_pose nor L_point).
model:
  init_args:
    objective:
      init_args:
        lambda_geo: 0.0
