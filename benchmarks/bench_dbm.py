"""Dynamic Bézier Maps: solver accuracy, structure sizes, and which fits are feasible at dof 4..7.

Run from the repository root (needs the ``puma`` and ``robots`` extras: Pinocchio, roboticstoolbox,
example-robot-data)::

    python benchmarks/bench_dbm.py            # ~10-20 min on 2 cores
    python benchmarks/bench_dbm.py --quick    # dof 4 only, < 1 min
    python benchmarks/bench_dbm.py --big      # adds the dof-5 thesis DBM by QR (12,743 parameters)

A benchmark, not a test: nothing here raises on a missed target. Baselines are measured in the same
run on the same data. Each fit of section 3 runs in a fresh subprocess, whose resident-set growth
(``VmHWM`` after the fit minus ``VmRSS`` before it, the high-water mark reset first where Linux
allows it) is its peak memory. Results go to ``benchmarks/results/bench_dbm.{json,md}``.

Data: noiseless rigid-body torques of ``kbm_torch.robots.puma560(dof)`` (dof 4-6) and of the
Panda (dof 7) from Pinocchio, q within +-45 deg, qd within +-0.25 rad/s, qdd within +-1 rad/s^2 (the
thesis's ch. 6.2 ranges); errors are the maximum absolute torque error on fresh samples inside
those ranges ("in") and inside twice them ("2x"), relative to the largest torque.

1. Solver: the thesis's DBM (dof 4, 1,831 parameters, 3 P samples) solved by the normal equations
   (``NormalEquations``, Cholesky / eigh) and by the streamed QR the DBM uses (``StreamingQR``).
   Target: QR error at least 1000x smaller; its time ratio to the normal equations is printed.
2. Structures at dof 4: thesis DBM, ``structure="serial"``, ``LagrangianDBM``: parameters, the
   samples each was fitted on (3 P / dof equations per sample for the Lagrangian model), error.
   Target: all three exact (relative error < 1e-9 inside the ranges).
3. Feasibility: for each dof, structure and method, the size of the one big float64 matrix
   (``P x P`` factor or ``n x n`` kernel) and, where it fits the run's budget, the measured time,
   peak memory and error.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time

import torch

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _machine import cpu_name  # noqa: E402

RANGES = (math.pi / 4, 0.25, 1.0)


def robot(dof: int):
    if dof <= 6:
        from kbm_torch.robots import puma560

        return puma560(dof, dtype=torch.float64)
    from kbm_torch.robots import panda

    return panda(dtype=torch.float64)


def draw(n, dof, seed, scale=1.0):
    g = torch.Generator().manual_seed(seed)
    return [(torch.rand(n, dof, generator=g, dtype=torch.float64) * 2 - 1) * r * scale for r in RANGES]


def errors(model, rob, dof, seed=99):
    out = {}
    for name, scale in (("in", 1.0), ("2x", 2.0)):
        q, qd, qdd = draw(500, dof, seed, scale)
        tau = rob.inverse_dynamics(q, qd, qdd)
        out[name] = float((model.predict(q, qd, qdd) - tau).abs().max() / tau.abs().max())
    return out


def make_model(structure, dof):
    from kbm_torch import DBM, LagrangianDBM

    if structure == "lagrangian":
        return LagrangianDBM(dof, dtype=torch.float64)
    return DBM(dof, structure=structure, dtype=torch.float64)


def fit(model, q, qd, qdd, tau, method):
    if method == "qr":
        return model.fit(q, qd, qdd, tau)
    return model.fit(q, qd, qdd, tau, method=method, ridge=1e-10 if method == "kernel" else 0.0)


# --------------------------------------------------------------------------------------- sections
def section_solver():
    from kbm_torch import DBM
    from kbm_torch.solvers import NormalEquations, StreamingQR

    dof = 4
    rob = robot(dof)
    model = DBM(dof, dtype=torch.float64)
    p = model.n_parameters
    q, qd, qdd = draw(3 * p, dof, 0)
    tau = rob.inverse_dynamics(q, qd, qdd)
    from kbm_torch.models._dbm_regressors import regressor_rows

    group = model._groups[0]
    rows = regressor_rows(group, list(range(len(group.blocks))), q, qd, qdd, model.coulomb_width)
    out = {}
    for name, cls in (("normal_equations", NormalEquations), ("streaming_qr", StreamingQR)):
        t0 = time.perf_counter()
        stats = cls(p, dof)
        for s in range(0, rows.shape[0], p):
            stats.update(rows[s : s + p], tau[s : s + p])
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            w, info = stats.solve()
        seconds = time.perf_counter() - t0
        model._weights(0).copy_(w)
        model.fitted.fill_(True)
        out[name] = {"seconds": seconds, "solve": info.method, "rank": info.rank, **errors(model, rob, dof)}
        print(
            f"  {name:17s} {info.method:9s} rank {info.rank:5d}  {seconds:6.2f} s   "
            f"error in {out[name]['in']:.1e}  2x {out[name]['2x']:.1e}"
        )
    ratio = out["normal_equations"]["in"] / max(out["streaming_qr"]["in"], 1e-300)
    tratio = out["streaming_qr"]["seconds"] / out["normal_equations"]["seconds"]
    verdict = "ok" if ratio >= 1000 else "MISS"
    print(f"  error(NE) / error(QR) = {ratio:.1e} (target >= 1e3: {verdict});  time(QR) / time(NE) = {tratio:.2f}")
    out.update(error_ratio=ratio, time_ratio=tratio, verdict=verdict, n_samples=3 * p, n_parameters=p)
    return out


def section_structures():
    dof = 4
    rob = robot(dof)
    out = {}
    for structure in ("full", "serial", "lagrangian"):
        model = make_model(structure, dof)
        p = model.n_parameters
        n = 3 * p if structure != "lagrangian" else math.ceil(3 * p / dof)
        q, qd, qdd = draw(n, dof, 1)
        tau = rob.inverse_dynamics(q, qd, qdd)
        t0 = time.perf_counter()
        model.fit(q, qd, qdd, tau)
        seconds = time.perf_counter() - t0
        total = getattr(model, "n_parameters_total", p)
        err = errors(model, rob, dof)
        out[structure] = {
            "n_parameters": p,
            "n_parameters_all_torques": total,
            "n_samples": n,
            "seconds": seconds,
            **err,
        }
        print(
            f"  {structure:10s} P {p:5d} (all torques {total:5d})  samples {n:5d}  {seconds:6.2f} s  "
            f"error in {err['in']:.1e}  2x {err['2x']:.1e}"
        )
    out["verdict"] = "ok" if all(v["in"] < 1e-9 for v in out.values() if isinstance(v, dict)) else "MISS"
    print(f"  all exact inside the ranges: {out['verdict']}")
    return out


def child(case):
    """Run one fit (in a subprocess) and print its JSON record."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass

    def status(key):
        for line in open("/proc/self/status"):
            if line.startswith(key):
                return int(line.split()[1]) * 1024
        return 0

    dof, structure, method, n = case["dof"], case["structure"], case["method"], case["n"]
    rob = robot(dof)
    q, qd, qdd = draw(n, dof, 2)
    tau = rob.inverse_dynamics(q, qd, qdd)
    model = make_model(structure, dof)
    import warnings

    base = status("VmRSS")
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fit(model, q, qd, qdd, tau, method)
    seconds = time.perf_counter() - t0
    peak = status("VmHWM") - base
    print(json.dumps({"seconds": seconds, "peak_bytes": peak, **errors(model, rob, dof)}))


def section_feasibility(cases, budget):
    out = []
    for dof, structure, method, n in cases:
        model = make_model(structure, dof)
        p = model.n_parameters
        big = 8 * (p * p if method == "qr" else n * n)
        row = {
            "dof": dof,
            "structure": structure,
            "method": method,
            "n_parameters": p,
            "n_samples": n,
            "matrix_bytes": big,
        }
        if big > budget:
            row["status"] = f"skipped: needs {big / 2**30:.1f} GiB > budget {budget / 2**30:.0f} GiB"
        else:
            case = json.dumps({"dof": dof, "structure": structure, "method": method, "n": n})
            run = subprocess.run([sys.executable, __file__, "--child", case], capture_output=True, text=True, cwd=REPO)
            if run.returncode != 0:
                row["status"] = "failed: " + run.stderr.strip().splitlines()[-1][:200]
            else:
                row.update(json.loads(run.stdout.strip().splitlines()[-1]))
                row["status"] = "ran"
        out.append(row)
        extra = (
            (
                f"{row['seconds']:7.1f} s  peak {row['peak_bytes'] / 2**30:5.2f} GiB  error in {row['in']:.1e}"
                f"  2x {row['2x']:.1e}"
            )
            if row["status"] == "ran"
            else row["status"]
        )
        print(f"  dof {dof} {structure:10s} {method:6s} P {p:7d} n {n:6d} matrix {big / 2**30:6.2f} GiB  {extra}")
    return out


def feasibility_cases(quick: bool, big: bool):
    if quick:
        return [(4, "full", "qr", 3 * 1831), (4, "full", "kernel", 2000), (4, "lagrangian", "qr", 310)]
    cases = [
        (4, "full", "qr", 3 * 1831),
        (4, "serial", "qr", 3 * 1070),
        (4, "lagrangian", "qr", 310),
        (5, "serial", "qr", 2 * 6710),
        (5, "lagrangian", "qr", 2 * 2013 // 5 * 3),
        (5, "full", "kernel", 8000),
        (6, "full", "kernel", 8000),
        (6, "serial", "kernel", 8000),
        (6, "lagrangian", "qr", 9947 * 2 // 6),
        (7, "full", "kernel", 6000),
        (7, "serial", "kernel", 6000),
        (7, "full", "qr", 6000),
        (7, "lagrangian", "qr", 49374 * 2 // 7),
    ]
    if big:
        cases.insert(3, (5, "full", "qr", 2 * 12743))
    return cases


def write_markdown(path, record):
    lines = [
        "# Dynamic Bézier Maps: solver, structures, feasibility",
        "",
        f"`python benchmarks/bench_dbm.py{' --quick' if record['quick'] else ''}` on {record['cpu']}, "
        f"torch {record['torch']}, {record['threads']} threads, {record['date']}.",
        "",
        "## Solver (thesis DBM, PUMA-560 dof 4, 3 P samples)",
        "",
        "| solver | solve | seconds | max rel. error in | 2x |",
        "|---|---|---|---|---|",
    ]
    for name in ("normal_equations", "streaming_qr"):
        r = record["solver"][name]
        lines.append(f"| {name} | {r['solve']} | {r['seconds']:.2f} | {r['in']:.1e} | {r['2x']:.1e} |")
    lines += [
        "",
        f"error ratio NE / QR = {record['solver']['error_ratio']:.1e} ({record['solver']['verdict']}); "
        f"time ratio QR / NE = {record['solver']['time_ratio']:.2f}",
        "",
        "## Structures (dof 4)",
        "",
        "| structure | parameters | all torques | samples | seconds | error in | 2x |",
        "|---|---|---|---|---|---|---|",
    ]
    for name in ("full", "serial", "lagrangian"):
        r = record["structures"][name]
        lines.append(
            f"| {name} | {r['n_parameters']} | {r['n_parameters_all_torques']} | {r['n_samples']} | "
            f"{r['seconds']:.2f} | {r['in']:.1e} | {r['2x']:.1e} |"
        )
    lines += [
        "",
        "## Feasibility",
        "",
        f"Budget for the one big matrix: {record['budget'] / 2**30:.0f} GiB.",
        "",
        "| dof | structure | method | parameters | samples | matrix GiB | seconds | peak GiB | error in | 2x |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in record["feasibility"]:
        if r["status"] == "ran":
            tail = f"{r['seconds']:.1f} | {r['peak_bytes'] / 2**30:.2f} | {r['in']:.1e} | {r['2x']:.1e}"
        else:
            tail = f"{r['status']} | | | "
        lines.append(
            f"| {r['dof']} | {r['structure']} | {r['method']} | {r['n_parameters']} | {r['n_samples']} | "
            f"{r['matrix_bytes'] / 2**30:.2f} | {tail} |"
        )
    open(path, "w").write("\n".join(lines) + "\n")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--big", action="store_true", help="also the dof-5 thesis DBM by QR (slow)")
    ap.add_argument("--budget-gib", type=float, default=12.0, help="largest matrix a fit may build")
    ap.add_argument("--json", default=os.path.join(REPO, "benchmarks", "results", "bench_dbm.json"))
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        return child(json.loads(args.child))
    print(f"bench_dbm on {cpu_name()}, torch {torch.__version__}, {torch.get_num_threads()} threads")
    record = {
        "quick": args.quick,
        "cpu": cpu_name(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "date": time.strftime("%Y-%m-%d"),
        "budget": int(args.budget_gib * 2**30),
    }
    print("1. solver: normal equations vs streamed QR")
    record["solver"] = section_solver()
    print("2. structures at dof 4")
    record["structures"] = section_structures()
    print("3. feasibility")
    record["feasibility"] = section_feasibility(feasibility_cases(args.quick, args.big), record["budget"])
    if not args.quick or args.json != ap.get_default("json"):
        path = args.json if not args.quick else args.json
        os.makedirs(os.path.dirname(path), exist_ok=True)
        json.dump(record, open(path, "w"), indent=1)
        write_markdown(os.path.splitext(path)[0] + ".md", record)
        print(f"wrote {path} and .md")


if __name__ == "__main__":
    main()
