"""SO(3) log / exp, the right Jacobian inverse and the geometric Jacobian of a pose derivative."""

import math

import pytest
import torch

from kbm_torch.transforms import skew, so3_exp, so3_log, so3_right_jacobian_inverse, twist_jacobian, vee

F64 = torch.float64


def _rotvecs(n, max_angle, seed=0, dtype=F64):
    gen = torch.Generator().manual_seed(seed)
    axis = torch.randn(n, 3, generator=gen, dtype=F64)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    angle = torch.rand(n, 1, generator=gen, dtype=F64) * max_angle
    return (axis * angle).to(dtype)


def _naive_exp(v):
    return torch.linalg.matrix_exp(skew(v))


@pytest.mark.parametrize("max_angle", [1e-9, 1e-5, 0.5, 3.0, math.pi - 1e-7])
def test_exp_and_log_are_inverse(max_angle):
    v = _rotvecs(200, max_angle)
    rot = so3_exp(v)
    torch.testing.assert_close(rot, _naive_exp(v), atol=1e-12, rtol=0)
    torch.testing.assert_close(so3_log(rot), v, atol=5e-7 if max_angle > 3.1 else 1e-12, rtol=0)


def test_log_at_pi_and_identity():
    for axis in torch.eye(3, dtype=F64):
        rot = so3_exp(math.pi * axis)
        got = so3_log(rot)
        assert float(got.norm()) == pytest.approx(math.pi, abs=1e-12)
        assert float(torch.linalg.cross(got, axis).norm()) < 1e-12  # +-axis, both logs
    torch.testing.assert_close(so3_log(torch.eye(3, dtype=F64)), torch.zeros(3, dtype=F64), atol=0, rtol=0)


def test_log_gradient_is_finite_at_identity():
    v = torch.zeros(3, dtype=F64, requires_grad=True)
    jac = torch.autograd.functional.jacobian(lambda x: so3_log(so3_exp(x)), v)
    torch.testing.assert_close(jac, torch.eye(3, dtype=F64), atol=1e-12, rtol=0)


def test_skew_and_vee():
    v = _rotvecs(5, 2.0)
    w = _rotvecs(5, 2.0, seed=1)
    torch.testing.assert_close((skew(v) @ w[..., None])[..., 0], torch.linalg.cross(v, w), atol=1e-15, rtol=0)
    torch.testing.assert_close(vee(skew(v)), v, atol=0, rtol=0)


def test_right_jacobian_inverse_against_differences():
    phi = _rotvecs(20, 2.5, seed=3)
    h = 1e-6
    num = []
    for k in range(3):
        d = torch.zeros(3, dtype=F64)
        d[k] = h
        plus = so3_log(so3_exp(phi) @ so3_exp(d.expand_as(phi)))
        minus = so3_log(so3_exp(phi) @ so3_exp(-d.expand_as(phi)))
        num.append((plus - minus) / (2 * h))
    torch.testing.assert_close(so3_right_jacobian_inverse(phi), torch.stack(num, -1), atol=1e-7, rtol=0)
    small = so3_right_jacobian_inverse(torch.full((3,), 1e-7, dtype=F64))
    torch.testing.assert_close(
        small, torch.eye(3, dtype=F64) + skew(torch.full((3,), 1e-7, dtype=F64)) / 2, atol=1e-14, rtol=0
    )


def test_twist_jacobian_of_a_rotation_about_a_moving_axis():
    # T(t) = [exp(t w) | exp(t w) p + t v]: at t = 0 the twist is (dp/dt, w)
    w = torch.tensor([0.3, -0.2, 0.9], dtype=F64)
    p = torch.tensor([0.1, 0.2, 0.3], dtype=F64)
    v = torch.tensor([1.0, 0.0, -1.0], dtype=F64)

    def pose(t):
        r = so3_exp(t * w)
        out = torch.eye(4, dtype=F64)
        out[:3, :3], out[:3, 3] = r, r @ p + t * v
        return out

    dpose = torch.func.jacfwd(pose)(torch.tensor(0.0, dtype=F64))  # (4, 4)
    jac = twist_jacobian(pose(torch.tensor(0.0, dtype=F64)), dpose[None])  # (6, 1)
    torch.testing.assert_close(jac[:, 0], torch.cat((torch.linalg.cross(w, p) + v, w)), atol=1e-14, rtol=0)
