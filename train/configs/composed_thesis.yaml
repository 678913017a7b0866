# Kinematics decomposition (thesis ch. 5) of the 8-joint thesis arm into two 4-joint KBM parts, learned
# from end-effector poses only. Epoch 0, independent learning (Alg. 14/15): per part 243 configurations
# of its joints in Theta_intra(45 deg), the other joints at the reference (the centre), 1 + 2 * 243 = 487
# poses with 1 deg joint noise (a single 8-joint KBM has 3**8 = 6561 coefficients per output); each
# part's closed-form statistics are merged over the DDP processes and solved once (ridge 1e-4).
# Epoch 1, concurrent learning (Alg. 16): 1000 arbitrary noisy samples refine both parts (NLMS, step
# 0.1; train/prequential_error). Logs val/interp_error, val/extrap_error (metres, noise-free
# Theta_intra / Theta_extra(45 deg)) after each phase; kbm fit prints the last ones in mm (about
# 29 mm after the independent fit, 19 mm after the concurrent epoch).
#
# The loaders change with the epoch (exploration, then samples): reload_dataloaders_every_n_epochs: 1.
# Concurrent learning is sequential: under DDP every process learns every sample (the processes stay
# identical), so only the independent phase is split: --trainer.strategy ddp --trainer.devices 2.
#
#   kbm fit --config train/configs/composed_thesis.yaml
seed_everything: 0
trainer:
  accelerator: cpu
  devices: 1
  max_epochs: 2
  reload_dataloaders_every_n_epochs: 1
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
      name: composed_thesis
model:
  class_path: kbm_torch.lightning.ComposedKBMFit
  init_args:
    dof: 8
    splits: [4, 4]
    method: lstsq
    ridge: 1.0e-4
    lr: 0.1
    ratio: auto
data:
  class_path: kbm_torch.lightning.ComposedRobotDataModule
  init_args:
    robot: thesis_arm
    dof: 8
    splits: [4, 4]
    n_per_part: 243
    train_size: 1000
    val_size: 300
    test_size: 300
    delta_deg: 45.0
    noise_deg: 1.0
    batch_size: 100
    seed: 0
