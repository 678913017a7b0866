import math

import pytest
import torch

from conftest import DTYPES, tol
from kbm_torch import basis


def bezier_reference(theta, alpha):
    """The thesis's tan-parameter form (eq. 3.16 ff.), valid away from theta = +-pi."""
    t = torch.tan(theta / 2) / (2 * math.tan(alpha / 2)) + 0.5
    b = torch.stack(((1 - t) ** 2, 2 * t * (1 - t) * math.cos(alpha), t**2), dim=-1)
    return b / b.sum(-1, keepdim=True)


def spline_reference(theta):
    """Three rational quadratic segments (opening angle pi/3) whose end control points are the
    midpoints of three shared control points; piecewise, as the thesis constructs it."""
    out = torch.zeros(theta.shape + (3,), dtype=theta.dtype)
    centres = basis.SPLINE_CENTRES
    for idx in range(theta.numel()):
        th = float(theta.reshape(-1)[idx])
        wrapped = [math.remainder(th - c, 2 * math.pi) for c in centres]
        k = min(range(3), key=lambda i: abs(wrapped[i]))
        b = bezier_reference(torch.tensor(wrapped[k], dtype=torch.float64), math.pi / 3)
        row = torch.zeros(3, dtype=torch.float64)
        row[(k - 1) % 3] += b[0] / 2
        row[k] += b[0] / 2 + b[1] + b[2] / 2
        row[(k + 1) % 3] += b[2] / 2
        out.reshape(-1, 3)[idx] = row.to(theta.dtype)
    return out


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("alpha", [0.3, math.pi / 4, 1.2, 2.0])
def test_bezier_fast_equals_tan_form(dtype, alpha, gen):
    theta = ((torch.rand(200, generator=gen, dtype=torch.float64) * 2 - 1) * (math.pi - 0.2)).to(dtype)
    mats = basis.bezier_matrix(torch.tensor([alpha], dtype=dtype))
    fast = basis.joint_basis(theta[:, None], mats)[:, 0]
    ref = bezier_reference(theta.double(), alpha).to(dtype)
    torch.testing.assert_close(fast, ref, atol=tol(dtype, 1e-12, 1e-5), rtol=tol(dtype, 0, 1e-5))


def test_bezier_matrix_matches_notes_value():
    a = basis.bezier_matrix(torch.tensor(math.pi / 4, dtype=torch.float64))
    s = math.sqrt(0.5)
    torch.testing.assert_close(a[0], torch.tensor([1.0, -s, -s], dtype=torch.float64))
    torch.testing.assert_close(a[2], torch.tensor([1.0, -s, s], dtype=torch.float64))


@pytest.mark.parametrize("dtype", DTYPES)
def test_stable_over_whole_circle(dtype):
    theta = torch.tensor([-math.pi, -math.pi + 1e-7, 0.0, math.pi - 1e-7, math.pi], dtype=dtype)
    for mats in (basis.bezier_matrix(torch.tensor([math.pi / 4], dtype=dtype)), basis.spline_matrix(dtype=dtype)[None]):
        phi = basis.joint_basis(theta[:, None], mats)[:, 0]
        assert torch.isfinite(phi).all()
        torch.testing.assert_close(phi.sum(-1), torch.ones_like(theta))
        # continuity across +-pi
        torch.testing.assert_close(phi[0], phi[-1], atol=tol(dtype, 1e-12, 1e-6), rtol=0)


@pytest.mark.parametrize("dtype", DTYPES)
def test_spline_fast_equals_piecewise(dtype, gen):
    theta = ((torch.rand(300, generator=gen, dtype=torch.float64) * 2 - 1) * math.pi).to(dtype)
    fast = basis.joint_basis(theta[:, None], basis.spline_matrix(dtype=dtype)[None])[:, 0]
    torch.testing.assert_close(fast, spline_reference(theta), atol=tol(dtype, 1e-12, 1e-5), rtol=0)
    assert (fast >= -1e-7).all()  # convex combination: nonnegative weights


@pytest.mark.parametrize("variant", ["bezier", "spline"])
def test_derivative_matches_autograd_and_fd(variant, gen):
    dof = 3
    mats = (
        basis.bezier_matrix(torch.tensor([0.4, 0.8, 1.1], dtype=torch.float64))
        if variant == "bezier"
        else basis.spline_matrix(dtype=torch.float64).expand(dof, 3, 3)
    )
    theta = (torch.rand(7, dof, generator=gen, dtype=torch.float64) * 2 - 1) * math.pi
    d = basis.joint_basis_derivative(theta, mats)
    auto = torch.func.vmap(torch.func.jacfwd(lambda t: basis.joint_basis(t, mats)))(theta)  # (n, dof, 3, dof)
    torch.testing.assert_close(d, torch.einsum("njkj->njk", auto))
    h = 1e-6
    fd = (basis.joint_basis(theta + h, mats) - basis.joint_basis(theta - h, mats)) / (2 * h)
    torch.testing.assert_close(d, fd, atol=1e-8, rtol=0)


@pytest.mark.parametrize("bad", [0.0, -0.1, math.pi, 4.0, math.pi / 2, float("nan")])
def test_check_alpha_rejects(bad):
    with pytest.raises(ValueError, match="alpha"):
        basis.check_alpha(torch.tensor([0.5, bad]))


def test_linear_init_points():
    alpha = torch.tensor([0.3, math.pi / 4, 1.3], dtype=torch.float64)
    rho = basis.linear_init_points(basis.bezier_matrix(alpha))
    expected = torch.stack((-alpha.sin(), torch.zeros_like(alpha), alpha.sin()), dim=1)
    torch.testing.assert_close(rho, expected)
    theta = torch.linspace(-3, 3, 50, dtype=torch.float64)[:, None].expand(50, 3)
    phi = basis.joint_basis(theta, basis.bezier_matrix(alpha))
    torch.testing.assert_close((phi * rho).sum(-1), theta.sin())
