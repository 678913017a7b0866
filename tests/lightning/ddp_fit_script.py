"""Run a KBMBatchFit on 1 or 2 CPU processes (gloo) and save the control points (used by the tests).

python tests/lightning/ddp_fit_script.py --devices 2 --out cp.pt [--streaming] [--train-size 601] [--ridge 0]
"""

import argparse
import warnings

import lightning as L
import torch

from kbm_torch.lightning import KBMBatchFit, SimulatedRobotDataModule, close_process_group


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--devices", type=int, default=1)
    p.add_argument("--out", required=True)
    p.add_argument("--streaming", action="store_true")
    p.add_argument("--train-size", type=int, default=600)
    p.add_argument("--ridge", type=float, default=1e-5)  # 0: plain LLMS, the all-gathered QR factor
    args = p.parse_args()
    warnings.filterwarnings("ignore")
    dm = SimulatedRobotDataModule(
        dof=4,
        train_size=args.train_size,
        val_size=200,
        test_size=200,
        noise_deg=2.0,
        batch_size=50,
        seed=3,
        streaming=args.streaming,
    )
    model = KBMBatchFit(4, ridge=args.ridge)
    trainer = L.Trainer(
        max_epochs=1,
        accelerator="cpu",
        devices=args.devices,
        strategy="ddp" if args.devices > 1 else "auto",
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        use_distributed_sampler=True,
    )
    trainer.fit(model, dm)
    if trainer.global_rank == 0:
        torch.save({"control_points": model.model.control_points.detach().clone(), "count": model._fitted_on}, args.out)
    close_process_group()


if __name__ == "__main__":
    main()
