"""Core performance benchmark of kbm_torch (CPU): predict, fit, NLMS update, fit memory.

Run from the repository root::

    python benchmarks/bench_core.py                   # full run, dof 4..7, ~1-3 min on 2 cores
    python benchmarks/bench_core.py --quick           # small sizes and repeats, < 30 s
    python benchmarks/bench_core.py --dofs 6 7 --dtype float32 --json /tmp/bench.json

This is a benchmark script, not a test: a missed target is printed as ``MISS`` and never raises.
Every baseline is measured in the same run, on the same machine and the same data, as the number
it is compared with. Timings are medians over repeats after a warm-up call, taken with
``time.perf_counter``; ``torch.set_num_threads`` is left at its default (printed in the header).
All numbers are written to a JSON file (default ``benchmarks/results/bench_core.json``).

Sections (``P = 3**dof`` control points, robot ``kbm_torch.robots.thesis_arm(dof)``):

1. Predict throughput (issue 17, item 2), float64 and float32, dof 6-7 (the ``--dofs`` >= 6). The
   same N joint configurations go through ``KBM.predict`` (a model fitted exactly to the arm's
   position, ``init_from(arm.position)``), through ``arm.chain.forward_kinematics(theta).get_matrix()``
   (pytorch-kinematics itself) and through one ``2048 x 2048`` GEMM of the same dtype, the machine's
   GEMM rate measured in the same run (the four take turns). The KBM's rate counts the multiply-adds
   of its contraction, ``2 * 3**dof * out`` per sample. Targets: KBM rate >= 30 % of the GEMM rate,
   time(pk) / time(kbm) >= 10. 1b: latency of batches of 1, 4 and 16 configurations (the IK loop's
   regime) against one elementwise op on the same batch (the dispatch floor) and pk (information).
2. Fit time vs the B^T B floor. ``KBM(dof, 3).fit(theta, x)`` on m = 3 P samples, the whole call
   (validation, feature map, chunked accumulation of the normal equations, Cholesky, conversion to
   control points), against ONE product ``B.T @ B`` of a dense float64 (m, P) basis matrix built
   beforehand: the unavoidable cost of forming the Gram matrix. The fit accumulates in float64
   whatever the model's dtype, so the floor is float64 too. Target: ratio <= 1.5 from dof 4 up
   (issue 17, item 3). A breakdown of the
   fit (feature map / accumulation / solve) is printed for information. Since the exact fit (issue 18:
   refinement passes with residuals in bounded coordinates, ``kbm_torch.solvers.tensor_lstsq.refined_lstsq``) the same loop also
   times the plain normal-equation route it replaced (feature map, ``fit_statistics(solver="normal")``,
   ``fit_from_statistics``). Target: fit / normal route <= 1.5.
3. NLMS single-sample latency. ``model.partial_fit(theta_i, x_i, lr=0.5)`` with ``theta_i`` of shape
   ``(dof,)``, each call timed on its own: median and 99th percentile in microseconds. Target (for
   7 dof in the foundation issue; printed for every dof): median < 1 ms. Also the per-sample cost
   when a batch of samples goes through one ``partial_fit`` call (information).
4. Peak memory of a chunked fit. torch CPU tensors are invisible to ``tracemalloc``, so each fit runs
   in a fresh subprocess and the growth of its resident set is measured: the high-water mark after
   the fit minus the resident set just before it. The high-water mark is ``VmHWM`` from
   ``/proc/self/status``; ``resource.getrusage(RUSAGE_SELF).ru_maxrss`` is only the fallback (on
   Linux a spawned child's ``ru_maxrss`` starts at the RSS of the process that forked it, here the
   benchmark itself, which would hide the fit). Where Linux allows it the high-water mark is first
   reset to the current resident set (``/proc/self/clear_refs``), so data preparation cannot mask
   the fit's peak. It is compared with
   the size of the materialised basis (m P 8 bytes), of the Gram matrix (P^2 8 bytes) and of one
   basis chunk (``kbm_torch.models.kbm.CHUNK_ELEMENTS`` elements at most). Each dof is fitted on
   m = 3 P and on two larger m of several chunks each (2 and 6 chunks; ``--quick``: 1 and 3).
   Target: between the two multi-chunk sizes the peak grows by less than half of what the full
   basis grows (chunking bounds it; an unchunked fit would grow ~1:1). The 3P row is information
   (for dof <= 6 its basis fits in one chunk and is materialised whole).
5. Online learning at control rates (issue 17, item 1): ``benchmarks/bench_online.py`` (its
   docstring lists the learners, targets and floors): lean NLMS (<= 30 us eager, <= 15 us compiled
   at dof 7), RLS (<= 1.3x one rank-one update of the covariances), the concurrent update of a
   ``ComposedKBM(8, (4, 4))`` (<= 200 us) and ``run_stream`` at 1 kHz.
6. Bayesian fit with evidence at dof 7 (issue 17, item 4; not with ``--quick`` or ``--no-bayes``):
   ``KBM(7, 3).fit(method="bayes")`` on 2 P samples against its floor in the same run, one ``B^T B``
   plus one ``P x P`` Cholesky (``bench_bayes.dof7_evidence``). Target: <= 20 s on 2 cores. The
   LagrangianDBM at dof 7 (item 5) is measured by ``benchmarks/bench_lagrangian_dof7.py`` and the
   slow test ``tests/models/test_lagrangian_iterative.py`` (minutes: not part of this script).
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import bench_bayes  # noqa: E402  (benchmarks/ is on sys.path when run as a script)
import bench_online  # noqa: E402
import torch
from _machine import cpu_name  # noqa: E402

import kbm_torch
from kbm_torch import KBM, basis
from kbm_torch.data import sample_intra
from kbm_torch.models import kbm as kbm_module
from kbm_torch.robots import thesis_arm

REPO = Path(__file__).resolve().parents[1]
DEFAULT_JSON = REPO / "benchmarks" / "results" / "bench_core.json"
MIB = 2**20

# Targets (foundation issue).
PREDICT_GEMM_FRACTION = 0.30  # KBM.predict GFLOP/s >= 30 % of the machine's GEMM rate (issue 17)
PREDICT_PK_SPEEDUP = 10.0  # time(pytorch-kinematics FK) / time(KBM.predict) >= 10 (issue 17)
FIT_RATIO_TARGET = 1.5  # time(fit) / time(B^T B) <= 1.5 from dof 4 up (issue 17)
EXACT_FIT_RATIO_TARGET = 1.5  # time(exact fit) / time(normal-equation route) <= 1.5 (issue 18)
NLMS_TARGET_US = 1000.0  # single-sample update, median < 1 ms ("well under" for 7 dof)
MEMORY_GROWTH_TARGET = 0.5  # d(peak) / d(full basis) between small and large m


# --------------------------------------------------------------------------- helpers
def median(xs):
    return statistics.median(xs)


def percentile(xs, q):
    s = sorted(xs)
    return s[min(len(s) - 1, max(0, math.ceil(q / 100 * len(s)) - 1))]


def time_call(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def time_interleaved(fns: dict, repeats: int, warmup: int = 1, spread: dict | None = None) -> dict:
    """Median seconds per callable; the callables take turns so that drifts hit all alike.

    ``spread``, if given, receives ``{name: {"min": s, "max": s}}`` for the JSON.
    """
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    times = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            times[k].append(time_call(fn))
    if spread is not None:
        spread.update({k: {"min": min(v), "max": max(v)} for k, v in times.items()})
    return {k: median(v) for k, v in times.items()}


def status(ok: bool) -> str:
    return "PASS" if ok else "MISS"


def table(title: str, target: str, header: list[str], rows: list[list]) -> None:
    cells = [[str(c) for c in r] for r in rows]
    widths = [max(len(h), *(len(r[i]) for r in cells)) if cells else len(h) for i, h in enumerate(header)]
    line = "  ".join(h.rjust(w) for h, w in zip(header, widths))
    print(f"\n== {title}")
    print(f"   target: {target}")
    print(line)
    print("-" * len(line))
    for r in cells:
        print("  ".join(c.rjust(w) for c, w in zip(r, widths)))


def git_state() -> dict:
    def run(*args):
        try:
            return subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True, timeout=10).stdout.strip()
        except Exception:  # noqa: BLE001 - informational only
            return ""

    dirty = run("status", "--porcelain", "--", "kbm_torch")
    return {
        "commit": run("rev-parse", "--short", "HEAD"),
        "package_dirty": bool(dirty),
        "dirty_files": dirty.splitlines(),
    }


def position_in_chunks(arm, theta: torch.Tensor, rows: int = 8192) -> torch.Tensor:
    return torch.cat([arm.position(theta[i : i + rows]) for i in range(0, theta.shape[0], rows)])


def chunk_rows(dof: int) -> int:
    return max(1, kbm_module.CHUNK_ELEMENTS // 3**dof)


# --------------------------------------------------------------------------- 1. predict
def bench_predict(dofs, dtypes, n, repeats, small_batches=(1, 4, 16)):
    rows, small_rows, out = [], [], []
    for dtype in dtypes:
        name = str(dtype).replace("torch.", "")
        for dof in dofs:
            arm = thesis_arm(dof, dtype=dtype)
            gen = torch.Generator().manual_seed(100 + dof)
            theta = sample_intra(n, dof, math.pi, generator=gen, dtype=dtype)
            model = KBM(dof, 3, dtype=dtype).init_from(arm.position)
            chain = arm.chain.to(dtype=dtype)
            ref = arm.position(theta)
            err_kbm = float((model.predict(theta) - ref).abs().max())
            err_pk = float((chain.forward_kinematics(theta).get_matrix()[:, :3, 3] - ref).abs().max())
            a = torch.randn(2048, 2048, dtype=dtype)
            spread = {}
            t = time_interleaved(
                {
                    "kbm": lambda: model.predict(theta),
                    "pk": lambda: chain.forward_kinematics(theta).get_matrix(),
                    "own": lambda: arm.position(theta),
                    "gemm": lambda: a @ a,
                },
                repeats,
                spread=spread,
            )
            flops = 2 * 3**dof * 3 * n  # the contraction's multiply-adds (the GEMM of contract)
            kbm_gf, gemm_gf = flops / t["kbm"] / 1e9, 2 * 2048**3 / t["gemm"] / 1e9
            frac, speed_pk = kbm_gf / gemm_gf, t["pk"] / t["kbm"]
            ok_frac, ok_pk = frac >= PREDICT_GEMM_FRACTION, speed_pk >= PREDICT_PK_SPEEDUP
            out.append(
                dict(
                    dtype=name,
                    dof=dof,
                    n=n,
                    repeats=repeats,
                    kbm_s=t["kbm"],
                    pk_s=t["pk"],
                    own_fk_s=t["own"],
                    gemm_2048_s=t["gemm"],
                    kbm_gflops=kbm_gf,
                    gemm_gflops=gemm_gf,
                    fraction_of_gemm=frac,
                    speedup_vs_pk=speed_pk,
                    speedup_vs_own_fk=t["own"] / t["kbm"],
                    kbm_samples_per_s=n / t["kbm"],
                    max_abs_err_kbm_vs_own_fk_m=err_kbm,
                    max_abs_err_pk_vs_own_fk_m=err_pk,
                    spread_s=spread,
                    target=f"fraction_of_gemm >= {PREDICT_GEMM_FRACTION}, speedup_vs_pk >= {PREDICT_PK_SPEEDUP}",
                    status_gemm=status(ok_frac),
                    status_pk=status(ok_pk),
                )
            )
            rows.append(
                [
                    name,
                    dof,
                    n,
                    f"{t['kbm'] * 1e3:.2f}",
                    f"{kbm_gf:.1f}",
                    f"{gemm_gf:.1f}",
                    f"{frac:.3f}",
                    status(ok_frac),
                    f"{t['pk'] * 1e3:.2f}",
                    f"{speed_pk:.1f}",
                    status(ok_pk),
                    f"{t['own'] / t['kbm']:.1f}",
                    f"{err_kbm:.1e}",
                ]
            )
            for b in small_batches:
                tb = theta[:b]
                lat = time_interleaved(
                    {
                        "kbm": lambda tb=tb: model.predict(tb),
                        "pk": lambda tb=tb: chain.forward_kinematics(tb).get_matrix(),
                        "own": lambda tb=tb: arm.position(tb),
                        "op": lambda tb=tb: tb + tb,
                    },
                    max(50, repeats * 10),
                )
                out[-1].setdefault("small_batch", []).append(
                    dict(
                        batch=b,
                        kbm_us=lat["kbm"] * 1e6,
                        pk_us=lat["pk"] * 1e6,
                        own_fk_us=lat["own"] * 1e6,
                        one_op_us=lat["op"] * 1e6,
                    )
                )
                small_rows.append(
                    [
                        name,
                        dof,
                        b,
                        f"{lat['kbm'] * 1e6:.1f}",
                        f"{lat['op'] * 1e6:.2f}",
                        f"{lat['kbm'] / lat['op']:.0f}",
                        f"{lat['pk'] * 1e6:.1f}",
                        f"{lat['pk'] / lat['kbm']:.1f}",
                        f"{lat['own'] * 1e6:.1f}",
                    ]
                )
    table(
        "1. predict throughput: KBM.predict vs the machine's GEMM rate and pytorch-kinematics FK (same arm, same theta)",
        f"KBM GFLOP/s (2 * 3**dof * 3 per sample) / GEMM GFLOP/s (2048 x 2048, same run) >= {PREDICT_GEMM_FRACTION:g}; "
        f"time(pk) / time(kbm) >= {PREDICT_PK_SPEEDUP:g}",
        [
            "dtype",
            "dof",
            "N",
            "kbm ms",
            "kbm GF/s",
            "GEMM GF/s",
            "fraction",
            "status",
            "pk ms",
            "pk/kbm",
            "status",
            "own/kbm",
            "|err| m",
        ],
        rows,
    )
    table(
        "1b. small-batch latency (the IK loop's regime): KBM.predict vs one elementwise op on the batch and pk FK",
        "information (minimised: batches up to kbm_torch.models.kbm.SMALL_BATCH_ROWS take basis.contract_small)",
        ["dtype", "dof", "batch", "kbm us", "one op us", "kbm/op", "pk us", "pk/kbm", "own us"],
        small_rows,
    )
    return out


# --------------------------------------------------------------------------- 2. fit
def bench_fit(dofs, dtype, repeats_for):
    rows, out = [], []
    for dof in dofs:
        p = 3**dof
        m = 3 * p
        reps = repeats_for(dof)
        arm = thesis_arm(dof, dtype=dtype)
        gen = torch.Generator().manual_seed(200 + dof)
        theta = sample_intra(m, dof, 1.0, generator=gen, dtype=dtype)
        x = arm.position(theta)
        probe = KBM(dof, 3, dtype=dtype)
        # The floor: one Gram product of a dense float64 basis of the same shape, built beforehand.
        b = basis.tensor_product_rows(basis.joint_basis(theta.double(), probe.feature_map)).contiguous()
        assert b.shape == (m, p) and b.dtype == torch.float64
        # fit() recomputes everything (feature map, statistics, solve) and keeps no state from an
        # earlier call, so one model is refitted; building a KBM is timed apart (information).
        model = KBM(dof, 3, dtype=dtype)
        spread = {}
        old = KBM(dof, 3, dtype=dtype)

        def normal_route():  # the route before the exact fit: feature map, normal equations, Cholesky
            old.set_feature_map(theta)
            old.fit_from_statistics(old.fit_statistics(theta, x, solver="normal"))

        t = time_interleaved(
            {"fit": lambda: model.fit(theta, x), "floor": lambda: b.T @ b, "normal": normal_route}, reps, spread=spread
        )
        t_new = median([time_call(lambda: KBM(dof, 3, dtype=dtype)) for _ in range(max(5, reps))])
        # Breakdown of the same fit, for information.
        parts = {"feature_map": [], "statistics": [], "solve": []}
        for _ in range(max(1, reps // 2)):
            mdl = KBM(dof, 3, dtype=dtype)
            parts["feature_map"].append(time_call(lambda: mdl.set_feature_map(theta)))
            holder = {}
            parts["statistics"].append(time_call(lambda: holder.setdefault("s", mdl.fit_statistics(theta, x))))
            parts["solve"].append(time_call(lambda: mdl.fit_from_statistics(holder["s"])))
        parts = {k: median(v) for k, v in parts.items()}
        method = model.fit_info_.method
        ratio = t["fit"] / t["floor"]
        ok = ratio <= FIT_RATIO_TARGET
        exact_ratio = t["fit"] / t["normal"]
        exact_ok = exact_ratio <= EXACT_FIT_RATIO_TARGET
        gflops = 2 * m * p * p / t["floor"] / 1e9
        out.append(
            dict(
                dof=dof,
                m=m,
                n_parameters=p,
                repeats=reps,
                fit_s=t["fit"],
                floor_btb_s=t["floor"],
                ratio=ratio,
                floor_gflops=gflops,
                breakdown_s=parts,
                construct_kbm_s=t_new,
                spread_s=spread,
                solve_method=method,
                rms_residual_m=model.fit_info_.rms_residual.tolist(),
                target=f"ratio <= {FIT_RATIO_TARGET}",
                status=status(ok),
                normal_route_s=t["normal"],
                exact_over_normal=exact_ratio,
                exact_target=f"fit / normal route <= {EXACT_FIT_RATIO_TARGET}",
                exact_status=status(exact_ok),
            )
        )
        rows.append(
            [
                dof,
                m,
                p,
                f"{t['fit'] * 1e3:.2f}",
                f"{t['floor'] * 1e3:.2f}",
                f"{ratio:.2f}",
                f"{parts['feature_map'] * 1e3:.2f}",
                f"{parts['statistics'] * 1e3:.2f}",
                f"{parts['solve'] * 1e3:.2f}",
                f"{t_new * 1e6:.0f}",
                f"{gflops:.0f}",
                method,
                status(ok),
                f"{t['normal'] * 1e3:.2f}",
                f"{exact_ratio:.2f}",
                status(exact_ok),
            ]
        )
    table(
        "2. fit time: KBM(dof, 3).fit(theta, x) on m = 3 * 3**dof samples vs ONE float64 B.T @ B (m, 3**dof)",
        f"fit / B^T B <= {FIT_RATIO_TARGET:g}   (information: breakdown of fit() into feature map / accumulation / "
        "solve, time to build a KBM, GEMM rate of the floor); exact fit (refinement) / the plain normal-equation "
        f"route timed in the same loop <= {EXACT_FIT_RATIO_TARGET:g}",
        [
            "dof",
            "m",
            "P",
            "fit ms",
            "BtB ms",
            "ratio",
            "fmap ms",
            "accum ms",
            "solve ms",
            "KBM() us",
            "BtB GF/s",
            "solver",
            "status",
            "normal ms",
            "fit/normal",
            "status",
        ],
        rows,
    )
    return out


# --------------------------------------------------------------------------- 3. NLMS
def bench_nlms(dofs, dtype, calls, batch, batch_repeats):
    rows, out = [], []
    for dof in dofs:
        arm = thesis_arm(dof, dtype=dtype)
        gen = torch.Generator().manual_seed(300 + dof)
        theta = sample_intra(max(calls, batch) + 20, dof, 1.0, generator=gen, dtype=dtype)
        x = arm.position(theta)
        model = KBM(dof, 3, dtype=dtype).init_from(arm.position)
        for i in range(20):  # warm-up
            model.partial_fit(theta[i], x[i], lr=0.5)
        single = [time_call(lambda i=i: model.partial_fit(theta[20 + i], x[20 + i], lr=0.5)) for i in range(calls)]
        med_us, p99_us = median(single) * 1e6, percentile(single, 99) * 1e6
        tb, tx = theta[20 : 20 + batch], x[20 : 20 + batch]
        model.partial_fit(tb, tx, lr=0.5)  # warm-up
        tbatch = median([time_call(lambda: model.partial_fit(tb, tx, lr=0.5)) for _ in range(batch_repeats)])
        per_us = tbatch / batch * 1e6
        ok = med_us < NLMS_TARGET_US
        out.append(
            dict(
                dof=dof,
                n_parameters=3**dof,
                calls=calls,
                single_median_us=med_us,
                single_p99_us=p99_us,
                batch=batch,
                batch_repeats=batch_repeats,
                batch_s=tbatch,
                batch_per_sample_us=per_us,
                target=f"single_median_us < {NLMS_TARGET_US:g}",
                status=status(ok),
            )
        )
        rows.append([dof, 3**dof, calls, f"{med_us:.1f}", f"{p99_us:.1f}", batch, f"{per_us:.1f}", status(ok)])
    table(
        "3. NLMS update latency: partial_fit(theta_i (dof,), x_i, lr=0.5), one call per sample",
        f"single-sample median < {NLMS_TARGET_US / 1000:g} ms (foundation issue: 7 dof, 'well under'); "
        "batch column: per-sample cost inside one call (information)",
        ["dof", "P", "calls", "median us", "p99 us", "batch", "batch us/sample", "status"],
        rows,
    )
    return out


# --------------------------------------------------------------------------- 4. memory
def _proc_status_bytes(key: str) -> int | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) * 1024  # kB
    except OSError:
        pass
    return None


def _rss_bytes() -> int:
    rss = _proc_status_bytes("VmRSS")
    return rss if rss is not None else _maxrss_bytes()


def _maxrss_bytes() -> int:
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r if sys.platform == "darwin" else r * 1024


def _peak_bytes() -> tuple[int, str]:
    """The process's peak resident set and where it was read.

    ``VmHWM`` (Linux) is the high-water mark of this process's own address space. On Linux
    ``ru_maxrss`` of a freshly spawned child also counts the address space it had *before exec*, i.e.
    the forked copy of this (large) benchmark process, so it is only the fallback.
    """
    hwm = _proc_status_bytes("VmHWM")
    return (hwm, "VmHWM") if hwm is not None else (_maxrss_bytes(), "ru_maxrss")


def _malloc_trim() -> bool:
    """Give freed heap memory back to the OS (glibc), so the baseline RSS holds live data only."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
        return True
    except (OSError, AttributeError):
        return False


def memory_child(spec: dict) -> dict:
    """Runs in a fresh interpreter: one fit, growth of the resident set's high-water mark."""
    dof, m, dtype = spec["dof"], spec["m"], getattr(torch, spec["dtype"])
    arm = thesis_arm(dof, dtype=dtype)
    gen = torch.Generator().manual_seed(400 + dof)
    theta = sample_intra(m, dof, 1.0, generator=gen, dtype=dtype)
    x = position_in_chunks(arm, theta)
    # Warm-up on a tiny model: loads the BLAS/LAPACK code paths without big allocations.
    tiny = thesis_arm(2, dtype=dtype)
    t2 = sample_intra(64, 2, 1.0, generator=gen, dtype=dtype)
    KBM(2, 3, dtype=dtype).fit(t2, tiny.position(t2))
    model = KBM(dof, 3, dtype=dtype)
    gc.collect()
    trimmed = _malloc_trim()
    reset = False
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")  # reset the high-water mark to the current resident set (Linux >= 4.0)
        reset = True
    except OSError:
        pass
    rss0 = _rss_bytes()
    peak0, source = _peak_bytes()
    t0 = time.perf_counter()
    model.fit(theta, x)
    secs = time.perf_counter() - t0
    peak1, _ = _peak_bytes()
    return dict(
        rss_before=rss0,
        peak_before=peak0,
        peak_after=peak1,
        peak_source=source,
        peak_delta=peak1 - rss0,
        hwm_reset=reset,
        malloc_trim=trimmed,
        masked=(not reset and peak1 <= peak0),
        ru_maxrss_after=_maxrss_bytes(),
        fit_s=secs,
        solver=model.fit_info_.method,
    )


def run_memory_child(dof, m, dtype_name) -> dict:
    spec = json.dumps({"dof": dof, "m": m, "dtype": dtype_name})
    proc = subprocess.run(
        [sys.executable, str(Path(__file__).resolve()), "--_memory-child", spec],
        capture_output=True,
        text=True,
        timeout=600,
    )
    if proc.returncode != 0:
        raise RuntimeError(f"memory child dof={dof} m={m} failed:\n{proc.stderr[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def bench_memory(dofs, dtype_name, chunk_multiples):
    """Per dof: m = 3P, then two sizes of several chunks each; growth is measured between the latter."""
    from concurrent.futures import ThreadPoolExecutor

    jobs = []
    for dof in dofs:
        p, crows = 3**dof, chunk_rows(dof)
        jobs += [(dof, "3P", 3 * p)] + [(dof, f"{k} chunks", k * crows) for k in chunk_multiples]
    # Children run two at a time: each one's peak RSS is its own; their fit times are not reported.
    with ThreadPoolExecutor(max_workers=2) as pool:
        results = list(pool.map(lambda j: run_memory_child(j[0], j[2], dtype_name), jobs))
    rows, out, by_dof = [], [], {}
    for (dof, label, m), r in zip(jobs, results):
        p, crows = 3**dof, chunk_rows(dof)
        gram, full, chunk = p * p * 8, m * p * 8, min(m, crows) * p * 8
        peak = r["peak_delta"]
        rec = dict(
            dof=dof,
            label=label,
            m=m,
            n_parameters=p,
            full_basis_bytes=full,
            gram_bytes=gram,
            chunk_rows=crows,
            chunk_bytes=chunk,
            peak_delta_bytes=peak,
            peak_over_full_basis=peak / full,
            peak_over_gram=peak / gram,
            peak_over_gram_plus_chunk=peak / (gram + chunk),
            child=r,
        )
        growth, st = "", "info"
        prev = by_dof.get(dof)
        if label != "3P" and prev is not None and prev["label"] != "3P":
            g = (peak - prev["peak_delta_bytes"]) / (full - prev["full_basis_bytes"])
            ok = g < MEMORY_GROWTH_TARGET
            rec.update(
                growth_vs_basis=g,
                growth_from_m=prev["m"],
                target=f"growth_vs_basis < {MEMORY_GROWTH_TARGET}",
                status=status(ok),
            )
            growth, st = f"{g:.3f}", status(ok)
        if r.get("masked"):
            st += " (masked)"
        by_dof[dof] = rec
        out.append(rec)
        rows.append(
            [
                dof,
                label,
                m,
                f"{full / MIB:.1f}",
                f"{gram / MIB:.1f}",
                f"{chunk / MIB:.1f}",
                f"{peak / MIB:.1f}",
                f"{peak / full:.2f}",
                f"{peak / (gram + chunk):.2f}",
                growth,
                st,
            ]
        )
    table(
        "4. peak memory of fit() (fresh subprocess per row; growth of the peak RSS during the call)",
        f"between the two multi-chunk sizes, d(peak) / d(full basis) < {MEMORY_GROWTH_TARGET:g} (a fit whose memory "
        f"grew with the basis would give ~1); chunk = at most CHUNK_ELEMENTS = {kbm_module.CHUNK_ELEMENTS} "
        "float64 basis entries; other rows: information",
        [
            "dof",
            "size",
            "m",
            "basis MiB",
            "Gram MiB",
            "chunk MiB",
            "peak MiB",
            "peak/basis",
            "peak/(G+chunk)",
            "growth",
            "status",
        ],
        rows,
    )
    return out


# --------------------------------------------------------------------------- main
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dofs", type=int, nargs="+", default=[4, 5, 6, 7])
    ap.add_argument("--dtype", choices=["float64", "float32"], default="float64")
    ap.add_argument("--quick", action="store_true", help="small sizes and repeats (< 30 s)")
    ap.add_argument("--no-compile", action="store_true", help="skip the torch.compile row of section 5")
    ap.add_argument("--no-bayes", action="store_true", help="skip section 6 (the dof-7 Bayesian fit, ~30 s)")
    ap.add_argument("--json", type=Path, default=DEFAULT_JSON, help=f"results file (default {DEFAULT_JSON})")
    ap.add_argument("--_memory-child", dest="memory_child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    if args.memory_child is not None:
        print(json.dumps(memory_child(json.loads(args.memory_child))))
        return 0

    dtype = getattr(torch, args.dtype)
    if args.quick:
        cfg = dict(
            n=20_000,
            predict_repeats=5,
            fit_repeats=lambda d: 2 if d >= 7 else 5,
            nlms_calls=50,
            nlms_batch=200,
            nlms_batch_repeats=3,
            memory_chunks=(1, 3),
        )
    else:
        cfg = dict(
            n=200_000,
            predict_repeats=7,
            fit_repeats=lambda d: 7 if d >= 7 else 21,
            nlms_calls=200,
            nlms_batch=1000,
            nlms_batch_repeats=5,
            memory_chunks=(2, 6),
        )

    git = git_state()
    env = dict(
        python=platform.python_version(),
        torch=torch.__version__,
        kbm_torch=kbm_torch.__version__,
        pytorch_kinematics=_pk_version(),
        cpu=cpu_name(),
        cores=os.cpu_count(),
        torch_num_threads=torch.get_num_threads(),
        torch_num_interop_threads=torch.get_num_interop_threads(),
        dtype=args.dtype,
        quick=args.quick,
        dofs=args.dofs,
        git=git,
        chunk_elements=kbm_module.CHUNK_ELEMENTS,
    )
    print("kbm_torch core benchmark")
    print(
        f"  python {env['python']}, torch {env['torch']}, pytorch-kinematics {env['pytorch_kinematics']}, "
        f"kbm_torch {env['kbm_torch']} (git {git['commit']}{', package has uncommitted changes' if git['package_dirty'] else ''})"
    )
    print(
        f"  cpu: {env['cpu']}, {env['cores']} cores; torch.get_num_threads() = {env['torch_num_threads']} "
        f"(default, not set), interop threads = {env['torch_num_interop_threads']}"
    )
    print(
        f"  dtype {args.dtype}, dofs {args.dofs}, {'--quick' if args.quick else 'default sizes'}; "
        "times are medians over repeats after warm-up (time.perf_counter)"
    )

    t_start = time.perf_counter()
    results = dict(environment=env)
    predict_dofs = [d for d in args.dofs if d >= 6] or args.dofs
    results["predict"] = bench_predict(predict_dofs, [torch.float64, torch.float32], cfg["n"], cfg["predict_repeats"])
    results["fit"] = bench_fit(args.dofs, dtype, cfg["fit_repeats"])
    results["nlms"] = bench_nlms(args.dofs, dtype, cfg["nlms_calls"], cfg["nlms_batch"], cfg["nlms_batch_repeats"])
    results["online"] = bench_online.run(args.quick, compiled=not args.no_compile)
    if not (args.quick or args.no_bayes):
        print("\n== 6. Bayesian fit with evidence at dof 7 (bench_bayes.dof7_evidence; target <= 20 s)")
        results["bayes_dof7"] = bench_bayes.dof7_evidence(lambda msg: print("  ", msg), one_thread=False)
        for f in results["bayes_dof7"]["fits"]:
            f["status"] = "PASS" if f["target"] == "OK" else "MISS"
    results["memory"] = bench_memory(args.dofs, args.dtype, cfg["memory_chunks"])
    total = time.perf_counter() - t_start
    results["total_s"] = total

    online_rows = [r for sec in ("nlms", "rls") for r in results["online"][sec]] + [results["online"]["composed"]]
    online_rows += results.get("bayes_dof7", {}).get("fits", [])
    flags = [
        r[k]
        for r in [r for sec in ("predict", "fit", "nlms", "memory") for r in results[sec]] + online_rows
        for k in ("status", "exact_status", "status_gemm", "status_pk", "status_eager", "status_compiled")
        if k in r
    ]
    print(f"\nsummary: {flags.count('PASS')} PASS, {flags.count('MISS')} MISS; total {total:.1f} s")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(results, indent=2) + "\n")
    print(f"results written to {args.json}")
    return 0


def _pk_version() -> str:
    try:
        from importlib.metadata import version

        return version("pytorch-kinematics")
    except Exception:  # noqa: BLE001
        return "unknown"


if __name__ == "__main__":
    sys.exit(main())
