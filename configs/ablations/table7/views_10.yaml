# Override config: stack it on a base pretraining config, e.g.
#   unisplat fit --config configs/pretrain/tiny.yaml --config configs/ablations/table7/views_10.yaml
# Table 7 (tab:ablation_view_num): 10 input (context) views per clip. The shard set must hold at least
# 10 + n_target views per clip; on the synthetic data this override generates such a set in its own folder.
data:
  init_args:
    n_context: 10
    root: data/synth_views11
    synthetic:
      views: 11
