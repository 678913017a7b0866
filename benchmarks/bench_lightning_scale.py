"""Scale benchmark of the Lightning batch fit (CPU): 10**7 streamed samples, 1 process vs 2 DDP processes.

Run from the repository root (needs the ``lightning`` extra)::

    python benchmarks/bench_lightning_scale.py            # 10**7 samples (minutes on 2 cores)
    python benchmarks/bench_lightning_scale.py --quick    # 10**5 samples, < 1 min (smoke run)
    python benchmarks/bench_lightning_scale.py --samples 3000000 --json /tmp/scale.json

``KBMBatchFit`` (ridge 1e-4) on ``SimulatedRobotDataModule(streaming=True)``: the thesis's 6R arm,
training angles uniform in Theta_intra(45 deg) with 2 deg joint noise, generated batch by batch
(20,000 samples per batch) while the normal equations accumulate, so memory stays bounded whatever the
number of samples. Each configuration runs in its own subprocess: 1 process, then 2 processes
(``strategy="ddp"``, ``devices=2``, CPU, gloo) that each take every second batch and sum the statistics
with one ``all_reduce`` before the solve. Reported per configuration:

- ``wall_s``: the subprocess from start to exit (interpreter, imports, DDP launch and fit);
- ``fit_s``: ``on_fit_start`` to ``on_fit_end`` on rank 0 (accumulation, reduce, solve, validation);
  ``accumulate_s``: the training epoch alone (batch generation + normal equations), slowest rank;
- ``samples_per_s`` = samples / ``fit_s``; ``speedup_vs_1_process`` = ``fit_s`` (1 process) / ``fit_s``;
- per rank: ``VmHWM`` (peak resident set of the process) read from ``/proc/self/status`` at the end of
  the fit, the resident set at the start of the fit, torch's thread count and the samples that rank saw;
- the validation errors, and the largest absolute difference between the control points of the 1- and
  2-process fits (they should agree to rounding: the summed statistics are the same numbers added in
  another order).

Writes ``benchmarks/results/bench_lightning_scale.json`` (``--json`` to change). Numbers depend on the
machine: compare runs only on the same one. This is a script, not a test.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _machine import cpu_name  # noqa: E402  (benchmarks/ is on sys.path when run as a script)

REPO = Path(__file__).resolve().parents[1]
DEFAULT_JSON = REPO / "benchmarks" / "results" / "bench_lightning_scale.json"
AGREE_TOL = 1e-9  # metres: 1- and 2-process control points must agree to rounding


def proc_status_kib() -> dict:
    """``VmHWM`` / ``VmRSS`` of this process in KiB (Linux ``/proc/self/status``)."""
    out = {}
    try:
        for line in open("/proc/self/status"):
            key, _, value = line.partition(":")
            if key in ("VmHWM", "VmRSS"):
                out[key] = int(value.split()[0])
    except OSError:  # not Linux: ru_maxrss is KiB on Linux, bytes on macOS; informational only
        import resource

        out["VmHWM"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return out


# --------------------------------------------------------------------------- worker (one configuration)
def worker(args) -> None:
    import warnings

    warnings.filterwarnings("ignore")
    import lightning as L
    import torch

    from kbm_torch.lightning import KBMBatchFit, SimulatedRobotDataModule, close_process_group

    out = Path(args.out)

    class Probe(L.Callback):
        """Times the fit and reads this rank's peak memory at its end."""

        def on_fit_start(self, trainer, pl_module):
            self.t_fit, self.rss_start = time.perf_counter(), proc_status_kib().get("VmRSS")

        def on_train_epoch_start(self, trainer, pl_module):
            self.t_train = time.perf_counter()

        def on_validation_start(self, trainer, pl_module):
            if not trainer.sanity_checking and not hasattr(self, "accumulate_s"):
                self.accumulate_s = time.perf_counter() - self.t_train  # the solve follows (on_validation_epoch_start)

        def on_fit_end(self, trainer, pl_module):
            fit_s = time.perf_counter() - self.t_fit
            status = proc_status_kib()
            rank = trainer.global_rank
            (out / f"rank{rank}.json").write_text(
                json.dumps(
                    dict(
                        rank=rank,
                        world_size=trainer.world_size,
                        pid=os.getpid(),
                        torch_num_threads=torch.get_num_threads(),
                        samples_this_rank=int(pl_module._stats.count),
                        fit_s=fit_s,
                        accumulate_s=self.accumulate_s,
                        vmhwm_mib=status.get("VmHWM", 0) / 1024,
                        vmrss_fit_start_mib=(self.rss_start or 0) / 1024,
                    )
                )
            )

    dm = SimulatedRobotDataModule(
        dof=args.dof,
        train_size=args.samples,
        val_size=2000,
        test_size=10,
        delta_deg=45.0,
        noise_deg=2.0,
        batch_size=args.batch,
        seed=0,
        streaming=True,
    )
    task = KBMBatchFit(args.dof, ridge=1e-4)
    trainer = L.Trainer(
        accelerator="cpu",
        devices=args.processes,
        strategy="ddp" if args.processes > 1 else "auto",
        max_epochs=1,
        num_sanity_val_steps=0,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        callbacks=[Probe()],
    )
    trainer.fit(task, dm)
    if trainer.global_rank == 0:
        m = trainer.callback_metrics
        torch.save(task.model.control_points.detach().clone(), out / "control_points.pt")
        (out / "result.json").write_text(
            json.dumps(
                dict(
                    fitted_on=int(task._fitted_on),
                    val_interp_error_mm=1000 * float(m["val/interp_error"]),
                    val_extrap_error_mm=1000 * float(m["val/extrap_error"]),
                )
            )
        )
    close_process_group()


# --------------------------------------------------------------------------- driver
def run_configuration(devices: int, args, out: Path) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    cmd = [
        sys.executable,
        os.path.abspath(__file__),
        "--_worker",
        "--_processes",
        str(devices),
        "--samples",
        str(args.samples),
        "--batch",
        str(args.batch),
        "--dof",
        str(args.dof),
        "--out",
        str(out),
    ]
    t0 = time.perf_counter()
    # a fresh process group, so a stuck DDP run can be killed whole (DDP ranks ignore SIGTERM mid-collective)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        log, _ = proc.communicate(timeout=args.timeout)
    except subprocess.TimeoutExpired as err:
        os.killpg(proc.pid, signal.SIGKILL)
        raise SystemExit(f"{devices}-process run exceeded {args.timeout} s: killed") from err
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{devices}-process run failed (exit {proc.returncode}):\n{log[-4000:]}")
    ranks = [json.loads((out / f"rank{r}.json").read_text()) for r in range(devices)]
    res = json.loads((out / "result.json").read_text())
    fit_s = ranks[0]["fit_s"]
    return dict(
        processes=devices,
        strategy="ddp" if devices > 1 else "single process",
        wall_s=wall,
        fit_s=fit_s,
        accumulate_s=max(r["accumulate_s"] for r in ranks),
        samples_per_s=args.samples / fit_s,
        **res,
        ranks=ranks,
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="10**5 samples (smoke run)")
    ap.add_argument(
        "--samples", type=int, default=None, help="number of training samples (default 10**7, --quick 10**5)"
    )
    ap.add_argument("--batch", type=int, default=20_000, help="samples per streamed batch")
    ap.add_argument("--dof", type=int, default=6)
    ap.add_argument("--devices", type=int, nargs="+", default=[1, 2], help="process counts to run (default 1 2)")
    ap.add_argument("--timeout", type=float, default=3600, help="seconds per configuration before it is killed")
    ap.add_argument("--json", type=Path, default=DEFAULT_JSON, help=f"results file (default {DEFAULT_JSON})")
    ap.add_argument("--_worker", dest="worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--_processes", dest="processes", type=int, default=1, help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.samples is None:
        args.samples = 10**5 if args.quick else 10**7
    if args.worker:
        worker(args)
        return 0

    import lightning
    import torch

    import kbm_torch

    env = dict(
        python=platform.python_version(),
        torch=torch.__version__,
        lightning=lightning.__version__,
        kbm_torch=kbm_torch.__version__,
        cpu=cpu_name(),
        cores=os.cpu_count(),
        samples=args.samples,
        batch_size=args.batch,
        dof=args.dof,
        quick=args.quick,
    )
    print(
        f"KBMBatchFit scale benchmark: {args.dof}-dof thesis arm, {args.samples:,} streamed samples, "
        f"batch {args.batch:,}, CPU ({env['cpu']}, {env['cores']} cores)"
    )
    print(f"  python {env['python']}, torch {env['torch']}, lightning {env['lightning']}")
    results = dict(environment=env, configurations=[])
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="kbm_scale_") as tmp:
        for devices in args.devices:
            print(f"running {devices} process(es) ...", flush=True)
            results["configurations"].append(run_configuration(devices, args, Path(tmp) / f"p{devices}"))
        cps = {d: torch.load(Path(tmp) / f"p{d}" / "control_points.pt") for d in args.devices}
    base = results["configurations"][0]
    for c in results["configurations"]:
        c["speedup_vs_1_process"] = base["fit_s"] / c["fit_s"] if base["processes"] == 1 else None

    header = (
        "processes",
        "wall [s]",
        "fit [s]",
        "accumulate [s]",
        "samples/s",
        "speedup",
        "threads/rank",
        "peak RSS/rank [MiB]",
        "val interp [mm]",
        "val extrap [mm]",
    )
    rows = [
        (
            str(c["processes"]),
            f"{c['wall_s']:.1f}",
            f"{c['fit_s']:.1f}",
            f"{c['accumulate_s']:.1f}",
            f"{c['samples_per_s']:,.0f}",
            "" if c["speedup_vs_1_process"] is None else f"{c['speedup_vs_1_process']:.2f}",
            ",".join(str(r["torch_num_threads"]) for r in c["ranks"]),
            ",".join(f"{r['vmhwm_mib']:.0f}" for r in c["ranks"]),
            f"{c['val_interp_error_mm']:.2f}",
            f"{c['val_extrap_error_mm']:.2f}",
        )
        for c in results["configurations"]
    ]
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    line = "  ".join(h.rjust(w) for h, w in zip(header, widths))
    print("\n" + line + "\n" + "-" * len(line))
    for r in rows:
        print("  ".join(v.rjust(w) for v, w in zip(r, widths)))
    for c in results["configurations"]:
        print(
            f"  {c['processes']} process(es): samples per rank {[r['samples_this_rank'] for r in c['ranks']]}, "
            f"fitted on {c['fitted_on']:,}"
        )

    if 1 in cps and len(cps) > 1:
        diffs = {d: float((cps[d] - cps[1]).abs().max()) for d in cps if d != 1}
        results["control_points_max_abs_diff_vs_1_process"] = diffs
        results["control_points_agree"] = all(v < AGREE_TOL for v in diffs.values())
        for d, v in diffs.items():
            print(
                f"control points, {d} vs 1 process: max |diff| = {v:.3e} "
                f"({'PASS' if v < AGREE_TOL else 'MISS'}, tolerance {AGREE_TOL:g})"
            )
    results["total_s"] = time.perf_counter() - t_start
    print(f"total {results['total_s']:.1f} s")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(results, indent=2) + "\n")
    print(f"results written to {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
