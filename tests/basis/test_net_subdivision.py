"""Subdivision of the control net onto joint boxes (kbm_torch.basis.subdivision)."""

import math

import pytest
import torch

from kbm_torch import KBM, basis
from kbm_torch.basis.subdivision import (
    bisect_control_points,
    bisection_matrices,
    interval_inverse,
    interval_matrices,
    rounding_bound,
    subdivide_control_points,
    subdivide_control_points_naive,
    subdivision_matrices,
)
from kbm_torch.robots import thesis_arm

F64 = torch.float64


def random_boxes(n, dof, gen, max_width=3.0):
    low = (torch.rand(n, dof, generator=gen, dtype=F64) * 2 - 1) * math.pi
    width = 0.01 + (max_width - 0.01) * torch.rand(n, dof, generator=gen, dtype=F64)
    return low, low + width


def inside(low, high, n, gen):
    """``(B, n, dof)`` angles inside each box, the corners' edges included."""
    u = torch.rand(low.shape[0], n, low.shape[1], generator=gen, dtype=F64)
    u[:, 0], u[:, 1] = 0.0, 1.0
    return low[:, None] + (high - low)[:, None] * u


def model_matrices(dof, variant, alpha=math.pi / 4):
    return KBM(dof, 1, alpha=alpha, variant=variant, dtype=F64).matrices


@pytest.mark.parametrize("variant,alpha", [("bezier", math.pi / 4), ("bezier", 1.2), ("spline", None)])
@pytest.mark.parametrize("dof", [1, 2, 3])
def test_fast_equals_naive(dof, variant, alpha, gen):
    mats = model_matrices(dof, variant, alpha or math.pi / 4)
    cp = torch.randn(3**dof, 4, generator=gen, dtype=F64)
    low, high = random_boxes(7, dof, gen)
    fast = subdivide_control_points(cp, mats, low, high)
    torch.testing.assert_close(fast, subdivide_control_points_naive(cp, mats, low, high), atol=1e-11, rtol=0)


def test_unbatched_box(gen):
    mats = model_matrices(2, "bezier")
    cp = torch.randn(9, 3, generator=gen, dtype=F64)
    low, high = random_boxes(1, 2, gen)
    one = subdivide_control_points(cp, mats, low[0], high[0])
    assert one.shape == (9, 3)
    torch.testing.assert_close(one, subdivide_control_points(cp, mats, low, high)[0])
    assert interval_matrices(low[0], high[0]).shape == (2, 3, 3)


def test_inverse_is_closed_form_inverse(gen):
    low, high = random_boxes(20, 3, gen, max_width=3.1)
    eye = torch.eye(3, dtype=F64).expand(20, 3, 3, 3)
    torch.testing.assert_close(interval_matrices(low, high) @ interval_inverse(low, high), eye, atol=1e-13, rtol=0)


def test_box_basis_is_nonnegative_partition_of_unity(gen):
    low, high = random_boxes(30, 2, gen, max_width=3.1)
    g = interval_matrices(low, high)  # (B, dof, 3, 3)
    theta = inside(low, high, 200, gen)  # (B, n, dof)
    phi = torch.einsum("bjkl,bnjl->bnjk", g, basis.trig_features(theta))  # (B, n, dof, 3)
    assert float(phi.min()) >= -1e-12  # zeros at the edges, up to rounding
    torch.testing.assert_close(phi.sum(-1), torch.ones_like(phi[..., 0]), atol=1e-13, rtol=0)
    # outside the box some box function goes negative (the sign test can fail)
    outside = high[:, None] + 0.05
    phi_out = torch.einsum("bjkl,bnjl->bnjk", g, basis.trig_features(outside))
    assert float(phi_out.min()) < 0


@pytest.mark.parametrize("variant", ["bezier", "spline"])
@pytest.mark.parametrize("dof", [2, 3, 4])
def test_net_reproduces_prediction(dof, variant, gen):
    """Box net + box basis == model.predict inside the box, to 1e-12 (float64)."""
    arm = thesis_arm(dof, dtype=F64)
    model = KBM(dof, 12, variant=variant, dtype=F64).init_from(lambda t: arm.pose(t)[..., :3, :].reshape(-1, 12))
    low, high = random_boxes(6, dof, gen)
    nets = subdivide_control_points(model.control_points, model.matrices, low, high)  # (B, P, 12)
    g = interval_matrices(low, high)
    theta = inside(low, high, 50, gen)
    for b in range(low.shape[0]):
        box_value = basis.contract(nets[b], basis.joint_basis(theta[b], g[b]))
        torch.testing.assert_close(box_value, model.predict(theta[b]), atol=1e-12, rtol=0)


def test_convex_hull_contains_image(gen):
    arm = thesis_arm(3, dtype=F64)
    model = KBM(3, 3, dtype=F64).init_from(arm.position)
    low, high = random_boxes(10, 3, gen, max_width=1.5)
    nets = subdivide_control_points(model.control_points, model.matrices, low, high)
    pts = model.predict(inside(low, high, 500, gen))  # (B, n, 3)
    assert bool((pts >= nets.amin(1)[:, None] - 1e-14).all() & (pts <= nets.amax(1)[:, None] + 1e-14).all())


def test_de_casteljau_split_one_joint(gen):
    """The left half [-alpha, 0] of the model's own segment: P0, (P0 + c P1)/(1 + c), (P0 + 2c P1 + P2)/(2 + 2c)."""
    alpha = 0.7
    mats = model_matrices(1, "bezier", alpha)
    p = torch.randn(3, 2, generator=gen, dtype=F64)
    c = math.cos(alpha)
    expected = torch.stack((p[0], (p[0] + c * p[1]) / (1 + c), (p[0] + 2 * c * p[1] + p[2]) / (2 + 2 * c)))
    left = subdivide_control_points(p, mats, torch.tensor([-alpha], dtype=F64), torch.tensor([0.0], dtype=F64))
    torch.testing.assert_close(left, expected, atol=1e-14, rtol=0)
    # the whole segment gives the model's own net back
    whole = subdivide_control_points(p, mats, torch.tensor([-alpha], dtype=F64), torch.tensor([alpha], dtype=F64))
    torch.testing.assert_close(whole, p, atol=1e-14, rtol=0)


def test_bisection_matrices_are_the_change_of_basis():
    for h in (0.05, 0.6, 1.5):
        ht = torch.tensor(h, dtype=F64)
        s = bisection_matrices(ht)  # (2, 3, 3)
        assert float(s.min()) >= 0
        torch.testing.assert_close(s.sum(1), torch.ones(2, 3, dtype=F64), atol=1e-15, rtol=0)
        for k, m in enumerate((-h / 2, h / 2)):  # left half centred at -h/2, right at +h/2 (parent centre 0)
            lo, hi = torch.tensor([[-h]], dtype=F64), torch.tensor([[h]], dtype=F64)
            c_lo, c_hi = torch.tensor([[m - h / 2]], dtype=F64), torch.tensor([[m + h / 2]], dtype=F64)
            parent = interval_matrices(lo, hi)[0, 0]
            child_inv = interval_inverse(c_lo, c_hi)[0, 0]
            # the product form rounds like A(h) ~ 1/h**2; the closed form does not
            torch.testing.assert_close(s[k], parent @ child_inv, atol=1e-14 / min(h, 1) ** 2, rtol=0)


@pytest.mark.parametrize("joint", [0, 1, 2])
def test_bisection_equals_direct_subdivision(joint, gen):
    mats = model_matrices(3, "bezier")
    cp = torch.randn(27, 3, generator=gen, dtype=F64)
    low, high = random_boxes(5, 3, gen)
    high[:, joint] = low[:, joint] + 1.3  # a shared half-width along the bisected joint
    nets = subdivide_control_points(cp, mats, low, high)
    left, right = bisect_control_points(nets, joint, 0.65)
    mid = (low[:, joint] + high[:, joint]) / 2
    hi_l, lo_r = high.clone(), low.clone()
    hi_l[:, joint], lo_r[:, joint] = mid, mid
    torch.testing.assert_close(left, subdivide_control_points(cp, mats, low, hi_l), atol=1e-13, rtol=0)
    torch.testing.assert_close(right, subdivide_control_points(cp, mats, lo_r, high), atol=1e-13, rtol=0)


def test_subdivision_matrices_map_model_basis(gen):
    mats = model_matrices(2, "bezier")
    low, high = random_boxes(4, 2, gen)
    m = subdivision_matrices(mats, low, high)  # beta_hat = M beta'
    g = interval_matrices(low, high)
    theta = inside(low, high, 20, gen)
    t = basis.trig_features(theta)  # (B, n, dof, 3)
    lhs = torch.einsum("jkl,bnjl->bnjk", mats, t)
    rhs = torch.einsum("bjkm,bjml,bnjl->bnjk", m, g, t)
    torch.testing.assert_close(lhs, rhs, atol=1e-13, rtol=0)


def test_rounding_bound_holds_in_float32(gen):
    """float32 nets differ from float64 nets by less than the float32 bound."""
    dof = 4
    mats = model_matrices(dof, "bezier")
    cp = torch.randn(3**dof, 3, generator=gen, dtype=F64)
    low, high = random_boxes(20, dof, gen)
    low, high = low.float().double(), high.float().double()  # boxes exact in both precisions
    exact = subdivide_control_points(cp.float().double(), mats.float().double(), low, high)
    approx = subdivide_control_points(cp.float(), mats.float(), low.float(), high.float()).double()
    bound = rounding_bound(cp.float(), mats.float(), low.float(), high.float()).double()
    err = (approx - exact).abs().amax(dim=(1, 2))
    assert bool((err <= bound).all()), (err / bound).max()


def test_errors():
    mats = model_matrices(2, "bezier")
    cp = torch.zeros(9, 3, dtype=F64)
    lo = torch.zeros(1, 2, dtype=F64)
    with pytest.raises(ValueError, match="< pi.*split the box"):
        interval_matrices(lo, lo + math.pi)
    with pytest.raises(ValueError, match="low < high"):
        subdivide_control_points(cp, mats, lo, lo - 0.1)
    with pytest.raises(ValueError, match="low < high"):
        interval_matrices(lo, lo)
    with pytest.raises(ValueError, match="one shape"):
        interval_matrices(lo, torch.ones(1, 3, dtype=F64))
    with pytest.raises(ValueError, match="finite"):
        interval_matrices(lo, torch.full((1, 2), float("nan"), dtype=F64))
    with pytest.raises(ValueError, match=r"control_points of shape \(3\*\*3"):
        subdivide_control_points(cp, model_matrices(3, "bezier"), torch.zeros(3, dtype=F64), torch.ones(3, dtype=F64))
    with pytest.raises(ValueError, match=r"matrices of shape \(2, 3, 3\)"):
        subdivide_control_points(cp, mats[:1], lo, lo + 1)
    with pytest.raises(ValueError, match="half_width"):
        bisection_matrices(torch.tensor(2.0, dtype=F64))
    with pytest.raises(ValueError, match="joint"):
        bisect_control_points(torch.zeros(1, 9, 3, dtype=F64), 2, 0.5)
