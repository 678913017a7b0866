"""Property tests of the basis identities (kbm_torch.basis; KBM_NOTES §1)."""

from __future__ import annotations

import math

import torch
from hypothesis import assume, given
from hypothesis import strategies as st
from prop_strategies import (
    alphas,
    batch_shapes,
    dtypes,
    floats,
    prop,
    seeds,
    tol,
    uniform,
)

from kbm_torch import basis as B


def _matrices(variant, alpha_list, dtype):
    dof = len(alpha_list)
    if variant == "spline":
        return B.spline_matrix(dtype=dtype).expand(dof, 3, 3).clone()
    return B.bezier_matrix(torch.tensor(alpha_list, dtype=torch.float64)).to(dtype)


joint_alphas = st.integers(1, 4).flatmap(lambda d: st.lists(alphas, min_size=d, max_size=d))
variants = st.sampled_from(("bezier", "spline"))


@prop(60)
@given(al=joint_alphas, variant=variants, dtype=dtypes, batch=batch_shapes, seed=seeds)
def test_joint_basis_is_the_trig_map_and_a_partition_of_unity(al, variant, dtype, batch, seed):
    """``joint_basis(theta, M)[..., j, :] = M_j @ (1, cos theta_j, sin theta_j)``, rows sum to one over
    the whole circle, shape ``(..., dof, 3)``, dtype kept."""
    dof = len(al)
    mats = _matrices(variant, al, dtype)
    theta = uniform((*batch, dof), -math.pi, math.pi, seed, dtype)
    phi = B.joint_basis(theta, mats)
    assert phi.shape == (*batch, dof, 3) and phi.dtype == dtype
    trig = B.trig_features(theta)
    assert trig.shape == (*batch, dof, 3)
    expected = (trig.unsqueeze(-2) @ mats.transpose(-1, -2)).squeeze(-2)
    mag = float(mats.double().abs().sum(-1).max())  # size of the terms of each row
    torch.testing.assert_close(phi, expected, atol=tol(dtype, 1e-15, 1e-6) * mag, rtol=0)
    torch.testing.assert_close(
        phi.sum(-1), torch.ones_like(phi[..., 0]), atol=tol(dtype, 1e-15, 1e-6) * 3 * mag, rtol=0
    )
    # (1, cos, sin) itself
    torch.testing.assert_close(trig[..., 0], torch.ones_like(theta))
    torch.testing.assert_close(
        trig[..., 1] ** 2 + trig[..., 2] ** 2, torch.ones_like(theta), atol=tol(dtype, 1e-14, 1e-6), rtol=0
    )


@prop(60)
@given(alpha=alphas, theta=floats(-math.pi + 0.05, math.pi - 0.05))
def test_bezier_basis_equals_the_rational_bernstein_functions(alpha, theta):
    """Thesis eq. 3.16: with ``t = tan(theta/2) / (2 tan(alpha/2)) + 1/2`` the normalised basis is
    ``beta / sum(beta)`` for ``beta = ((1-t)^2, 2 t (1-t) cos alpha, t^2)`` on ``(-pi, pi)``
    (``sum(beta) = 1 - 2 t (1-t) (1 - cos alpha) > 0``). The *unnormalised* weighted functions do not
    sum to one (unless alpha -> 0); the normalised ones do, which is what ``joint_basis`` returns."""
    a = torch.tensor(alpha, dtype=torch.float64)
    th = torch.tensor([[theta]], dtype=torch.float64)
    phi = B.joint_basis(th, B.bezier_matrix(a)[None])[0, 0]
    t = math.tan(theta / 2) / (2 * math.tan(alpha / 2)) + 0.5
    beta = torch.tensor([(1 - t) ** 2, 2 * t * (1 - t) * math.cos(alpha), t**2], dtype=torch.float64)
    assume(float(beta.sum().abs()) > 1e-6)
    expected = beta / beta.sum()
    scale = float(expected.abs().max()) + 1.0
    torch.testing.assert_close(phi, expected, atol=1e-10 * scale, rtol=0)


@prop(40)
@given(al=joint_alphas, dtype=dtypes, batch=batch_shapes, seed=seeds)
def test_joint_basis_derivative_is_the_derivative(al, dtype, batch, seed):
    dof = len(al)
    mats = _matrices("bezier", al, torch.float64)
    theta = uniform((*batch, dof), -math.pi, math.pi, seed)
    d = B.joint_basis_derivative(theta.to(dtype), mats.to(dtype))
    h = 1e-6
    fd = (B.joint_basis(theta + h, mats) - B.joint_basis(theta - h, mats)) / (2 * h)
    mag = float(mats.abs().sum(-1).max())
    torch.testing.assert_close(d, fd.to(dtype), atol=tol(dtype, 1e-9, 1e-6) * mag, rtol=0)
    torch.testing.assert_close(d.sum(-1), torch.zeros_like(d[..., 0]), atol=tol(dtype, 1e-15, 1e-6) * 3 * mag, rtol=0)


@prop(40)
@given(al=joint_alphas, variant=variants, dtype=dtypes, n=st.integers(1, 6), seed=seeds)
def test_tensor_product_rows(al, variant, dtype, n, seed):
    """Rows of the tensor product sum to one (product of per-joint partitions of unity); column
    ``iota(i) = sum_j i_j 3**j`` is ``prod_j phi[:, j, i_j]``; ``contract`` equals rows @ coeffs."""
    dof = len(al)
    mats = _matrices(variant, al, dtype)
    theta = uniform((n, dof), -math.pi, math.pi, seed, dtype)
    phi = B.joint_basis(theta, mats)
    rows = B.tensor_product_rows(phi)
    assert rows.shape == (n, 3**dof)
    # rounding scales with the size of the terms: for a small alpha the Bezier functions are large
    # (and of both signs) away from the opening angle, so sums of them cancel
    mag = float(phi.double().abs().sum(-1).prod(-1).max())
    torch.testing.assert_close(rows.sum(-1), torch.ones(n, dtype=dtype), atol=tol(dtype, 1e-14, 1e-6) * mag, rtol=0)
    g = torch.Generator().manual_seed(seed)
    for _ in range(3):
        i = int(torch.randint(3**dof, (1,), generator=g))
        digits = [(i // 3**j) % 3 for j in range(dof)]
        col = torch.ones(n, dtype=dtype)
        for j, dj in enumerate(digits):
            col = col * phi[:, j, dj]
        torch.testing.assert_close(rows[:, i], col, atol=tol(dtype, 1e-14, 1e-6), rtol=0)
    coeffs = torch.randn(3**dof, 2, generator=g, dtype=torch.float64).to(dtype)
    big = mag * float(coeffs.abs().max()) * 3
    torch.testing.assert_close(B.contract(coeffs, phi), rows @ coeffs, atol=tol(dtype, 1e-14, 1e-6) * big, rtol=0)
    dphi = B.joint_basis_derivative(theta, mats)
    value, jac = B.contract_with_jacobian(coeffs, phi, dphi)
    torch.testing.assert_close(value, rows @ coeffs, atol=tol(dtype, 1e-14, 1e-6) * big, rtol=0)
    drows = B.tensor_product_row_derivatives(phi, dphi)
    assert drows.shape == (n, dof, 3**dof)
    torch.testing.assert_close(
        jac, torch.einsum("njp,po->noj", drows, coeffs), atol=tol(dtype, 1e-14, 1e-6) * big, rtol=0
    )


@st.composite
def boxes(draw, dof):
    low, high = [], []
    for _ in range(dof):
        w = draw(floats(0.05, 3.0))  # width < pi
        lo = draw(floats(-math.pi, math.pi - w))
        low.append(lo)
        high.append(lo + w)
    return low, high


@prop(40)
@given(data=st.data(), al=joint_alphas, variant=variants, dtype=dtypes, seed=seeds)
def test_subdivision_leaves_predictions_unchanged_on_the_sub_box(data, al, variant, dtype, seed):
    """On box ``[low, high]`` the subdivided net with the box basis ``interval_matrices`` predicts what
    the model predicts; the box basis is non-negative there and sums to one (convex hull property)."""
    dof = len(al)
    low, high = data.draw(boxes(dof))
    mats = _matrices(variant, al, torch.float64)
    g = torch.Generator().manual_seed(seed)
    cp = torch.randn(3**dof, 3, generator=g, dtype=torch.float64)
    lo, hi = torch.tensor(low, dtype=torch.float64), torch.tensor(high, dtype=torch.float64)
    net = B.subdivide_control_points(cp.to(dtype), mats.to(dtype), lo.to(dtype), hi.to(dtype))
    assert net.shape == cp.shape and net.dtype == dtype
    theta = lo + (hi - lo) * torch.rand(16, dof, generator=g, dtype=torch.float64)
    gmat = B.interval_matrices(lo, hi)
    box_phi = B.joint_basis(theta, gmat)
    assert float(box_phi.min()) >= -1e-12
    torch.testing.assert_close(box_phi.sum(-1), torch.ones(16, dof, dtype=torch.float64), atol=1e-12, rtol=0)
    ref = B.contract(cp, B.joint_basis(theta, mats))
    got = B.contract(net.double(), box_phi)
    scale = float(cp.abs().max()) * 9.0**dof
    torch.testing.assert_close(got, ref, atol=tol(dtype, 1e-13, 1e-5) * scale, rtol=0)
    # convex hull: every prediction inside the box lies in the bounding box of the net
    slack = tol(dtype, 1e-10, 1e-4) * scale
    assert bool((ref >= net.double().amin(0) - slack).all() and (ref <= net.double().amax(0) + slack).all())
    # the slow reference agrees
    naive = B.subdivide_control_points_naive(cp, mats, lo, hi)
    torch.testing.assert_close(net.double(), naive, atol=tol(dtype, 1e-11, 1e-4) * scale, rtol=0)


@prop(40)
@given(data=st.data(), al=joint_alphas, seed=seeds)
def test_bisection_equals_subdivision_of_the_halves(data, al, seed):
    dof = len(al)
    joint = data.draw(st.integers(0, dof - 1))
    low, high = data.draw(boxes(dof))
    mats = _matrices("bezier", al, torch.float64)
    g = torch.Generator().manual_seed(seed)
    cp = torch.randn(3**dof, 2, generator=g, dtype=torch.float64)
    lo, hi = torch.tensor(low, dtype=torch.float64), torch.tensor(high, dtype=torch.float64)
    parent = B.subdivide_control_points(cp, mats, lo, hi)[None]
    left, right = B.bisect_control_points(parent, joint, (hi[joint] - lo[joint]) / 2)
    mid = (lo[joint] + hi[joint]) / 2
    hi_l, lo_r = hi.clone(), lo.clone()
    hi_l[joint], lo_r[joint] = mid, mid
    scale = float(cp.abs().max()) * 9.0**dof
    torch.testing.assert_close(left[0], B.subdivide_control_points(cp, mats, lo, hi_l), atol=1e-13 * scale, rtol=0)
    torch.testing.assert_close(right[0], B.subdivide_control_points(cp, mats, lo_r, hi), atol=1e-13 * scale, rtol=0)
    # the split is a convex combination: the halves' nets lie in the parent's bounding box
    for half in (left, right):
        assert bool((half >= parent.amin(1, keepdim=True) - 1e-12 * scale).all())
        assert bool((half <= parent.amax(1, keepdim=True) + 1e-12 * scale).all())
