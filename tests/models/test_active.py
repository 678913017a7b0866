import pytest
import torch

from kbm_torch import KBM
from kbm_torch.active import propose_next
from kbm_torch.data import sample_intra, sample_uniform
from kbm_torch.robots import thesis_arm
from kbm_torch.solvers import BayesHyper

F64 = torch.float64


@pytest.fixture
def model(gen):
    arm = thesis_arm(2, dtype=F64)
    theta = sample_intra(12, 2, 0.5, generator=gen, dtype=F64)
    hyper = BayesHyper(torch.ones(2, dtype=F64), torch.full((3,), 0.02, dtype=F64), torch.full((3,), 0.01, dtype=F64))
    return KBM(2, 3, dtype=F64).fit(theta, arm.position(theta), method="bayes", hyper=hyper), arm


def test_first_pick_has_largest_variance_and_limits_hold(model):
    m, _ = model
    low = torch.tensor([-2.0, -1.0], dtype=F64)
    high = torch.tensor([2.0, 1.5], dtype=F64)
    picks = propose_next(m, 5, low, high, n_candidates=300, generator=torch.Generator().manual_seed(0))
    assert picks.shape == (5, 2)
    assert (picks >= low).all() and (picks <= high).all()
    pool = sample_uniform(300, low, high, generator=torch.Generator().manual_seed(0), dtype=F64)
    gain = (m.predict_std(pool, include_noise=False) ** 2 / m.noise_std**2).sum(-1)
    torch.testing.assert_close(picks[0], pool[gain.argmax()])
    assert len({tuple(p.tolist()) for p in picks}) == 5  # no repeats


def test_greedy_batch_equals_sequential_fantasy_updates(model):
    """Each pick maximises the gain of the posterior updated by the previous picks (exact RLS fantasy)."""
    m, arm = model
    low, high = torch.full((2,), -3.0, dtype=F64), torch.full((2,), 3.0, dtype=F64)
    g = torch.Generator().manual_seed(1)
    picks = propose_next(m, 3, low, high, n_candidates=200, generator=g)
    pool = sample_uniform(200, low, high, generator=torch.Generator().manual_seed(1), dtype=F64)
    ref = KBM(2, 3, dtype=F64)
    ref.load_state_dict(m.state_dict())
    for k in range(3):
        gain = (ref.predict_std(pool, include_noise=False) ** 2 / ref.noise_std**2).sum(-1)
        for p in picks[:k]:
            gain[(pool == p).all(1)] = -float("inf")
        torch.testing.assert_close(picks[k], pool[gain.argmax()])
        # observing any target leaves the covariance the same: use the robot's
        ref.partial_fit(picks[k], arm.position(picks[k]), method="rls")


def test_active_needs_posterior():
    with pytest.raises(RuntimeError, match="Bayesian"):
        propose_next(KBM(2).init_from(thesis_arm(2).position), 3, torch.zeros(2), torch.ones(2))
