import pytest
import torch

from kbm_torch.solvers import NormalEquations, pls1


def nipals_reference(w0, x0, k_max):
    """Thesis Alg. 6 + 7 on the data matrix (indices corrected: step k uses W_{k-1}, x_{k-1})."""
    w, x = w0.clone(), x0.clone()  # (P, n), (n,)
    us, ps, qs = [], [], []
    for _ in range(k_max):
        u = w @ x
        b = w.T @ u
        q = (x @ b) / (b @ b)
        x = x - q * b
        p = w @ b / (b @ b)
        w = w - torch.outer(p, b)
        us.append(u), ps.append(p), qs.append(q)
    # Alg. 7: reconstruct the coefficients
    wr = torch.eye(w0.shape[0], dtype=w0.dtype)
    c = torch.zeros(w0.shape[0], dtype=w0.dtype)
    for u, p, q in zip(us, ps, qs):
        b = wr.T @ u
        c = c + q * b
        wr = wr - torch.outer(p, b)
    return c


def problem(gen, n=80, p=8):
    f = torch.rand(n, p, generator=gen, dtype=torch.float64)
    x = f @ torch.randn(p, 2, generator=gen, dtype=torch.float64) + 0.1 * torch.randn(
        n, 2, generator=gen, dtype=torch.float64
    )
    return f, x


def test_emax_zero_equals_lstsq(gen):
    f, x = problem(gen)
    c, info = pls1(NormalEquations(8, 2).update(f, x), e_max=0.0)
    torch.testing.assert_close(c, torch.linalg.lstsq(f, x).solution, atol=1e-9, rtol=1e-7)
    assert info.n_components == [8, 8]


@pytest.mark.parametrize("k", [1, 2, 4])
def test_equals_nipals_after_k_components(k, gen):
    f, x = problem(gen)
    c, info = pls1(NormalEquations(8, 2).update(f, x), max_components=k)
    assert info.n_components == [k, k]
    for o in range(2):
        torch.testing.assert_close(c[:, o], nipals_reference(f.T, x[:, o], k), atol=1e-9, rtol=1e-7)


def test_emax_stops_early_with_residual_below_threshold(gen):
    f, x = problem(gen)
    stats = NormalEquations(8, 2).update(f, x)
    full, _ = pls1(stats)
    e_full = ((f @ full - x) ** 2).mean(0).sqrt()
    e_max = float(e_full.max()) * 1.5
    c, info = pls1(stats, e_max=e_max)
    assert all(k < 8 for k in info.n_components)
    rms = ((f @ c - x) ** 2).mean(0).sqrt()
    assert (rms <= e_max + 1e-12).all()
    for hist, r in zip(info.rms_history, rms):
        assert hist[-1] == pytest.approx(float(r), rel=1e-9)
        assert all(a >= b - 1e-12 for a, b in zip(hist, hist[1:]))  # monotone
    with pytest.raises(ValueError, match="e_max"):
        pls1(stats, e_max=-1.0)
