"""Online learning at control rates (issue 17, item 1): per-sample latency of the lean learners.

Run from the repository root (``bench_core.py`` runs it as its section 5)::

    python benchmarks/bench_online.py [--quick] [--json benchmarks/results/bench_online.json]

Every figure is a median over single-sample calls (``time.perf_counter`` around each call; each
sample is its own tensor, made before the timing, as :func:`~kbm_torch.online.run_stream` does), and
every target is printed with its ratio against a floor or baseline measured in the same run:

- NLMS, ``KBM(dof, 3)`` (thesis arm): :class:`kbm_torch.online.OnlineNLMS` (NumPy back end, the
  default on the CPU; and the torch back end), against the targets 30 us (eager) and, for
  ``torch.compile`` of the same torch step, 15 us. Floors: one elementwise torch op on 81 numbers
  (the dispatch cost of a single operation) and the update's own memory-bound core, one rank-one
  update of the ``(P, out)`` control points. Baseline: ``KBM.partial_fit`` per sample.
- RLS, ``KBM(dof, 3)`` with a weight-space posterior: :class:`kbm_torch.online.OnlineRLS` against
  one rank-one update of the ``(out, P, P)`` covariances (``baddbmm_``, a read and write pass: the
  issue's memory-bound floor); target <= 1.3x. Baseline: ``KBM.partial_fit(method="rls")`` per sample.
- Composed, ``ComposedKBM(8, (4, 4))`` of the thesis arm: :class:`kbm_torch.online.OnlineComposed`,
  target <= 200 us per sample; baseline ``ComposedKBM.partial_fit(..., chunk=1)`` per sample.
- ``run_stream`` at 1 kHz: missed deadlines of each learner on the same stream.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

import torch

from kbm_torch import KBM
from kbm_torch.data import sample_intra
from kbm_torch.decomposition import ComposedKBM
from kbm_torch.online import OnlineComposed, OnlineNLMS, OnlineRLS, run_stream
from kbm_torch.online._lean import LeanKBM, rank_one_update
from kbm_torch.robots import thesis_arm
from kbm_torch.solvers import BayesHyper

REPO = Path(__file__).resolve().parents[1]
NLMS_EAGER_US = 30.0
NLMS_COMPILED_US = 15.0
RLS_FLOOR_RATIO = 1.3
COMPOSED_US = 200.0
F64 = torch.float64


def _status(ok: bool) -> str:
    return "PASS" if ok else "MISS"


def per_call_us(fn, n: int, warmup: int = 20) -> dict:
    """Median / p99 of ``fn(i)`` over ``n`` single calls, microseconds."""
    for i in range(warmup):
        fn(i)
    ts = []
    for i in range(n):
        t0 = time.perf_counter()
        fn(i)
        ts.append(time.perf_counter() - t0)
    ts.sort()
    return {"median_us": statistics.median(ts) * 1e6, "p99_us": ts[min(n - 1, math.ceil(0.99 * n) - 1)] * 1e6}


def _compiled_step(lean: LeanKBM, lr: float):
    """The torch back end's NLMS step as one function for ``torch.compile`` (no finiteness check)."""
    rows = lean.rows
    m, mask, shift, index = rows._m, rows._mask, rows._shift, rows._index
    n_low, out, view = rows.n_low, lean.out, lean.view
    one = torch.ones(1, dtype=view.dtype)

    def step(theta, x):
        f = torch.cos(torch.addcmul(-shift, theta[:, None], mask))
        pj = torch.bmm(m, f[:, :, None]).reshape(-1)
        both = torch.cat((pj, one))[index].prod(0)
        low, high = both[:n_low], both[n_low:]
        r = x - low @ (high @ view).view(n_low, out)
        s = r * (lr / ((high @ high) * (low @ low)))
        view.add_(torch.outer(high, torch.outer(low, s).flatten()))
        return r

    return torch.compile(step, fullgraph=True, dynamic=False)


def bench_nlms(dofs, calls: int, compiled: bool) -> list[dict]:
    out = []
    print("\n== 5a. NLMS per sample: OnlineNLMS vs KBM.partial_fit, KBM(dof, 3), float64")
    print(f"   target: eager median <= {NLMS_EAGER_US:g} us, compiled <= {NLMS_COMPILED_US:g} us (dof 7)")
    for dof in dofs:
        arm = thesis_arm(dof, dtype=F64)
        n = calls + 40
        theta = sample_intra(n, dof, 1.0, generator=torch.Generator().manual_seed(500 + dof), dtype=F64)
        x = arm.position(theta)
        # one tensor per sample, made before the timing (as run_stream does): the harness's indexing is not timed
        theta, x = list(theta.unbind(0)), list(x.unbind(0))
        base = KBM(dof, 3, dtype=F64).init_from(arm.position)
        models = {k: KBM(dof, 3, dtype=F64).init_from(arm.position) for k in ("numpy", "torch", "ref", "compiled")}
        learners = {k: OnlineNLMS(models[k], lr=0.5, backend=k) for k in ("numpy", "torch")}
        vec = torch.randn(81, dtype=F64)
        lean = LeanKBM(base, "numpy")
        low, high = lean.rows.halves(theta[0].numpy())
        zero_step = (low[:, None] * torch.zeros(3, dtype=F64).numpy()).ravel()  # (3**h * out,), adds nothing
        r = {
            "dof": dof,
            "n_parameters": 3**dof,
            "calls": calls,
            "floor_one_op": per_call_us(lambda i: vec + vec, calls),
            "floor_rank_one": per_call_us(lambda i: rank_one_update(lean.view, high, zero_step), calls),
            "online_numpy": per_call_us(lambda i: learners["numpy"].step(theta[i], x[i]), calls),
            "online_torch": per_call_us(lambda i: learners["torch"].step(theta[i], x[i]), calls),
            "partial_fit": per_call_us(lambda i: models["ref"].partial_fit(theta[i], x[i], lr=0.5), calls),
        }
        if compiled:
            t0 = time.perf_counter()
            try:
                step = _compiled_step(LeanKBM(models["compiled"], "torch"), 0.5)
                tb, xb = torch.zeros(dof, dtype=F64), torch.zeros(3, dtype=F64)

                def call(i, step=step, tb=tb, xb=xb):
                    tb.copy_(theta[i])
                    xb.copy_(x[i])
                    return step(tb, xb)

                call(0)
                r["compile_s"] = time.perf_counter() - t0
                r["online_compiled"] = per_call_us(call, calls)
            except Exception as exc:  # noqa: BLE001  (no compiler, unsupported platform: report, do not fail)
                r["compiled_error"] = f"{type(exc).__name__}: {exc}"[:300]
        med = r["online_numpy"]["median_us"]
        r["speedup_vs_partial_fit"] = r["partial_fit"]["median_us"] / med
        r["ratio_vs_one_op"] = med / r["floor_one_op"]["median_us"]
        r["ratio_vs_rank_one"] = med / r["floor_rank_one"]["median_us"]
        r["target_eager_us"] = NLMS_EAGER_US
        r["status_eager"] = _status(med <= NLMS_EAGER_US)
        if "online_compiled" in r:
            r["target_compiled_us"] = NLMS_COMPILED_US
            r["status_compiled"] = _status(r["online_compiled"]["median_us"] <= NLMS_COMPILED_US)
        out.append(r)
        comp = r.get("online_compiled", {}).get("median_us", math.nan)
        print(
            f"   dof {dof} (P {3**dof}): numpy {med:.1f} us (p99 {r['online_numpy']['p99_us']:.1f}) "
            f"= {r['ratio_vs_one_op']:.1f} x one torch op ({r['floor_one_op']['median_us']:.2f} us), "
            f"{r['ratio_vs_rank_one']:.1f} x the rank-one update ({r['floor_rank_one']['median_us']:.2f} us); "
            f"torch {r['online_torch']['median_us']:.1f} us; compiled {comp:.1f} us; partial_fit "
            f"{r['partial_fit']['median_us']:.1f} us ({r['speedup_vs_partial_fit']:.1f}x slower)  "
            f"eager {r['status_eager']}" + (f", compiled {r['status_compiled']}" if "status_compiled" in r else "")
        )
    return out


def bench_rls(dofs, calls: int) -> list[dict]:
    out = []
    print("\n== 5b. RLS per sample: OnlineRLS vs one rank-one update of the (3, P, P) covariances")
    print(f"   target: OnlineRLS / rank-one floor <= {RLS_FLOOR_RATIO:g}")
    for dof in dofs:
        arm = thesis_arm(dof, dtype=F64)
        p = 3**dof
        gen = torch.Generator().manual_seed(600 + dof)
        theta = sample_intra(calls + 5, dof, 1.0, generator=gen, dtype=F64)
        x = arm.position(theta) + 1e-4 * torch.randn(theta.shape[0], 3, generator=gen, dtype=F64)
        hyper = BayesHyper(
            torch.ones(dof, dtype=F64), torch.full((3,), 0.1, dtype=F64), torch.full((3,), 1e-4, dtype=F64)
        )
        model = KBM(dof, 3, dtype=F64).set_prior(hyper)
        ref = KBM(dof, 3, dtype=F64).set_prior(hyper)
        learner = OnlineRLS(model)
        cov = model.posterior_cov.clone()  # the floor's own copy (the learner refuses writes it did not make)
        v = torch.randn(3, p, dtype=F64) * 1e-9
        stream_t, stream_x = theta, x
        times = {"online": [], "floor": [], "partial_fit": []}
        for i in range(calls + 5):  # interleaved, so that drifts hit all alike; the first 5 warm up
            t0 = time.perf_counter()
            learner.step(stream_t[i], stream_x[i])
            t1 = time.perf_counter()
            cov.baddbmm_(v[:, :, None], v[:, None, :], alpha=-1.0)  # the floor (undone below, untimed)
            t2 = time.perf_counter()
            cov.baddbmm_(v[:, :, None], v[:, None, :], alpha=1.0)
            t3 = time.perf_counter()
            ref.partial_fit(stream_t[i], stream_x[i], method="rls")
            t4 = time.perf_counter()
            if i >= 5:
                times["online"].append(t1 - t0)
                times["floor"].append(t2 - t1)
                times["partial_fit"].append(t4 - t3)
        learner.sync()
        med = {k: statistics.median(vv) * 1e3 for k, vv in times.items() if vv}
        ratio = med["online"] / med["floor"]
        r = {
            "dof": dof,
            "n_parameters": p,
            "calls": calls,
            "covariance_MB": 3 * p * p * 8 / 1e6,
            "online_ms": med["online"],
            "floor_rank_one_ms": med["floor"],
            "partial_fit_ms": med["partial_fit"],
            "ratio_vs_floor": ratio,
            "target": f"<= {RLS_FLOOR_RATIO}",
            "status": _status(ratio <= RLS_FLOOR_RATIO),
            "pending": learner.pending,
        }
        out.append(r)
        print(
            f"   dof {dof} (P {p}, covariances {r['covariance_MB']:.0f} MB): OnlineRLS {med['online']:.3f} ms, "
            f"one rank-one update {med['floor']:.3f} ms -> {ratio:.2f}x; partial_fit(method='rls') "
            f"{r['partial_fit_ms']:.3f} ms  {r['status']}"
        )
    return out


def bench_composed(calls: int) -> dict:
    arm = thesis_arm(8, dtype=F64)
    gen = torch.Generator().manual_seed(700)
    model = ComposedKBM(8, (4, 4), dtype=F64).fit_independent(arm, 9, delta=math.radians(60), generator=gen)
    theta = sample_intra(calls + 60, 8, math.radians(60), generator=gen, dtype=F64)
    poses = arm.pose(theta)
    rows_t, rows_p = list(theta.unbind(0)), list(poses.unbind(0))
    lean_model = ComposedKBM(8, (4, 4), dtype=F64)
    lean_model.load_state_dict(model.state_dict())
    lean_model.trained = list(model.trained)
    learner = OnlineComposed(lean_model, lr=0.5)
    online = per_call_us(lambda i: learner.step(rows_t[i], rows_p[i]), calls)
    ref_calls = max(20, calls // 5)
    baseline = per_call_us(lambda i: model.partial_fit(theta[i : i + 1], poses[i : i + 1], lr=0.5, chunk=1), ref_calls)
    r = {
        "splits": [4, 4],
        "calls": calls,
        "online": online,
        "partial_fit": baseline,
        "speedup": baseline["median_us"] / online["median_us"],
        "target_us": COMPOSED_US,
        "status": _status(online["median_us"] <= COMPOSED_US),
    }
    print("\n== 5c. concurrent update of ComposedKBM(8, (4, 4)) per sample")
    print(f"   target: median <= {COMPOSED_US:g} us")
    print(
        f"   OnlineComposed {online['median_us']:.1f} us (p99 {online['p99_us']:.1f}); partial_fit(chunk=1) "
        f"{baseline['median_us']:.1f} us -> {r['speedup']:.1f}x faster  {r['status']}"
    )
    return r


def bench_stream(n: int) -> dict:
    arm = thesis_arm(7, dtype=F64)
    theta = sample_intra(n, 7, 1.0, generator=torch.Generator().manual_seed(800), dtype=F64)
    x = arm.position(theta)
    out = {}
    print("\n== 5d. run_stream at 1 kHz (budget 1 ms per sample), KBM(7, 3) from the arm's model, float64")
    for name, make in (
        ("OnlineNLMS", lambda m: OnlineNLMS(m, lr=0.5)),
        ("KBM.partial_fit", lambda m: m),
    ):
        model = KBM(7, 3, dtype=F64).init_from(lambda t: 0.95 * arm.position(t))
        rep = run_stream(make(model), theta, x, budget_s=1e-3)
        out[name] = {
            "n": rep.n_samples,
            "missed": rep.missed,
            "median_us": rep.median_us,
            "p99_us": rep.p99_us,
            "max_us": rep.max_us,
        }
        print(f"   {name}: {rep}")
    return out


def run(quick: bool = False, compiled: bool = True) -> dict:
    calls = 300 if quick else 3000
    dofs = [6, 7]
    return {
        "nlms": bench_nlms(dofs, calls, compiled),
        "rls": bench_rls([6] if quick else [6, 7], 20 if quick else 60),
        "composed": bench_composed(100 if quick else 1000),
        "stream": bench_stream(500 if quick else 5000),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--no-compile", action="store_true", help="skip the torch.compile row")
    ap.add_argument("--json", type=Path, default=REPO / "benchmarks" / "results" / "bench_online.json")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    res = run(args.quick, not args.no_compile)
    res["total_s"] = time.perf_counter() - t0
    res["torch_num_threads"] = torch.get_num_threads()
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(res, indent=2) + "\n")
    print(f"results written to {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
