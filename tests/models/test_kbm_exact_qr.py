"""Exact LLMS (issue 18 item 3): fits of exact kinematics extrapolate to ~1e-9.

Training: uniform in +-45 deg. Test: every joint at +-160 deg (random signs) and uniform in +-160 deg.
The old route (normal equations of the whitened features, Cholesky; still what
``fit_from_statistics(fit_statistics(...))`` does by default) is computed alongside for reference:
it extrapolates to ~6e-8 (6R arm) and ~2.5e-7 (Panda pose), because the whitened coordinates grow
~20x per joint outside the training box (see ``kbm_torch.solvers.refined_lstsq``).
"""

import math
import warnings

import pytest
import torch

from kbm_torch import KBM, RankDeficientWarning, UnderdeterminedWarning, basis
from kbm_torch.robots import panda, thesis_arm
from kbm_torch.transforms import pose_to_features

F64 = torch.float64
FAR = math.radians(160)


def _data(dof, fn, seed, n=None):
    g = torch.Generator().manual_seed(seed)
    n = 3 * 3**dof if n is None else n
    theta = (torch.rand(n, dof, generator=g, dtype=F64) * 2 - 1) * math.pi / 4
    signs = (torch.randint(0, 2, (1000, dof), generator=g) * 2 - 1).to(F64) * FAR
    uniform = (torch.rand(1000, dof, generator=g, dtype=F64) * 2 - 1) * FAR
    return theta, fn(theta), {"signs": (signs, fn(signs)), "uniform": (uniform, fn(uniform))}


def _err(model, tests):
    return {k: float((model.predict(t) - x).abs().max()) for k, (t, x) in tests.items()}


def _old_route(dof, out, theta, x):
    m = KBM(dof, out, dtype=F64).set_feature_map(theta)
    return m.fit_from_statistics(m.fit_statistics(theta, x))


def _qr_route(dof, out, theta, x, chunk=None):
    m = KBM(dof, out, dtype=F64)
    chunk = chunk or theta.shape[0]
    stats = None
    for s in range(0, theta.shape[0], chunk):
        stats = m.fit_statistics(theta[s : s + chunk], x[s : s + chunk], stats, solver="qr")
    return m.fit_from_statistics(stats)


@pytest.mark.parametrize("seed", [0, 1])
def test_thesis_arm_extrapolates_to_1e8(seed):
    arm = thesis_arm(6, dtype=F64)
    theta, x, tests = _data(6, arm.position, seed)
    fit = KBM(6, 3, dtype=F64).fit(theta, x)
    qr = _qr_route(6, 3, theta, x)
    for name, model in (("fit", fit), ("qr", qr)):
        err = _err(model, tests)
        assert max(err.values()) < 1e-8, (name, err)
    assert fit.fit_info_.rms_residual.max() < 1e-13  # residuals from the samples, no cancellation
    assert qr.fit_info_.method == "qr" and qr.fit_info_.rms_residual.max() < 1e-13


def _rounding_floor(dof, theta, x, tests):
    """Prediction error any float64 least-squares solve must expect at the test points, per test set:
    ``eps * max|x| * max_t ||t^T F^+||``.

    First-order perturbation of LLMS: rounding the samples (targets and design rows) by a relative
    ``eps`` moves the solution by ``F^+ delta`` and a prediction at ``t`` by ``t^T F^+ delta``, i.e.
    by about ``eps * |x| * ||t^T F^+||``; a backward-stable solver adds a backward error of a few
    ``eps`` of its own. ``||t^T F^+|| = sqrt(t^T G^-1 t)`` does not depend on the coordinates, so it
    is computed from the well-conditioned whitened normal equations (Cholesky of ``G_w``).
    """
    m = KBM(dof, x.shape[1], dtype=F64).set_feature_map(theta)
    chol = torch.linalg.cholesky(m.fit_statistics(theta, x).gram)
    floor = {}
    for name, (t, _) in tests.items():
        rows = basis.tensor_product_rows(torch.einsum("jkl,njl->njk", m.feature_map, basis.trig_features(t)))
        cond = torch.linalg.solve_triangular(chol, rows.T, upper=False).pow(2).sum(0).sqrt()  # ||t^T F^+||
        floor[name] = torch.finfo(F64).eps * float(x.abs().max()) * float(cond.max())
    return floor


def test_panda_pose_five_times_closer_than_normal_equations():
    robot = panda(dtype=F64)
    theta, x, tests = _data(7, lambda t: pose_to_features(robot.pose(t)), 0)
    old = _err(_old_route(7, 12, theta, x), tests)
    new = _err(KBM(7, 12, dtype=F64).fit(theta, x), tests)
    assert new["uniform"] * 5 < old["uniform"], (old, new)
    assert new["signs"] * 5 < old["signs"], (old, new)
    # The attainable accuracy at +-160 deg is set by the conditioning, not by the solver: the rounding
    # floor (_rounding_floor) is 2.2e-8 (signs) / 7.4e-9 (uniform) for this sample, and perturbing the
    # targets alone by one relative eps moves an exact (SVD) solution by 8.9e-8 / 2.3e-8 there. The
    # refined fit measures 3.5x-6x the floor on every problem tried (6R arm and Panda) on two machines
    # (Panda signs: 8.6e-8 on one, 1.2e-7 on the other; an SVD lstsq in the circle coordinates: 8e-8 and
    # 3.9e-7), so the former fixed bound 1e-7 (4.5x the floor) held only by one machine's rounding.
    # 16x leaves room for rounding differences and still fails a solve that loses a digit (the
    # normal-equation route: 2.3e-5 here, 1000x).
    floor = _rounding_floor(7, theta, x, tests)
    for name in tests:
        assert new[name] < 16 * floor[name], (name, new, floor)


def test_streamed_merged_and_one_shot_qr_agree():
    arm = thesis_arm(5, dtype=F64)
    theta, x, tests = _data(5, arm.position, 2)
    one = _qr_route(5, 3, theta, x)
    streamed = _qr_route(5, 3, theta, x, chunk=100)  # 8 chunks, buffered blocks
    m = KBM(5, 3, dtype=F64)
    half = theta.shape[0] // 2
    a = m.fit_statistics(theta[:half], x[:half], solver="qr")
    b = m.fit_statistics(theta[half:], x[half:], solver="qr")
    merged = KBM(5, 3, dtype=F64).fit_from_statistics(a.merge(b))
    inside = theta[:300]
    scale = float(one.control_points.abs().max())
    for other in (streamed, merged):
        assert float((other.predict(inside) - one.predict(inside)).abs().max()) < 1e-12
        assert float((other.control_points - one.control_points).abs().max()) < 1e-11 * scale
        assert max(_err(other, tests).values()) < 1e-8
    # fit() (refined normal equations) and the QR factor agree too
    fit = KBM(5, 3, dtype=F64).fit(theta, x)
    assert float((fit.predict(tests["uniform"][0]) - one.predict(tests["uniform"][0])).abs().max()) < 1e-8


def test_qr_ridge_equals_normal_equation_ridge():
    arm = thesis_arm(4, dtype=F64)
    theta, x, _ = _data(4, arm.position, 3, n=300)
    x = x + 1e-3 * torch.randn(x.shape, generator=torch.Generator().manual_seed(4), dtype=F64)
    stats = KBM(4, 3, dtype=F64).fit_statistics(theta, x, solver="qr")
    for space in ("trig", "bezier"):
        ne = KBM(4, 3, dtype=F64).fit(theta, x, ridge=1e-4, ridge_space=space)
        qr = KBM(4, 3, dtype=F64).fit_from_statistics(stats, ridge=1e-4, ridge_space=space)
        torch.testing.assert_close(qr.control_points, ne.control_points, atol=1e-9, rtol=0)
    with pytest.raises(ValueError, match="normal equations"):
        KBM(4, 3, dtype=F64).fit_from_statistics(stats, method="pls")


def _qr_min_norm(theta, x):
    # the minimum-norm solution is taken in the feature_map coordinates, as fit() does
    m = KBM(3, 3, dtype=F64).set_feature_map(theta)
    return m.fit_from_statistics(m.fit_statistics(theta, x, solver="qr"))


def test_rank_deficient_and_underdetermined_keep_minimum_norm():
    arm = thesis_arm(3, dtype=F64)
    theta, x, _ = _data(3, arm.position, 5, n=200)
    theta[:, 1] = 0.3  # joint 2 never moves: rank deficient in any coordinates
    x = arm.position(theta)
    with pytest.warns(RankDeficientWarning):
        fit = KBM(3, 3, dtype=F64).fit(theta, x)
    with pytest.warns(RankDeficientWarning):
        qr = _qr_min_norm(theta, x)
    assert qr.fit_info_.rank == fit.fit_info_.rank == 9
    assert float((qr.predict(theta) - x).abs().max()) < 1e-10
    # the null space is ill-determined (its whitening has a 1e-10 jitter): compare the fitted function
    torch.testing.assert_close(qr.predict(theta), fit.predict(theta), atol=1e-9, rtol=0)
    # fewer samples than parameters: the statistics route equals fit()'s (n, n) kernel route
    theta, x, _ = _data(3, arm.position, 6, n=20)
    with pytest.warns(UnderdeterminedWarning):
        fast = KBM(3, 3, dtype=F64).fit(theta, x)
    with pytest.warns(UnderdeterminedWarning):
        qr = _qr_min_norm(theta, x)
    assert qr.fit_info_.rank == 20
    torch.testing.assert_close(
        qr.control_points, fast.control_points, atol=1e-7 * float(fast.control_points.abs().max()), rtol=0
    )


def test_narrow_box_is_well_posed_without_warning():
    # +-3 deg: singular in the circle coordinates, well posed in the preconditioned ones.
    arm = thesis_arm(4, dtype=F64)
    g = torch.Generator().manual_seed(7)
    theta = (torch.rand(400, 4, generator=g, dtype=F64) * 2 - 1) * math.radians(3)
    x = arm.position(theta)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fit = KBM(4, 3, dtype=F64).fit(theta, x)
        m = KBM(4, 3, dtype=F64).set_feature_map(theta)  # the rank is judged in these coordinates
        qr = m.fit_from_statistics(m.fit_statistics(theta, x, solver="qr"))
    for m in (fit, qr):
        assert float((m.predict(theta) - x).abs().max()) < 1e-10
    assert qr.fit_info_.rank == 81
