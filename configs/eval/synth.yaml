# Evaluate a tiny UniSplat checkpoint on the built-in synthetic test split (DESIGN §7; Tables 1, 3, A1, A3 layouts):
# source-view OVSS / depth, target-view NVS / OVSS, relative-pose AUC from C_final, C_coarse and PnP, recon time.
#   unisplat test --config configs/eval/synth.yaml --model.checkpoint runs/pretrain_tiny/version_0/checkpoints/last.ckpt
# `unisplat fit --config configs/pretrain/tiny.yaml` prints the checkpoint path when it finishes. The data are those of
# the tiny pretraining (data/synth, generated on first use with the same settings); the test split's
# evaluation_index.json picks the context/target views (ends of each 4-view clip as context, the rest as targets).
# results.json, results.md and eval_recording.rrd go to the run's log dir (runs/eval_synth/version_N).
seed_everything: 0
trainer:
  accelerator: cpu
  devices: 1
  precision: 32-true
  default_root_dir: runs/eval_synth
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger
    init_args:
      save_dir: runs
      name: eval_synth
model:
  class_path: unisplat.tasks.eval_protocol.EvalProtocolTask
  init_args:
    checkpoint: runs/pretrain_tiny/version_0/checkpoints/last.ckpt  # read in setup(); override with --model.checkpoint
    text_encoder: builtin          # the synthetic teacher's semantics come from it (checked against index.json)
    target_scale: baseline         # predicted / ground-truth context baseline
    depth_align: median
    pose_alignment: false          # NoPoSplat test-time alignment: --model.pose_alignment=true
    pnp: true                      # PnP rows need opencv-python-headless (unisplat[pnp]); else "unavailable"
    use_lpips: null                # LPIPS when the VGG-16 weights are in $TORCH_HOME/hub/checkpoints
    record: true
    record_scenes: 8
data:
  class_path: unisplat.data.datamodule.MultiViewDataModule
  init_args:
    root: data/synth
    eval_batch_size: 4
    image_size: [32, 32]
    n_context: 2
    test_sampler: index
    synthetic: {}                  # as configs/pretrain/tiny.yaml: generate data/synth when missing
