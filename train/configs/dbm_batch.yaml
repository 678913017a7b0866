# Batch learning of the inverse dynamics (thesis ch. 6.2.2, Fig. 6.9): a DBM(4) (Table 3.1 basis,
# 1,831 parameters per torque) fitted in closed form (LLMS, a streamed QR factor) on the first four
# joints of the PUMA-560, rigid-body torques from Pinocchio (puma560 reads its parameters from
# roboticstoolbox-python: pip install "kbm_torch[puma]"). 3 * 1831 = 5493 samples with q in
# Theta_intra(45 deg), qd in [-0.25, 0.25], qdd in [-1, 1] (rad/s, rad/s^2), noise-free (the thesis
# adds 5 % of each joint's torque range: --data.init_args.noise 0.05). Logs val/interp_error and
# val/extrap_error, the mean norm of the torque error (N m), which kbm fit prints at the end. Under DDP
# the processes' samples are gathered and every process solves the same fit.
#
#   kbm fit --config train/configs/dbm_batch.yaml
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
      name: dbm_batch
model:
  class_path: kbm_torch.lightning.DBMBatchFit
  init_args:
    dof: 4
    structure: full
    method: lstsq
    ridge: 0.0
data:
  class_path: kbm_torch.lightning.SimulatedDynamicsDataModule
  init_args:
    robot: puma560
    dof: 4
    train_size: 5493
    val_size: 2000
    test_size: 2000
    q_deg: 45.0
    qd_max: 0.25
    qdd_max: 1.0
    noise: 0.0
    batch_size: 1024
    seed: 0
