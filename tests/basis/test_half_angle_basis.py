"""Half-angle features, their derivatives and the grid; the quaternion helpers of kbm_torch.transforms."""

import math

import pytest
import torch

from kbm_torch.basis import (
    half_angle_features,
    half_angle_features_derivative,
    half_angle_grid,
    half_angle_square_features,
    half_angle_square_features_derivative,
    trig_features,
)
from kbm_torch.transforms import (
    matrix_to_quaternion,
    quaternion_conjugate,
    quaternion_distance,
    quaternion_multiply,
    quaternion_to_matrix,
    so3_exp,
)

F64 = torch.float64


def _theta(seed=0, shape=(50, 4)):
    gen = torch.Generator().manual_seed(seed)
    return (2 * torch.rand(*shape, generator=gen, dtype=F64) - 1) * 2 * math.pi


def test_square_features_are_products_of_half_angle_features_and_span_trig():
    theta = _theta()
    cs = half_angle_features(theta)
    c, s = cs[..., 0], cs[..., 1]
    sq = half_angle_square_features(theta)
    torch.testing.assert_close(sq, torch.stack((c * c, c * s, s * s), -1), atol=1e-15, rtol=0)
    # (c^2, cs, s^2) = M (1, cos, sin): the KBM's per-joint space
    m = torch.tensor([[0.5, 0.5, 0.0], [0.0, 0.0, 0.5], [0.5, -0.5, 0.0]], dtype=F64)
    torch.testing.assert_close(sq, trig_features(theta) @ m.T, atol=1e-15, rtol=0)


@pytest.mark.parametrize(
    "fn,dfn",
    [
        (half_angle_features, half_angle_features_derivative),
        (half_angle_square_features, half_angle_square_features_derivative),
    ],
)
def test_derivatives_match_autograd(fn, dfn):
    theta = _theta(1, (3, 4))
    auto = torch.autograd.functional.jacobian(fn, theta)  # (3, 4, k, 3, 4)
    diag = torch.stack([torch.stack([auto[b, j, :, b, j] for j in range(4)]) for b in range(3)])
    torch.testing.assert_close(dfn(theta), diag, atol=1e-14, rtol=0)


def test_grid_order_values_and_errors():
    g = half_angle_grid(3, dtype=F64)
    w = math.pi / 3
    assert g.shape == (8, 3)
    torch.testing.assert_close(g[1], torch.tensor([w, -w, -w], dtype=F64))  # joint 0 varies fastest
    g3 = half_angle_grid(2, points=3, centre=[0.0, 1.0], dtype=F64)
    assert g3.shape == (9, 2) and set(g3[:, 1].tolist()) == {1 - 2 * math.pi / 3, 1.0, 1 + 2 * math.pi / 3}
    with pytest.raises(ValueError, match="odd multiple of pi"):
        half_angle_grid(2, half_width=math.pi / 2)  # neighbours pi apart: orthogonal quaternions
    with pytest.raises(ValueError, match="points"):
        half_angle_grid(2, points=4)
    with pytest.raises(ValueError, match="entries"):
        half_angle_grid(3, half_width=[0.5, 0.5])


# ---------------------------------------------------------------------------- quaternion helpers
def _rotations(n=500, seed=0):
    gen = torch.Generator().manual_seed(seed)
    axis = torch.randn(n, 3, generator=gen, dtype=F64)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    angle = torch.rand(n, 1, generator=gen, dtype=F64) * math.pi
    angle[:5] = math.pi  # half-turns: w = 0
    angle[5:10] = 0.0
    return so3_exp(axis * angle), axis, angle


def test_matrix_quaternion_round_trip_and_axis_angle_identity():
    rot, axis, angle = _rotations()
    q = matrix_to_quaternion(rot)
    torch.testing.assert_close(q.norm(dim=-1), torch.ones(len(q), dtype=F64), atol=1e-14, rtol=0)
    assert bool((q[:, 0] >= 0).all())
    torch.testing.assert_close(quaternion_to_matrix(q), rot, atol=1e-14, rtol=0)
    # q = (cos(angle/2), sin(angle/2) axis) up to sign
    expect = torch.cat((torch.cos(angle / 2), torch.sin(angle / 2) * axis), -1)
    assert float(quaternion_distance(q, expect).max()) < 1e-12
    torch.testing.assert_close(quaternion_to_matrix(-3 * q), rot, atol=1e-14, rtol=0)  # any nonzero scale, any sign


def test_product_matches_matrix_product_and_conjugate_inverts():
    r1, _, _ = _rotations(seed=1)
    r2, _, _ = _rotations(seed=2)
    q1, q2 = matrix_to_quaternion(r1), matrix_to_quaternion(r2)
    torch.testing.assert_close(quaternion_to_matrix(quaternion_multiply(q1, q2)), r1 @ r2, atol=1e-14, rtol=0)
    ident = quaternion_multiply(q1, quaternion_conjugate(q1))
    torch.testing.assert_close(ident, torch.tensor([1.0, 0, 0, 0], dtype=F64).expand_as(ident), atol=1e-15, rtol=0)


def test_matches_pytorch_kinematics():
    pk = pytest.importorskip("pytorch_kinematics")
    rot, _, _ = _rotations(seed=3)
    q = matrix_to_quaternion(rot)
    assert float(quaternion_distance(q, pk.matrix_to_quaternion(rot)).max()) < 1e-12
    torch.testing.assert_close(quaternion_to_matrix(q), pk.quaternion_to_matrix(q), atol=1e-14, rtol=0)
    torch.testing.assert_close(
        quaternion_multiply(q, q.flip(0)), pk.quaternion_raw_multiply(q, q.flip(0)), atol=1e-14, rtol=0
    )
