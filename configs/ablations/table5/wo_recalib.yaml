# Override config: stack it on a base pretraining config and the full row (the grid's --base pair), e.g.
#   unisplat fit --config configs/pretrain/tiny.yaml --config configs/ablations/table5/full.yaml \
#     --config configs/ablations/table5/wo_recalib.yaml
# (on tiny.yaml alone the row would also lose the dual mask, which tiny.yaml turns off and full.yaml back on).
# Table 5, row "w/o L_recalib": no recalibration term at all — the whole L_recalib group: the geometric and
# semantic terms (eq. 10-11) and the point-map / rendered-depth agreement (the paper config's lambda_recalib_geom,
# off there; configs/pretrain/tiny.yaml sets it to 0.1 as lambda_recalib_depth). Before session 13 this row
# zeroed the first two only, so on the tiny base it still trained with that third term.
model:
  init_args:
    objective:
      init_args:
        lambda_recalib: 0.0
        lambda_recalib_geo: 0.0
        lambda_recalib_sem: 0.0
        lambda_recalib_depth: 0.0
