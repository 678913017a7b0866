import warnings

import pytest
import torch

from kbm_torch._chunks import chunk_rows, map_rows, row_slices
from kbm_torch.exceptions import FitStatus, RankDeficientWarning, UnderdeterminedWarning
from kbm_torch.solvers.kernel import solve_kernel


def _design(n, p, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, p, generator=g, dtype=torch.float64), torch.randn(n, 2, generator=g, dtype=torch.float64)


def test_ridge_solve_matches_torch_linalg():
    f, y = _design(12, 30)
    a, info = solve_kernel(f @ f.T, y, ridge=0.3)
    ref = torch.linalg.solve(f @ f.T + 0.3 * torch.eye(12, dtype=torch.float64), y)
    torch.testing.assert_close(a, ref, rtol=1e-12, atol=1e-12)
    assert info.method == "cholesky" and info.status is FitStatus.SOLVED


def test_min_norm_interpolant_equals_pinv_and_warns():
    f, y = _design(10, 30)
    with pytest.warns(UnderdeterminedWarning, match="10 samples for 30"):
        a, info = solve_kernel(f @ f.T, y, n_parameters=30)
    torch.testing.assert_close(f.T @ a, torch.linalg.pinv(f) @ y, rtol=1e-10, atol=1e-12)
    assert info.method == "eigh" and info.rank == 10 and info.status is FitStatus.RANK_DEFICIENT


def test_singular_gram_with_ridge_retries_jitter_or_falls_back():
    f, y = _design(4, 3)
    gram = torch.cat([f, f]) @ torch.cat([f, f]).T  # rank 3 of 8: repeated rows
    y = torch.cat([y, y])
    a, info = solve_kernel(gram, y, ridge=1e-3)
    ref = torch.linalg.solve(gram + 1e-3 * torch.eye(8, dtype=torch.float64), y)
    torch.testing.assert_close(a, ref, rtol=1e-8, atol=1e-8)
    assert info.status is FitStatus.SOLVED
    with pytest.warns(RankDeficientWarning):
        _, info = solve_kernel(-torch.eye(3, dtype=torch.float64), torch.ones(3, 1, dtype=torch.float64), ridge=1e-3)
    assert info.method == "eigh" and info.status is FitStatus.RANK_DEFICIENT


def test_input_errors():
    with pytest.raises(ValueError, match="square"):
        solve_kernel(torch.zeros(2, 3), torch.zeros(2, 1))
    with pytest.raises(ValueError, match="rows like gram"):
        solve_kernel(torch.eye(2), torch.zeros(3, 1))
    with pytest.raises(ValueError, match="ridge must be >= 0"):
        solve_kernel(torch.eye(2), torch.zeros(2, 1), ridge=-1.0)


def test_chunks_cover_the_batch_and_map_rows_matches_one_call():
    assert chunk_rows(10, elements=100) == 10 and chunk_rows(1000, elements=100) == 1
    slices = list(row_slices(25, 10, elements=100))
    assert [(s.start, s.stop) for s in slices] == [(0, 10), (10, 20), (20, 25)]
    x = torch.arange(50.0).reshape(25, 2)
    out = map_rows(lambda t: t * 2, x, per_row=10, empty=x.new_zeros(0, 2), elements=100)
    torch.testing.assert_close(out, x * 2)
    assert map_rows(lambda t: t, x[:0], per_row=1, empty=x.new_zeros(0, 2)).shape == (0, 2)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert map_rows(lambda t: t, x, per_row=1, empty=x).data_ptr() == x.data_ptr()


def test_fit_status_serialises_as_its_value():
    import json

    assert json.loads(json.dumps({"status": FitStatus.MAX_ITERATIONS})) == {"status": "max_iterations"}
    assert FitStatus("solved") is FitStatus.SOLVED and FitStatus.SOLVED.ok and not FitStatus.RANK_DEFICIENT.ok
