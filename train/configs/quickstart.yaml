# The main job's KBM under Lightning: the thesis's 6R arm (a = 200 mm, alpha = 90 deg) learned from
# 3 * 3**6 = 2187 samples uniform in Theta_intra(45 deg) with 2 deg Gaussian joint noise; ridge 1e-4 in
# the trigonometric coordinates. KBMBatchFit is closed-form (no optimizer): one epoch accumulates the
# normal equations and solves them once. Logs val/interp_error and val/extrap_error (metres, noise-free
# Theta_intra / Theta_extra(45 deg)) to runs/quickstart/version_N/metrics.csv; checkpoints/last.ckpt next to it.
#
#   kbm fit --config train/configs/quickstart.yaml [--trainer.default_root_dir /tmp/run]
#   kbm validate --config train/configs/quickstart.yaml --ckpt_path runs/quickstart/version_0/checkpoints/last.ckpt
seed_everything: 0
trainer:
  accelerator: cpu
  devices: 1
  max_epochs: 1
  log_every_n_steps: 1
  num_sanity_val_steps: 0
  default_root_dir: runs           # the logger's save_dir follows it
  callbacks:
    # one checkpoint per run, checkpoints/last.ckpt (save_top_k: 0 keeps no epoch=...-step=....ckpt besides it);
    # every training step counts as one update (global_step)
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        save_top_k: 0
        save_last: true
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger   # or lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      name: quickstart
model:
  class_path: kbm_torch.lightning.KBMBatchFit
  init_args:
    dof: 6
    out_features: 3
    method: lstsq
    ridge: 1.0e-4
    ridge_space: trig
data:
  class_path: kbm_torch.lightning.SimulatedRobotDataModule
  init_args:
    robot: thesis_arm
    dof: 6
    train_size: 2187
    val_size: 2000
    test_size: 2000
    delta_deg: 45.0
    noise_deg: 2.0
    batch_size: 512
    seed: 0
