import warnings

import pytest
import torch

from kbm_torch.solvers import NormalEquations, RankDeficientWarning, StreamingQR, UnderdeterminedWarning


def test_matches_lstsq_for_any_chunking(gen):
    f = torch.randn(100, 7, generator=gen, dtype=torch.float64)
    x = torch.randn(100, 2, generator=gen, dtype=torch.float64)
    want = torch.linalg.lstsq(f, x).solution
    for step in (1, 6, 33, 100):
        qr = StreamingQR(7, 2)
        for s in range(0, 100, step):
            qr.update(f[s:s + step], x[s:s + step])
        w, info = qr.solve()
        assert info.method == "qr"
        assert torch.allclose(w, want, atol=1e-12)
        resid = (f @ want - x).pow(2).mean(0).sqrt()
        assert torch.allclose(info.rms_residual, resid, atol=1e-10)


def test_ridge_equals_closed_form(gen):
    f = torch.randn(40, 5, generator=gen, dtype=torch.float64)
    x = torch.randn(40, 1, generator=gen, dtype=torch.float64)
    w, _ = StreamingQR(5, 1).update(f, x).solve(penalty=0.7)
    want = torch.linalg.solve(f.T @ f + 0.7 * torch.eye(5, dtype=torch.float64), f.T @ x)
    assert torch.allclose(w, want, atol=1e-12)


def test_underdetermined_gives_minimum_norm(gen):
    f = torch.randn(4, 9, generator=gen, dtype=torch.float64)
    x = torch.randn(4, 1, generator=gen, dtype=torch.float64)
    with pytest.warns(UnderdeterminedWarning):
        w, info = StreamingQR(9, 1).update(f, x).solve()
    assert info.rank == 4
    assert torch.allclose(w, torch.linalg.pinv(f) @ x, atol=1e-12)


def test_rank_deficient_warns_and_gives_minimum_norm(gen):
    f = torch.randn(30, 3, generator=gen, dtype=torch.float64)
    f = torch.cat([f, f[:, :1]], dim=1)  # a repeated column
    x = torch.randn(30, 1, generator=gen, dtype=torch.float64)
    with pytest.warns(RankDeficientWarning):
        w, info = StreamingQR(4, 1).update(f, x).solve()
    assert info.rank == 3
    assert torch.allclose(w, torch.linalg.pinv(f) @ x, atol=1e-10)


def test_keeps_digits_the_normal_equations_lose(gen):
    # A Vandermonde-like design with condition ~1e9: squaring it leaves nothing in float64.
    t = torch.linspace(0, 1, 200, dtype=torch.float64)[:, None]
    f = t ** torch.arange(10, dtype=torch.float64)
    w_true = torch.randn(10, 1, generator=gen, dtype=torch.float64)
    x = f @ w_true
    w_qr, _ = StreamingQR(10, 1).update(f[:120], x[:120]).update(f[120:], x[120:]).solve()
    ne = NormalEquations(10, 1).update(f, x)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # whether Cholesky reports the loss or not
        w_ne, _ = ne.solve()
    err_qr = float((f @ w_qr - x).abs().max())
    err_ne = float((f @ w_ne - x).abs().max())
    assert err_qr < 1e-9
    assert err_ne > 100 * err_qr


def test_empty_raises():
    with pytest.raises(ValueError, match="no samples"):
        StreamingQR(3, 1).solve()
