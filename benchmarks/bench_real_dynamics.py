"""Real robot inverse dynamics: per-joint nMSE of DBM, MLP, GP and rigid-body models on held-out blocks.

For each set of :mod:`kbm_torch.datasets` (SARCOS test file, UR10 pick-and-place, KUKA LWR and
Baxter trajectories) the rows are split by :func:`kbm_torch.datasets.contiguous_split`: 5 contiguous
test blocks holding 20 % of the rows (with a gap of ``--gap`` rows dropped from training on each side)
for the single recordings SARCOS and UR10, 2 of the 10 whole trajectories for KUKA and Baxter. A
validation part is carved out of the training rows the same way (1 block or 2 trajectories); it
picks the DBM's ridge and the residual row's weights, and nothing is chosen on the test rows. SARCOS is split inside its 4,449-row
test file, because the training file is not available here.

Learners (inputs ``x = [q, qd, qdd]``, outputs ``tau``; torques per joint scaled by the training
std and mean, put back before scoring):

- ``DBM``: ``kbm_torch.DBM(dof, structure="serial")`` fitted with ``method="kernel"`` on a random
  subset of ``dbm_n`` training rows; ``qd``, ``qdd`` divided per joint by their training RMS
  (the model is linear in them, so this only rescales weights and the ridge's effect); ridge from
  ``ridges`` by validation nMSE, fitted on a subset of ``dbm_val_n`` rows (the sizes are in :func:`settings`).
- ``DBM serial + friction``: the same with ``friction=True`` (viscous ``qd_j`` and Coulomb
  ``tanh(qd_j / 0.01)`` columns, ``qd_j`` in units of its training RMS), ridges ``friction_ridges``.
- ``DBM full + friction``: ``DBM(dof, structure="full", friction=True)``, kernel fit; its kernel has
  only 2 distinct factors, so it takes ``full_n`` rows; every ridge of ``full_ridges`` is fitted on those
  same rows and the one with the best validation nMSE is kept.
- ``LagrangianDBM + friction`` (UR10 only; the dof-7 QR does not fit in memory):
  ``LagrangianDBM(dof, friction=True).fit(ridge=, torque_scale=training std)`` on ``lagrangian_n``
  rows, each ridge of ``lagrangian_ridges`` fitted on those rows, the best on validation kept (each
  fit is a QR of ~10,000 columns: minutes on 2 cores, hence few rows and ridges; skipped in ``--quick``).
- ``training mean``: the reference every nMSE is read against (the test mean would score 1.0).
- ``MLP``: :class:`kbm_torch.baselines.MLPRegressor` (two hidden layers of 128, Adam, batches of 256,
  early stopping on a random 10 % of its training rows, at most ``mlp_seconds`` of training) on all
  training rows.
- ``GP``: :class:`kbm_torch.baselines.gp_torch.TorchGPRegressor`, exact, independent ARD-RBF GP per
  joint, on a random subset of ``gp_n`` training rows (hyperparameters on ``gp_hyper`` of them).
- ``URDF nominal``: the URDF's rigid-body dynamics (Pinocchio RNEA) as they are; and
  ``URDF nominal, affine``: per joint ``a_j tau_urdf + b_j`` fitted on the training rows (detects a
  unit / sign / offset convention; the ``a_j`` are reported).
- ``DBM full + friction + MLP / GP residuals and blends``:
  :class:`kbm_torch.models.dbm_residual.ResidualDynamics` with the ``DBM full + friction`` prior (the ridge
  that row chose), out-of-fold residuals of all training rows, an MLP and a GP on those residuals and an
  MLP and a GP on the torques (blends), combined per torque by convex weights chosen on the validation
  rows (:func:`run_residual`). It contains learners of the baselines' kinds: a DBM-led ensemble.
- ``rigid-body ID``: :class:`kbm_torch.baselines.dynamics_id.RigidBodyIdentification`, 10 inertial
  parameters per body + viscous, Coulomb and offset per joint, least squares on all training rows.
  Only for UR10 (example-robot-data ``ur_description/urdf/ur10_robot.urdf``) and Baxter
  (``baxter_description``, both arms compared); there is no URDF for SARCOS or the KUKA LWR here.

Every figure is also read against a reference of the same run: each row's mean nMSE over the training
mean's (``/ floor``), and per set the best DBM-family row over the best baseline row (``summary``: OK when
<= 1, else MISS). ``shift`` holds data numbers (train vs test torque mean / std, test rows outside the
training range of ``q`` / ``qd``) for sets where nothing beats the floor by much.

Output: ``<out>.json`` (every number) and ``<out>.md`` (the table). Wall times are for this machine
and run only.

    python benchmarks/bench_real_dynamics.py [--quick] [--sets sarcos ur10 kuka baxter] [--out PREFIX]
    python benchmarks/bench_real_dynamics.py --merge A.json B.json --out PREFIX   # one table from runs of some sets each
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import subprocess
import sys
import time
import warnings

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _machine import cpu_name  # noqa: E402

from kbm_torch import DBM, LagrangianDBM  # noqa: E402
from kbm_torch.baselines import MLPRegressor  # noqa: E402
from kbm_torch.datasets import LOADERS, contiguous_split, nmse  # noqa: E402
from kbm_torch.models.dbm_residual import ResidualDynamics, ResidualMLP  # noqa: E402

F64 = torch.float64
REPO = pathlib.Path(__file__).resolve().parents[1]
DEFAULT_ROOT = REPO.parent / "shared" / "data" / "external"
URDFS = {  # set -> list of (label, urdf path in example-robot-data, end link, root link)
    "ur10": [("UR10", "ur_description/urdf/ur10_robot.urdf", "wrist_3_link", "base_link")],
    "baxter": [
        ("Baxter left arm", "baxter_description/urdf/baxter.urdf", "left_gripper", "base"),
        ("Baxter right arm", "baxter_description/urdf/baxter.urdf", "right_gripper", "base"),
    ],
}
NO_URDF = {
    "sarcos": "no URDF of the SARCOS arm is available here",
    "kuka": "no URDF of the KUKA LWR (the data's robot) is available here",
}


def settings(quick: bool) -> dict:
    if quick:
        return dict(
            dbm_n=150,
            dbm_val_n=150,
            ridges=[1e-1, 1.0],
            friction_ridges=[1e-1, 1.0],
            full_ridges=[1e-1, 1.0],
            full_n=200,
            mlp_seconds=1.0,
            mlp_epochs=10,
            gp_n=150,
            gp_hyper=100,
            gp_iter=5,
            id_n=1000,
            test_max=120,
            val_max=60,
            gap=20,
            lagrangian_sets=[],
            lagrangian_n=0,
            lagrangian_ridges=[],
            residual_folds=3,
            residual_val_max=60,
            residual_mlp_seconds=1.0,
            residual_mlp_epochs=10,
        )
    # sized for a shared 2-core machine (DBM.predict of the 7-dof serial basis costs ~0.06 s per row there)
    # the friction rows' grids span 1e-3 to 1e4 (first runs picked both ends of narrower grids: 0.1 on SARCOS, 100 on UR10 and
    # KUKA); the full kernel is cheap (6,000 rows: ~15 s a fit, 1.2 GB), the Lagrangian is a QR of 9,959 columns (minutes a
    # fit): 1,000 rows, 3 ridges
    wide = [1e-3, 1e-2, 1e-1, 1.0, 10.0, 100.0, 1e3, 1e4]
    return dict(
        dbm_n=2000,
        dbm_val_n=600,
        ridges=[1e-3, 1e-2, 1e-1, 1.0, 10.0, 100.0],
        friction_ridges=wide,
        full_ridges=wide,
        full_n=6000,
        mlp_seconds=120.0,
        mlp_epochs=2000,
        gp_n=1500,
        gp_hyper=400,
        gp_iter=50,
        id_n=None,
        test_max=1500,
        val_max=300,
        gap=50,
        lagrangian_sets=["ur10"],
        lagrangian_n=1000,
        lagrangian_ridges=[1e-4, 1e-2, 1.0],
        residual_folds=3,
        residual_val_max=1000,
        residual_mlp_seconds=90.0,
        residual_mlp_epochs=2000,
    )


def _cap(idx: torch.Tensor, m, gen) -> torch.Tensor:
    """At most ``m`` of the indices, evenly spaced over them (every learner is scored on the same rows)."""
    if m is None or idx.numel() <= m:
        return idx
    return idx[torch.linspace(0, idx.numel() - 1, m).round().long()]


def _subset(idx: torch.Tensor, m, gen) -> torch.Tensor:
    if m is None or idx.numel() <= m:
        return idx
    return idx[torch.randperm(idx.numel(), generator=gen)[:m]].sort().values


class Scaler:
    """Per-joint scales from the training rows: tau -> (tau - mean) / std, qd, qdd -> / RMS."""

    def __init__(self, d, rows):
        self.t_mean, self.t_std = d.tau[rows].mean(0), d.tau[rows].std(0)
        self.v = d.qd[rows].pow(2).mean(0).sqrt().clamp_min(1e-12)
        self.a = d.qdd[rows].pow(2).mean(0).sqrt().clamp_min(1e-12)

    def inputs(self, d, rows):
        return d.q[rows], d.qd[rows] / self.v, d.qdd[rows] / self.a

    def target(self, d, rows):
        return (d.tau[rows] - self.t_mean) / self.t_std

    def back(self, y):
        return y * self.t_std + self.t_mean


def _row(model, d, test, pred, seconds_fit, seconds_pred, n_train, **extra):
    e = nmse(pred.to(F64), d.tau[test])
    return dict(
        model=model,
        n_train=int(n_train),
        n_test=int(test.numel()),
        nmse=e.tolist(),
        mean_nmse=float(e.mean()),
        fit_seconds=seconds_fit,
        predict_seconds=seconds_pred,
        **extra,
    )


class RawScaler(Scaler):
    """Raw ``q, qd, qdd`` and torques (for fits that take a ``torque_scale``); the training std is kept.

    The Lagrangian model ties the ``qd_j qd_k`` terms to the derivatives of the ``qdd_k`` terms'
    ``M(q)``, and has no constant torque: rescaling ``qd``, ``qdd`` per joint or centring the
    torques would take the data out of its space.
    """

    def inputs(self, d, rows):
        return d.q[rows], d.qd[rows], d.qdd[rows]

    def target(self, d, rows):
        return d.tau[rows]

    def back(self, y):
        return y


def _dbm_variant(d, train, val, test, cfg, gen, log, *, label, make, ridges, n_select, n_fit, scaler=Scaler):
    """Ridge from ``ridges`` by validation mean nMSE, then the final fit; one benchmark row.

    ``make(ridge, rows, sc)`` returns a fitted model. The selection fits use ``n_select`` random
    training rows; with ``n_fit == n_select`` they are the final rows too and the best one is kept,
    otherwise the chosen ridge is refitted on ``n_fit`` rows.
    """
    sc = scaler(d, train)
    fit_rows = _subset(train, n_select, gen)
    val_rows = _cap(val, cfg["val_max"], gen)
    t0 = time.perf_counter()
    scores, best_model = {}, None
    for ridge in ridges:
        m = make(ridge, fit_rows, sc)
        scores[ridge] = float(nmse(sc.back(m.predict(*sc.inputs(d, val_rows))), d.tau[val_rows]).mean())
        log(f"    {label} ridge {ridge:g}: validation mean nMSE {scores[ridge]:.4f}")
        if ridge == min(scores, key=scores.get):
            best_model = m
    best = min(scores, key=scores.get)
    select_seconds = time.perf_counter() - t0
    if n_fit == n_select:
        m, rows, fit_s = best_model, fit_rows, select_seconds / len(scores)
    else:
        rows = _subset(train, n_fit, gen)
        t0 = time.perf_counter()
        m = make(best, rows, sc)
        fit_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    pred = sc.back(m.predict(*sc.inputs(d, test)))
    pred_s = time.perf_counter() - t0
    return _row(
        label,
        d,
        test,
        pred,
        fit_s,
        pred_s,
        rows.numel(),
        ridge=best,
        validation_mean_nmse=scores,
        ridge_selection_seconds=select_seconds,
        n_select=int(fit_rows.numel()),
        n_parameters=m.n_parameters,
    )


MEMORY = 6 * 2**30  # the 6,000-row full kernel needs ~1.2 GB; the bound only guards against oversized settings


def _kernel_dbm(d, structure, friction):
    def make(ridge, rows, sc):
        return DBM(d.dof, structure=structure, friction=friction, dtype=F64).fit(
            *sc.inputs(d, rows), sc.target(d, rows), method="kernel", ridge=ridge, max_memory=MEMORY
        )

    return make


def run_dbm(d, train, val, test, cfg, gen, log):
    return _dbm_variant(
        d,
        train,
        val,
        test,
        cfg,
        gen,
        log,
        label="DBM (serial, kernel ridge)",
        make=_kernel_dbm(d, "serial", False),
        ridges=cfg["ridges"],
        n_select=cfg["dbm_val_n"],
        n_fit=cfg["dbm_n"],
    )


def run_dbm_serial_friction(d, train, val, test, cfg, gen, log):
    return _dbm_variant(
        d,
        train,
        val,
        test,
        cfg,
        gen,
        log,
        label="DBM serial + friction (kernel)",
        make=_kernel_dbm(d, "serial", True),
        ridges=cfg["friction_ridges"],
        n_select=cfg["dbm_val_n"],
        n_fit=cfg["dbm_n"],
    )


def run_dbm_full_friction(d, train, val, test, cfg, gen, log):
    return _dbm_variant(
        d,
        train,
        val,
        test,
        cfg,
        gen,
        log,
        label="DBM full + friction (kernel)",
        make=_kernel_dbm(d, "full", True),
        ridges=cfg["full_ridges"],
        n_select=cfg["full_n"],
        n_fit=cfg["full_n"],
    )


def run_lagrangian(d, train, val, test, cfg, gen, log):
    """``LagrangianDBM(dof, friction=True)`` on raw samples with ``torque_scale`` = the torques' training std per joint."""

    def make(ridge, rows, sc):
        return LagrangianDBM(d.dof, friction=True, dtype=F64).fit(
            *sc.inputs(d, rows), sc.target(d, rows), ridge=ridge, torque_scale=sc.t_std
        )

    return _dbm_variant(
        d,
        train,
        val,
        test,
        cfg,
        gen,
        log,
        label="LagrangianDBM + friction",
        make=make,
        ridges=cfg["lagrangian_ridges"],
        n_select=cfg["lagrangian_n"],
        n_fit=cfg["lagrangian_n"],
        scaler=RawScaler,
    )


def run_mlp(d, train, val, test, cfg, gen, log):
    x = lambda r: torch.cat([d.q[r], d.qd[r], d.qdd[r]], 1)
    mlp = MLPRegressor(
        hidden=128, max_epochs=cfg["mlp_epochs"], patience=30, batch_size=256, time_limit=cfg["mlp_seconds"], seed=0
    )
    mlp.fit(x(train), d.tau[train])
    t0 = time.perf_counter()
    pred = mlp.predict(x(test))
    return _row(
        "MLP (2x128, early stopping)",
        d,
        test,
        pred,
        mlp.fit_seconds_,
        time.perf_counter() - t0,
        train.numel(),
        epochs=mlp.epochs_run,
        time_limited=bool(mlp.epochs_run < cfg["mlp_epochs"] and mlp.fit_seconds_ >= cfg["mlp_seconds"]),
    )


def run_mean(d, train, val, test, cfg, gen, log):
    """Reference: the training mean of each joint's torque (nMSE above 1 when train and test means differ)."""
    pred = d.tau[train].mean(0).expand(test.numel(), d.dof)
    return _row("training mean (reference)", d, test, pred, 0.0, 0.0, train.numel())


def run_gp(d, train, val, test, cfg, gen, log):
    from kbm_torch.baselines.gp_torch import TorchGPRegressor

    x = lambda r: torch.cat([d.q[r], d.qd[r], d.qdd[r]], 1)
    gp = TorchGPRegressor(max_train=cfg["gp_n"], n_hyper=cfg["gp_hyper"], n_iter=cfg["gp_iter"], seed=0)
    gp.fit(x(train), d.tau[train])
    t0 = time.perf_counter()
    pred = gp.predict(x(test))
    return _row(
        "GP (GPyTorch exact, ARD RBF)",
        d,
        test,
        pred,
        gp.fit_seconds_,
        time.perf_counter() - t0,
        gp.n_train_,
        n_hyper=gp.params_["n_hyper"],
    )


RESIDUAL_LABEL = "DBM full + friction + MLP / GP residuals and blends (convex weights chosen on validation)"


def run_residual(d, train, val, test, cfg, gen, log, *, ridge):
    """:class:`kbm_torch.models.dbm_residual.ResidualDynamics`: the ``DBM full + friction`` prior with the
    ridge its own row chose on validation, fitted on at most ``full_n`` evenly spaced training rows; out-of-fold
    residuals of all training rows (``residual_folds`` contiguous folds); four candidates: a plain-torch MLP (2x128,
    early stopping on validation) and the GPyTorch GP (``gp_n`` rows) fitted to those residuals, and the same two
    fitted to the torques (blends); per torque, weights of the four (tenths, >= 0, summing to at most 1, the rest
    on the prior: ``combine="simplex"``) with the smallest MSE on the validation rows (at most
    ``residual_val_max``), or the prior alone where they do not lower its validation MSE. The
    blend candidates make this row a DBM-led ensemble that contains an MLP and a GP of its own."""
    from kbm_torch.baselines.gp_torch import TorchGPRegressor

    sc = Scaler(d, train)
    val_rows = _cap(val, cfg["residual_val_max"], gen)
    residual = {
        "MLP": ResidualMLP(
            128, 2, max_epochs=cfg["residual_mlp_epochs"], patience=50, time_limit=cfg["residual_mlp_seconds"], seed=0
        ),
        "GP": TorchGPRegressor(max_train=cfg["gp_n"], n_hyper=cfg["gp_hyper"], n_iter=cfg["gp_iter"], seed=0),
    }
    mlp_blend = ResidualMLP(
        128, 2, max_epochs=cfg["residual_mlp_epochs"], patience=50, time_limit=cfg["residual_mlp_seconds"], seed=1
    )
    gp_blend = TorchGPRegressor(max_train=cfg["gp_n"], n_hyper=cfg["gp_hyper"], n_iter=cfg["gp_iter"], seed=1)
    residual.update({"MLP blend": mlp_blend, "GP blend": gp_blend})
    model = ResidualDynamics(
        DBM(d.dof, structure="full", friction=True, dtype=F64),
        residual,
        n_folds=cfg["residual_folds"],
        max_prior_samples=cfg["full_n"],
        blend=["MLP blend", "GP blend"],
        combine="simplex",
    )
    t0 = time.perf_counter()
    model.fit(
        *sc.inputs(d, train),
        sc.target(d, train),
        validation=(*sc.inputs(d, val_rows), sc.target(d, val_rows)),
        prior_options=dict(method="kernel", ridge=ridge, max_memory=MEMORY),
    )
    fit_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    pred = sc.back(model.predict(*sc.inputs(d, test)))
    pred_s = time.perf_counter() - t0
    rec = model.validation_
    mlp = model.residuals["MLP"]
    return _row(
        RESIDUAL_LABEL,
        d,
        test,
        pred,
        fit_s,
        pred_s,
        train.numel(),
        prior_ridge=ridge,
        prior_n_train=int(min(cfg["full_n"], train.numel())),
        n_folds=rec["n_folds"],
        n_validation=int(val_rows.numel()),
        choice=model.choice_,
        prior_validation_nmse=rec["prior_validation_nmse"],
        validation_nmse=rec["validation_nmse"],
        residual_validation_nmse=rec["residual_validation_nmse"],
        mlp_epochs=mlp.epochs_run,
        mlp_seconds=mlp.fit_seconds_,
        gp_n_train=residual["GP"].n_train_,
        stack_coef=rec["stack_coef"],
        mlp_blend_epochs=mlp_blend.epochs_run,
    )


def shift_diagnostics(d, train, val, test) -> dict:
    """Numbers for "is the test part like the training part": per joint the torques' mean and std on train and
    test, the test mean's distance from the training mean in training stds, the share of test rows outside
    the training range of ``q`` / ``qd``, and the training mean's nMSE on validation (vs test in the table)."""
    tr, te = d.tau[train], d.tau[test]
    out = dict(
        tau_train_mean=tr.mean(0).tolist(),
        tau_train_std=tr.std(0).tolist(),
        tau_test_mean=te.mean(0).tolist(),
        tau_test_std=te.std(0).tolist(),
        tau_mean_shift_in_train_std=((te.mean(0) - tr.mean(0)) / tr.std(0)).tolist(),
        tau_std_ratio_test_over_train=(te.std(0) / tr.std(0)).tolist(),
        training_mean_validation_nmse=nmse(d.tau[train].mean(0).expand(val.numel(), d.dof), d.tau[val]).tolist(),
    )
    for name in ("q", "qd", "qdd"):
        x, xt = getattr(d, name)[train], getattr(d, name)[test]
        outside = (xt < x.min(0).values) | (xt > x.max(0).values)
        out[f"{name}_test_outside_train_range"] = outside.double().mean(0).tolist()
        out[f"{name}_test_rows_outside_any_joint"] = float(outside.any(1).double().mean())
    return out


def run_rigid_body(d, train, val, test, cfg, gen, log):
    from kbm_torch.baselines.dynamics_id import RigidBodyIdentification
    from kbm_torch.robots import example_robot_data_path, from_urdf

    rows_out, chosen, nominal_train = [], None, {}
    robots = {}
    fit_rows = _subset(train, cfg["id_n"], gen)
    for label, rel, end, root in URDFS[d.name]:
        robot = from_urdf(example_robot_data_path(rel), end, root, dtype=F64)
        if d.joint_names is not None and list(robot.joint_names) != list(d.joint_names):
            raise ValueError(f"{label}: URDF joints {robot.joint_names} differ from the data's {d.joint_names}")
        robots[label] = robot
        t0 = time.perf_counter()
        pred = robot.inverse_dynamics(d.q[test], d.qd[test], d.qdd[test])
        pred_s = time.perf_counter() - t0
        rows_out.append(_row(f"URDF nominal ({label})", d, test, pred, 0.0, pred_s, 0, joint_names=robot.joint_names))
        # per-joint affine map of the nominal torques, fitted on the training rows
        t0 = time.perf_counter()
        nom_tr = robot.inverse_dynamics(d.q[fit_rows], d.qd[fit_rows], d.qdd[fit_rows])
        nominal_train[label] = float(nmse(nom_tr, d.tau[fit_rows]).mean())
        coef = []
        for j in range(d.dof):
            a = torch.stack([nom_tr[:, j], torch.ones_like(nom_tr[:, j])], 1)
            coef.append(torch.linalg.lstsq(a, d.tau[fit_rows, j : j + 1]).solution[:, 0])
        coef = torch.stack(coef)  # (dof, 2)
        fit_s = time.perf_counter() - t0
        rows_out.append(
            _row(
                f"URDF nominal, per-joint affine ({label})",
                d,
                test,
                pred * coef[:, 0] + coef[:, 1],
                fit_s,
                pred_s,
                fit_rows.numel(),
                scale=coef[:, 0].tolist(),
                offset=coef[:, 1].tolist(),
            )
        )
    # identification with the URDF that fits the training rows better (Baxter: the arms are mirror images)
    chosen = min(nominal_train, key=nominal_train.get)
    labels = list(robots)
    if len(labels) == 2:
        a, b = (robots[k].inverse_dynamics(d.q[test[:500]], d.qd[test[:500]], d.qdd[test[:500]]) for k in labels)
        arms_max_abs_difference = float((a - b).abs().max())
    else:
        arms_max_abs_difference = None
    ident = RigidBodyIdentification(robots[chosen], friction=("viscous", "coulomb", "offset"))
    ident.fit(d.q[fit_rows], d.qd[fit_rows], d.qdd[fit_rows], d.tau[fit_rows])
    t0 = time.perf_counter()
    pred = ident.predict(d.q[test], d.qd[test], d.qdd[test])
    rows_out.append(
        _row(
            f"rigid-body ID + friction ({chosen})",
            d,
            test,
            pred,
            ident.fit_seconds_,
            time.perf_counter() - t0,
            fit_rows.numel(),
            rank=ident.rank_,
            n_parameters=ident.n_parameters,
        )
    )
    return rows_out, dict(
        urdf_choice=chosen,
        nominal_train_mean_nmse=nominal_train,
        arms_max_abs_torque_difference_on_500_test_rows=arms_max_abs_difference,
    )


def run_set(name, root, cfg, seed, log):
    d = LOADERS[name](root)
    gen = torch.Generator().manual_seed(seed)
    n_blocks = 5
    train, test = contiguous_split(d, test_fraction=0.2, n_blocks=n_blocks, gap=cfg["gap"], seed=seed)
    train, val = contiguous_split(d, test_fraction=0.2, n_blocks=1, gap=cfg["gap"], seed=seed + 1, rows=train)
    test_all = test
    test = _cap(test, cfg["test_max"], gen)
    log(f"{name}: {d.n} rows, dof {d.dof}, train {train.numel()}, validation {val.numel()}, test {test.numel()}")
    rec = dict(
        set=name,
        source=d.source,
        n_rows=d.n,
        dof=d.dof,
        dt=d.dt,
        loader_info=d.info,
        n_train=int(train.numel()),
        n_validation=int(val.numel()),
        n_test=int(test.numel()),
        n_test_blocks_rows=int(test_all.numel()),
        test_trajectories=sorted(set(d.trajectory[test].tolist())) if d.n_trajectories > 1 else None,
        test_variance=d.tau[test].var(0, unbiased=False).tolist(),
        results=[],
    )
    # every learner trains on the training rows only; the validation rows pick the DBM ridge
    learners = [run_mean, run_dbm, run_dbm_serial_friction, run_dbm_full_friction]
    learners += [run_lagrangian] if name in cfg["lagrangian_sets"] else []
    for fn in learners + [run_mlp, run_gp]:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            r = fn(d, train, val, test, cfg, gen, log)
        log(f"  {r['model']}: mean nMSE {r['mean_nmse']:.4f} (fit {r['fit_seconds']:.1f} s on {r['n_train']})")
        rec["results"].append(r)
    full = next(r for r in rec["results"] if r["model"] == "DBM full + friction (kernel)")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = run_residual(d, train, val, test, cfg, gen, log, ridge=full["ridge"])
    log(
        f"  {r['model']}: mean nMSE {r['mean_nmse']:.4f} (fit {r['fit_seconds']:.1f} s on {r['n_train']}; {r['choice']})"
    )
    rec["results"].append(r)
    if name in URDFS:
        rows, extra = run_rigid_body(d, train, val, test, cfg, gen, log)
        for r in rows:
            log(f"  {r['model']}: mean nMSE {r['mean_nmse']:.4f}")
        rec["results"] += rows
        rec["rigid_body"] = extra
    else:
        rec["rigid_body"] = {"skipped": NO_URDF[name]}
    rec["shift"] = shift_diagnostics(d, train, val, test)
    rec["summary"] = summary(rec)
    return rec


def is_dbm_family(model: str) -> bool:
    return model.startswith("DBM") or model.startswith("LagrangianDBM")


def summary(s) -> dict:
    """Ratios inside one set's run: each learner's mean nMSE over the training-mean floor, and the best
    DBM-family row over the best baseline row (MLP, GP, URDF nominal / affine, rigid-body ID); OK when <= 1."""
    res = s["results"]
    floor = next(r for r in res if r["model"].startswith("training mean"))["mean_nmse"]
    dbm = min((r for r in res if is_dbm_family(r["model"])), key=lambda r: r["mean_nmse"])
    base = min(
        (r for r in res if not is_dbm_family(r["model"]) and not r["model"].startswith("training mean")),
        key=lambda r: r["mean_nmse"],
    )
    ratio = dbm["mean_nmse"] / base["mean_nmse"]
    alone = min(
        (r for r in res if is_dbm_family(r["model"]) and r["model"] != RESIDUAL_LABEL), key=lambda r: r["mean_nmse"]
    )
    return dict(
        best_dbm_alone=alone["model"],
        best_dbm_alone_mean_nmse=alone["mean_nmse"],
        ratio_best_dbm_alone_over_best_baseline=alone["mean_nmse"] / base["mean_nmse"],
        floor_mean_nmse=floor,
        vs_floor={r["model"]: r["mean_nmse"] / floor for r in res},
        best_dbm_family=dbm["model"],
        best_dbm_family_mean_nmse=dbm["mean_nmse"],
        best_baseline=base["model"],
        best_baseline_mean_nmse=base["mean_nmse"],
        ratio_best_dbm_family_over_best_baseline=ratio,
        verdict="OK" if ratio <= 1.0 else "MISS",
    )


def _git():
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout.strip()
        return sha
    except OSError:
        return None


def markdown(record) -> str:
    cfg = record["settings"]
    lines = [
        "# Real robot inverse dynamics: nMSE per joint on held-out contiguous blocks",
        "",
        f"Generated by `python benchmarks/bench_real_dynamics.py{' --quick' if record['quick'] else ''}` "
        f"(commit {record['git_commit']}, {record['cpu']}, {record['threads']} threads, total {record['total_seconds']:.0f} s).",
        "nMSE = MSE / variance of the test torques (1.0 = predicting the test mean). Split: SARCOS and UR10 5 contiguous "
        f"test blocks (20 % of rows, {cfg['gap']} rows dropped on each side), KUKA and Baxter 2 whole held-out trajectories; "
        "validation (for the DBM ridges and the residual row's weights only) carved out of the training part the same way. "
        "SARCOS: only the 4,449-row test "
        "file is available, so all of its numbers come from splitting that file.",
        f"Every learner is scored on the same rows: {'all' if cfg['test_max'] is None else 'at most ' + str(cfg['test_max']) + ' evenly spaced'} "
        "rows of the test blocks / trajectories. Train rows: what the learner was fitted on (DBM and GP: random subsets "
        f"of the training part: DBM serial {cfg['dbm_n']} (ridge chosen with fits on {cfg['dbm_val_n']}), DBM full + friction "
        f"up to {cfg['full_n']} (all of a smaller training part), LagrangianDBM {cfg['lagrangian_n']} (UR10 only), GP {cfg['gp_n']} rows). Every DBM ridge is chosen "
        f"on the validation part ({'all' if cfg['val_max'] is None else 'at most ' + str(cfg['val_max'])} of its rows), never on the test rows; "
        "the chosen ridge and every candidate's validation nMSE are under each table. Wall times are for this run on this (shared) machine; "
        "a DBM's fit [s] is its final fit (or, when the selection fits are the final rows, their mean).",
    ]
    if record.get("note"):
        lines.append(f"Run note: {record['note']}")
    if record.get("merged_from"):
        lines.append(
            f"Merged with `--merge` from {len(record['merged_from'])} runs (sets "
            + "; ".join(record.get("merged_sets", []))
            + f"), the first with {record['threads']} torch thread(s) "
            "(`OMP_NUM_THREADS`; see the JSON for each run)."
        )
    lines += [
        "",
        "## Summary: best DBM-family row vs best baseline row, measured in the same run",
        "",
        "DBM family: every `DBM ...` and `LagrangianDBM ...` row; baselines: MLP, GP, URDF nominal (as is / per-joint "
        "affine) and rigid-body identification. Both sides take their best row on the test rows; ratio = DBM-family / "
        "baseline mean nMSE, OK when <= 1. Floor = the training mean's nMSE on the same test rows (> 1 when the test "
        "torques' mean differs from the training one). The residual row contains an MLP and a GP of its own (as residuals "
        "and as blend partners), so the last column gives the best DBM row without it.",
        "",
        "| set | best DBM-family row | mean nMSE | best baseline row | mean nMSE | ratio | verdict | DBM-family / floor | baseline / floor | best DBM row without the residual row: ratio |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for s in record["sets"]:
        sm = summary(s)
        f = sm["floor_mean_nmse"]
        lines.append(
            f"| {s['set']} | {sm['best_dbm_family']} | {sm['best_dbm_family_mean_nmse']:.4f} | {sm['best_baseline']} | "
            f"{sm['best_baseline_mean_nmse']:.4f} | {sm['ratio_best_dbm_family_over_best_baseline']:.3f} | "
            f"{sm['verdict']} | {sm['best_dbm_family_mean_nmse'] / f:.3f} | {sm['best_baseline_mean_nmse'] / f:.3f} | "
            f"{sm['best_dbm_alone']}: {sm['ratio_best_dbm_alone_over_best_baseline']:.3f} |"
        )
    lines.append("")
    for s in record["sets"]:
        sm = summary(s)
        lines += [
            f"## {s['set']} ({s['dof']} dof, {s['n_rows']} rows; train {s['n_train']}, validation {s['n_validation']}, "
            f"test {s['n_test']})",
            "",
        ]
        if s["set"] in ("kuka", "baxter"):
            lines += [
                f"dt estimated {s['dt']:.6f} s; qdd by central differences of qd; test trajectories {s['test_trajectories']}.",
                "",
            ]
        head = (
            "| model | train rows | mean nMSE | / floor | "
            + " | ".join(f"j{j + 1}" for j in range(s["dof"]))
            + " | fit [s] | predict [s] |"
        )
        lines += [head, "|" + "---|" * (s["dof"] + 6)]
        for r in s["results"]:
            lines.append(
                f"| {r['model']} | {r['n_train']} | {r['mean_nmse']:.4f} | {r['mean_nmse'] / sm['floor_mean_nmse']:.3f} | "
                + " | ".join(f"{v:.4f}" for v in r["nmse"])
                + f" | {r['fit_seconds']:.1f} | {r['predict_seconds']:.1f} |"
            )
        rb = s["rigid_body"]
        lines.append("")
        if "skipped" in rb:
            lines.append(f"Rigid-body rows: {rb['skipped']}.")
        else:
            for r in s["results"]:
                if "scale" in r:
                    lines.append(
                        f"{r['model']}: scale a_j = "
                        + ", ".join(f"{v:.3f}" for v in r["scale"])
                        + "; offset b_j = "
                        + ", ".join(f"{v:.2f}" for v in r["offset"])
                        + "."
                    )
                if "rank" in r:
                    lines.append(
                        f"{r['model']}: {r['n_parameters']} parameters, rank {r['rank']} (identifiable combinations)."
                    )
            if rb.get("arms_max_abs_torque_difference_on_500_test_rows") is not None:
                lines.append(
                    f"Left vs right arm URDF: largest torque difference {rb['arms_max_abs_torque_difference_on_500_test_rows']:.2e} N m "
                    "on 500 test rows (mirror-image arms: the data cannot tell which arm it is)."
                )
        lines.append(
            f"Best DBM-family / best baseline: {sm['best_dbm_family_mean_nmse']:.4f} / {sm['best_baseline_mean_nmse']:.4f} = "
            f"{sm['ratio_best_dbm_family_over_best_baseline']:.3f} ({sm['verdict']}); / floor = mean nMSE over the training "
            f"mean's {sm['floor_mean_nmse']:.4f}."
        )
        for r in s["results"]:
            if "choice" in r:
                lines.append(
                    f"{r['model']}: prior ridge {r['prior_ridge']:g} (from the DBM full + friction row), prior on "
                    f"{r['prior_n_train']} rows, out-of-fold residuals of {r['n_train']} rows ({r['n_folds']} contiguous folds), "
                    f"weights (>= 0, sum <= 1, the rest on the prior) chosen on {r['n_validation']} validation rows, per joint ["
                    + "; ".join(
                        "prior alone" if c is None else ", ".join(f"{k} {w[j]:.1f}" for k, w in r["stack_coef"].items())
                        for j, c in enumerate(r["choice"])
                    )
                    + "]"
                    + "; validation nMSE prior alone "
                    + ", ".join(f"{v:.4f}" for v in r["prior_validation_nmse"])
                    + " -> chosen "
                    + ", ".join(f"{v:.4f}" for v in r["validation_nmse"])
                    + f" (mean {sum(r['validation_nmse']) / len(r['validation_nmse']):.4f} on validation vs {r['mean_nmse']:.4f} "
                    f"on test; residual MLP {r['mlp_epochs']} epochs, {r['mlp_seconds']:.0f} s; blend MLP "
                    f"{r['mlp_blend_epochs']} epochs; GPs on {r['gp_n_train']} rows)."
                )
            if "epochs" in r:
                lines.append(
                    f"MLP: {r['epochs']} epochs"
                    + (" (stopped by the time limit)." if r.get("time_limited") else " (early stopping).")
                )
            if "ridge" in r:
                per = "in all (shared by the torques)" if r["model"].startswith("Lagrangian") else "per torque"
                sel = r.get("n_select", record["settings"]["dbm_val_n"])
                lines.append(
                    f"{r['model']}: {r['n_train']} train rows, {r['n_parameters']} parameters {per}, ridge {r['ridge']:g} "
                    f"chosen on validation with fits on {sel} rows "
                    f"({', '.join(f'{float(k):g}: {v:.4f}' for k, v in r['validation_mean_nmse'].items())})."
                )
        sh = s.get("shift")
        if sh:
            lines += [
                "",
                "Train vs test (data, not models): torques' mean / std per joint, test mean shift in training stds, "
                "share of test rows outside the training range.",
                "",
                "| | " + " | ".join(f"j{j + 1}" for j in range(s["dof"])) + " |",
                "|" + "---|" * (s["dof"] + 1),
            ]
            rows = [
                ("tau mean train", "tau_train_mean", "{:.3g}"),
                ("tau mean test", "tau_test_mean", "{:.3g}"),
                ("tau std train", "tau_train_std", "{:.3g}"),
                ("tau std test", "tau_test_std", "{:.3g}"),
                ("test mean shift [train std]", "tau_mean_shift_in_train_std", "{:+.2f}"),
                ("test / train std", "tau_std_ratio_test_over_train", "{:.2f}"),
                ("q test outside train range", "q_test_outside_train_range", "{:.1%}"),
                ("qd test outside train range", "qd_test_outside_train_range", "{:.1%}"),
                ("training mean nMSE, validation", "training_mean_validation_nmse", "{:.3f}"),
            ]
            for label, key, fmt in rows:
                lines.append(f"| {label} | " + " | ".join(fmt.format(v) for v in sh[key]) + " |")
            lines += [
                "",
                f"Test rows with some joint outside the training range: q {sh['q_test_rows_outside_any_joint']:.1%}, "
                f"qd {sh['qd_test_rows_outside_any_joint']:.1%}, qdd {sh['qdd_test_rows_outside_any_joint']:.1%}."
                + (
                    f" Consistency of q and qd (loader's dt fit, relative residual of q(t+1) - q(t) = dt (qd(t) + qd(t+1)) / 2): "
                    f"{s['loader_info']['dt_relative_residual']:.2f}."
                    if "dt_relative_residual" in s.get("loader_info", {})
                    else ""
                ),
            ]
        lines.append("")
    return "\n".join(lines)


def merge(paths, out, note=None) -> dict:
    """Combine the ``sets`` of several runs (same ``quick`` flag and settings) into one record."""
    records = [json.load(open(p)) for p in paths]
    first = records[0]
    for r in records[1:]:
        if r["settings"] != first["settings"] or r["quick"] != first["quick"] or r["seed"] != first["seed"]:
            raise ValueError(f"cannot merge runs with different settings, quick flags or seeds: {paths}")
    sets = [s for r in records for s in r["sets"]]
    for s in sets:
        s["summary"] = summary(s)  # recomputed from the rows (a pure function of them)
    record = dict(
        first,
        sets=sets,
        total_seconds=sum(r["total_seconds"] for r in records),
        git_commit=",".join(sorted({r["git_commit"] or "?" for r in records})),
        merged_from=[str(p) for p in paths],
        merged_sets=[", ".join(s["set"] for s in r["sets"]) for r in records],
        merged_threads=[r["threads"] for r in records],
    )
    if note:
        record["note"] = note
    out = out or str(REPO / "benchmarks" / "results" / "real_dynamics")
    write(record, out)
    print(f"wrote {out}.json and {out}.md from {len(paths)} runs")
    return record


def write(record, out: str) -> None:
    """``<out>.json`` and the table ``<out>.md`` of a record."""
    with open(out + ".json", "w") as f:
        json.dump(record, f, indent=1)
    with open(out + ".md", "w") as f:
        f.write(markdown(record))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="CI-sized run (< 60 s): small subsets, few test rows")
    p.add_argument("--sets", nargs="+", default=list(LOADERS), choices=list(LOADERS))
    p.add_argument("--root", default=str(DEFAULT_ROOT), help="directory holding the data sets' folders")
    p.add_argument("--out", default=None, help="output prefix (default benchmarks/results/real_dynamics[_quick])")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--merge",
        nargs="+",
        default=None,
        metavar="JSON",
        help="do not run: combine the sets of earlier runs' JSON files (same settings) into --out",
    )
    p.add_argument(
        "--note", default=None, help="with --merge: a line on how the runs were made, kept in the JSON and the table"
    )
    args = p.parse_args(argv)
    if args.merge:
        return merge(args.merge, args.out, args.note)
    cfg = settings(args.quick)
    out = args.out or str(REPO / "benchmarks" / "results" / ("real_dynamics_quick" if args.quick else "real_dynamics"))
    pathlib.Path(out).parent.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(args.seed)
    start = time.perf_counter()
    log = lambda s: print(s, flush=True)
    sets = [run_set(name, args.root, cfg, args.seed, log) for name in args.sets]
    record = dict(
        quick=args.quick,
        settings=cfg,
        seed=args.seed,
        git_commit=_git(),
        cpu=cpu_name(),
        threads=torch.get_num_threads(),
        python=platform.python_version(),
        torch=torch.__version__,
        total_seconds=time.perf_counter() - start,
        sets=sets,
    )
    write(record, out)
    log(f"wrote {out}.json and {out}.md ({record['total_seconds']:.0f} s)")
    return record


if __name__ == "__main__":
    main()
