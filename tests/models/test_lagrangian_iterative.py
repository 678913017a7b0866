"""LagrangianDBM.fit(solver="cg"): the matrix-free design, CG against the QR, and dof 7 on the Panda (issue 17)."""

import math
import os
import subprocess
import sys
import textwrap

import pytest
import torch

from kbm_torch import LagrangianDBM
from kbm_torch.exceptions import ConvergenceWarning, FitStatus
from kbm_torch.models._lagrangian_design import _LagrangianDesign
from kbm_torch.solvers.iterative_lstsq import pcg_normal_equations

F64 = torch.float64
# persistently exciting samples: |q| <= pi, |qd| <= 1 rad/s, |qdd| <= 1 rad/s^2 (CG's iterations grow
# with the conditioning; the thesis's |q| <= 45 deg makes the normal matrix ~1e16-conditioned at dof 4)
WIDE = (math.pi, 1.0, 1.0)


def draw(n, ranges, seed, dof):
    g = torch.Generator().manual_seed(seed)
    return [(torch.rand(n, dof, generator=g, dtype=F64) * 2 - 1) * r for r in ranges]


@pytest.fixture(scope="module")
def puma():
    pytest.importorskip("pinocchio")
    pytest.importorskip("roboticstoolbox")
    from kbm_torch.robots import puma560

    return puma560(4, dtype=F64)


@pytest.mark.parametrize("dof, friction", [(2, False), (3, True), (4, True)])
def test_matrix_free_products_equal_the_dense_rows(dof, friction):
    model = LagrangianDBM(dof, friction=friction, dtype=F64)
    q, qd, qdd = (torch.randn(29, dof, dtype=F64, generator=torch.Generator().manual_seed(s)) for s in range(3))
    scale = torch.linspace(0.5, 2.0, dof, dtype=F64)
    a = (model._rows(q, qd, qdd) / scale[:, None]).reshape(-1, model.n_parameters)
    design = _LagrangianDesign(model, q, qd, qdd, scale, elements=600)  # several chunks
    assert len(design.slices) > 1
    w = torch.randn(model.n_parameters, dtype=F64)
    y = torch.randn(29, dof, dtype=F64)
    assert torch.allclose(design.matvec(w).reshape(-1), a @ w, rtol=1e-12, atol=1e-12)
    assert torch.allclose(design.rmatvec(y), a.T @ y.reshape(-1), rtol=1e-12, atol=1e-12)
    assert torch.allclose(design.normal(w), a.T @ (a @ w), rtol=1e-12, atol=1e-10)
    cached = _LagrangianDesign(model, q, qd, qdd, scale, elements=600, cache_bytes=2**30)
    assert cached._cache is not None
    for _ in range(2):  # the first pass fills the cache, the second reads it
        assert torch.allclose(cached.normal(w), a.T @ (a @ w), rtol=1e-12, atol=1e-10)
    assert len(cached._cache) == len(cached.slices)


def test_preconditioner_is_symmetric_positive_definite_and_helps():
    dof = 3
    model = LagrangianDBM(dof, friction=True, dtype=F64)
    q, qd, qdd = draw(200, (math.pi / 4, 0.25, 1.0), 0, dof)
    design = _LagrangianDesign(model, q, qd, qdd, torch.ones(dof, dtype=F64))
    eye = torch.eye(model.n_parameters, dtype=F64)
    m_inv = torch.stack([design.preconditioner(0.0)(e) for e in eye], 1)
    assert torch.allclose(m_inv, m_inv.T, rtol=1e-10, atol=1e-12 * float(m_inv.abs().max()))
    chol = torch.linalg.cholesky(m_inv)
    gram = torch.stack([design.normal(e) for e in eye], 1)

    def cond(m):
        ev = torch.linalg.eigvalsh(m)
        return float(ev.max() / ev.min())

    assert cond(chol.T @ gram @ chol) < 1e-3 * cond(gram)  # the narrow range's collinear features


def test_cg_equals_qr_on_the_puma(puma):
    n = math.ceil(3 * LagrangianDBM(4).n_parameters / 4)
    q, qd, qdd = draw(n, WIDE, 0, 4)
    tau = puma.inverse_dynamics(q, qd, qdd)
    qr = LagrangianDBM(4, dtype=F64).fit(q, qd, qdd, tau, solver="qr")
    cg = LagrangianDBM(4, dtype=F64).fit(q, qd, qdd, tau, solver="cg", tol=1e-12)
    info = cg.fit_info_.parts[0].solve
    assert cg.fit_info_.method == "cg" and cg.fit_info_.status is FitStatus.CONVERGED
    assert 0 < info.iterations < 200 and info.relative_residual < 1e-10
    assert torch.allclose(cg.weights, qr.weights, atol=1e-7 * float(qr.weights.abs().max()))
    qt, qdt, qddt = draw(300, WIDE, 1, 4)
    tt = puma.inverse_dynamics(qt, qdt, qddt)
    err = (cg.predict(qt, qdt, qddt) - tt).pow(2).mean().sqrt() / tt.pow(2).mean().sqrt()
    assert float(err) < 1e-9


def test_cg_with_ridge_friction_and_scale_solves_the_qr_problem():
    dof = 3
    q, qd, qdd = draw(60, WIDE, 2, dof)  # 180 equations, 90 parameters: noisy torques
    tau = torch.randn(60, dof, dtype=F64, generator=torch.Generator().manual_seed(3))
    opts = dict(ridge=1e-3, torque_scale=[1.0, 2.0, 0.5])
    qr = LagrangianDBM(dof, friction=True, dtype=F64).fit(q, qd, qdd, tau, solver="qr", **opts)
    cg = LagrangianDBM(dof, friction=True, dtype=F64).fit(q, qd, qdd, tau, solver="cg", tol=1e-13, **opts)
    assert torch.allclose(cg.weights, qr.weights, atol=1e-8 * float(qr.weights.abs().max()))
    other = LagrangianDBM(dof, friction=True, dtype=F64).fit(q, qd, qdd, tau, solver="cg", ridge=1e-1)
    assert float((other.weights - qr.weights).abs().max()) > 1e-4  # negative control: the ridge counts


def test_auto_takes_cg_when_the_qr_does_not_fit(puma):
    q, qd, qdd = draw(120, WIDE, 4, 4)
    tau = puma.inverse_dynamics(q, qd, qdd)
    assert LagrangianDBM(4, dtype=F64).fit(q, qd, qdd, tau).fit_info_.method == "lstsq"
    qr_bytes = 6 * 8 * 410**2
    model = LagrangianDBM(4, dtype=F64).fit(q, qd, qdd, tau, max_memory=qr_bytes // 2)
    assert model.fit_info_.method == "cg"
    with pytest.raises(MemoryError, match="solver='cg'"):
        LagrangianDBM(4, dtype=F64).fit(q, qd, qdd, tau, solver="qr", max_memory=qr_bytes // 2)


def test_underdetermined_ridge_fit_takes_plain_cg_and_both_agree():
    dof = 3
    q, qd, qdd = draw(20, WIDE, 12, dof)  # 60 equations, 84 parameters
    tau = torch.randn(20, dof, dtype=F64, generator=torch.Generator().manual_seed(13))
    fits = {
        name: LagrangianDBM(dof, dtype=F64).fit(
            q, qd, qdd, tau, ridge=1e-3, solver="cg", tol=1e-12, preconditioner=name
        )
        for name in ("auto", "kronecker", "none")
    }
    assert fits["auto"].fit_info_.parts[0].solve.preconditioner == "none"
    assert fits["kronecker"].fit_info_.parts[0].solve.preconditioner == "kronecker"
    qr = LagrangianDBM(dof, dtype=F64).fit(q, qd, qdd, tau, ridge=1e-3, solver="qr")
    for model in fits.values():
        assert torch.allclose(model.weights, qr.weights, atol=1e-8 * float(qr.weights.abs().max()))


def test_warm_start_continues_from_the_current_weights():
    q, qd, qdd = draw(60, WIDE, 14, 3)
    tau = torch.randn(60, 3, dtype=F64, generator=torch.Generator().manual_seed(15))
    model = LagrangianDBM(3, dtype=F64).fit(q, qd, qdd, tau, ridge=1e-1, solver="cg")
    cold = LagrangianDBM(3, dtype=F64).fit(q, qd, qdd, tau, ridge=1e-2, solver="cg")
    model.fit(q, qd, qdd, tau, ridge=1e-2, solver="cg", warm_start=True)
    assert model.fit_info_.parts[0].solve.iterations < cold.fit_info_.parts[0].solve.iterations
    assert torch.allclose(model.weights, cold.weights, atol=1e-6 * float(cold.weights.abs().max()))
    again = model.fit(q, qd, qdd, tau, ridge=1e-2, solver="cg", warm_start=True, tol=1e-6)
    assert again.fit_info_.parts[0].solve.iterations == 0
    with pytest.raises(ValueError, match="warm_start"):
        model.fit(q, qd, qdd, tau, solver="cg", warm_start=1)


def test_iteration_limit_warns_and_records():
    q, qd, qdd = draw(50, WIDE, 5, 3)
    tau = torch.randn(50, 3, dtype=F64, generator=torch.Generator().manual_seed(6))
    with pytest.warns(ConvergenceWarning, match="max_iter = 2"):
        model = LagrangianDBM(3, dtype=F64).fit(q, qd, qdd, tau, solver="cg", max_iter=2)
    info = model.fit_info_.parts[0].solve
    assert model.fit_info_.status is FitStatus.MAX_ITERATIONS and info.iterations == 2 and len(info.history) == 2
    assert info.relative_residual > info.tol


def test_float32_model_and_bad_options():
    q, qd, qdd = draw(50, WIDE, 7, 2)
    tau = torch.randn(50, 2, dtype=F64, generator=torch.Generator().manual_seed(8))
    model = LagrangianDBM(2, dtype=torch.float32).fit(q.float(), qd.float(), qdd.float(), tau.float(), solver="cg")
    assert model.weights.dtype == torch.float32 and model.fit_info_.status is FitStatus.CONVERGED
    for bad, match in [
        (dict(solver="lu"), "solver"),
        (dict(tol=0.0), "tol"),
        (dict(tol=1.5), "tol"),
        (dict(max_iter=0), "max_iter"),
        (dict(max_iter=2.5), "max_iter"),
        (dict(preconditioner="ilu"), "preconditioner"),
    ]:
        with pytest.raises(ValueError, match=match):
            LagrangianDBM(2, dtype=F64).fit(q, qd, qdd, tau, **bad)
    with pytest.raises(MemoryError, match="partial_fit"):
        LagrangianDBM(2, dtype=F64).fit(q, qd, qdd, tau, solver="cg", max_memory=1000)


def test_pcg_on_a_small_least_squares_problem():
    g = torch.Generator().manual_seed(9)
    a = torch.randn(40, 10, dtype=F64, generator=g)
    y = torch.randn(40, dtype=F64, generator=g)
    x, info = pcg_normal_equations(lambda v: a.T @ (a @ v), a.T @ y, ridge=0.5, tol=1e-13)
    ref = torch.linalg.solve(a.T @ a + 0.5 * torch.eye(10, dtype=F64), a.T @ y)
    assert torch.allclose(x, ref, atol=1e-11) and info.status is FitStatus.CONVERGED and info.iterations <= 10
    zero, info = pcg_normal_equations(lambda v: a.T @ (a @ v), torch.zeros(10, dtype=F64))
    assert torch.equal(zero, torch.zeros(10, dtype=F64)) and info.iterations == 0


PANDA_SCRIPT = textwrap.dedent(
    """
    import json, math, time, torch
    from kbm_torch import LagrangianDBM
    from kbm_torch.robots import panda
    F64 = torch.float64
    def draw(n, ranges, seed):
        g = torch.Generator().manual_seed(seed)
        return [(torch.rand(n, 7, generator=g, dtype=F64) * 2 - 1) * r for r in ranges]
    robot = panda(dtype=F64)
    model = LagrangianDBM(7, dtype=F64)
    n = math.ceil(3 * model.n_parameters / 7)
    ranges = (math.pi, 1.0, 1.0)
    q, qd, qdd = draw(n, ranges, 0)
    tau = robot.inverse_dynamics(q, qd, qdd)
    t0 = time.perf_counter()
    model.fit(q, qd, qdd, tau)
    fit_s = time.perf_counter() - t0
    info = model.fit_info_.parts[0].solve
    qt, qdt, qddt = draw(500, ranges, 1)
    tt = robot.inverse_dynamics(qt, qdt, qddt)
    err = (model.predict(qt, qdt, qddt) - tt).pow(2).mean().sqrt() / tt.pow(2).mean().sqrt()
    hwm = [int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM")][0] * 1024
    print(json.dumps(dict(n=n, method=model.fit_info_.method, status=str(info.status.value), iterations=info.iterations,
                          relative_residual=info.relative_residual, rel_rms=float(err), fit_s=fit_s, peak_bytes=hwm)))
    """
)


@pytest.mark.slow
def test_dof7_panda_is_exact_within_8_gb():
    """The 49,374-parameter dof-7 fit (QR: ~117 GB) on the Panda's rigid-body torques: exact, peak RSS < 8 GiB.

    In a subprocess, so that its peak resident memory (VmHWM) is its own. ~10-20 min on one thread.
    """
    pytest.importorskip("pinocchio")
    try:
        from kbm_torch.robots import panda

        panda()
    except (FileNotFoundError, ImportError) as exc:
        pytest.skip(str(exc))
    import json

    env = dict(os.environ, OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"))
    out = subprocess.run([sys.executable, "-c", PANDA_SCRIPT], capture_output=True, text=True, env=env, check=True)
    r = json.loads(out.stdout.strip().splitlines()[-1])
    print(f"\nPanda dof 7: {r}")
    assert r["method"] == "cg" and r["status"] == "converged", r
    assert r["rel_rms"] < 1e-6, r  # held-out torques
    assert r["peak_bytes"] < 8 * 2**30, r


def test_large_models_predict_through_the_matrix_free_design():
    dof = 5
    model = LagrangianDBM(dof, friction=True, dtype=F64)
    with torch.no_grad():
        model.weights.copy_(torch.randn(model.n_parameters, dtype=F64, generator=torch.Generator().manual_seed(10)))
    model.fitted.fill_(True)
    q, qd, qdd = draw(40, WIDE, 11, dof)
    dense = model._rows(q, qd, qdd) @ model.weights.detach()
    assert torch.allclose(model.predict(q, qd, qdd), dense, rtol=1e-11, atol=1e-11)
    for kinds, fn in [(("gravity",), lambda: model.gravity(q)), (("coriolis",), lambda: model.coriolis(q, qd))]:
        assert torch.allclose(fn(), model._rows(q, qd, qdd, kinds) @ model.weights.detach(), rtol=1e-11, atol=1e-11)
    assert torch.allclose(
        model.friction_torque(qd), model._rows(q, qd, qdd, ("viscous", "coulomb")) @ model.weights.detach()
    )
    m = model.mass_matrix(q)
    assert torch.allclose(m, m.transpose(-1, -2)) and model.predict(q[:0], qd[:0], qdd[:0]).shape == (0, dof)
