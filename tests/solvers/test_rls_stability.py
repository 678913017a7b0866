"""Issue 13, case 1: RLS with forgetting < 1 must not wind up or break down (solvers/rls.py).

Plain exponential forgetting divided the covariance by lambda every sample; after 2000 updates at
lambda = 0.5 the predictions were NaN, at 0.9 / 6000 updates the predictive std was 1e126 m and the
smallest posterior variance -7e254. Stabilised forgetting keeps the covariance below the prior's.
"""

import math

import pytest
import torch

from kbm_torch import KBM, basis
from kbm_torch.robots import thesis_arm
from kbm_torch.solvers import BayesHyper, rls_sequence
from kbm_torch.solvers.bayes import prior_shape

F64 = torch.float64


@pytest.fixture(scope="module")
def arm_data():
    g = torch.Generator().manual_seed(0)
    th = (torch.rand(200, 3, generator=g, dtype=F64) * 2 - 1) * 0.75
    x = thesis_arm(3, dtype=F64).position(th)
    test = (torch.rand(300, 3, generator=g, dtype=F64) * 2 - 1) * math.pi  # the whole circle
    return th, x, test


def _prior_var(model):
    """``(out, P)`` diagonal of the prior covariance of the model's batch fit."""
    hyper = model.fit_info_.hyper
    return hyper.scale[:, None] * prior_shape(hyper.ratio)[None]


def _prior_std(model, theta):
    """Predictive std (no noise) of the prior the model's posterior came from."""
    rows = basis.tensor_product_rows(basis.trig_features(theta))
    return ((rows**2) @ _prior_var(model).T).sqrt()


def _check_bounded(model, th, x, test, err_tol):
    cov = model.posterior_cov
    assert bool(torch.isfinite(cov).all()) and bool(torch.isfinite(model.posterior_mean).all())
    assert torch.equal(cov, cov.mT), "covariance lost symmetry"
    assert bool((torch.linalg.eigvalsh(cov) > 0).all()), "covariance lost positive definiteness"
    # S <= S0 (Loewner): the prior minus the posterior covariance is positive semidefinite
    gap = torch.linalg.eigvalsh(torch.diag_embed(_prior_var(model)) - cov)
    assert float(gap.min()) >= -1e-12 * float(_prior_var(model).max())
    mean, std = model.predict(test, return_std=True, include_noise=False)
    assert bool((std <= _prior_std(model, test) * (1 + 1e-9)).all()), "predictive std above the prior's"
    assert float((model.predict(th) - x).abs().max()) < err_tol


@pytest.mark.parametrize("lam", [0.9, 0.99])
def test_rls_forgetting_1e5_updates_stays_right_symmetric_pd_and_bounded(arm_data, lam):
    th, x, test = arm_data
    m = KBM(3, 3, dtype=F64).fit(th[:50], x[:50], method="bayes")
    th5, x5 = th.repeat(5, 1), x.repeat(5, 1)
    for _ in range(100):  # 100 calls x 1000 samples = 1e5 sequential updates
        m.partial_fit(th5, x5, method="rls", forgetting=lam)
    _check_bounded(m, th, x, test, err_tol=1e-5)


def test_rls_forgetting_0_5_does_not_break_down(arm_data):
    th, x, test = arm_data
    m = KBM(3, 3, dtype=F64).fit(th[:50], x[:50], method="bayes")
    for _ in range(10):
        m.partial_fit(th, x, method="rls", forgetting=0.5)
    # a memory of ~2 samples leaves most of the 27 coefficients to the prior: bounded, not exact
    _check_bounded(m, th, x, test, err_tol=0.05)
    mean, std = m.predict(th, return_std=True, include_noise=False)
    assert float((mean - x).abs().max()) < 5 * float(std.max())  # the std covers the error


def test_rls_forgetting_equals_stabilised_batch_across_calls(arm_data):
    """From a batch posterior, per-sample calls == one call == the closed form
    L = lam^n L_start + (1 - lam^n) S0^-1 + sum_i lam^(n-1-i) t_i t_i^T / noise^2."""
    th, x, _ = arm_data
    lam, n = 0.95, 60
    hyper = BayesHyper(torch.ones(3, dtype=F64), torch.full((3,), 0.1, dtype=F64), torch.full((3,), 1e-3, dtype=F64))
    start = KBM(3, 3, dtype=F64).fit(th[:50], x[:50], method="bayes", hyper=hyper)
    one = KBM(3, 3, dtype=F64)
    one.load_state_dict(start.state_dict())
    one.partial_fit(th[50 : 50 + n], x[50 : 50 + n], method="rls", forgetting=lam)
    each = KBM(3, 3, dtype=F64)
    each.load_state_dict(start.state_dict())
    for i in range(50, 50 + n):
        each.partial_fit(th[i], x[i], method="rls", forgetting=lam)
    rows = basis.tensor_product_rows(basis.trig_features(th[50 : 50 + n]))
    w = lam ** torch.arange(n - 1, -1, -1, dtype=F64)
    for o in range(3):
        s2 = start.noise_std[o] ** 2
        l_start = torch.linalg.inv(start.posterior_cov[o])
        l0 = torch.diag(1 / _prior_var(start)[o])
        prec = lam**n * l_start + (1 - lam**n) * l0 + (rows.T * w) @ rows / s2
        rhs = lam**n * l_start @ start.posterior_mean[:, o]  # zero prior mean
        mean = torch.linalg.solve(prec, rhs + (rows.T * w) @ x[50 : 50 + n, o] / s2)
        scale = float(mean.abs().max())
        for model in (one, each):
            torch.testing.assert_close(model.posterior_mean[:, o], mean, atol=1e-8 * scale, rtol=0)
            cov = model.posterior_cov[o]
            torch.testing.assert_close(cov @ prec, torch.eye(27, dtype=F64), atol=1e-6, rtol=0)


def test_rls_no_forgetting_per_sample_and_block_equal_batch(arm_data):
    """lambda = 1: the per-sample path (calls shorter than P) and the block path both give the batch posterior."""
    th, x, _ = arm_data
    hyper = BayesHyper(torch.ones(3, dtype=F64), torch.full((3,), 0.1, dtype=F64), torch.full((3,), 1e-3, dtype=F64))
    batch = KBM(3, 3, dtype=F64).fit(th, x, method="bayes", hyper=hyper)
    block = (
        KBM(3, 3, dtype=F64)
        .fit(th[:50], x[:50], method="bayes", hyper=hyper)
        .partial_fit(th[50:], x[50:], method="rls")
    )
    per = KBM(3, 3, dtype=F64).fit(th[:50], x[:50], method="bayes", hyper=hyper)
    for i in range(50, 200, 10):
        per.partial_fit(th[i : i + 10], x[i : i + 10], method="rls")
    for model in (block, per):
        torch.testing.assert_close(model.posterior_mean, batch.posterior_mean, atol=1e-9, rtol=0)
        torch.testing.assert_close(model.predict_std(th), batch.predict_std(th), atol=0, rtol=1e-6)
        assert torch.equal(model.posterior_cov, model.posterior_cov.mT)


def test_rls_forgetting_needs_the_prior(arm_data):
    th, x, _ = arm_data
    m = KBM(3, 3, dtype=F64).fit(th[:50], x[:50], method="bayes")
    old = {k: v for k, v in m.state_dict().items() if not k.startswith("prior_")}  # an older checkpoint
    back = KBM(3, 3, dtype=F64)
    back.load_state_dict(old)
    back.partial_fit(th[50:60], x[50:60], method="rls")  # forgetting 1 needs no prior
    with pytest.raises(RuntimeError, match="set_prior"):
        back.partial_fit(th, x, method="rls", forgetting=0.9)
    rows = basis.tensor_product_rows(basis.trig_features(th[:5]))
    with pytest.raises(ValueError, match="prior"):
        rls_sequence(m.posterior_mean.clone(), m.posterior_cov.clone(), rows, x[:5], m.noise_std**2, 0.9)
    partial = dict(m.state_dict())
    del partial["prior_var"]
    with pytest.raises(ValueError, match="part of a KBM prior"):
        KBM(3, 3, dtype=F64).load_state_dict(partial)


def test_rls_indefinite_covariance_is_repaired_with_a_warning(arm_data):
    th, x, test = arm_data
    m = KBM(3, 3, dtype=F64).fit(th[:50], x[:50], method="bayes")
    evals, evecs = torch.linalg.eigh(m.posterior_cov)
    evals[:, 0] = -1e-3 * evals[:, -1]  # as an older, unstable update could leave it
    m.posterior_cov = evecs @ torch.diag_embed(evals) @ evecs.mT
    with pytest.warns(RuntimeWarning, match="not positive definite"):
        m.partial_fit(th, x, method="rls", forgetting=0.9)
    assert bool((torch.linalg.eigvalsh(m.posterior_cov) > 0).all())
