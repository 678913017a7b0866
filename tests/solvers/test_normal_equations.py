import pytest
import torch

from kbm_torch.solvers import NormalEquations, RankDeficientWarning, UnderdeterminedWarning


def problem(gen, n=50, p=6, out=2):
    f = torch.randn(n, p, generator=gen, dtype=torch.float64)
    x = torch.randn(n, out, generator=gen, dtype=torch.float64)
    return f, x


def test_solve_equals_lstsq(gen):
    f, x = problem(gen)
    w, info = NormalEquations(6, 2).update(f, x).solve()
    torch.testing.assert_close(w, torch.linalg.lstsq(f, x).solution)
    assert info.method == "cholesky" and info.rank == 6 and info.n_samples == 50
    torch.testing.assert_close(info.rms_residual, ((f @ w - x) ** 2).mean(0).sqrt())


def test_chunks_and_merge_equal_one_pass(gen):
    f, x = problem(gen)
    one = NormalEquations(6, 2).update(f, x)
    chunked = NormalEquations(6, 2)
    for i in range(0, 50, 7):
        chunked.update(f[i : i + 7], x[i : i + 7])
    a = NormalEquations(6, 2).update(f[:20], x[:20])
    b = NormalEquations(6, 2).update(f[20:], x[20:])
    merged = a.merge(b)
    for other in (chunked, merged):
        torch.testing.assert_close(other.gram, one.gram)
        torch.testing.assert_close(other.moment, one.moment)
        torch.testing.assert_close(other.sq, one.sq)
        assert other.count == one.count
    # merge does not modify its inputs
    assert a.count == 20 and b.count == 30


def test_tensors_roundtrip(gen):
    f, x = problem(gen)
    ne = NormalEquations(6, 2).update(f, x)
    summed = [t * 2 for t in ne.tensors()]  # what an all_reduce over two identical ranks gives
    back = NormalEquations(6, 2).load_tensors(summed)
    assert back.count == 100
    torch.testing.assert_close(back.solve()[0], ne.solve()[0])


def test_ridge_scalar_and_matrix(gen):
    f, x = problem(gen)
    ne = NormalEquations(6, 2).update(f, x)
    lam = 3.0
    expected = torch.linalg.solve(f.T @ f + lam * torch.eye(6, dtype=torch.float64), f.T @ x)
    torch.testing.assert_close(ne.solve(lam)[0], expected)
    torch.testing.assert_close(ne.solve(lam * torch.eye(6, dtype=torch.float64))[0], expected)


def test_underdetermined_min_norm_with_warning(gen):
    f, x = problem(gen, n=4, p=6)
    ne = NormalEquations(6, 2).update(f, x)
    with pytest.warns(UnderdeterminedWarning, match="4 samples for 6 parameters"):
        w, info = ne.solve()
    torch.testing.assert_close(w, torch.linalg.pinv(f) @ x)
    assert info.method == "eigh" and info.rank == 4


def test_rank_deficient_min_norm_with_warning(gen):
    f, x = problem(gen)
    f[:, 5] = f[:, 0] + f[:, 1]  # exactly collinear column
    ne = NormalEquations(6, 2).update(f, x)
    with pytest.warns(RankDeficientWarning, match="numerically singular"):
        w, info = ne.solve()
    torch.testing.assert_close(w, torch.linalg.pinv(f) @ x, atol=1e-8, rtol=1e-6)
    assert info.rank == 5


def test_errors(gen):
    with pytest.raises(ValueError, match="no samples"):
        NormalEquations(3, 1).solve()
    with pytest.raises(ValueError, match="cannot merge"):
        NormalEquations(3, 1).merge(NormalEquations(4, 1))


def test_blocked_upper_gram_is_symmetric_and_exact(gen):
    """update() computes only the upper block triangle; reads mirror it, also between updates."""
    f = torch.randn(300, 200, generator=gen, dtype=torch.float64)
    x = torch.randn(300, 1, generator=gen, dtype=torch.float64)
    ne = NormalEquations(200, 1).update(f[:100], x[:100])
    torch.testing.assert_close(ne.gram, f[:100].T @ f[:100])
    ne.update(f[100:], x[100:])  # after a read: the lower triangle must not go stale
    torch.testing.assert_close(ne.gram, f.T @ f)
    torch.testing.assert_close(ne.solve()[0], torch.linalg.lstsq(f, x).solution)
