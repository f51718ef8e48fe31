# For the resume tests (after tiny.yaml and small.yaml): a checkpoint every 2 steps, last.ckpt kept, the rest
# of tiny.yaml's callbacks as they are.
trainer:
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        save_last: true
        every_n_train_steps: 2
        save_top_k: -1
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: step
    - class_path: unisplat.callbacks.RerunTrainingView
      init_args:
        every_n_steps: 50
