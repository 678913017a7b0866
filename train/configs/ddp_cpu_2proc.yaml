# quickstart.yaml on 2 CPU processes (DDP, gloo): each process accumulates the normal equations of its
# share of the samples, KBMBatchFit sums them with one all_reduce and solves, so the control points
# equal a one-process fit on the same batches. The training batches are generated on the fly
# (streaming: rank r takes batches r, r + 2, ...), which splits the 2187 samples exactly; a
# DistributedSampler would pad 2187 to 2 * 1094 with a repeated sample.
#
# DDP re-launches this process's command line once per extra device, so it needs a __main__ entry
# point: the kbm console script or python -m kbm_torch.cli (not a notebook or an interactive session).
#
#   kbm fit --config train/configs/ddp_cpu_2proc.yaml
seed_everything: 0
trainer:
  accelerator: cpu
  strategy: ddp
  devices: 2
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
      name: ddp_cpu_2proc
model:
  class_path: kbm_torch.lightning.KBMBatchFit
  init_args:
    dof: 6
    ridge: 1.0e-4
data:
  class_path: kbm_torch.lightning.SimulatedRobotDataModule
  init_args:
    robot: thesis_arm
    dof: 6
    train_size: 2187
    delta_deg: 45.0
    noise_deg: 2.0
    batch_size: 512
    streaming: true
    seed: 0
