"""Cross-validated calibration on real laser-tracker data: 36 poses of a FANUC R-2000iC/165F-class arm.

Run from the repository root::

    python benchmarks/bench_laser_tracker.py            # all three targets, LOO + 6-fold + leave-one-sweep-out
    python benchmarks/bench_laser_tracker.py --quick    # target 0, first 2 folds of 6-fold and of leave-one-sweep-out
    python benchmarks/bench_laser_tracker.py --root ../shared/data/external --out /tmp/laser_tracker

This is a benchmark script, not a test: a missed target is printed as ``MISS`` and never raises.

Data: :func:`kbm_torch.datasets.load_laser_tracker` (Boby & Klimchik; 36 poses, joint values and three
SMR targets measured by a laser tracker, in the tracker's frame). Each target is its own marker: every
learner is fitted per target on ``(theta (n, 6), x (n, 3))``; an error is the distance [mm] between a
held-out pose's predicted and measured target position, averaged over the held-out poses and the
targets (max: over both).

The poses are six single-joint sweeps of six poses each (J1; J2 with J3 = -J2; J3; J4; J5; J6), so three
splits are reported:

- ``loo``: leave one pose out (36 folds). Every held-out pose lies on a sweep whose other five poses
  are in training; at J4 and J6 = +-360 deg two poses are the same configuration.
- ``kfold6``: 6 folds of every 6th pose (each fold holds one pose of every sweep out).
- ``loso``: leave one sweep out (6 folds): the held-out sweep's joint never moves in training (J1 sweep
  out: all training poses have J1 = 47 deg; for the J3 sweep, J3 also moves in the J2 sweep, J3 = -J2,
  but the elbow's DH angle -(q2 + q3) does not), an extrapolation that only a model with a nominal can do.
- Twins: at J5 = 0 the J4 and J6 axes are collinear, so the J4 sweep (poses 18-23) and the J6 sweep
  (30-35) reach the same marker positions to 0.1-1.2 mm, and poses 18 / 23 / 30 / 35 are one
  configuration; a held-out pose of one of these sweeps has a physical twin in training in every
  split (leave one pose out, 6-fold, and leave one sweep out for J4 or J6): their errors are the
  lowest of every learner.

Nominal model: the FANUC R-2000iC/165F's catalogue dimensions (J1-J2 offset 312 mm, upper arm 1075 mm,
J3 offset 225 mm, forearm 1280 mm, J5 to flange 215 mm) as a standard DH chain in FANUC's world frame
(at J2 height), with FANUC's elbow coupling (the elbow's DH angle is ``-(q2 + q3)``: J3 is read
against the horizontal). The data hold no nominal model: the robot was identified from the authors'
scripts (which read the controller's poses in FANUC's W, P, R convention), from the coupling (the
J2 sweep with J3 = -J2 is a rigid rotation about the J2 axis) and from the sweep axes measured here
(their distances reproduce 312 / 1075 / 225 / 1280 mm to about 1 mm; recorded under
``identification``). The joint directions were read off the sweep axes' measured directions (on all 36
poses, held-out ones included: a small modelling leak into the nominal, which only fixes signs). The
registration (tracker frame and marker offset, :func:`kbm_torch.calibration.register`) is fitted on
the training poses of each fold.

Learners (all float64, fitted on the training poses of each fold only):

- ``mean``: the training mean (the floor any model must beat).
- ``nominal``: the nominal FK after registration.
- ``dh_calibration``: :class:`~kbm_torch.baselines.DHCalibration` of the 24 DH parameters, the base
  transform and the marker, started from the registered nominal (the classical geometric calibration).
- ``kbm_bayes``: ``KBM(6, 3).fit(method="bayes")``, no prior (kernel route, evidence hyperparameters).
- ``kbm_bayes_nominal``: the same with ``prior_mean`` = the registered nominal.
- ``kernel_kbm2_nominal``: ``KernelKBM(order=2, prior=registered nominal).fit(method="bayes")``.
- ``kbm_bayes_dh``: ``KBM(6, 3).fit(method="bayes", prior_mean=dh_calibration.predict)``.

The KBM rows need the kernel route (``kbm_torch.models.KernelKBM``); where it is missing they are
recorded as not run, with the reason.
"""

from __future__ import annotations

import argparse
import math
import os
import re
import sys
import time
import warnings
from pathlib import Path

import torch

from kbm_torch import KBM
from kbm_torch.baselines import DHCalibration
from kbm_torch.calibration import register
from kbm_torch.datasets import LaserTrackerData, load_laser_tracker, sweep_axes
from kbm_torch.robots import Robot, dh_to_urdf

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import environment, log_checks, write_record  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
DEFAULT_ROOT = REPO.parent / "shared" / "data" / "external"
DEFAULT_OUT = REPO / "benchmarks" / "results" / "laser_tracker"
F64 = torch.float64
H = math.pi / 2

# FANUC R-2000iC/165F, standard DH in the world frame at J2 height (metres, radians)
NOMINAL_DH = dict(
    a=[0.312, 1.075, 0.225, 0.0, 0.0, 0.0],
    alpha=[-H, 0.0, H, H, -H, 0.0],
    d=[0.0, 0.0, 0.0, -1.280, 0.0, -0.215],
    offset=[0.0, -H, 0.0, 0.0, 0.0, 0.0],
)
CATALOGUE_MM = dict(j1_j2_offset=312.0, upper_arm=1075.0, j3_offset=225.0, forearm=1280.0)


def elbow_coupling(dtype=F64) -> torch.Tensor:
    """``(6, 6)`` map from the controller's joints ``q`` to the DH angles ``p = C q``: ``p3 = -(q2 + q3)``."""
    c = torch.eye(6, dtype=dtype)
    c[2, 1] = c[2, 2] = -1.0
    return c


def nominal_robot() -> Robot:
    """The nominal arm as a :class:`~kbm_torch.robots.Robot` of the controller's joints (coupled elbow)."""
    urdf = dh_to_urdf(NOMINAL_DH["a"], NOMINAL_DH["alpha"], NOMINAL_DH["d"], NOMINAL_DH["offset"], name="fanuc_r2000ic")
    return Robot(urdf, "ee_link", "base_link", dtype=F64, coupling=elbow_coupling())


def kbm_kernel_route():
    """``(KBM, KernelKBM)`` where the kernel route is available, else a string saying why not."""
    try:
        from kbm_torch.models import KernelKBM
    except ImportError as err:
        return f"kbm_torch.models.KernelKBM is not available ({err})"
    return KBM, KernelKBM


# ------------------------------------------------------------------ identification from the sweeps
def identification(data: LaserTrackerData) -> dict:
    """Link lengths measured from the sweep axes (all poses; reported, not used by any learner)."""
    ax = sweep_axes(data)
    w, c = ax["direction"], ax["point"]
    order = [data.swept_joint(s) for s in range(data.n_sweeps)]
    if order != list(range(6)):
        return dict(note=f"sweeps move joints {order}, not J1..J6 in order: axes not compared")

    def normal_feet(i, j):
        """Points of axes i and j closest to each other, and the distance between the axes."""
        n = torch.linalg.cross(w[i], w[j])
        if float(n.norm()) < 1e-2:  # parallel to 0.6 deg: the feet are ill-determined, the distance is not
            d = c[j] - c[i]
            return c[i], c[j], float((d - w[i] * (w[i] @ d)).norm())
        a = torch.stack((w[i], -w[j]), dim=1)  # (3, 2): c_i + s w_i = c_j + u w_j
        s, u = torch.linalg.lstsq(a, (c[j] - c[i])[:, None]).solution[:, 0]
        pi, pj = c[i] + s * w[i], c[j] + u * w[j]
        return pi, pj, float((pj - pi).norm())

    _, _, d12 = normal_feet(0, 1)
    _, _, d23 = normal_feet(1, 2)
    _, foot34, d34 = normal_feet(2, 3)
    foot45, _, d45 = normal_feet(3, 4)
    _, _, d56 = normal_feet(4, 5)
    forearm = float((foot45 - foot34).norm())
    angle = lambda i, j: math.degrees(math.acos(min(1.0, abs(float(w[i] @ w[j])))))  # noqa: E731
    return dict(
        measured_mm=dict(
            j1_j2_offset=d12 * 1e3, upper_arm=d23 * 1e3, j3_offset=d34 * 1e3, forearm=forearm * 1e3, j4_j5=d45 * 1e3
        ),
        j5_j6_distance_mm=d56 * 1e3,
        axis_angles_deg={f"J{i + 1}-J{i + 2}": angle(i, i + 1) for i in range(5)},
        catalogue_mm=CATALOGUE_MM,
        rigid_residual_max_mm=float(ax["rigid_residual"].max()) * 1e3,
    )


# ------------------------------------------------------------------ folds and learners
def folds(data: LaserTrackerData, scheme: str) -> list[torch.Tensor]:
    """Held-out index sets of a split scheme: ``loo``, ``kfold6`` or ``loso``."""
    idx = torch.arange(data.n)
    if scheme == "loo":
        return [idx[i : i + 1] for i in range(data.n)]
    if scheme == "kfold6":
        return [idx[idx % 6 == k] for k in range(6)]
    if scheme == "loso":
        return [idx[data.sweep == s] for s in range(data.n_sweeps)]
    raise ValueError(f"expected scheme 'loo', 'kfold6' or 'loso', got {scheme!r}")


def registered_nominal(robot: Robot, theta: torch.Tensor, x: torch.Tensor):
    """The registration on the training poses and the registered nominal as a callable ``theta -> x``."""
    reg = register(robot, theta, x)

    def predict(t: torch.Tensor) -> torch.Tensor:
        return reg.apply(robot.pose(t.to(F64))).to(t)

    return reg, predict


def fit_learners(robot: Robot, theta: torch.Tensor, x: torch.Tensor, kernel) -> dict:
    """Every learner fitted on ``theta (n, 6), x (n, 3)``: name -> (predict, predict_std or None, info)."""
    out: dict = {}
    mean = x.mean(0)
    out["mean"] = (lambda t: mean.expand(t.shape[0], 3), None, {})
    reg, nominal = registered_nominal(robot, theta, x)
    out["nominal"] = (nominal, None, dict(registration_rms_mm=reg.rms * 1e3))
    c = elbow_coupling()
    dh = DHCalibration(
        dict(NOMINAL_DH, convention="standard"), base=reg.base, tool=reg.marker, fit_base=True, fit_tool=True
    ).fit(theta @ c.T, x)
    out["dh_calibration"] = (
        lambda t: dh.predict(t @ c.T),
        None,
        dict(train_rms_mm=dh.params_["rms_position_error_m"] * 1e3, rank=dh.params_["identifiability"]["rank"]),
    )
    if isinstance(kernel, str):
        return out
    kbm_cls, kernel_cls = kernel
    variants = {
        "kbm_bayes": lambda: kbm_cls(6, 3, dtype=F64).fit(theta, x, method="bayes"),
        "kbm_bayes_nominal": lambda: kbm_cls(6, 3, dtype=F64).fit(theta, x, method="bayes", prior_mean=nominal),
        "kernel_kbm2_nominal": lambda: kernel_cls(6, 3, order=2, prior=nominal, dtype=F64).fit(
            theta, x, method="bayes"
        ),
        "kbm_bayes_dh": lambda: kbm_cls(6, 3, dtype=F64).fit(
            theta, x, method="bayes", prior_mean=lambda t: out["dh_calibration"][0](t)
        ),
    }
    for name, make in variants.items():
        start = time.perf_counter()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            model = make()
        for w in caught:  # the learner's name first, for the record
            warnings.warn_explicit(f"{name}: {w.message}", w.category, w.filename, w.lineno)
        info = {"fit_s": time.perf_counter() - start}
        evidence = getattr(getattr(model, "fit_info_", None), "log_evidence", None)
        if evidence is not None:
            info["log_evidence"] = float(torch.as_tensor(evidence).sum())  # summed over the 3 outputs
        out[name] = (model.predict, lambda t, m=model: m.predict(t, return_std=True)[1], info)
    return out


def evaluate(
    data: LaserTrackerData, scheme: str, markers: list[int], robot: Robot, kernel, log, max_folds: int | None = None
) -> dict:
    """Held-out errors of every learner under one split scheme (its first ``max_folds`` folds; None: all)."""
    per: dict = {}  # learner -> list of (pose, marker, error_m, std_m or nan)
    infos: dict = {}
    start = time.perf_counter()
    caught_all: list[str] = []
    chosen = folds(data, scheme)[:max_folds]
    for held in chosen:
        train = torch.ones(data.n, dtype=torch.bool)
        train[held] = False
        for k in markers:
            x = data.targets[:, k]
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                learners = fit_learners(robot, data.theta[train], x[train], kernel)
            caught_all += [f"{type(w.message).__name__}: {w.message}" for w in caught]
            for name, (predict, predict_std, info) in learners.items():
                with torch.no_grad():
                    err = (predict(data.theta[held]) - x[held]).norm(dim=-1)  # (m,)
                    std = (
                        predict_std(data.theta[held]).norm(dim=-1)
                        if predict_std is not None
                        else torch.full_like(err, math.nan)
                    )
                per.setdefault(name, []).extend(
                    (int(i), k, float(e), float(s)) for i, e, s in zip(held.tolist(), err, std)
                )
                for key, v in info.items():
                    infos.setdefault(name, {}).setdefault(key, []).append(v)
    results = {}
    for name, rows in per.items():
        e = torch.tensor([r[2] for r in rows], dtype=F64)
        s = torch.tensor([r[3] for r in rows], dtype=F64)
        sweeps = data.sweep[torch.tensor([r[0] for r in rows])]
        r = dict(
            mean_mm=float(e.mean()) * 1e3,
            rms_mm=float(e.pow(2).mean().sqrt()) * 1e3,
            max_mm=float(e.max()) * 1e3,
            per_sweep_mean_mm=[
                float(e[sweeps == s_].mean()) * 1e3 if bool((sweeps == s_).any()) else None
                for s_ in range(data.n_sweeps)
            ],
            n_errors=len(rows),
        )
        if not bool(torch.isnan(s).all()):
            # predictive std of the 3-D position (sqrt of the summed per-axis variances) vs the error
            r["mean_predictive_std_mm"] = float(s.mean()) * 1e3
        for key, vals in infos.get(name, {}).items():
            r[f"{key}_median"] = float(torch.tensor(vals, dtype=F64).median())
        results[name] = r
        log(f"{scheme:6s} {name:20s}: mean {r['mean_mm']:8.3f} mm, rms {r['rms_mm']:8.3f}, max {r['max_mm']:8.3f}")
    warn_counts: dict = {}
    for w in caught_all:  # "Class: learner: text", grouped by the text up to its first number
        parts = w.split(": ", 2)
        head, text = ": ".join(parts[:-1]), parts[-1]
        key = f"{head}: " + re.split(r"\d", text, maxsplit=1)[0].rstrip(" (=") + " ..."
        warn_counts[key] = warn_counts.get(key, 0) + 1
    return dict(results=results, n_folds=len(chosen), seconds=time.perf_counter() - start, warnings=warn_counts)


# ------------------------------------------------------------------ record
def checks(record: dict) -> list[dict]:
    out = []
    runs = record["runs"]

    def row(scheme, name):
        return runs.get(scheme, {}).get("results", {}).get(name)

    for scheme in [s for s in ("loo", "kfold6") if s in runs]:
        mean, nominal, dh = row(scheme, "mean"), row(scheme, "nominal"), row(scheme, "dh_calibration")
        out.append(
            dict(
                target=f"{scheme}: the registered nominal beats the mean predictor by >= 10x",
                measured=f"{nominal['mean_mm']:.3g} mm vs {mean['mean_mm']:.4g} mm",
                ok=nominal["mean_mm"] * 10 <= mean["mean_mm"],
            )
        )
        out.append(
            dict(
                target=f"{scheme}: DH calibration beats the registered nominal",
                measured=f"{dh['mean_mm']:.3g} mm vs {nominal['mean_mm']:.3g} mm",
                ok=dh["mean_mm"] < nominal["mean_mm"],
            )
        )
        kbm = row(scheme, "kbm_bayes_nominal")
        if kbm is not None:
            out.append(
                dict(
                    target=f"{scheme}: KBM (kernel Bayes, nominal prior) within 1.2x of DH calibration",
                    measured=f"{kbm['mean_mm']:.3g} mm vs {dh['mean_mm']:.3g} mm = {kbm['mean_mm'] / dh['mean_mm']:.3g}",
                    ok=kbm["mean_mm"] <= 1.2 * dh["mean_mm"],
                )
            )
    if "loso" in runs:
        bare, prior = row("loso", "kbm_bayes"), row("loso", "kbm_bayes_nominal")
        if bare is not None and prior is not None:
            out.append(
                dict(
                    target="loso: the nominal prior keeps the KBM within 2x of the nominal on an unseen joint's sweep",
                    measured=f"{prior['mean_mm']:.3g} mm (no prior: {bare['mean_mm']:.4g} mm; nominal "
                    f"{row('loso', 'nominal')['mean_mm']:.3g} mm)",
                    ok=prior["mean_mm"] <= 2 * row("loso", "nominal")["mean_mm"],
                )
            )
    return out


LABELS = {
    "mean": "mean predictor (floor)",
    "nominal": "nominal + registration",
    "dh_calibration": "DH calibration (33 unknowns)",
    "kbm_bayes": "KBM kernel Bayes, no prior",
    "kbm_bayes_nominal": "KBM kernel Bayes, nominal prior",
    "kernel_kbm2_nominal": "KernelKBM order 2, nominal prior",
    "kbm_bayes_dh": "KBM kernel Bayes, DH-calibration prior",
}
SCHEME_LABELS = {"loo": "leave one pose out", "kfold6": "6-fold (every 6th pose)", "loso": "leave one sweep out"}


def markdown(record: dict) -> str:
    env, ident = record["environment"], record["identification"]
    cmd = "python benchmarks/bench_laser_tracker.py" + (" --quick" if record["quick"] else "")
    schemes = list(record["runs"])
    lines = [
        "# Laser-tracker calibration (real data): cross-validated held-out position error",
        "",
        f"Generated by `{cmd}` in {record['total_s']:.0f} s, float64. Data: Boby & Klimchik, 36 poses of a "
        "FANUC R-2000iC/165F-class arm, six single-joint sweeps, three SMR targets measured by a laser tracker; "
        f"targets used: {record['markers']} (each its own marker, 3 outputs)"
        + ("" if record["max_folds"] is None else f"; only the first {record['max_folds']} folds of each split")
        + ". Error: distance of the predicted "
        "to the measured target position on held-out poses, mean over poses and targets.",
        "",
        f"Machine: {env['cpu']}, {env['cores']} cores, torch threads {env['torch_num_threads']}; python "
        f"{env['python']}, torch {env['torch']}, kbm_torch {env['kbm_torch']} (git {env['git_commit']}"
        + (f", {len(env['package_dirty_files'])} uncommitted package files" if env["package_dirty_files"] else "")
        + ").",
        "",
        "Splits: leave one pose out (36 folds; at J4 and J6 = +-360 deg two poses are one configuration); 6-fold, "
        "every 6th pose (each fold holds one pose of every sweep out); leave one sweep out (6 folds: the held-out "
        "sweep's joint never moves in training; for J3, the elbow's DH angle -(q2 + q3) does not). Twins: at J5 = 0 "
        "the J4 and J6 axes are collinear, so the J4 sweep (poses 18-23) and the J6 sweep (30-35) reach the same "
        "marker positions to 0.1-1.2 mm: a held-out pose of either has a twin in training in every split. Nominal: "
        "the FANUC R-2000iC/165F catalogue dimensions as standard DH with FANUC's elbow coupling (`nominal_dh` in "
        "the JSON; joint signs read off the sweep axes of all 36 poses), registered (tracker frame + marker) on "
        "each fold's training poses; the data hold no nominal model (see Which robot).",
        "",
        "| learner | " + " | ".join(f"{SCHEME_LABELS[s]}: mean / max (mm)" for s in schemes) + " |",
        "| --- | " + " | ".join("---" for _ in schemes) + " |",
    ]
    names = [n for n in LABELS if any(n in record["runs"][s]["results"] for s in schemes)]
    for name in names:
        cells = []
        for s in schemes:
            r = record["runs"][s]["results"].get(name)
            cells.append("n/a" if r is None else f"{r['mean_mm']:.3g} / {r['max_mm']:.3g}")
        lines.append(f"| {LABELS[name]} | " + " | ".join(cells) + " |")
    if record.get("kbm_rows_not_run"):
        lines += ["", f"KBM rows not run: {record['kbm_rows_not_run']}."]
    if "loso" in record["runs"]:
        lines += [
            "",
            "Leave one sweep out, mean error (mm) per held-out sweep (J1; J2 with J3 = -J2; J3; J4; J5; J6):",
            "",
            "| learner | " + " | ".join(f"sweep {s}" for s in range(6)) + " |",
            "| --- | " + " | ".join("---" for _ in range(6)) + " |",
        ]
        for name in names:
            r = record["runs"]["loso"]["results"].get(name)
            if r is not None:
                cells = ["n/a" if v is None else f"{v:.3g}" for v in r["per_sweep_mean_mm"]]
                lines.append(f"| {LABELS[name]} | " + " | ".join(cells) + " |")
    std_rows = [
        (s, n, r) for s in schemes for n, r in record["runs"][s]["results"].items() if "mean_predictive_std_mm" in r
    ]
    if std_rows:
        lines += ["", "Predictive std of the Bayesian fits against their errors (mean over held-out poses, mm):", ""]
        lines += [
            f"- {SCHEME_LABELS[s]}, {LABELS.get(n, n)}: std {r['mean_predictive_std_mm']:.3g}, error {r['mean_mm']:.3g}"
            for s, n, r in std_rows
        ]
    if "measured_mm" in ident:
        m, c = ident["measured_mm"], ident["catalogue_mm"]
        lines += [
            "",
            "## Which robot",
            "",
            "Link lengths measured from the sweep axes (circle-point analysis on all 36 poses; not used by any "
            "learner) against the FANUC R-2000iC/165F catalogue: "
            + ", ".join(f"{k} {m[k]:.1f} mm ({c[k]:g})" for k in c)
            + f"; J4-J5 axis distance {m['j4_j5']:.2f} mm, J5-J6 {ident['j5_j6_distance_mm']:.2f} mm; axis angles "
            + ", ".join(f"{k} {v:.2f} deg" for k, v in ident["axis_angles_deg"].items())
            + f". Largest deviation of the three targets from a rigid motion within a sweep: "
            f"{ident['rigid_residual_max_mm']:.3f} mm (the measurement floor).",
        ]
    warned: dict = {}
    for s in schemes:
        for w, count in record["runs"][s]["warnings"].items():
            warned[w] = warned.get(w, 0) + count
    lines += ["", "Warnings during the fits: " + ("; ".join(f"{w} (x{n})" for w, n in warned.items()) or "none") + "."]
    lines += ["", "## Targets", ""]
    lines += [f"- **{'OK' if c['ok'] else 'MISS'}** {c['target']}: {c['measured']}" for c in record["checks"]]
    return "\n".join(lines) + "\n"


def plot(record: dict, path: Path) -> Path | None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    schemes = list(record["runs"])
    names = [n for n in LABELS if n != "mean" and any(n in record["runs"][s]["results"] for s in schemes)]
    fig, ax = plt.subplots(figsize=(9, 4))
    width = 0.8 / len(schemes)
    for j, s in enumerate(schemes):
        vals = [record["runs"][s]["results"].get(n, {}).get("mean_mm", math.nan) for n in names]
        ax.bar([i + j * width for i in range(len(names))], vals, width, label=SCHEME_LABELS[s])
    ax.set_xticks([i + 0.4 - width / 2 for i in range(len(names))])
    ax.set_xticklabels([LABELS[n] for n in names], rotation=20, ha="right", fontsize=8)
    ax.set_yscale("log")
    ax.set_ylabel("held-out error, mean (mm)")
    ax.set_title("Laser-tracker data (36 real poses): cross-validated position error")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument(
        "--quick", action="store_true", help="target 0 only, the first 2 folds of 6-fold and of leave-one-sweep-out"
    )
    p.add_argument("--root", default=str(DEFAULT_ROOT), help="directory holding laser_tracker_boby_klimchik/")
    p.add_argument(
        "--out",
        default=None,
        help="output prefix: PREFIX.json, PREFIX.md, PREFIX.png "
        "(default benchmarks/results/laser_tracker, or laser_tracker_quick with --quick)",
    )
    p.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's default)")
    args = p.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(max(1, args.threads))
    out = (
        Path(args.out) if args.out else DEFAULT_OUT.with_name("laser_tracker_quick" if args.quick else "laser_tracker")
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    log = lambda s: print(s, flush=True)  # noqa: E731
    start = time.perf_counter()
    data = load_laser_tracker(args.root)
    robot = nominal_robot()
    kernel = kbm_kernel_route()
    markers = [0] if args.quick else [0, 1, 2]
    schemes = ("kfold6", "loso") if args.quick else ("loo", "kfold6", "loso")
    max_folds = 2 if args.quick else None
    record = dict(
        quick=args.quick,
        markers=markers,
        threads_set=args.threads,
        environment=environment(),
        data=dict(source=os.path.relpath(data.source, REPO), n=data.n, sweeps=data.n_sweeps, info=data.info),
        nominal_dh=NOMINAL_DH,
        identification=identification(data),
        kbm_rows_not_run=kernel if isinstance(kernel, str) else None,
        max_folds=max_folds,
        runs={s: evaluate(data, s, markers, robot, kernel, log, max_folds) for s in schemes},
    )
    record["checks"] = checks(record)
    record["total_s"] = time.perf_counter() - start
    json_path, md_path = write_record(record, out, markdown(record))
    png = plot(record, out.with_name(out.name + ".png"))
    log_checks(record["checks"], log)
    log(f"wrote {json_path}, {md_path}" + (f", {png}" if png else "") + f" ({record['total_s']:.0f} s)")
    return record


if __name__ == "__main__":
    main()
