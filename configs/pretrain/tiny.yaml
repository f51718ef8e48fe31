# UniSplat tiny CPU pretraining (DESIGN §5 "Tiny CPU configuration", but at 32² instead of its 64², see below):
# 32² images, 2 context views, patch 4, width 96, 2 + 2 alternating encoder blocks, 2 decoder blocks,
# N_g = 64 (8×8), K_s = K_a = 4, batch 4, λ_LPIPS = 0, λ_point 0.5, no dual mask. 420 steps, capped at 5.5 minutes:
# on 2 idle cores the run takes 2.3–2.9 steps/s with data loading, validation, logging and checkpoints, so `make demo`
# (fit + verdict) ends after about 3 minutes (session 10: 2 min 48 s with .venv and the data in place, 4 min 22 s
# from a fresh clone, set-up included; session 11: 4 min 43 s, the same scores; session 12, on an AVX-512 AMD EPYC
# whose numpy and torch round the generated set's last bits differently: 4 min 6 s, context 17.23 / target 15.47 dB,
# rotation 25.1 / 13.3°; session 13, the same CPU: 5 min 14 s, the same scores to 0.01; then, with weight decay
# no longer on the child heads' 2-D child_embed / child_bias (a fix: unisplat.tasks.decay), 3 min 22 s with .venv
# and data in place, context 17.19 / target 15.46 dB, rotation 25.4 / 14.5°, 8 / 10 clear wins; its 10-minute report,
# 2 threads, 1,567 steps: 17.04 / 15.60 dB = +3.29 / +1.97, AbsRel 0.61× (point head 0.59×), rotation 23.5 / 11.0°
# = 0.78× / 0.68× identity's, 10 / 10). The built-in synthetic
# set (256 training clips, 32 val, 32 test; 64² shards, resized to 32² on loading) is generated under data/synth on
# first use.
#   unisplat fit --config configs/pretrain/tiny.yaml
# Settings that make this budget learn (the paper config keeps the DESIGN defaults). "val" below = 8 validation
# scenes after 300 steps, each setting added in turn; 10-minute numbers: tools/bench/learning_report.py (29 scenes).
# Each paragraph's "this config" is the config of its session (64², patch 8, dual mask on before session 10).
# - 32² images at patch 4 (the same 8×8 patch and Gaussian grids), lambda_point 0.5 (DESIGN: 1), enc_mask and
#   dec_mask none (issue 23, session 10; the session-9 paragraph below measures each part). `make demo`, scored by
#   `unisplat verdict` on the 29 val scenes: context 17.16 / target 15.48 dB against the 32² mean-colour baselines
#   13.75 / 13.63 (+3.40 / +1.84 dB; the 64² config before it: 14.98 / 14.19 against 13.02 / 12.88, +1.96 / +1.31),
#   depth AbsRel 25.6% (constant 41.2%), C_final rotation mean / median 25.1 / 14.1° (identity 29.9 / 16.2°).
#   Seeds 0/1/2 at 1 thread: context 17.16/17.05/17.18, target 15.43/15.32/15.60 dB, rotation median 13.7/11.4/12.0°.
#   tools/bench/learning_report.py --minutes 10 (1,675 steps): context +3.27, target +1.98 dB, AbsRel 0.62× the
#   constant's (point head 0.59×), rotation mean / median 0.80× / 0.74× identity's (the 64² config: +1.90 / +1.28 dB,
#   0.66×, 0.79× / 0.86×): 4× the demo's steps move the renders by ±0.15 dB and the rotation error by 1–2°.
#   The test split, scored once at the end (the session-10 demo checkpoint): context 16.96 / target 15.40 dB against
#   13.93 / 13.85 (+3.03 / +1.55), AbsRel 24.9% (40.6%), rotation mean 28.2° (identity 30.9°), median 17.4° (15.9°).
#   Every downstream tiny config and configs/eval/synth.yaml moved to 32² / patch 4 with it, and the Table 5 grid
#   stacks configs/ablations/table5/full.yaml (both masks on) on this file, so its rows still remove one part each
#   from the full method.
# - lambda_recalib_depth 0.1 (the first build's use_recalib_geom / lambda_recalib_geom): without a term tying
#   G_app's rendered depth to the point head, the rendered depth drifts off the scene (median 0.9 → 3.4× the true
#   depth in 300 steps), the occlusion test of L_recalib then accepts no pixel (valid fraction 0.05 → 0) and
#   L_recalib does nothing.
#   With it the rendered depth stays at 0.95–1.06× and the valid fraction at 0.3–0.6.
# - view_flow (the first build's camera_flow): the camera heads alone never learn the relative pose here (their
#   C_final rotation error equals the identity pose's to 0.01° after 600 pose-only steps; an early-fusion CNN does
#   no better in 1,400), so cross-view flow tokens hand them the patch matching (val rotation 32.2° → 29.1°).
# - recalib_pose_grad false: the recalibration's camera gradient is ~25× L_pose's at initialisation and
#   holds the cameras near the mean pose; with it detached the val rotation error is 25.2°.
# - lambda_pose 50 (paper 10): val 25.2° → 23.6°; a 10-minute run reaches 23.2° (identity pose: 29.9°).
# - enc/dec mask ratio 0.25 (paper 0.5/0.5): the decoder then sees 56% of the patches instead of 25%;
#   val context PSNR 13.7 → 14.6 dB (kept for Table 5's full row; this file turns both masks off).
# - background context_mean, train_background black (issue 23; `unisplat verdict` on the 29 val scenes after 300
#   steps, seeds 0/1/2, 1 thread): target PSNR 13.2/13.3/13.1 → 14.1/14.2/14.1 dB (baseline 12.9), context unchanged
#   (15.1/15.0/15.1; baseline 13.0), 6–7 → 7–8 of 10 clear wins. The training renders cover the views (α 1.00) but a
#   target view sees 7% of its pixels uncovered on average (α 0.93), which rendered black; the mean input colour now
#   fills them. The mean colour behind the training renders instead made the Gaussians transparent (context α 0.36,
#   13.5 dB); a random colour per scene there: 14.7 / 13.8 dB (seed 0).
# - 420 steps instead of 300 (issue 23; the issue-22 overhead removal made the step 1.23× faster, so the demo keeps its
#   budget): seeds 0/1, C_final rotation median 13.7/14.6° → 11.7/13.5°, mean 24.7/25.2° → 23.4/24.8°; PSNR unchanged
#   within 0.2 dB (context 15.1/15.0 → 14.9/15.1, target 14.1/14.2 → 14.1/14.3 dB).
# Tried and rejected (issue 23, seed 0 unless stated; context / target PSNR, C_final rotation median; this config
# at seed 0: 15.1 / 14.1 dB, 13.7°): rgb_shortcut with a random training background 15.4 / 14.0 dB, 11.6° but seeds
# 1/2 14.0 / 13.6 and 14.4 / 13.9 dB (mean context −0.5 dB); on top of that variant: lambda_rgb 3 15.1 / 13.6, 16.6°;
# lambda_pose 150 15.0 / 14.1, 14.2°; G_app init_scale_ratio 0.4 15.5 / 13.9; context_gap [2, 3] (the val pairs'
# spread) 14.9 / 13.8, 14.6°. Photometric gradients kept off the cameras (black background throughout): 14.9 / 13.2 dB,
# 15.4° against 15.1 / 13.2 dB, 13.7° with them (they help the pose).
# Also rejected (issue 23, `unisplat verdict` on all 29 val scenes, 200 steps with total_steps 200, 1 thread,
# load ~14): lr 2e-3 vs 1e-3 — context PSNR 13.9 vs 14.2 dB, target 12.3 vs 12.6 dB, C_final rotation median
# 17.7° vs 16.7° (mean 26.6° vs 26.7°); worse at every logged val step (13.59 vs 13.89 dB at step 127), so lr stays
# 1e-3.
# Also rejected (issue 23, session 6; 420 steps, seed 0, `unisplat verdict` on the 29 val scenes; this config: 14.9 /
# 14.1 dB, C_final rotation 23.4° / 11.7° mean / median; seed 1: 15.1 / 14.3 dB, 24.8° / 13.5°): child heads'
# max_scale_ratio 1.0 15.1 / 14.2 dB, 24.2° / 11.3°; batch 2 for 660 steps 15.1 / 14.1, 24.7° / 13.8°; rgb_shortcut
# 15.0 / 14.2, 24.0° / 13.3°; 1,024 training scenes instead of 256 (same val/test) 15.0 / 14.2, 24.7° / 14.0° —
# all within the seed spread. tools/bench/render_ceiling.py on this config's checkpoint (29 val scenes, 100 fit
# steps): the model renders 14.9 dB; free Gaussians from its G_app refitted at its own C_final reach 18.4 dB, true
# geometry at the true cameras 27.8 dB, at one shared camera 15.9 dB.
# Also rejected (issue 23, session 7; 420 steps, `unisplat verdict` on the 29 val scenes, 1 thread; this config at
# seeds 0/1/2: context 14.9/15.1/15.1, target 14.1/14.3/14.2 dB, C_final rotation mean 23.4/24.8/24.2°, median
# 11.7/13.5/11.3°): rgb_shortcut with G_app's scale capped (init/max 0.35/0.5 of its parent's) and G_geo's at one cell
# footprint, the anchors' at 1.2× their parent's — seeds 0/1/2 15.5/14.7/15.3, 14.2/14.0/14.0 dB, median
# 12.8/14.3/14.2°; the same without the G_geo/anchor caps 15.3/14.0 dB, 12.0°; those caps alone 15.1/14.3 dB, 15.8°;
# no dual mask 15.5/14.2 dB, 13.8° (with the capped shortcut 15.8/14.1 dB, 11.6°; the mask stays, Table 5 ablates
# it); a finer flow descriptor (12-px patches every 2 px, 3-px box blur, argmax matches) 15.2/14.2 dB, 19.1°, pooled
# over 3×3 patches 14.9/14.2 dB, 14.9°; lambda_point 4.5 14.3/13.7 dB, 12.4°; lambda_recalib_depth 1.0 14.7/14.1 dB,
# 15.1°; more capacity at the same 420 steps — width 144 (1.36× the step time) 15.0/14.1 dB, 11.6°, 6 encoder + 3
# decoder blocks (1.26×) 15.1/14.3 dB, 14.3°; 3 context views in training (val keeps 2; 2.2× the step time) 14.9/14.2
# dB, 12.7°, 2–3 views per batch (1.56×) 15.0/14.3 dB, 13.3°. What bounds it, on the Table 5 grid's full seed-0
# checkpoint: each context view rendered from its own Gaussians alone scores 15.9 dB against 14.9 with both views'
# (tools/bench/render_ceiling.py; with the capped shortcut and no dual mask 17.7 vs 15.8), so the other view's
# Gaussians, placed through the predicted pose, cost 1–2 dB; and the pose
# (tools/bench/pose_ceiling.py, seeds 0/1/2, mean / median): identity 29.9 / 16.2°, C_final 23.4–24.8 / 11.3–13.5°, a
# ridge read-out of the flow descriptor on 768 train pairs 25.1 / 11.1°, fine patch matches lifted with the true depth
# 21.3 / 4.8°, with the model's rendered depth 24.3–25.7 / 8.9–10.6° — the camera heads take from the flow tokens
# about what a linear read-out can, and the matches hold the pose only with a depth better than the model's.
# Also rejected (issue 23, session 8; 420 steps, `unisplat verdict` on the 29 val scenes, 1 thread; this config at
# seeds 0/1: context 14.9/15.1, target 14.1/14.3 dB, C_final rotation median 11.7/13.5°): an L1 term on a held-out
# view (G_app rendered at the teacher's camera of the batch's target view, carried into the predicted frame as the
# evaluation carries the true one; weight 1, the mean input colour behind it) 15.0/14.8, 14.3/14.1 dB, 12.2/14.3°
# (black behind it 14.8 / 14.2 dB); with the capped shortcut 15.2 / 14.2 dB, with it and no dual mask 15.6/15.2,
# 14.4/14.3 dB, 10.9/12.3°, with it and mask ratios 0.1 15.3 / 14.4 dB; MSE instead of L1 (weight 1 / 4) 14.9 /
# 14.1 and 15.1 / 14.2 dB — within the seed spread; a term on the predicted camera centres (1 − cos of the baseline
# direction + |log| of its length against the teacher's, weight 1, both heads) 14.7 / 14.2 dB, rotation 30.3 / 19.6°
# (worse than identity), the baseline 0.54× the true one but its direction no better (median error 53°, this
# config 40°) — and with the capped shortcut 15.2 / 14.1 dB, 29.2 / 19.3°. What bounds it (Table 5 grid's full
# seed-0 checkpoint): the predicted context baseline is 0.16× the true one (median; the rendered depth 0.90×), and
# the model is consistent with it — target views at depth-scaled cameras score 14.02 against 14.08 dB at
# baseline-scaled ones (32 scenes).
# Trained and scored with the ground-truth cameras in place of C_coarse and C_final (tools/bench/camera_oracle.py;
# the shipped network never reads a camera) this config reaches 15.6 / 15.0 dB (seed 0; the same run scored with its
# own cameras 14.9 / 14.2) and the capped shortcut 16.3/16.0, 15.4/15.2 dB (seeds 0/1), about the demo's targets —
# against 15.5/14.7, 14.2/14.0 dB trained and scored with its predicted cameras: with sharper Gaussians the
# predicted pose is what holds the renders back, with this config's blurred ones less so.
# Also rejected (issue 23, session 9; 420 steps, `unisplat verdict` on the 29 val scenes, 1 thread; this config at seeds
# 0/1: context 14.9/15.1, target 14.1/14.3 dB, C_final rotation median 11.7/13.5°): lambda_point 0.5 (L_geo is ~88% of
# L_total here, L_rgb ~5%) 15.2/15.0, 14.3/14.2 dB, 14.7/12.5°; lambda_point 0.15 15.2 / 14.3 dB, 12.8°; lambda_point 0
# and lambda_sem 0 15.0 / 14.2 dB (depth AbsRel 40.7%, the constant's 41.3%); gradient_clip_val 1.0 14.9 / 14.2 dB,
# 13.9°; G_app init_opacity 0.8 15.2 / 14.2 dB, 13.0° (with G_sem's 0.8 and G_app init_scale_ratio 0.5 14.9 / 14.3 dB,
# 11.9°) — all within the seed spread; a convolutional stem for the patch embedding (three 3×3 stride-2 convolutions of
# 32 channels with GELU, then 1×1 to the width) 13.67/12.86, 13.13/12.69 dB. Resolution (patch 4 at 32², 6 at 48², the
# same 8×8 grids; the mean-colour baselines rise to 13.75 / 13.63 dB at 32²): 32² 16.51/16.19, 15.43/15.21 dB
# (+2.76/+2.44, +1.80/+1.58), with lambda_point 0.5 16.62/16.35, 15.46/15.31 dB (+2.87/+2.60, +1.83/+1.68), the same for
# 600 steps 16.39 / 15.36; 48² 15.88 / 14.81 dB (+2.46 / +1.52) — still short of +3 dB on the context views, and every
# downstream tiny config (built on this network at 64²) would have to follow, so the resolution stays. But 32² with
# lambda_point 0.5 and no dual mask (enc_mask, dec_mask none) reaches 17.16/17.05, 15.43/15.32 dB (+3.41/+3.30,
# +1.80/+1.69; rotation median 13.7/11.4°): the demo's two targets at seeds 0/1 on val — adopted in session 10 (the
# first bullet above). What bounds the 64² config:
# trained on L_rgb alone with the true cameras (tools/bench/camera_oracle.py, every other weight 0) the renders reach
# 15.70 / 15.12 dB, as with the full objective (15.58 / 15.02): the other terms do not crowd out the appearance; without
# the dual mask 16.23 / 15.44, and for 1,000 steps instead of 420 16.04 / 15.25 — more steps do not lift it. On the
# Table 5 grid's full seed-0 checkpoint (tools/bench/render_ceiling.py, 8 val scenes) the render (14.78 dB) sits below
# the images' 4×4 block means (15.47; 8×8 16.81, 16×16 18.69), and 100 Adam steps on one G_app parameter group at its
# C_final lift it to 16.18 (rgb), 15.83 (opacity), 15.99 (scales), 15.47 (means), 17.80 (all): no one part of the
# Gaussian heads is the bottleneck.
# Also rejected (issue 23, session 10, on this 32² config; 420 steps, `unisplat verdict` on the 29 val scenes, 1 thread;
# this config at seeds 0/1: context 17.16/17.05, target 15.43/15.32 dB, C_final rotation median 13.7/11.4°): width 144
# 17.19 / 15.41 dB, 14.0°; K_a 8 17.26 / 15.40 dB, 12.5°; lambda_pose 150 17.23/17.04, 15.40/15.38 dB, 10.9/13.5°;
# batch 8 17.26/17.20, 15.59/15.56 dB, 13.8/13.9° — +0.1–0.2 dB on the target views, about the seed spread (seed 2 of
# this config: 17.18 / 15.60 dB), for 1.8× the step time (1.13 against 2.08 steps/s, run side by side).
# Also rejected (issue 23, session 11, on this config; 420 steps, `unisplat verdict` on the 29 val scenes, 1 thread;
# this config at seeds 0/1/2: context 17.16/17.05/17.18, target 15.43/15.32/15.60 dB, C_final rotation median
# 13.7/11.4/12.0°, pose AUC@20 0.110/0.105/0.101): 1,024 training clips instead of 256 (val and test the same) —
# seeds 0/1 17.17/17.25, 15.44/15.42 dB, median 14.2/14.5°, AUC@20 0.050/0.045: the demo's pose gets worse. The
# Table 5 grid on them (test split, 3 seeds) loses 0.045–0.06 AUC@20 in every row with a pose and up to 0.22 dB of
# target PSNR (full: 15.30 against 15.44 dB, AUC@20 0.028 against 0.087). Only the 10-minute report gains (the 256
# clips are memorised there: L_pose 0.0054 on the training pairs against 0.035 on val at the end, 0.0198 with 1,024
# clips): seed 0 (2 threads) 17.21 / 15.77 dB, rotation 22.6 / 11.1° against 17.02 / 15.61, 23.9 / 12.0°; seed 1
# (1 thread, run side by side) 17.05 / 15.78 dB, 23.9 / 12.7° against 16.96 / 15.64, 24.4 / 11.5° — renders
# +0.1–0.2 dB, pose mixed.
# Also (seed 0: context 17.16 / target 15.43 dB, C_final rotation mean / median 25.1 / 13.7°):
# EMA weights (Lightning's EMAWeightAveraging, decay 0.99 / 0.98) 17.20 / 15.43 dB, 25.3 / 15.3° and 17.22 / 15.43
# dB, 25.2 / 13.9°; camera heads with 4 iterations and 2 trunk blocks 17.24 / 15.42 dB, 24.2 / 13.4°; training
# context pairs spread as the evaluation's (context_gap [3, 3]: the clip's two ends, as val holds them) 17.07 /
# 15.71 dB but 26.5 / 16.6° (the median worse than identity's), [2, 3] 17.03 / 15.49 dB, 23.7 / 14.7°. What bounds
# it: trained and scored with the true cameras (tools/bench/camera_oracle.py, seed 0) this config reaches 18.10 /
# 17.08 dB (+4.35 / +3.45 over the mean colour, past the 10-minute targets) against 17.05 / 15.35 dB with its own
# cameras, so the predicted pose costs 1.0 / 1.7 dB; and the pose's mean error comes from the widest turns: on the
# 10-minute checkpoint the 7 of 29 val pairs that turn by 61–87° (the views then share little; FoV 55–75°) hold 64 %
# of the summed rotation error, their predicted turn (about the vertical) being 0–25°; the other 22 average 11.3°.
# Also rejected (issue 23, session 12, on the AMD machine above; 420 steps, `unisplat verdict` on the 29 val scenes, 1
# thread; this config at seed 0: 17.19 / 15.50 dB, rotation 24.8 / 13.5°, AUC@20 0.102; its 10-minute report there, 2
# threads, 1,595 steps: 17.08 / 15.64 dB = +3.33 / +2.01, AbsRel 0.62× (point head 0.58×), rotation 0.82× / 0.70×
# identity's). On the 420-step checkpoint the 8 val pairs turning by more than 45° are predicted to turn 0.14× as far
# (yaw), with the right sign in 6 of 8: the L2-like Huber (δ 1 on quaternion entries of ~0.5) pulls an uncertain turn to
# the mean. L_pose with Huber δ 0.1 (near L1) and lambda_pose 500: 17.14 / 15.29 dB, 22.9 / 12.8° (wide turns 0.24×;
# seed 1 17.01 / 15.24 dB, 22.9 / 13.4°, this config's seed 1 in session 11 17.05 / 15.32, 24.5 / 11.4°); with
# lambda_pose 200 17.17 / 15.37 dB, 23.0 / 13.1°. But in the 10-minute report (1 thread, run side by side with this
# config: 1,387 against 1,399 steps) it loses: 16.98 / 15.65 dB, 25.7 / 12.2° against 17.20 / 15.64 dB, 24.2 / 12.5°.
# Also at 10 minutes (run side by side, 1,142 / 1,160 steps, slowed by tests run beside them): weight_decay 0.3 17.12 /
# 15.74 dB, 23.8 / 13.1°; lr 2e-3 16.87 / 15.62 dB, 23.8 / 14.4°; camera heads with 4 iterations and 2 trunk blocks
# (1,046 steps) 17.18 / 15.60 dB, 24.0 / 13.6° against this config's seed 1 run beside it (1,039 steps) 16.98 / 15.66
# dB, 24.7 / 12.8° — within the spread. A second estimate of the pose, PnP-RANSAC on the point head's view-1 points
# (they are in view 0's frame) at C_final's intrinsics, is worse than C_final: 29.4 / 13.7° on the 10-minute checkpoint.
# Also rejected (session 13, test time, the demo checkpoint): C_final averaged over both view orders (the pair fed
# reversed, its rotation inverted, the chordal mean of the two) 23.6 / 13.3° against 25.1 / 13.3° (reversed alone
# 23.9 / 15.4°); the 7 pairs turning by 61–87° keep errors of 31–77° (predicted turns 8–44°), so a second look
# at the same two views does not find the wide turns, and the renders would not change.
seed_everything: 0
trainer:
  accelerator: cpu
  devices: 1
  precision: 32-true
  max_steps: 420
  max_time: "00:00:05:30"
  limit_val_batches: 2
  log_every_n_steps: 10
  num_sanity_val_steps: 0
  default_root_dir: runs/pretrain_tiny
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger
    init_args:
      save_dir: runs
      name: pretrain_tiny
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        save_last: true
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: step
    - class_path: unisplat.callbacks.RerunTrainingView
      init_args:
        every_n_steps: 50
model:
  class_path: unisplat.tasks.PretrainTask
  init_args:
    model:
      class_path: unisplat.models.UniSplat
      init_args:
        image_size: [32, 32]
        encoder:
          class_path: unisplat.models.encoder.MultiViewEncoder
          init_args:
            embed_dim: 96
            depth: 4
            num_heads: 4
            patch_size: 4
            gaussian_grid: [8, 8]
            num_registers: 2
        decoder:
          class_path: unisplat.models.decoder.MultiViewDecoder
          init_args:
            embed_dim: 96
            depth: 2
            num_heads: 4
        camera_coarse:            # camera_final (unset): the same head on the decoder's camera tokens
          class_path: unisplat.models.heads.camera.CameraHead
          init_args:
            trunk_depth: 1
            iterations: 2
        gaussian_anchor:
          class_path: unisplat.models.heads.gaussians.AnchorGaussianHead
          init_args:
            sem_dim: 64
        gaussian_sem:             # K_s semantic Gaussians per anchor
          class_path: unisplat.models.heads.gaussians.ChildGaussianHead
          init_args:
            children: 4
        gaussian_app:             # K_a appearance Gaussians per semantic Gaussian
          class_path: unisplat.models.heads.gaussians.ChildGaussianHead
          init_args:
            children: 4
        point_head:
          class_path: unisplat.models.heads.point.DPTPointHead
          init_args:
            features: 32
        renderer: torch           # RENDERERS name, or class_path unisplat.render.SplatRenderer with settings
        view_flow:                # cross-view flow tokens for both camera heads (off in the paper)
          class_path: unisplat.models.heads.view_flow.ViewFlowTokens
        enc_mask: none            # the dual mask is off here (header); Table 5's full row turns it on
        enc_mask_ratio: 0.25
        dec_mask: none
        dec_mask_ratio: 0.25
        coarse_to_fine: true
        teacher_sem_dim: 64
        init_depth: 2.0
        background: context_mean  # behind renders: the input views' mean colour (header) ...
        train_background: black   # ... but black behind the training renders (header)
    objective:
      class_path: unisplat.losses.UniSplatObjective
      init_args:
        lambda_lpips: 0.0
        lambda_pose: 50.0
        lambda_point: 0.5
        lambda_recalib_depth: 0.1
        recalib_pose_grad: false
    lr: 1.0e-3
    weight_decay: 0.05
    warmup_steps: 20
    total_steps: 420
    min_lr_ratio: 0.05
data:
  class_path: unisplat.data.datamodule.MultiViewDataModule
  init_args:
    root: data/synth
    batch_size: 4
    image_size: [32, 32]
    n_context: 2
    n_target: 1
    synthetic: {}
