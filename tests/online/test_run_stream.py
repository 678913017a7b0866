"""run_stream: virtual fixed-rate clock, missed and dropped deadlines, progress, any learner."""

import pytest
import torch

from kbm_torch import KBM
from kbm_torch.data import sample_intra
from kbm_torch.online import OnlineNLMS, StreamReport, run_stream
from kbm_torch.robots import thesis_arm

F64 = torch.float64


@pytest.fixture
def data():
    arm = thesis_arm(3, dtype=F64)
    theta = sample_intra(300, 3, 1.0, generator=torch.Generator().manual_seed(0), dtype=F64)
    return theta, arm.position(theta)


def test_generous_budget_learns_without_misses(data):
    theta, x = data
    model = KBM(3, 3, dtype=F64)
    seen = []
    report = run_stream(
        OnlineNLMS(model), theta, x, budget_s=10.0, progress=lambda d, n: seen.append((d, n)), progress_every=100
    )
    assert isinstance(report, StreamReport)
    assert (report.n_samples, report.updated, report.missed, report.dropped) == (300, 300, 0, 0)
    assert report.latency_s.shape == (300,) and bool((report.latency_s > 0).all())
    assert report.error.shape == (300, 3)
    assert seen == [(100, 300), (200, 300), (300, 300)]
    # prequential error falls as the model learns (exact in the function space)
    assert float(report.error[-20:].norm(dim=-1).mean()) < 0.1 * float(report.error[:20].norm(dim=-1).mean())
    assert model.fit_info_.n_samples == 300  # synced at the end
    assert "300 samples" in str(report) and report.median_us > 0 and report.p99_us >= report.median_us


def test_impossible_budget_misses_every_deadline_or_drops(data):
    theta, x = data
    late = run_stream(OnlineNLMS(KBM(3, 3, dtype=F64)), theta, x, budget_s=1e-12)
    assert late.updated == 300 and late.missed == 300 and late.miss_rate == 1.0
    dropping = run_stream(OnlineNLMS(KBM(3, 3, dtype=F64)), theta, x, budget_s=1e-12, drop_late=True)
    assert dropping.dropped > 0 and dropping.updated + dropping.dropped == 300
    assert dropping.error.shape == (dropping.updated, 3)


def test_model_partial_fit_is_a_learner_too(data):
    theta, x = data
    a, b = KBM(3, 3, dtype=F64), KBM(3, 3, dtype=F64)
    report = run_stream(a, theta[:50], x[:50], budget_s=1.0)
    assert report.updated == 50 and report.error is None
    run_stream(OnlineNLMS(b), theta[:50], x[:50], budget_s=1.0)
    torch.testing.assert_close(a.control_points, b.control_points, atol=1e-12, rtol=0)


def test_bad_arguments(data):
    theta, x = data
    learner = OnlineNLMS(KBM(3, 3, dtype=F64))
    with pytest.raises(ValueError, match="budget_s"):
        run_stream(learner, theta, x, budget_s=0)
    with pytest.raises(ValueError, match="same n"):
        run_stream(learner, theta, x[:10])
    with pytest.raises(TypeError, match="step\\(theta, x\\)"):
        run_stream(object(), theta, x)
    with pytest.raises(TypeError, match="tensors"):
        run_stream(learner, theta.numpy(), x)
