"""Per-joint feature kinds (kbm_torch.basis.joint_types): revolute and prismatic."""

import math

import pytest
import torch

from kbm_torch import basis
from kbm_torch.basis import joint_types as jt

F64 = torch.float64
KINDS = ("revolute", "prismatic", "prismatic", "revolute")


@pytest.fixture
def stroke():
    return jt.check_stroke(torch.tensor([[0.0, 0.0], [0.1, 0.4], [-2.0, 1.0], [0.0, 0.0]], dtype=F64), KINDS)


def _theta(n, gen):
    return 3 * torch.randn(n, len(KINDS), generator=gen, dtype=F64)


def test_features_by_kind_naive(stroke):
    gen = torch.Generator().manual_seed(0)
    theta = _theta(20, gen)
    mask = jt.prismatic_mask(KINDS)
    got = jt.joint_features(theta, mask, stroke)  # (20, 4, 3)
    for j, kind in enumerate(KINDS):
        t = theta[:, j]
        if kind == "revolute":
            ref = torch.stack((torch.ones_like(t), t.cos(), t.sin()), -1)
        else:
            lo, hi = float(stroke[j, 0]), float(stroke[j, 1])
            s = (2 * t - lo - hi) / (hi - lo)
            ref = torch.stack((torch.ones_like(s), s, s * s), -1)
        assert torch.allclose(got[:, j], ref, rtol=0, atol=1e-14)
    assert torch.equal(jt.joint_features(theta), basis.trig_features(theta))  # no mask: all revolute


def test_feature_derivative_matches_autograd(stroke):
    theta = _theta(6, torch.Generator().manual_seed(1)).requires_grad_(True)
    mask = jt.prismatic_mask(KINDS)
    f = jt.joint_features(theta, mask, stroke)  # (6, 4, 3)
    d = jt.joint_features_derivative(theta, mask, stroke)
    for k in range(3):
        (g,) = torch.autograd.grad(f[..., k].sum(), theta, retain_graph=True)
        assert torch.allclose(g, d[..., k], rtol=0, atol=1e-12)


def test_bernstein_basis_on_the_stroke():
    p = jt.bernstein_matrix(dtype=F64)
    s = torch.linspace(-1, 1, 101, dtype=F64)
    feats = torch.stack((torch.ones_like(s), s, s * s), -1)
    b = feats @ p.T  # (101, 3)
    u = (s + 1) / 2
    ref = torch.stack(((1 - u) ** 2, 2 * u * (1 - u), u**2), -1)
    assert torch.allclose(b, ref, atol=1e-15)
    assert torch.allclose(b.sum(-1), torch.ones_like(s)) and bool((b >= 0).all())
    assert torch.allclose(p @ jt.bernstein_inverse(dtype=F64), torch.eye(3, dtype=F64), atol=1e-15)
    # the line d = centre + half s has the collinear, equidistant control points (low, centre, high)
    st = jt.check_stroke((0.1, 0.4), ("prismatic",))
    rho = basis.linear_init_points(p[None], ("prismatic",), st)
    assert torch.allclose(rho[0], torch.tensor([0.1, 0.25, 0.4], dtype=F64), atol=1e-15)


def test_joint_type_matrices_select_per_joint():
    a = basis.bezier_matrix(torch.full((4,), math.pi / 4, dtype=F64))
    m = jt.joint_type_matrices(a, jt.prismatic_mask(KINDS))
    assert torch.equal(m[0], a[0]) and torch.equal(m[3], a[3])
    assert torch.equal(m[1], jt.bernstein_matrix(dtype=F64)) and torch.equal(m[2], m[1])


def test_prismatic_box_basis_and_subdivision_reproduce_the_segment():
    """A quadratic Bézier segment on the stroke, re-expressed on a sub-interval (blossoming): the box
    basis is a non-negative partition of unity there, and the box net reproduces the segment."""
    st = jt.check_stroke((-0.5, 1.5), ("prismatic",))
    lo, hi = torch.tensor([[0.2]], dtype=F64), torch.tensor([[0.7]], dtype=F64)
    g = jt.polynomial_interval_matrices(lo, hi, st)[0, 0]  # (3, 3)
    g_inv = jt.polynomial_interval_inverse(lo, hi, st)[0, 0]
    assert torch.allclose(g @ g_inv, torch.eye(3, dtype=F64), atol=1e-13)
    d = torch.linspace(0.2, 0.7, 51, dtype=F64)[:, None]
    feats = jt.polynomial_features(d, st)[:, 0]  # (51, 3)
    box = feats @ g.T
    assert bool((box >= -1e-15).all()) and torch.allclose(box.sum(-1), torch.ones(51, dtype=F64))
    c = torch.randn(3, 2, generator=torch.Generator().manual_seed(2), dtype=F64)  # control points
    p = jt.bernstein_matrix(dtype=F64)
    net = (p @ g_inv).T @ c  # c' = M^T c, M = P G^-1
    assert torch.allclose(feats @ p.T @ c, box @ net, atol=1e-13)
    # the generic subdivision routine with these maps gives the same net (one joint)
    assert torch.allclose(basis.subdivision.batched_kron_apply((p @ g_inv)[None, None], c)[0], net, atol=1e-14)


def test_polynomial_bisection_is_de_casteljau():
    st = jt.check_stroke((0.0, 2.0), ("prismatic",))
    lo, mid, hi = (torch.tensor([[v]], dtype=F64) for v in (0.3, 0.8, 1.3))
    parent = jt.polynomial_interval_matrices(lo, hi, st)[0, 0]
    left = jt.polynomial_interval_inverse(lo, mid, st)[0, 0]
    right = jt.polynomial_interval_inverse(mid, hi, st)[0, 0]
    s = jt.polynomial_bisection_matrices(dtype=F64)
    assert torch.allclose(parent @ left, s[0], atol=1e-13) and torch.allclose(parent @ right, s[1], atol=1e-13)
    # the weight-1 limit of the rational split
    assert torch.allclose(basis.bisection_matrices(torch.tensor(1e-9, dtype=F64)), s, atol=1e-12)


def test_stroke_shapes_and_errors():
    kinds = ("prismatic", "revolute", "prismatic")
    default = jt.check_stroke(None, kinds)
    assert default[0].tolist() == [-1.0, 1.0] and default[1].tolist() == [-math.pi, math.pi]
    assert jt.check_stroke((0, 2), kinds)[2].tolist() == [0.0, 2.0]
    assert jt.check_stroke([[0, 1], [2, 3]], kinds)[2].tolist() == [2.0, 3.0]
    assert jt.check_stroke([[0, 1], [9, -9], [2, 3]], kinds)[1].tolist() == [-math.pi, math.pi]  # revolute row ignored
    with pytest.raises(ValueError, match="stroke must be a pair"):
        jt.check_stroke(torch.zeros(4, 2), kinds)
    with pytest.raises(ValueError, match="low < high"):
        jt.check_stroke((1.0, 1.0), kinds)
    with pytest.raises(ValueError, match="low < high"):
        jt.check_stroke((0.0, math.inf), kinds)
    with pytest.raises(ValueError, match=r"joint 2 has joint type 'spherical'"):
        jt.check_joint_types(("revolute", "prismatic", "spherical"), 3)
    assert jt.check_joint_types(None, 2) == ("revolute", "revolute")


def test_subdivided_net_of_a_mixed_kbm_reproduces_it_and_holds_its_box_in_the_hull():
    from kbm_torch import KBM

    gen = torch.Generator().manual_seed(3)
    model = KBM(3, 2, joint_types=("revolute", "prismatic", "revolute"), stroke=(0.0, 0.5), dtype=F64)
    theta = torch.rand(40, 3, generator=gen, dtype=F64)
    model.fit(theta, torch.randn(40, 2, generator=gen, dtype=F64))  # some fitted net
    low = torch.tensor([[0.2, 0.6, -1.0], [-0.5, -0.2, 0.1]], dtype=F64)  # a box beyond the stroke, too
    high = torch.tensor([[0.9, 0.9, 0.3], [0.4, 0.1, 1.2]], dtype=F64)
    nets = basis.subdivide_control_points(
        model.control_points, model.matrices, low, high, model.prismatic, model.stroke
    )
    for b in range(2):
        u = torch.rand(200, 3, generator=gen, dtype=F64)
        t = low[b] + (high[b] - low[b]) * u
        g = basis.interval_matrices(low[b], high[b], model.prismatic, model.stroke)  # (3, 3, 3)
        phi = torch.einsum("jkl,njl->njk", g, model._joint_features(t))  # box basis
        assert bool((phi >= -1e-14).all())
        assert torch.allclose(basis.contract(nets[b], phi), model.predict(t), atol=1e-10)
        lo, hi = nets[b].amin(0), nets[b].amax(0)
        pred = model.predict(t)
        assert bool(((pred >= lo - 1e-10) & (pred <= hi + 1e-10)).all())  # convex-hull property
    with pytest.raises(ValueError, match="widths must be < pi"):  # the width limit is the revolute one
        basis.subdivide_control_points(
            model.control_points,
            model.matrices,
            torch.zeros(3, dtype=F64),
            torch.tensor([4.0, 0.1, 0.1], dtype=F64),
            model.prismatic,
            model.stroke,
        )
    wide = torch.tensor([0.1, 4.0, 0.1], dtype=F64)  # a prismatic box of 4 m is fine
    basis.subdivide_control_points(
        model.control_points, model.matrices, torch.zeros(3, dtype=F64), wide, model.prismatic, model.stroke
    )


def test_joint_features_compile_without_graph_breaks(stroke):
    """The kind is a mask, not a branch: one graph for any layout (``fullgraph=True`` refuses breaks)."""
    mask = jt.prismatic_mask(KINDS)
    theta = _theta(5, torch.Generator().manual_seed(4))
    for fn in (jt.joint_features, jt.joint_features_derivative):
        compiled = torch.compile(fn, fullgraph=True, backend="eager")
        assert torch.equal(compiled(theta, mask, stroke), fn(theta, mask, stroke))
