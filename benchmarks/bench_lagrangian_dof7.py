"""LagrangianDBM at dof 7 on the real 7-dof sets (SARCOS, KUKA LWR, Baxter), through the matrix-free CG fit.

The dof-7 Lagrangian model has 49,374 parameters (+ 14 friction): its streamed QR needs ~117 GB, so
:mod:`bench_real_dynamics` runs it on UR10 (6 dof) only. ``LagrangianDBM.fit(solver="cg")`` (issue 17)
fits it in a few hundred MB. This script scores it on the same held-out rows as
``bench_real_dynamics.py``: its split (:func:`kbm_torch.datasets.contiguous_split`: 5 contiguous
test blocks of 20 % with a gap for SARCOS, 2 held-out trajectories for KUKA and Baxter; the validation
part carved out of the training rows the same way, seed 0 / 1), its row caps (``test_max``,
``val_max``, ``gap`` of its full :func:`settings`) and its raw-input scaler for the Lagrangian model
(``RawScaler``: raw ``q, qd, qdd``, raw torques, ``torque_scale`` = the training std per joint), all
imported read-only from ``bench_real_dynamics.py`` when that imports (else the same values here).

Model: ``LagrangianDBM(7, friction=True)``; each ridge of ``--ridges`` is fitted on the same
``--n-train`` random training rows, from the largest ridge down, each CG solve warm-started from the
previous solution (``fit(warm_start=True)``), and the one with the best validation mean nMSE is kept
(nothing is chosen on the test rows); a fit's time is its own solve on that path. CG: ``tol`` ``--tol`` (statistical errors dwarf it), ``max_iter``
``--max-iter``; the status and iterations of every fit are recorded. Each set runs in its own
subprocess, whose peak resident memory (``VmHWM``: loading, fits and predictions) is reported.

    python benchmarks/bench_lagrangian_dof7.py [--sets sarcos kuka baxter] [--n-train 2000] [--out PREFIX]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import time
import warnings

import torch

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _machine import cpu_name, git  # noqa: E402

from kbm_torch import LagrangianDBM  # noqa: E402
from kbm_torch.datasets import LOADERS, contiguous_split, nmse  # noqa: E402

F64 = torch.float64
DEFAULT_ROOT = HERE.parents[1] / "shared" / "data" / "external"
SETS = ("sarcos", "kuka", "baxter")

import bench_real_dynamics as _real  # noqa: E402  (the held-out protocol of bench_real_dynamics.py, read-only)

_CFG = _real.settings(False)
PROTOCOL = dict(source="bench_real_dynamics", gap=_CFG["gap"], test_max=_CFG["test_max"], val_max=_CFG["val_max"])
_cap, _subset, RawScaler = _real._cap, _real._subset, _real.RawScaler


def split(d, seed: int = 0):
    """``(train, validation, test)`` rows exactly as ``bench_real_dynamics.run_set`` makes them."""
    gen = torch.Generator().manual_seed(seed)
    train, test = contiguous_split(d, test_fraction=0.2, n_blocks=5, gap=PROTOCOL["gap"], seed=seed)
    train, val = contiguous_split(d, test_fraction=0.2, n_blocks=1, gap=PROTOCOL["gap"], seed=seed + 1, rows=train)
    return train, val, _cap(test, PROTOCOL["test_max"], gen)


def peak_bytes() -> int:
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM"):
            return int(line.split()[1]) * 1024
    return -1


def run_set(name: str, root: str, args) -> dict:
    d = LOADERS[name](root)
    train, val, test = split(d, args.seed)
    gen = torch.Generator().manual_seed(args.seed + 17)
    sc = RawScaler(d, train)
    rows = _subset(train, args.n_train, gen)
    val_rows = _cap(val, PROTOCOL["val_max"], gen)
    q, qd, qdd = (x.to(F64) for x in sc.inputs(d, rows))
    tau = sc.target(d, rows).to(F64)
    scale = sc.t_std.to(F64)
    fits, best = [], None
    model = LagrangianDBM(d.dof, friction=True, dtype=F64)
    for ridge in sorted(args.ridges, reverse=True):  # a ridge path: each fit starts from the previous one
        t0 = time.perf_counter()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            model.fit(
                q,
                qd,
                qdd,
                tau,
                ridge=ridge,
                torque_scale=scale,
                solver="cg",
                tol=args.tol,
                max_iter=args.max_iter,
                warm_start=True,
            )
        fit_s = time.perf_counter() - t0
        info = model.fit_info_.parts[0].solve
        t0 = time.perf_counter()
        pred = sc.back(model.predict(*(x.to(F64) for x in sc.inputs(d, val_rows))))
        val_s = time.perf_counter() - t0
        score = float(nmse(pred, d.tau[val_rows].to(F64)).mean())
        rec = dict(
            ridge=ridge,
            validation_mean_nmse=score,
            fit_seconds=fit_s,
            validation_predict_seconds=val_s,
            iterations=info.iterations,
            relative_residual=info.relative_residual,
            status=info.status.value,
            warnings=[str(w.message)[:200] for w in caught],
        )
        print(
            f"  {name} ridge {ridge:g}: validation mean nMSE {score:.4f}, fit {fit_s:.1f} s, "
            f"{info.iterations} iterations ({info.status.value}, residual {info.relative_residual:.1e})",
            flush=True,
        )
        fits.append(rec)
        if best is None or score < best[0]:
            best = (score, ridge, model.weights.detach().clone(), rec)
    _, ridge, weights, rec = best
    with torch.no_grad():
        model.weights.copy_(weights)
    t0 = time.perf_counter()
    pred = sc.back(model.predict(*(x.to(F64) for x in sc.inputs(d, test))))
    pred_s = time.perf_counter() - t0
    e = nmse(pred, d.tau[test].to(F64))
    mean_ref = nmse(sc.t_mean.to(F64).expand(test.numel(), -1), d.tau[test].to(F64))
    return dict(
        set=name,
        dof=d.dof,
        n_rows=d.n,
        n_train_part=int(train.numel()),
        n_validation=int(val.numel()),
        n_validation_scored=int(val_rows.numel()),
        n_test=int(test.numel()),
        n_train=int(rows.numel()),
        n_parameters=model.n_parameters,
        ridge=ridge,
        nmse=e.tolist(),
        mean_nmse=float(e.mean()),
        training_mean_mean_nmse=float(mean_ref.mean()),
        fit_seconds=rec["fit_seconds"],
        iterations=rec["iterations"],
        status=rec["status"],
        predict_seconds=pred_s,
        ridge_fits=fits,
        peak_rss_bytes=peak_bytes(),
    )


def reference_rows(name: str) -> dict:
    """Mean nMSE of every model of ``benchmarks/results/real_dynamics.json`` on this set (same test rows), if present."""
    path = HERE / "results" / "real_dynamics.json"
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    for s in record.get("sets", []):
        if s.get("set") == name:
            return {r["model"]: r["mean_nmse"] for r in s.get("results", [])}
    return {}


def markdown(record: dict) -> str:
    a = record["args"]
    lines = [
        "# LagrangianDBM at dof 7 on the real 7-dof sets (matrix-free CG fit)",
        "",
        f"Generated by `python benchmarks/bench_lagrangian_dof7.py` (commit {record['git_commit']}, {record['cpu']}, "
        f"OMP_NUM_THREADS={record['threads']}, total {record['total_seconds']:.0f} s, shared machine).",
        "Held-out rows: those of `bench_real_dynamics.py` (split, gap, caps and raw-input scaler from "
        f'{record["protocol"]["source"]}). Model `LagrangianDBM(7, friction=True)` fitted with `solver="cg"` '
        f"(tol {a['tol']:g}, max_iter {a['max_iter']}) on {a['n_train']} random training rows, torque_scale = training "
        f"std per joint; ridge path {sorted(a['ridges'], reverse=True)} (each CG solve warm-started from the previous), "
        f"the ridge by validation mean nMSE (at most {record['protocol']['val_max']} "
        "validation rows). nMSE = MSE / test variance. Peak RSS: the VmHWM of the set's own process (loading, all "
        "ridge fits and predictions).",
        "",
        "| set | train rows | parameters | ridge | mean nMSE | training mean nMSE | CG iterations | status | fit [s] | predict [s] | peak RSS [GiB] |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for s in record["sets"]:
        lines.append(
            f"| {s['set']} | {s['n_train']} | {s['n_parameters']} | {s['ridge']:g} | {s['mean_nmse']:.4f} | "
            f"{s['training_mean_mean_nmse']:.4f} | {s['iterations']} | {s['status']} | {s['fit_seconds']:.1f} | "
            f"{s['predict_seconds']:.1f} | {s['peak_rss_bytes'] / 2**30:.2f} |"
        )
    lines.append("")
    for s in record["sets"]:
        lines += [f"## {s['set']}", "", "per joint nMSE: " + ", ".join(f"{v:.4f}" for v in s["nmse"]), ""]
        lines.append(
            "ridge candidates (validation mean nMSE, fit s, iterations, status): "
            + "; ".join(
                f"{f['ridge']:g}: {f['validation_mean_nmse']:.4f}, {f['fit_seconds']:.1f} s, {f['iterations']}, {f['status']}"
                for f in s["ridge_fits"]
            )
        )
        ref = s.get("reference_rows") or {}
        if ref:
            lines += [
                "",
                "for reference, `benchmarks/results/real_dynamics.json` on the same test rows: "
                + "; ".join(f"{k} {v:.4f}" for k, v in ref.items()),
            ]
        lines.append("")
    return "\n".join(lines)


def main(argv=None) -> dict | None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sets", nargs="+", default=list(SETS), choices=SETS)
    p.add_argument("--root", default=str(DEFAULT_ROOT))
    p.add_argument("--n-train", type=int, default=2000)
    p.add_argument("--ridges", type=float, nargs="+", default=[1e-4, 1e-3, 1e-2, 1e-1, 1.0])
    p.add_argument("--tol", type=float, default=1e-4)
    p.add_argument("--max-iter", type=int, default=300)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=str(HERE / "results" / "lagrangian_dof7"))
    p.add_argument("--one", help=argparse.SUPPRESS)  # internal: run one set, print its JSON record
    args = p.parse_args(argv)
    torch.manual_seed(args.seed)
    if args.one:
        print("RECORD " + json.dumps(run_set(args.one, args.root, args)), flush=True)
        return None
    t0 = time.perf_counter()
    sets = []
    for name in args.sets:
        cmd = [sys.executable, __file__, "--one", name, "--root", args.root, "--n-train", str(args.n_train),
               "--tol", str(args.tol), "--max-iter", str(args.max_iter), "--seed", str(args.seed),
               "--ridges", *map(str, args.ridges)]  # fmt: skip
        print(f"{name}: ...", flush=True)
        proc = subprocess.run(cmd, stdout=subprocess.PIPE, text=True, check=True)
        lines = proc.stdout.splitlines()
        print("\n".join(line for line in lines if not line.startswith("RECORD ")), flush=True)
        rec = json.loads(next(line for line in lines if line.startswith("RECORD "))[7:])
        rec["reference_rows"] = reference_rows(name)
        print(
            f"{name}: mean nMSE {rec['mean_nmse']:.4f} (ridge {rec['ridge']:g}, fit {rec['fit_seconds']:.1f} s, "
            f"peak RSS {rec['peak_rss_bytes'] / 2**30:.2f} GiB)",
            flush=True,
        )
        sets.append(rec)
    record = dict(
        git_commit=git("rev-parse", "HEAD"),
        cpu=cpu_name(),
        threads=os.environ.get("OMP_NUM_THREADS", "unset"),
        total_seconds=time.perf_counter() - t0,
        protocol=PROTOCOL,
        args=dict(n_train=args.n_train, ridges=args.ridges, tol=args.tol, max_iter=args.max_iter, seed=args.seed),
        sets=sets,
    )
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(record, indent=1))
    out.with_suffix(".md").write_text(markdown(record))
    print(markdown(record))
    return record


if __name__ == "__main__":
    main()
