"""Symmetry solver (thesis ch. 4.4): triangle index rule, residuals, Jacobian, LM steps."""

import math

import pytest
import torch

from kbm_torch import KBM, basis
from kbm_torch.data import joint_noise, sample_intra
from kbm_torch.robots import from_dh, thesis_arm
from kbm_torch.solvers import NormalEquations, SymmetryInfo, symmetry_fit, symmetry_objective
from kbm_torch.solvers.symmetry import (
    isosceles_triangles,
    net_triangles,
    shift_control_points,
    triangle_residual_jacobian,
    triangle_residuals,
)

F64 = torch.float64


def random_dh_arm(gen, dof):
    a = 0.05 + 0.3 * torch.rand(dof, generator=gen, dtype=F64)
    twist = (torch.rand(dof, generator=gen, dtype=F64) - 0.5) * 3.0
    d = 0.3 * torch.rand(dof, generator=gen, dtype=F64)
    offset = (torch.rand(dof, generator=gen, dtype=F64) - 0.5) * 3.0
    return from_dh(a, twist, d, offset, dtype=F64)


def exact_net(arm, dof, alpha, gen):
    theta = sample_intra(3 * 3**dof, dof, 1.0, generator=gen, dtype=F64)
    return KBM(dof, 3, alpha=alpha, dtype=F64).fit(theta, arm.position(theta))


def bezier_statistics(theta, x, alpha):
    """Normal equations of the Bézier basis rows (the coordinates symmetry_fit works in)."""
    mats = basis.bezier_matrix(torch.as_tensor(alpha, dtype=F64).expand(theta.shape[-1]))
    rows = basis.tensor_product_rows(basis.joint_basis(theta, mats))
    return NormalEquations(rows.shape[1], 3).update(rows, x), rows


def noisy_problem(gen, dof=3, n=60):
    arm = thesis_arm(dof, dtype=F64)
    theta = sample_intra(n, dof, math.radians(45), generator=gen, dtype=F64)
    x = arm.position(joint_noise(theta, math.radians(2), generator=gen))
    x = (x - x.mean(0)) / float((x - x.mean(0)).max() - (x - x.mean(0)).min())  # normalised (eq. 4.20)
    return bezier_statistics(theta, x, math.pi / 4)


def differentiable_objective(cp, stats, tan2, weight, guard):
    tri, joint = isosceles_triangles(len(tan2))
    r = triangle_residuals(cp, tri, tan2[joint], guard=guard)
    data = stats.sq.sum() - 2 * (cp * stats.moment).sum() + (cp * (stats.gram @ cp)).sum()
    return weight * (r * r).sum() / tri.shape[0] + data / (3 * stats.count)


# ---------------------------------------------------------------------- triangles
@pytest.mark.parametrize("dof", [1, 2, 3, 4, 5])
def test_isosceles_triangle_count(dof):
    points, joints, iso = net_triangles(dof)
    assert points.shape == (dof * 3 ** (dof - 1), 3)
    assert int(iso.sum()) == 3**dof - 2**dof  # eq. 4.12
    tri, joint = isosceles_triangles(dof)
    assert tri.shape == (3**dof - 2**dof, 3) and joint.shape == (3**dof - 2**dof,)
    # every triangle steps along its own joint's digit: b = a + 3**j, c = a + 2 * 3**j
    step = 3**joints
    assert torch.equal(points[:, 1] - points[:, 0], step) and torch.equal(points[:, 2] - points[:, 1], step)


def test_two_dof_non_isosceles_triangle():
    points, joints, iso = net_triangles(2)
    assert points[~iso].tolist() == [[1, 4, 7]]  # b_(1,0) b_(1,1) b_(1,2): i_0 = 1 along joint 1
    assert joints[~iso].tolist() == [1]


@pytest.mark.parametrize("case", ["thesis_arm", "random_dh"])
@pytest.mark.parametrize("dof", [3, 4])
def test_exact_net_isosceles_iff_index_rule(case, dof):
    gen = torch.Generator().manual_seed(10 + dof)
    if case == "thesis_arm":
        arm, alpha = thesis_arm(dof, dtype=F64), math.pi / 4
    else:
        arm, alpha = random_dh_arm(gen, dof), 0.3 + 1.0 * torch.rand(dof, generator=gen, dtype=F64)
    model = exact_net(arm, dof, alpha, gen)
    points, joints, iso = net_triangles(dof)
    tan2 = torch.tan(model.alpha)[joints] ** 2
    cp = model.control_points
    r = triangle_residuals(cp, points, tan2)  # (T, 2), no guard
    legs = (cp[points[:, 0]] - cp[points[:, 1]]).norm(dim=-1)
    assert float(legs.min()) > 1e-3  # no degenerate triangle: the residuals mean something
    assert float(r[iso].abs().max()) < 1e-8
    assert float(r[~iso].abs().amax(dim=1).min()) > 0.01  # each non-isosceles one clearly fails


# ---------------------------------------------------------------------- residuals and derivatives
@pytest.mark.parametrize("guard", [0.0, 0.3])
def test_residual_jacobian_matches_autograd_and_finite_differences(guard):
    gen = torch.Generator().manual_seed(3)
    dof = 3
    cp = torch.randn(3**dof, 3, generator=gen, dtype=F64)
    tri, joint = isosceles_triangles(dof)
    tan2 = (0.2 + torch.rand(dof, generator=gen, dtype=F64))[joint]
    jac = triangle_residual_jacobian(cp, tri, tan2, guard=guard)  # (m, 2, 3, 3)
    dense = torch.zeros(tri.shape[0], 2, 3**dof, 3, dtype=F64)
    for v in range(3):
        dense[torch.arange(tri.shape[0]), :, tri[:, v]] += jac[:, :, v]
    auto = torch.func.jacrev(lambda c: triangle_residuals(c, tri, tan2, guard=guard))(cp)  # (m, 2, P, 3)
    torch.testing.assert_close(dense, auto, atol=1e-10, rtol=1e-10)
    h = 1e-6
    fd = torch.zeros_like(dense)
    for i in range(3**dof):
        for l in range(3):
            e = torch.zeros_like(cp)
            e[i, l] = h
            up = triangle_residuals(cp + e, tri, tan2, guard=guard)
            fd[:, :, i, l] = (up - triangle_residuals(cp - e, tri, tan2, guard=guard)) / (2 * h)
    torch.testing.assert_close(dense, fd, atol=1e-6, rtol=1e-6)


def test_residuals_are_scale_invariant_and_guard_handles_degenerate_triangles():
    gen = torch.Generator().manual_seed(4)
    cp = torch.randn(9, 3, generator=gen, dtype=F64)
    tri, joint = isosceles_triangles(2)
    tan2 = torch.ones(tri.shape[0], dtype=F64)
    torch.testing.assert_close(triangle_residuals(7.0 * cp + 2.0, tri, tan2), triangle_residuals(cp, tri, tan2))
    cp[[0, 1, 2]] = cp[0].clone()  # triangle (0, 1, 2): a control point on the joint axis, a = b = c
    r = triangle_residuals(cp, tri, tan2, guard=1e-6)
    j = triangle_residual_jacobian(cp, tri, tan2, guard=1e-6)
    assert torch.equal(r[0], torch.zeros(2, dtype=F64))
    assert bool(torch.isfinite(r).all() and torch.isfinite(j).all())
    assert bool(torch.isnan(triangle_residuals(cp, tri, tan2)[0]).all())  # unguarded: 0 / 0


def test_shift_control_points_is_exact():
    gen = torch.Generator().manual_seed(5)
    dof = 3
    mats = basis.bezier_matrix(torch.tensor([0.4, math.pi / 4, 1.1], dtype=F64))
    cp = torch.randn(3**dof, 2, generator=gen, dtype=F64)
    shift = torch.tensor([0.3, -1.2, 2.0], dtype=F64)
    theta = sample_intra(50, dof, math.pi, generator=gen, dtype=F64)
    moved = shift_control_points(cp, mats, shift)
    want = basis.contract(cp, basis.joint_basis(theta + shift, mats))
    torch.testing.assert_close(basis.contract(moved, basis.joint_basis(theta, mats)), want, atol=1e-12, rtol=0)
    torch.testing.assert_close(shift_control_points(moved, mats, -shift), cp, atol=1e-12, rtol=0)


def test_objective_terms_match_direct_evaluation():
    gen = torch.Generator().manual_seed(6)
    dof = 3
    cp = torch.randn(27, 3, generator=gen, dtype=F64)
    tan2 = torch.ones(dof, dtype=F64)
    theta = sample_intra(40, dof, 0.8, generator=gen, dtype=F64)
    y = torch.randn(40, 3, generator=gen, dtype=F64)
    stats, rows = bezier_statistics(theta, y, math.pi / 4)
    total, data, sym = symmetry_objective(cp, stats, tan2, symmetry_weight=0.7)
    assert data == pytest.approx(float(((rows @ cp - y) ** 2).mean()), rel=1e-10)
    tri, joint = isosceles_triangles(dof)
    r = triangle_residuals(cp, tri, tan2[joint], guard=1e-6)
    assert sym == pytest.approx(float((r**2).sum()) / 19, rel=1e-12)
    assert total == pytest.approx(0.7 * sym + data, rel=1e-12)


# ---------------------------------------------------------------------- Levenberg-Marquardt
def test_history_non_increasing_and_stationary_at_convergence():
    gen = torch.Generator().manual_seed(7)
    stats, _ = noisy_problem(gen)
    tan2 = torch.ones(3, dtype=F64)
    start = 0.3 * torch.randn(27, 3, generator=gen, dtype=F64)
    cp, info = symmetry_fit(stats, tan2, start, symmetry_weight=0.5, max_iter=500)
    assert isinstance(info, SymmetryInfo) and info.n_triangles == 19
    h = info.history
    assert len(h) >= 2 and len(h) <= info.iterations + 1
    assert all(b <= a for a, b in zip(h, h[1:]))
    assert h[-1] < 1e-2 * h[0]
    total, data, sym = symmetry_objective(cp, stats, tan2, symmetry_weight=0.5)
    assert h[0] == pytest.approx(symmetry_objective(start, stats, tan2, symmetry_weight=0.5)[0], rel=1e-9)
    assert h[-1] == pytest.approx(total, rel=1e-6, abs=1e-12)
    assert info.data_term == pytest.approx(data, rel=1e-6, abs=1e-12)
    assert info.symmetry_term == pytest.approx(sym, rel=1e-9, abs=1e-15)
    assert info.converged, info.reason
    c = cp.clone().requires_grad_(True)
    grad = torch.autograd.grad(differentiable_objective(c, stats, tan2, 0.5, 1e-6), c)[0]
    assert float(grad.abs().max()) < 1e-7  # a stationary point: gradient and GN matrix assembled right


def test_zero_weight_gives_least_squares():
    gen = torch.Generator().manual_seed(8)
    stats, rows = noisy_problem(gen)
    start = torch.randn(27, 3, generator=gen, dtype=F64)
    cp, info = symmetry_fit(stats, torch.ones(3, dtype=F64), start, symmetry_weight=0.0)
    ref = torch.linalg.solve(stats.gram, stats.moment)
    # stopping on the objective (relative decrease <= tol = 1e-10 of e ~ 1e-3) leaves predictions
    # accurate to ~sqrt(tol * e), far below any noise
    torch.testing.assert_close(rows @ cp, rows @ ref, atol=3e-6, rtol=0)
    assert info.converged
    far, _ = symmetry_fit(stats, torch.ones(3, dtype=F64), start, symmetry_weight=0.0, max_iter=2)
    assert float((rows @ far - rows @ ref).abs().max()) > 1e-3  # the start was far off


def test_max_iter_counts_trial_steps():
    gen = torch.Generator().manual_seed(9)
    stats, _ = noisy_problem(gen)
    _, info = symmetry_fit(stats, torch.ones(3, dtype=F64), torch.randn(27, 3, generator=gen, dtype=F64), max_iter=3)
    assert info.iterations == 3 and not info.converged and "max_iter" in info.reason


def test_solver_bad_inputs():
    gen = torch.Generator().manual_seed(10)
    stats, _ = noisy_problem(gen)
    tan2, start = torch.ones(3, dtype=F64), torch.zeros(27, 3, dtype=F64)
    with pytest.raises(ValueError, match="dof <= 7"):
        symmetry_fit(NormalEquations(3**8, 3), torch.ones(8, dtype=F64), torch.zeros(3**8, 3, dtype=F64))
    with pytest.raises(ValueError, match="27 features and 3 outputs"):
        symmetry_fit(NormalEquations(27, 2).update(torch.ones(1, 27), torch.ones(1, 2)), tan2, start)
    with pytest.raises(ValueError, match="empty"):
        symmetry_fit(NormalEquations(27, 3), tan2, start)
    with pytest.raises(ValueError, match="symmetry_weight"):
        symmetry_fit(stats, tan2, start, symmetry_weight=-1.0)
    with pytest.raises(ValueError, match="max_iter"):
        symmetry_fit(stats, tan2, start, max_iter=0)
    with pytest.raises(ValueError, match="tol"):
        symmetry_fit(stats, tan2, start, tol=-1e-3)
    with pytest.raises(ValueError, match="shape"):
        symmetry_fit(stats, tan2, torch.zeros(27, 2, dtype=F64))
    with pytest.raises(ValueError, match="NaN"):
        symmetry_fit(stats, tan2, torch.full((27, 3), float("nan"), dtype=F64))
    with pytest.raises(ValueError, match="tan2_alpha"):
        symmetry_fit(stats, torch.tensor([1.0, -1.0, 1.0], dtype=F64), start)
