# Override config: stack it on a base pretraining config, e.g.
#   unisplat fit --config configs/pretrain/tiny.yaml --config configs/ablations/table5/wo_sem.yaml
# Table 5, row "w/o L_sem": no semantic distillation from the teacher features.
model:
  init_args:
    objective:
      init_args:
        lambda_sem: 0.0
