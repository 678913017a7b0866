# Bayesian KBM on the 6R arm: a Gaussian prior on the trigonometric coefficients whose per-joint
# ratios, scales and noise are chosen by maximising the evidence, computed from the same streaming
# normal equations as the LLMS (so it runs batch by batch and over DDP processes alike). 2187 samples
# in Theta_intra(45 deg) with 2 deg joint noise, as in quickstart.yaml.
#
#   kbm fit --config train/configs/bayes_6r.yaml
seed_everything: 0
trainer:
  accelerator: cpu
  devices: 1
  max_epochs: 1
  log_every_n_steps: 1
  num_sanity_val_steps: 0
  default_root_dir: runs
  callbacks:
    # one checkpoint per run, checkpoints/last.ckpt (save_top_k: 0 keeps no epoch=...-step=....ckpt besides it);
    # every training step counts as one update (global_step)
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        save_top_k: 0
        save_last: true
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger
    init_args:
      name: bayes_6r
model:
  class_path: kbm_torch.lightning.KBMBatchFit
  init_args:
    dof: 6
    method: bayes
data:
  class_path: kbm_torch.lightning.SimulatedRobotDataModule
  init_args:
    robot: thesis_arm
    dof: 6
    train_size: 2187
    delta_deg: 45.0
    noise_deg: 2.0
    batch_size: 512
    seed: 0
