"""Calibration test bed (issue 16, item 6): learn a real robot from a few marker measurements on top of
its nominal model, against the classical calibrations, in one run.

Run from the repository root::

    python benchmarks/bench_calibration.py            # Panda (7) and iCub torso + arm (10), 50-1000 samples
    python benchmarks/bench_calibration.py --quick    # Panda only, 2 sizes, 4 rows (smoke run, < 60 s)
    python benchmarks/bench_calibration.py --threads 1 --out /tmp/calibration

This is a benchmark script, not a test: a missed target is printed as ``MISS`` and never raises.

What is measured (float64, seeded, :class:`kbm_torch.calibration.RealRobot`):

- robots: the Franka Panda (nominal ``panda()`` URDF, DH table ``PANDA_MODIFIED_DH``) and the iCub's
  torso + left arm (``icub_arm()``, 10 joints, DH table from ``dh_from_robot``, modified convention).
- scenarios (the same seed, so the same geometry): ``geometric``: DH lengths off by N(0, 1 mm^2),
  twists by N(0, (0.3 deg)^2), joint offsets N(0, (0.5 deg)^2), an unknown tracker frame (random
  rotation, translation N(0, 1 m^2)), a marker N(0, (5 cm)^2) per axis off the end link, 0.5 mm noise
  per axis and 2 % mislabelled samples (another pose's measurement); ``elastic``: the same plus gravity
  joint compliance (equal per joint, scaled to an RMS tool deflection of 10 mm over the measured range;
  torques from Pinocchio with the nominal URDF's inertias).
- data: the first 50 / 100 / 300 / 1000 of 1000 measurements at poses uniform in the central 60 % of
  every joint's range; test: 1000 held-out poses inside that range and 1000 outside it (every joint in
  the outer 20 % bands of its limits); error: distance to the noise-free true marker position (mm).
- rows: ``nominal_registered`` (nominal FK after Tukey registration of frame + marker),
  ``offset_calibration`` (joint offsets + base + tool point, :class:`OffsetCalibration`),
  ``dh_calibration`` (all DH parameters + base + tool point, modified DH, :class:`DHCalibration`),
  ``kbm_nominal`` (``KBM.fit(method="bayes", prior_mean=registered nominal)``: the kernel route),
  ``dh_kbm`` (the same with the DH calibration's prediction as prior), ``dh_kbm_order2``
  (``KernelKBM(order=2, prior=DH calibration)``), ``composed_positions`` (a two-part ``ComposedKBM``
  started from the registered nominal, ``init_from_robot``, and refined by ``fit_positions``:
  alternating least squares, at most 20 sweeps, the time budget of this row; its ridge towards the
  start chosen from {1e-4, ..., 1} on a hold-out fifth of the training measurements, then
  refitted on all of them: the default 1e-10 is the minimum-change step, far too weak for a few
  hundred measurements of 2 x 3**5 x 12 unknowns).
- outliers, for every row: the registration is Tukey-robust (noise scale from the median residual);
  samples it gives zero weight are left out of the calibrations, whose fit is then repeated on the
  samples within 5 sigma of the calibrated model (sigma from the chi-3 median of the residuals)
  until that set stops changing; the KBM rows learn from the registration's inliers (the residual
  rows too: the poses a DH model without elasticity fits worst are their signal, not outliers).
- targets (issue 16): geometric: the KBM routes within 1.2x of the DH calibration's held-out error;
  elastic: the order-2 residual >= 2x better than the DH calibration at 300 samples; the 10-joint,
  300-sample kernel Bayes fit (with evidence) in < 10 s.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
import traceback
import warnings
from pathlib import Path

import torch

from kbm_torch import KBM
from kbm_torch.baselines.calibration import DHCalibration, OffsetCalibration
from kbm_torch.baselines.dh_kinematics import PANDA_MODIFIED_DH
from kbm_torch.calibration import RealRobot, register
from kbm_torch.calibration.registration import CHI3_MEDIAN, OUTLIER_SIGMAS
from kbm_torch.robots import icub_arm, panda

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import environment, log_checks, write_record  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
DEFAULT_OUT = REPO / "benchmarks" / "results" / "calibration"
F64 = torch.float64
GEOMETRIC_RATIO = 1.2  # KBM route / DH calibration, purely geometric errors
ELASTIC_GAIN = 2.0  # DH calibration / KBM route, with elasticity, at CHECK_N samples
CHECK_N = 300
TIMING_LIMIT_S = 10.0
COMPOSED_SWEEPS = 20  # alternating least-squares sweeps of the decomposed row (its time budget)
COMPOSED_RIDGES = (1e-4, 1e-3, 1e-2, 1e-1, 1.0)  # ridge of fit_positions, chosen on a hold-out fifth
ROWS = (
    "nominal_registered",
    "offset_calibration",
    "dh_calibration",
    "kbm_nominal",
    "dh_kbm",
    "dh_kbm_order2",
    "composed_positions",
)
QUICK_ROWS = ("nominal_registered", "dh_calibration", "kbm_nominal", "dh_kbm_order2")


def settings(quick: bool) -> dict:
    common = dict(
        length_std=1e-3,
        angle_std_deg=0.3,
        offset_std_deg=0.5,
        frame_std=1.0,
        marker_std=0.05,
        noise_std=5e-4,
        outlier_fraction=0.02,
        inside_fraction=0.6,
        tool_deflection=0.01,
        scenarios=["geometric", "elastic"],
    )
    if quick:
        return dict(common, robots=["panda"], sizes=[50, 100], n_test=200, rows=list(QUICK_ROWS))
    return dict(common, robots=["panda", "icub"], sizes=[50, 100, 300, 1000], n_test=1000, rows=list(ROWS))


def nominal_robot(name: str) -> tuple:
    """The nominal URDF robot and its DH description."""
    if name == "panda":
        return panda(dtype=F64), dict(PANDA_MODIFIED_DH)
    if name == "icub":
        from kbm_torch.robots.dh_extract import dh_from_robot

        robot = icub_arm(dtype=F64)
        return robot, dh_from_robot(robot, convention="modified")
    raise ValueError(f"unknown robot {name!r}")


def real_robot(nominal, dh, scenario: str, cfg: dict, seed: int) -> RealRobot:
    return RealRobot(
        nominal,
        dh,
        generator=torch.Generator().manual_seed(seed),
        length_std=cfg["length_std"],
        angle_std=math.radians(cfg["angle_std_deg"]),
        offset_std=math.radians(cfg["offset_std_deg"]),
        frame_std=cfg["frame_std"],
        marker_std=cfg["marker_std"],
        noise_std=cfg["noise_std"],
        outlier_fraction=cfg["outlier_fraction"],
        inside_fraction=cfg["inside_fraction"],
        tool_deflection=cfg["tool_deflection"] if scenario == "elastic" else None,
    )


# ---------------------------------------------------------------------------- robust helpers
def sigma_of(dist: torch.Tensor) -> float:
    """Noise std per axis from 3-D residual distances (chi-3 median), robust to a minority of outliers."""
    return float(dist.median()) / CHI3_MEDIAN


def robust_refit(make, q: torch.Tensor, x: torch.Tensor, keep: torch.Tensor, rounds: int = 5):
    """Fit ``make()`` on ``keep``, then again on the samples within 5 sigma of the fitted model, until the
    inlier set stops changing. Returns the model and the final inlier mask."""
    model = None
    for _ in range(rounds):
        model = make().fit(q[keep], x[keep])
        dist = (model.predict(q) - x).norm(dim=-1)
        new = dist <= OUTLIER_SIGMAS * sigma_of(dist[keep])
        if bool((new == keep).all()):
            break
        keep = new
    return model, keep


def _kernel_kbm():
    try:
        from kbm_torch.models import KernelKBM
    except ImportError:
        return None
    return KernelKBM


def _composed_positions():
    """A ComposedKBM position learner where the installed package has one, else None."""
    from kbm_torch.decomposition import ComposedKBM

    for name in ("fit_positions",):
        if hasattr(ComposedKBM, name):
            return ComposedKBM
    return None


# ---------------------------------------------------------------------------- one size
def fit_rows(nominal, dh: dict, q: torch.Tensor, x: torch.Tensor, rows: list[str], log) -> dict:
    """Every row's predictor ``theta -> (n, 3)`` with its fit time and robust bookkeeping."""
    dof = nominal.dof
    out: dict = {}
    dh_table = {k: dh[k] for k in ("a", "alpha", "d", "offset")}
    dh_table["convention"] = dh["convention"]
    dh_base = torch.as_tensor(dh.get("base", torch.eye(4, dtype=F64)), dtype=F64)
    tool = torch.as_tensor(dh.get("tool", torch.zeros(3, dtype=F64)), dtype=F64)
    tool_m = (
        tool
        if tool.shape == (4, 4)
        else torch.cat((torch.eye(4, dtype=F64)[:, :3], torch.cat((tool, torch.ones(1, dtype=F64)))[:, None]), dim=1)
    )

    t0 = time.perf_counter()
    reg = register(nominal, q, x, loss="tukey")
    reg_s = time.perf_counter() - t0
    reg_keep = reg.weights > 0

    def registered(th):
        return reg.apply(nominal.pose(th))

    out["nominal_registered"] = dict(predict=registered, fit_s=reg_s, inliers=reg_keep)
    base0 = reg.base @ dh_base
    tool_point = tool_m[:3, :3] @ reg.marker + tool_m[:3, 3]
    calib_opts = dict(base=base0, tool=tool_point, fit_base=True, fit_tool=True, max_nfev=400)
    dh_model = None
    for name, cls in (("offset_calibration", OffsetCalibration), ("dh_calibration", DHCalibration)):
        if name not in rows and not (name == "dh_calibration" and any(r.startswith("dh_kbm") for r in rows)):
            continue
        t0 = time.perf_counter()
        model, keep = robust_refit(lambda c=cls: c(dh_table, **calib_opts), q, x, reg_keep)
        secs = time.perf_counter() - t0
        out[name] = dict(predict=model.predict, fit_s=secs, inliers=keep, nfev=int(model.params_["nfev"]))
        if name == "dh_calibration":
            dh_model = model

    def kbm_fit(prior, keep):
        m = KBM(dof, 3, dtype=F64).fit(q[keep], x[keep], method="bayes", prior_mean=prior)
        return m

    kernel_kbm = _kernel_kbm()
    builders = {
        "kbm_nominal": (lambda: kbm_fit(registered, reg_keep), reg_keep),
        # the residual rows learn from the registration's inliers: the poses the DH model fits worst
        # (5-sigma outliers of a model without elasticity) are the residual's signal, not outliers
        "dh_kbm": (lambda: kbm_fit(dh_model.predict, reg_keep), reg_keep),
        "dh_kbm_order2": (
            lambda: kernel_kbm(dof, 3, order=2, prior=dh_model.predict, dtype=F64).fit(
                q[reg_keep], x[reg_keep], method="bayes"
            ),
            reg_keep,
        ),
    }
    for name, (build, keep) in builders.items():
        if name not in rows:
            continue
        if name == "dh_kbm_order2" and kernel_kbm is None:
            out[name] = dict(error="kbm_torch.models.KernelKBM is not in this version of the package")
            continue
        t0 = time.perf_counter()
        try:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                model = build()
        except Exception as err:  # noqa: BLE001 - a failed row is recorded, not fatal
            out[name] = dict(error=f"{type(err).__name__}: {err}")
            log(f"    {name}: FAILED {type(err).__name__}: {err}")
            log("".join(traceback.format_exception_only(type(err), err)).strip())
            continue
        secs = time.perf_counter() - t0
        info = getattr(model, "fit_info_", None)
        evidence = getattr(info, "log_evidence", None)
        out[name] = dict(
            predict=model.predict,
            fit_s=secs,
            inliers=keep,
            log_evidence=None if evidence is None else torch.as_tensor(evidence).flatten().tolist(),
            warnings=[f"{type(w.message).__name__}: {w.message}" for w in caught],
        )
    if "composed_positions" in rows:
        composed = _composed_positions()
        if composed is None:
            out["composed_positions"] = dict(error="ComposedKBM has no position learner in this version")
        else:
            out["composed_positions"] = _fit_composed(composed, nominal, reg, q, x, reg_keep)
    return out


def _fit_composed(composed, nominal, reg, q, x, keep) -> dict:
    """``ComposedKBM.fit_positions`` on the inliers: two parts, started from the registered nominal
    (``init_from_robot`` with the pose ``base @ nominal(q) @ Tx(marker)``), refined by alternating least
    squares."""
    marker = torch.eye(4, dtype=F64)
    marker[:3, 3] = reg.marker

    def registered_pose(th):
        return reg.base @ nominal.pose(th) @ marker

    t0 = time.perf_counter()
    qk, xk = q[keep], x[keep]
    dof = nominal.dof
    split = (dof - dof // 2, dof // 2)

    def fit(ridge, qf, xf):
        model = composed(dof, split, dtype=F64).init_from_robot(registered_pose)
        model.fit_positions(qf, xf, max_iter=COMPOSED_SWEEPS, ridge=ridge)
        return model

    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            n_val = max(1, qk.shape[0] // 5)  # the last fifth (the poses are drawn independently)
            scores = {}
            for ridge in COMPOSED_RIDGES:
                m = fit(ridge, qk[:-n_val], xk[:-n_val])
                with torch.no_grad():
                    scores[ridge] = float((m.position(qk[-n_val:]) - xk[-n_val:]).norm(dim=-1).mean())
            ridge = min(scores, key=scores.__getitem__)
            model = fit(ridge, qk, xk)
    except Exception as err:  # noqa: BLE001 - a failed row is recorded, not fatal
        return dict(error=f"{type(err).__name__}: {err}")
    return dict(
        predict=model.position,
        fit_s=time.perf_counter() - t0,
        inliers=keep,
        ridge=ridge,
        warnings=[f"{type(w.message).__name__}: {w.message}" for w in caught],
    )


def error_mm(predict, theta: torch.Tensor, truth: torch.Tensor) -> dict:
    with torch.no_grad():
        e = (torch.as_tensor(predict(theta)).to(truth) - truth).norm(dim=-1) * 1e3
    return dict(mean_mm=float(e.mean()), max_mm=float(e.max()), median_mm=float(e.median()))


# ---------------------------------------------------------------------------- the run
def run(cfg: dict, seed: int, log) -> dict:
    results: dict = {}
    for robot_name in cfg["robots"]:
        nominal, dh = nominal_robot(robot_name)
        for scenario in cfg["scenarios"]:
            key = f"{robot_name}/{scenario}"
            real = real_robot(nominal, dh, scenario, cfg, seed)
            gen = torch.Generator().manual_seed(seed + 1)
            test_in = real.sample(cfg["n_test"], "inside", generator=gen)
            test_out = real.sample(cfg["n_test"], "outside", generator=gen)
            truth_in, truth_out = real.true_position(test_in), real.true_position(test_out)
            n_max = max(cfg["sizes"])
            q_all = real.sample(n_max, "inside", generator=gen)
            x_all, outlier = real.measure(q_all, generator=gen, return_outliers=True)
            defl_in = real.tool_deflection(test_in)
            defl_out = real.tool_deflection(test_out)
            entry = dict(
                dof=nominal.dof,
                compliance=real.compliance.tolist(),
                tool_deflection_rms_mm=dict(
                    inside=float(defl_in.pow(2).mean().sqrt()) * 1e3, outside=float(defl_out.pow(2).mean().sqrt()) * 1e3
                ),
                sizes={},
            )
            log(
                f"== {key}: {nominal.dof} joints, RMS tool deflection {entry['tool_deflection_rms_mm']['inside']:.3g} mm "
                f"inside / {entry['tool_deflection_rms_mm']['outside']:.3g} mm outside"
            )
            for n in cfg["sizes"]:
                q, x, bad = q_all[:n], x_all[:n], outlier[:n]
                fitted = fit_rows(nominal, dh, q, x, cfg["rows"], log)
                per: dict = {}
                for name in cfg["rows"]:
                    f = fitted.get(name)
                    if f is None:
                        continue
                    if "error" in f:
                        per[name] = dict(error=f["error"])
                        continue
                    r = dict(
                        inside=error_mm(f["predict"], test_in, truth_in),
                        outside=error_mm(f["predict"], test_out, truth_out),
                        fit_s=f["fit_s"],
                        n_used=int(f["inliers"].sum()),
                        outliers_kept=int((f["inliers"] & bad).sum()),
                        inliers_dropped=int((~f["inliers"] & ~bad).sum()),
                    )
                    for extra in ("nfev", "log_evidence", "warnings", "ridge"):
                        if extra in f:
                            r[extra] = f[extra]
                    per[name] = r
                    log(
                        f"  n={n:5d} {name:20s} inside {r['inside']['mean_mm']:8.3f} (max {r['inside']['max_mm']:8.2f}) mm, "
                        f"outside {r['outside']['mean_mm']:8.3f} (max {r['outside']['max_mm']:8.2f}) mm, "
                        f"fit {r['fit_s']:6.2f} s, used {r['n_used']}/{n} ({r['outliers_kept']} outliers kept)"
                    )
                for name, r in per.items():
                    if "error" in r:
                        log(f"  n={n:5d} {name:20s} FAILED: {r['error']}")
                entry["sizes"][str(n)] = dict(n_outliers=int(bad.sum()), rows=per)
            results[key] = entry
    return results


def _ratio_check(res, key, n, row, ref, region, target, better: bool) -> dict:
    """``row / ref <= target`` (``better=False``) or ``ref / row >= target`` (``better=True``)."""
    label = f"{key}, {n} samples, {region}: {row} mean error " + (
        f">= {target:g}x better than {ref}" if better else f"<= {target:g} x {ref}"
    )
    per = res.get(key, {}).get("sizes", {}).get(str(n), {}).get("rows", {})
    a, b = per.get(row), per.get(ref)
    if a is None or b is None or "error" in a or "error" in b:
        why = (a or {}).get("error") or (b or {}).get("error") or "row not run"
        return dict(target=label, measured=f"not measured ({why})", ok=False)
    ea, eb = a[region]["mean_mm"], b[region]["mean_mm"]
    if better:
        gain = eb / ea
        return dict(target=label, measured=f"{eb:.3g} mm / {ea:.3g} mm = {gain:.3g}x", ratio=gain, ok=gain >= target)
    ratio = ea / eb
    return dict(target=label, measured=f"{ea:.3g} mm / {eb:.3g} mm = {ratio:.3g}", ratio=ratio, ok=ratio <= target)


def checks(record: dict) -> list[dict]:
    res, cfg = record["results"], record["settings"]
    n = CHECK_N if CHECK_N in cfg["sizes"] else max(cfg["sizes"])
    out = []
    for robot in cfg["robots"]:
        for region in ("inside", "outside"):
            for row in ("kbm_nominal", "dh_kbm"):
                if row in cfg["rows"]:
                    out.append(
                        _ratio_check(
                            res, f"{robot}/geometric", n, row, "dh_calibration", region, GEOMETRIC_RATIO, False
                        )
                    )
            if "dh_kbm_order2" in cfg["rows"]:
                out.append(
                    _ratio_check(
                        res, f"{robot}/elastic", n, "dh_kbm_order2", "dh_calibration", region, ELASTIC_GAIN, True
                    )
                )
    if "icub" in cfg["robots"] and "kbm_nominal" in cfg["rows"]:
        r = res.get("icub/geometric", {}).get("sizes", {}).get(str(CHECK_N), {}).get("rows", {}).get("kbm_nominal")
        label = f"icub (10 joints), {CHECK_N} samples: kernel Bayes fit with evidence < {TIMING_LIMIT_S:g} s"
        if r is None or "error" in r:
            out.append(dict(target=label, measured=f"not measured ({(r or {}).get('error', 'row not run')})", ok=False))
        else:
            out.append(
                dict(target=label, measured=f"{r['fit_s']:.3g} s", seconds=r["fit_s"], ok=r["fit_s"] < TIMING_LIMIT_S)
            )
    return out


# ---------------------------------------------------------------------------- output


def markdown(record: dict) -> str:
    env, cfg, res = record["environment"], record["settings"], record["results"]
    cmd = (
        "python benchmarks/bench_calibration.py"
        + (" --quick" if record["quick"] else "")
        + (f" --threads {record['threads_set']}" if record.get("threads_set") is not None else "")
    )
    lines = [
        "# Calibration test bed: a simulated real robot learned from marker measurements",
        "",
        f"Generated by `{cmd}` in {record['total_s']:.0f} s (seed {record['seed']}), float64. "
        f"Errors: DH lengths N(0, ({cfg['length_std'] * 1e3:g} mm)^2), twists N(0, ({cfg['angle_std_deg']:g} deg)^2), "
        f"joint offsets N(0, ({cfg['offset_std_deg']:g} deg)^2); unknown tracker frame and marker (N(0, "
        f"({cfg['marker_std'] * 1e2:g} cm)^2) per axis); noise {cfg['noise_std'] * 1e3:g} mm per axis; "
        f"{cfg['outlier_fraction'] * 100:g} % mislabelled samples. `elastic` adds gravity joint compliance scaled to "
        f"{cfg['tool_deflection'] * 1e3:g} mm RMS tool deflection. Training poses in the central "
        f"{cfg['inside_fraction'] * 100:g} % of each joint range (the first n of {max(cfg['sizes'])} measurements); "
        f"test: {cfg['n_test']} poses inside, {cfg['n_test']} outside (every joint in the outer bands). "
        "Error: distance to the noise-free marker position, mm (mean / max).",
        "",
        f"Machine: {env['cpu']}, {env['cores']} cores, torch threads {env['torch_num_threads']}; python {env['python']}, "
        f"torch {env['torch']}, kbm_torch {env['kbm_torch']} (git {env['git_commit']}"
        + (f", {len(env['package_dirty_files'])} uncommitted package files" if env["package_dirty_files"] else "")
        + f"); load average {env['load_average_at_start'][0]:.1f} at the start, "
        f"{env.get('load_average_at_end', [math.nan])[0]:.1f} at the end (a busy machine makes the fit times upper bounds).",
        "",
        "Outliers: Tukey registration; calibrations refit on the samples within 5 sigma of their own fit; the KBM rows "
        "learn from the inliers of their prior's model (`used` = samples learned from, `kept` = mislabelled ones among them).",
    ]
    for key, entry in res.items():
        d = entry["tool_deflection_rms_mm"]
        lines += [
            "",
            f"## {key} ({entry['dof']} joints; RMS tool deflection {d['inside']:.3g} mm inside, {d['outside']:.3g} mm outside)",
            "",
            "| n | row | inside mean | inside max | outside mean | outside max | fit (s) | used | kept |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
        ]
        for n, per in entry["sizes"].items():
            for name, r in per["rows"].items():
                if "error" in r:
                    lines.append(f"| {n} | {name} | failed: {r['error'][:80]} | | | | | | |")
                    continue
                lines.append(
                    f"| {n} | {name} | {r['inside']['mean_mm']:.3g} | {r['inside']['max_mm']:.3g} | "
                    f"{r['outside']['mean_mm']:.3g} | {r['outside']['max_mm']:.3g} | {r['fit_s']:.3g} | "
                    f"{r['n_used']} | {r['outliers_kept']}/{per['n_outliers']} |"
                )
    warned: dict = {}  # (row, warning's first words) -> the fits that raised it
    for key, entry in res.items():
        for n, per in entry["sizes"].items():
            for name, r in per["rows"].items():
                for w in r.get("warnings", []):
                    warned.setdefault((name, w.split(" (")[0].split(" before ")[0][:110]), []).append(f"{key} n={n}")
    lines += ["", "Warnings during the fits (full texts in the JSON):" + ("" if warned else " none.")]
    lines += [f"- `{name}`: {text} ({len(where)} fits: {', '.join(where)})" for (name, text), where in warned.items()]
    missing = [r for r in ROWS if r not in cfg["rows"]]
    if missing:
        lines += ["", f"Rows not run in this mode: {', '.join(missing)}."]
    lines += [
        "",
        "## Targets",
        "",
        f"At {CHECK_N} samples, mean errors: geometric scenario, each order-1 KBM route (`kbm_nominal`: the KBM learns "
        f"the whole DH error on the registered nominal; `dh_kbm`: the residual of the DH calibration) within "
        f"{GEOMETRIC_RATIO:g}x of `dh_calibration`; elastic scenario, the order-2 residual `dh_kbm_order2` "
        f">= {ELASTIC_GAIN:g}x better than `dh_calibration`; inside and outside the measured ranges. Timing: the "
        "`kbm_nominal` fit (kernel route, hyperparameters by evidence) of the 10-joint iCub.",
        "",
    ]
    lines += [f"- **{'OK' if c['ok'] else 'MISS'}** {c['target']}: {c['measured']}" for c in record["checks"]]
    return "\n".join(lines) + "\n"


def plot(record: dict, path: Path) -> Path | None:
    try:
        import matplotlib
    except ImportError:
        return None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    res = record["results"]
    keys = list(res)
    cols = len(record["settings"]["scenarios"])
    rows_n = math.ceil(len(keys) / cols)
    fig, axes = plt.subplots(rows_n, cols, figsize=(5.0 * cols, 3.8 * rows_n), squeeze=False)
    colors = dict(zip(ROWS, plt.rcParams["axes.prop_cycle"].by_key()["color"]))
    for ax, key in zip(axes.flat, keys):
        sizes = [int(n) for n in res[key]["sizes"]]
        for name in record["settings"]["rows"]:
            for region, style in (("inside", "-"), ("outside", "--")):
                pts = [
                    (n, res[key]["sizes"][str(n)]["rows"][name][region]["mean_mm"])
                    for n in sizes
                    if name in res[key]["sizes"][str(n)]["rows"]
                    and "error" not in res[key]["sizes"][str(n)]["rows"][name]
                ]
                if pts:
                    ax.plot(
                        *zip(*pts),
                        style,
                        marker="o",
                        ms=3,
                        color=colors.get(name),
                        label=name if region == "inside" else None,
                    )
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xticks(sizes)
        ax.xaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.yaxis.set_major_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
        ax.yaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlabel("measurements")
        ax.set_ylabel("mean error (mm)")
        ax.set_title(f"{key} ({res[key]['dof']} joints)")
        ax.grid(True, which="both", alpha=0.3)
    axes.flat[0].legend(fontsize=7)
    fig.suptitle("Held-out marker error vs measurements: solid inside, dashed outside the measured ranges", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="Panda only, 2 sizes, 4 rows (smoke run)")
    p.add_argument(
        "--out",
        default=None,
        help="output prefix: PREFIX.json, PREFIX.md and PREFIX.png "
        "(default benchmarks/results/calibration, or calibration_quick with --quick)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's default)")
    args = p.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(max(1, args.threads))
    cfg = settings(args.quick)
    out = Path(args.out) if args.out else DEFAULT_OUT.with_name("calibration_quick" if args.quick else "calibration")
    out.parent.mkdir(parents=True, exist_ok=True)
    log = lambda s: print(s, flush=True)  # noqa: E731
    start = time.perf_counter()
    record = dict(
        quick=args.quick,
        seed=args.seed,
        settings=cfg,
        threads_set=args.threads,
        environment=environment(load_average_at_start=list(os.getloadavg())),
        results=run(cfg, args.seed, log),
    )
    record["checks"] = checks(record)
    record["total_s"] = time.perf_counter() - start
    record["environment"]["load_average_at_end"] = list(os.getloadavg())
    png = plot(record, out.with_name(out.name + ".png"))
    record["plot"] = None if png is None else png.name
    json_path, md_path = write_record(record, out, markdown(record))
    log_checks(record["checks"], log)
    log(
        f"wrote {json_path}, {md_path}"
        + (f" and {png}" if png else " (matplotlib not installed: no plot)")
        + f" ({record['total_s']:.0f} s)"
    )
    return record


if __name__ == "__main__":
    main()
