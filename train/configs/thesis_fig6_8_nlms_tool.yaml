# Thesis Fig. 6.8: incremental learning (delta rule / NLMS, eq. 4.9, step 0.5) adapts the ideal model
# of the 6R arm (init: robot, the exact KBM of the datamodule's arm without its tool) to a 200 mm
# tool (last link a6 = 400 mm, eq. 6.6). Samples arrive in order in Theta_intra(45 deg), 50 per step, learned sample by sample; the
# validation error on the tool arm (val/interp_error, val/extrap_error) is logged every 10 steps, so
# metrics.csv holds the learning curve; train/prequential_error is the error on each batch before it
# is learned. Noise 0 here; the thesis adds 2 deg (--data.init_args.noise_deg 2) and varies delta
# (--data.init_args.delta_deg). KBMIncremental is sequential: one process.
#
#   kbm fit --config train/configs/thesis_fig6_8_nlms_tool.yaml
seed_everything: 0
trainer:
  accelerator: cpu
  devices: 1
  max_epochs: 1
  log_every_n_steps: 1
  val_check_interval: 10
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
      name: thesis_fig6_8_nlms_tool
model:
  class_path: kbm_torch.lightning.KBMIncremental
  init_args:
    dof: 6
    method: nlms
    lr: 0.5
    passes: 1
    init: robot   # start from the datamodule's robot without the tool
data:
  class_path: kbm_torch.lightning.SimulatedRobotDataModule
  init_args:
    robot: thesis_arm
    dof: 6
    tool: 0.2
    train_size: 3000
    val_size: 1000
    test_size: 1000
    delta_deg: 45.0
    noise_deg: 0.0
    batch_size: 50
    shuffle: false
    seed: 0
