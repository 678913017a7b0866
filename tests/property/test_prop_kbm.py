"""Property tests of KBM fits on random revolute DH arms: exactness over the whole circle, batch
shapes, and the analytic Jacobians against autograd (and Robot's geometric Jacobian against finite
differences)."""

from __future__ import annotations

import math

import torch
from hypothesis import given
from hypothesis import strategies as st
from prop_strategies import (
    alphas,
    batch_shapes,
    dh_arms,
    dtypes,
    prop,
    seeds,
    tol,
    uniform,
)

from kbm_torch import KBM
from kbm_torch.transforms import pose_to_features


def _samples(dof: int, seed: int) -> torch.Tensor:
    """3 * 3**dof training angles, uniform in +-1 rad."""
    return uniform((3 * 3**dof, dof), -1.0, 1.0, seed)


def _fit(arm, seed, out=3, dtype=torch.float64, **kw) -> tuple[KBM, object]:
    robot = arm.robot(torch.float64)
    theta = _samples(arm.dof, seed)
    x = robot.position(theta) if out == 3 else pose_to_features(robot.pose(theta))
    model = KBM(arm.dof, out, dtype=torch.float64, **kw).fit(theta, x)
    return model.to(dtype), robot


def _vee(m: torch.Tensor) -> torch.Tensor:
    return torch.stack((m[..., 2, 1], m[..., 0, 2], m[..., 1, 0]), dim=-1)


def _batched_jacobian(fn, theta: torch.Tensor) -> torch.Tensor:
    """``d fn(theta)[..., o...] / d theta[..., k]`` per sample, ``(*batch, *out, dof)``: outputs of a
    sample depend on its own angles only, so the Jacobian of the batch sum is the per-sample one."""
    nb = theta.ndim - 1
    out_nd = fn(theta).ndim - nb

    def summed(t):
        return fn(t).sum(dim=tuple(range(nb))) if nb else fn(t)

    jac = torch.autograd.functional.jacobian(summed, theta)  # (*out, *batch, dof)
    return jac.movedim(tuple(range(out_nd)), tuple(range(nb, nb + out_nd)))


# ------------------------------------------------------------------ exactness
@prop(30)
@given(arm=dh_arms(max_dof=4), seed=seeds)
def test_position_fit_is_exact_over_the_whole_circle(arm, seed):
    """Positions of a revolute chain lie in the KBM function space (KBM_NOTES §1): 3 * 3**dof
    samples in +-1 rad give a model that predicts +-pi to 1e-8."""
    model, robot = _fit(arm, seed)
    test = uniform((64, arm.dof), -math.pi, math.pi, seed + 1)
    err = (model.predict(test) - robot.position(test)).abs().max()
    assert float(err) < 1e-8, f"max position error {float(err):.3g} for {arm}"


@prop(25)
@given(arm=dh_arms(max_dof=4), seed=seeds, variant=st.sampled_from(("bezier", "spline")), alpha=alphas)
def test_pose_fit_is_exact_over_the_whole_circle(arm, seed, variant, alpha):
    """The 12 pose features (rows of ``[R | p]``) are exact too, for either variant and any alpha;
    ``pose()`` returns the true pose."""
    kw = {"variant": variant} if variant == "spline" else {"alpha": alpha}
    model, robot = _fit(arm, seed, out=12, **kw)
    test = uniform((64, arm.dof), -math.pi, math.pi, seed + 1)
    truth = robot.pose(test)
    err = (model.predict(test) - pose_to_features(truth)).abs().max()
    tol = _representation_tol(model)
    assert float(err) < tol, f"max pose feature error {float(err):.3g} (bound {tol:.3g}) for {arm}, alpha {alpha}"
    with torch.no_grad():
        assert float((model.pose(test) - truth).abs().max()) < tol


def _representation_tol(model: KBM) -> float:
    """Rounding bound of an exact fit held as control points: the circle coordinates are exact to about
    eps, and the map to control points multiplies their rounding by up to the product of the per-joint
    basis maps' condition numbers (``alpha_condition`` per joint: 5.8 at pi/4, ~190 at this strategy's
    extremes 0.15 and pi - 0.15, so 2e-16 * 190**4 ~ 3e-7 there). Measured errors stay 10-100x below
    ``eps * prod(cond)``; the 1e-10 floor covers well-conditioned maps (measured ~3e-12 at pi/4)."""
    s = torch.linalg.svdvals(model.matrices.double())  # (dof, 3)
    cond = float((s[:, 0] / s[:, -1]).prod())
    return 1e-10 + 10 * torch.finfo(torch.float64).eps * cond


@prop(15)
@given(arm=dh_arms(max_dof=3), seed=seeds, batch=batch_shapes, dtype=dtypes)
def test_batch_shapes_and_dtypes(arm, seed, batch, dtype):
    """Any batch shape predicts what the flat batch predicts; outputs keep the batch and the dtype."""
    model, robot = _fit(arm, seed, out=12, dtype=dtype)
    theta = uniform((*batch, arm.dof), -math.pi, math.pi, seed + 2, dtype)
    flat = theta.reshape(-1, arm.dof)
    with torch.no_grad():
        for name, tail in (
            ("predict", (12,)),
            ("position", (3,)),
            ("pose", (4, 4)),
            ("jacobian", (12, arm.dof)),
            ("position_jacobian", (3, arm.dof)),
            ("pose_jacobian", (6, arm.dof)),
        ):
            fn = getattr(model, name)
            got = fn(theta)
            assert got.shape == (*batch, *tail), name
            assert got.dtype == dtype, name
            torch.testing.assert_close(got, fn(flat).reshape(*batch, *tail), atol=tol(dtype, 1e-12, 1e-5), rtol=0)
        ref = robot.position(theta.double())
        torch.testing.assert_close(model.position(theta).double(), ref, atol=tol(dtype, 1e-8, 2e-4), rtol=0)


# ------------------------------------------------------------------ Jacobians
@prop(30)
@given(arm=dh_arms(max_dof=3), seed=seeds, batch=batch_shapes, dtype=dtypes, perturb=st.booleans())
def test_kbm_jacobians_equal_autograd(arm, seed, batch, dtype, perturb):
    """``jacobian`` / ``position_jacobian`` are the derivatives of ``forward`` / ``position``;
    ``pose_jacobian`` has rows ``(dp/dtheta; vee(dR/dtheta R^T))`` of ``pose`` (through the SO(3)
    projection, also for a model whose raw rotation is not orthonormal: ``perturb``)."""
    model, _ = _fit(arm, seed, out=12, dtype=dtype)
    if perturb:
        g = torch.Generator().manual_seed(seed)
        model.control_points.add_(
            0.02 * torch.randn(model.control_points.shape, generator=g, dtype=torch.float64).to(dtype)
        )
    theta = uniform((*batch, arm.dof), -math.pi, math.pi, seed + 3, dtype)
    at = tol(dtype, 1e-9, 2e-3)
    torch.testing.assert_close(model.jacobian(theta), _batched_jacobian(model.forward, theta), atol=at, rtol=0)
    torch.testing.assert_close(
        model.position_jacobian(theta), _batched_jacobian(model.position, theta), atol=at, rtol=0
    )
    dpose = _batched_jacobian(model.pose, theta)  # (*batch, 4, 4, dof)
    pose = model.pose(theta).detach()
    lin = dpose[..., :3, 3, :]
    ang = _vee(torch.einsum("...abk,...cb->...kac", dpose[..., :3, :3, :], pose[..., :3, :3])).transpose(-1, -2)
    expected = torch.cat((lin, ang), dim=-2)
    torch.testing.assert_close(model.pose_jacobian(theta), expected, atol=at, rtol=0)
    p2, j2 = model.pose_and_jacobian(theta)
    torch.testing.assert_close(p2, pose, atol=tol(dtype, 1e-12, 1e-5), rtol=0)
    torch.testing.assert_close(j2, expected, atol=at, rtol=0)


@prop(10)
@given(arm=dh_arms(max_dof=3), seed=seeds, batch=batch_shapes, dtype=dtypes)
def test_position_model_jacobian_equals_autograd(arm, seed, batch, dtype):
    model, _ = _fit(arm, seed, out=3, dtype=dtype)
    theta = uniform((*batch, arm.dof), -math.pi, math.pi, seed + 4, dtype)
    auto = _batched_jacobian(model.forward, theta)
    torch.testing.assert_close(model.jacobian(theta), auto, atol=tol(dtype, 1e-9, 2e-3), rtol=0)
    torch.testing.assert_close(model.position_jacobian(theta), auto, atol=tol(dtype, 1e-9, 2e-3), rtol=0)


@prop(25)
@given(arm=dh_arms(max_dof=4), seed=seeds, batch=batch_shapes)
def test_robot_pose_jacobian_equals_finite_differences(arm, seed, batch):
    """``Robot.pose_jacobian``: linear rows = d position (central differences), angular rows =
    vee(dR R^T); the float32 robot agrees with the float64 one."""
    robot = arm.robot(torch.float64)
    theta = uniform((*batch, arm.dof), -math.pi, math.pi, seed)
    jac = robot.pose_jacobian(theta)
    assert jac.shape == (*batch, 6, arm.dof)
    pose = robot.pose(theta)
    h = 1e-6
    for k in range(arm.dof):
        e = torch.zeros(arm.dof, dtype=torch.float64)
        e[k] = h
        d = (robot.pose(theta + e) - robot.pose(theta - e)) / (2 * h)
        torch.testing.assert_close(jac[..., :3, k], d[..., :3, 3], atol=1e-8, rtol=0)
        w = _vee(d[..., :3, :3] @ pose[..., :3, :3].transpose(-1, -2))
        torch.testing.assert_close(jac[..., 3:, k], w, atol=1e-8, rtol=0)
    p, j = robot.position_and_jacobian(theta)
    torch.testing.assert_close(p, pose[..., :3, 3], atol=0, rtol=0)
    torch.testing.assert_close(j, jac[..., :3, :], atol=0, rtol=0)
    r32 = arm.robot(torch.float32)
    torch.testing.assert_close(r32.pose_jacobian(theta.float()).double(), jac, atol=2e-5, rtol=0)
