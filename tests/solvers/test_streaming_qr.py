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
            qr.update(f[s : s + step], x[s : s + step])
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


def test_merge_and_gathered_tensors_equal_the_whole(gen):
    from kbm_torch.solvers.streaming_qr import merge_gathered

    f = torch.randn(90, 6, generator=gen, dtype=torch.float64)
    x = torch.randn(90, 2, generator=gen, dtype=torch.float64)
    whole, _ = StreamingQR(6, 2).update(f, x).solve()
    a, b = StreamingQR(6, 2).update(f[:50], x[:50]), StreamingQR(6, 2).update(f[50:], x[50:])
    merged = a.merge(b)
    assert merged.count == 90
    torch.testing.assert_close(merged.solve()[0], whole, atol=1e-12, rtol=0)
    # all_gather: same-shaped tensors per process (a process with 3 rows pads its factor)
    c = StreamingQR(6, 2).update(f[50:53], x[50:53])
    assert [t.shape for t in c.tensors()] == [t.shape for t in a.tensors()] == [(8, 8), (1,)]
    parts = [a.tensors(), StreamingQR(6, 2).load_tensors(b.tensors()).tensors()]
    total = merge_gathered(torch.stack([p[0] for p in parts]), torch.stack([p[1] for p in parts]), 6)
    assert total.count == 90
    torch.testing.assert_close(total.solve()[0], whole, atol=1e-12, rtol=0)


def test_buffered_blocks_equal_one_factorisation(gen):
    f = torch.randn(300, 8, generator=gen, dtype=torch.float64)
    x = torch.randn(300, 1, generator=gen, dtype=torch.float64)
    want, info_want = StreamingQR(8, 1, block_rows=1).update(f, x).solve()
    for block in (1, 7, 64, 1000):
        qr = StreamingQR(8, 1, block_rows=block)
        for s in range(0, 300, 25):
            qr.update(f[s : s + 25], x[s : s + 25])
        w, info = qr.solve()
        torch.testing.assert_close(w, want, atol=1e-12, rtol=0)
        torch.testing.assert_close(info.rms_residual, info_want.rms_residual, atol=1e-12, rtol=0)
    assert qr.r.shape == (8, 8) and qr.qty.shape == (8, 1)


def test_residual_from_factor_does_not_cancel(gen):
    # Exact data: the residual from the augmented factor is ~1e-16, not ~sqrt(eps) as from sums of squares.
    f = torch.randn(50, 4, generator=gen, dtype=torch.float64)
    x = 1e3 * f @ torch.randn(4, 2, generator=gen, dtype=torch.float64)
    _, info = StreamingQR(4, 2).update(f, x).solve()
    assert float(info.rms_residual.max()) < 1e-11


def test_penalty_vector_and_rows(gen):
    f = torch.randn(30, 5, generator=gen, dtype=torch.float64)
    x = torch.randn(30, 2, generator=gen, dtype=torch.float64)
    d = torch.rand(5, generator=gen, dtype=torch.float64)
    w, _ = StreamingQR(5, 2).update(f, x).solve(penalty=d)
    torch.testing.assert_close(w, torch.linalg.solve(f.T @ f + torch.diag(d), f.T @ x), atol=1e-12, rtol=0)
    rows = torch.randn(3, 5, generator=gen, dtype=torch.float64)
    w, _ = StreamingQR(5, 2).update(f, x).solve(penalty=rows)
    torch.testing.assert_close(w, torch.linalg.solve(f.T @ f + rows.T @ rows, f.T @ x), atol=1e-12, rtol=0)
    with pytest.raises(ValueError, match="penalty"):
        StreamingQR(5, 2).update(f, x).solve(penalty=torch.ones(4, dtype=torch.float64))
    with pytest.raises(ValueError, match="cannot merge"):
        StreamingQR(5, 2).merge(StreamingQR(4, 2))
