# Thesis Fig. 6.3b, one point: the standard LLMS (plain least squares, ridge 0) on the 6R arm from
# 3 * 3**6 = 2187 samples in Theta_intra(45 deg) with 2 deg joint noise; noise-free validation inside
# the box and in Theta_extra(45 deg) (eq. 6.5). The thesis quotes 63.8 mm for the position error the
# noise causes; this code measures about 51 mm mean (KBM_NOTES sec. 5): compare val/*_error with that.
# Other points of the figure: --data.init_args.noise_deg 0 / 1 / 3, --data.init_args.train_size 729 ...
#
#   kbm fit --config train/configs/thesis_fig6_3b_llms.yaml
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
      name: thesis_fig6_3b_llms
model:
  class_path: kbm_torch.lightning.KBMBatchFit
  init_args:
    dof: 6
    method: lstsq
    ridge: 0.0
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
