import math

import pytest
import torch

from kbm_torch.basis import bezier_matrix
from kbm_torch.basis.harmonic import bezier4_matrix, harmonic_features, harmonic_features_derivative, kron_rows


def rational_bernstein4(theta, alpha):
    """Degree-4 rational Bernstein functions in the thesis parameter t, normalised (direct formula)."""
    t = torch.tan(theta / 2) / (2 * math.tan(alpha / 2)) + 0.5
    g = math.cos(alpha)
    w = torch.tensor([1, g, (1 + 2 * g * g) / 3, g, 1], dtype=theta.dtype)
    b = torch.stack([math.comb(4, k) * t**k * (1 - t) ** (4 - k) for k in range(5)], dim=-1) * w
    return b / b.sum(-1, keepdim=True)


@pytest.mark.parametrize("alpha", [math.pi / 6, math.pi / 4, 1.2, 2.0])
def test_bezier4_matrix_matches_rational_bernstein(alpha):
    theta = torch.linspace(-1.4, 1.4, 29, dtype=torch.float64)
    a4 = bezier4_matrix(torch.tensor(alpha, dtype=torch.float64))
    got = harmonic_features(theta[:, None])[:, 0] @ a4.T
    assert torch.allclose(got, rational_bernstein4(theta, alpha), atol=1e-13)
    # partition of unity: the rows sum to the constant function
    assert torch.allclose(a4.sum(0), torch.tensor([1.0, 0, 0, 0, 0], dtype=torch.float64), atol=1e-14)


def test_bezier4_is_products_of_degree2():
    alpha = torch.tensor(0.9, dtype=torch.float64)
    theta = torch.linspace(-3, 3, 11, dtype=torch.float64)
    f = harmonic_features(theta[:, None])[:, 0]
    b2 = f[:, :3] @ bezier_matrix(alpha).T
    b4 = f @ bezier4_matrix(alpha).T
    prod = b2[:, :, None] * b2[:, None, :]
    for k in range(5):
        want = sum(prod[:, a, k - a] for a in range(3) if 0 <= k - a <= 2)
        assert torch.allclose(b4[:, k], want, atol=1e-14)


def test_harmonic_derivative_matches_finite_differences():
    theta = torch.linspace(-3, 3, 13, dtype=torch.float64)[:, None]
    h = 1e-6
    fd = (harmonic_features(theta + h) - harmonic_features(theta - h)) / (2 * h)
    assert torch.allclose(harmonic_features_derivative(theta), fd, atol=1e-8)


def test_kron_rows_first_factor_least_significant():
    a = torch.tensor([[1.0, 2.0]])
    b = torch.tensor([[10.0, 20.0, 30.0]])
    out = kron_rows([a, b])
    assert out.tolist() == [[10.0, 20.0, 20.0, 40.0, 30.0, 60.0]]
