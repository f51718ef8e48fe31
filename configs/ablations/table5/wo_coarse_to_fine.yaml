# Override config: stack it on a base pretraining config and the full row (the grid's --base pair), e.g.
#   unisplat fit --config configs/pretrain/tiny.yaml --config configs/ablations/table5/full.yaml \
#     --config configs/ablations/table5/wo_coarse_to_fine.yaml
# (on tiny.yaml alone the row would also lose the dual mask, which tiny.yaml turns off and full.yaml back on).
# Table 5, row "w/o Coarse-to-Fine": G_anchor is rendered for RGB, depth and semantics.
model:
  init_args:
    model:
      init_args:
        coarse_to_fine: false
