"""kbm_torch.metrics against obvious per-element loops, and its input checks."""

import math

import pytest
import torch

from kbm_torch.metrics import error_summary, nmse, position_error, position_error_mm

DTYPES = [torch.float32, torch.float64]
BATCH_SHAPES = [(), (10,), (4, 5)]


def _position_error_loop(pred, target):
    flat_p, flat_t = pred.reshape(-1, pred.shape[-1]), target.reshape(-1, target.shape[-1])
    out = [math.sqrt(sum((float(a) - float(b)) ** 2 for a, b in zip(p, t))) for p, t in zip(flat_p, flat_t)]
    return torch.tensor(out, dtype=torch.float64).reshape(pred.shape[:-1])


def _nmse_loop(pred, target, correction):
    n, out = target.shape
    result = []
    for j in range(out):
        col = [float(target[i, j]) for i in range(n)]
        mean = sum(col) / n
        var = sum((v - mean) ** 2 for v in col) / (n - correction)
        mse = sum((float(pred[i, j]) - col[i]) ** 2 for i in range(n)) / n
        result.append(mse / var)
    return torch.tensor(result, dtype=torch.float64)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("batch", BATCH_SHAPES)
def test_position_error_matches_a_loop(dtype, batch):
    g = torch.Generator().manual_seed(0)
    pred = torch.randn(*batch, 3, generator=g, dtype=dtype)
    target = torch.randn(*batch, 3, generator=g, dtype=dtype)
    e = position_error(pred, target)
    assert e.shape == batch and e.dtype == dtype
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    assert torch.allclose(e.double(), _position_error_loop(pred, target), atol=tol, rtol=tol)
    assert torch.allclose(
        position_error_mm(pred, target).double(), 1000.0 * _position_error_loop(pred, target), atol=1000 * tol, rtol=tol
    )


def test_position_error_in_mm_of_a_3_4_5_triangle():
    pred = torch.zeros(2, 3, dtype=torch.float64)
    target = torch.tensor([[0.003, 0.004, 0.0], [0.0, 0.0, 0.001]], dtype=torch.float64)
    assert position_error_mm(pred, target).tolist() == pytest.approx([5.0, 1.0])
    assert position_error(pred, target).tolist() == pytest.approx([0.005, 0.001])


def test_position_error_refuses_shape_mismatch_and_non_tensors():
    with pytest.raises(ValueError, match=r"same shape \(\.\.\., d\), got \(4, 3\) and \(4, 2\)"):
        position_error(torch.zeros(4, 3), torch.zeros(4, 2))
    with pytest.raises(ValueError, match="same shape"):
        position_error(torch.zeros(4, 3), torch.zeros(3))  # would broadcast: refused
    with pytest.raises(TypeError, match="as tensors"):
        position_error([[0.0, 0.0, 0.0]], torch.zeros(1, 3))


def test_error_summary_matches_a_loop():
    e = torch.tensor([3.0, 1.0, 4.0, 1.0, 5.0], dtype=torch.float64)
    s = error_summary(e)
    vals = e.tolist()
    assert s == pytest.approx({"mean": sum(vals) / 5, "rms": math.sqrt(sum(v * v for v in vals) / 5), "max": 5.0})
    with pytest.raises(ValueError, match="non-empty"):
        error_summary(torch.zeros(0))


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("correction", [0, 1])
def test_nmse_matches_a_loop(dtype, correction):
    g = torch.Generator().manual_seed(1)
    target = torch.randn(30, 4, generator=g, dtype=dtype) * torch.tensor([1.0, 10.0, 0.1, 3.0], dtype=dtype)
    pred = target + 0.3 * torch.randn(30, 4, generator=g, dtype=dtype)
    e = nmse(pred, target, correction=correction)
    assert e.shape == (4,) and e.dtype == dtype
    tol = 1e-12 if dtype == torch.float64 else 1e-4
    assert torch.allclose(e.double(), _nmse_loop(pred, target, correction), rtol=tol, atol=tol)


def test_nmse_correction_is_torch_var():
    """correction=0 is the dataset protocol's population variance, 1 the sample variance of Fig. 6.9/6.10."""
    g = torch.Generator().manual_seed(2)
    target, pred = (
        torch.randn(50, 3, generator=g, dtype=torch.float64),
        torch.randn(50, 3, generator=g, dtype=torch.float64),
    )
    mse = (pred - target).pow(2).mean(0)
    assert torch.equal(nmse(pred, target), mse / target.var(0, unbiased=False))
    assert torch.equal(nmse(pred, target, correction=1), mse / target.var(dim=0))
    # predicting the mean: 1 with the population variance, (n - 1) / n with the sample variance
    mean = target.mean(0).expand_as(target)
    assert torch.allclose(nmse(mean, target), torch.ones(3, dtype=torch.float64))
    assert torch.allclose(nmse(mean, target, correction=1), torch.full((3,), 49 / 50, dtype=torch.float64))


def test_nmse_with_a_given_variance_and_its_errors():
    target = torch.tensor([[1.0, 0.0], [3.0, 2.0], [5.0, 4.0]], dtype=torch.float64)
    pred = torch.tensor([[2.0, 0.0], [3.0, 1.0], [4.0, 4.0]], dtype=torch.float64)
    assert torch.allclose(
        nmse(pred, target, torch.tensor([2.0 / 3, 1.0])), torch.tensor([1.0, 1.0 / 3], dtype=torch.float64)
    )
    with pytest.raises(ValueError, match=r"expected var of shape \(2,\), got \(3,\)"):
        nmse(pred, target, torch.ones(3))
    with pytest.raises(ValueError, match="same shape"):
        nmse(pred[:, :1], target)
    with pytest.raises(ValueError, match="same shape"):
        nmse(pred[0], target[0])  # (out,) is not (n, out)
    with pytest.raises(ValueError, match="at least two rows"):
        nmse(pred[:1], target[:1])
    with pytest.raises(ValueError, match="zero variance"):
        nmse(pred, torch.ones_like(target))
    bad = pred.clone()
    bad[1, 1] = math.nan
    with pytest.raises(ValueError, match="NaN or inf"):
        nmse(bad, target)
    with pytest.raises(ValueError, match="correction 0"):
        nmse(pred, target, correction=2)
