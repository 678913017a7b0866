"""Bayesian KBM: weight-space posterior == GP with the product-cosine kernel; RLS == batch; calibration."""

import math

import pytest
import torch

from kbm_torch import KBM
from kbm_torch.data import joint_noise, sample_extra, sample_intra, sample_uniform
from kbm_torch.robots import thesis_arm
from kbm_torch.solvers import BayesHyper

F64 = torch.float64


def kernel(a, b, hyper, o):
    """k(theta, theta') = s_o prod_j (1 + r_j cos(theta_j - theta'_j)), (n, m)."""
    diff = a[:, None, :] - b[None, :, :]
    return hyper.scale[o] * (1 + hyper.ratio * torch.cos(diff)).prod(-1)


@pytest.fixture
def small(gen):
    arm = thesis_arm(2, dtype=F64)
    theta = sample_intra(30, 2, 1.0, generator=gen, dtype=F64)
    x = arm.position(theta) + 0.01 * torch.randn(30, 3, generator=gen, dtype=F64)
    hyper = BayesHyper(
        torch.tensor([0.7, 2.0], dtype=F64),
        torch.tensor([0.02, 0.03, 0.01], dtype=F64),
        torch.tensor([0.01, 0.02, 0.015], dtype=F64),
    )
    return arm, theta, x, hyper


def gp_reference(theta, x, test, hyper, prior_mean=None):
    """Function-space GP posterior (N x N matrices), per output."""
    mus, sds, evid = [], [], []
    m_train = prior_mean(theta) if prior_mean else torch.zeros_like(x)
    m_test = prior_mean(test) if prior_mean else torch.zeros(test.shape[0], x.shape[1], dtype=F64)
    for o in range(x.shape[1]):
        k = kernel(theta, theta, hyper, o) + hyper.noise[o] ** 2 * torch.eye(theta.shape[0], dtype=F64)
        ks = kernel(test, theta, hyper, o)
        r = x[:, o] - m_train[:, o]
        mus.append(m_test[:, o] + ks @ torch.linalg.solve(k, r))
        var = kernel(test, test, hyper, o).diagonal() - (ks * torch.linalg.solve(k, ks.T).T).sum(1)
        sds.append(var.sqrt())
        evid.append(torch.distributions.MultivariateNormal(torch.zeros_like(r), k).log_prob(r))
    return torch.stack(mus, 1), torch.stack(sds, 1), torch.stack(evid)


@pytest.mark.parametrize("variant", ["bezier", "spline"])
def test_posterior_equals_function_space_gp(small, gen, variant):
    arm, theta, x, hyper = small
    test = sample_intra(40, 2, 3.0, generator=gen, dtype=F64)
    model = KBM(2, 3, variant=variant, dtype=F64).fit(theta, x, method="bayes", hyper=hyper)
    mu, sd, ev = gp_reference(theta, x, test, hyper)
    mean, std = model.predict(test, return_std=True, include_noise=False)
    torch.testing.assert_close(mean, mu, atol=1e-9, rtol=0)
    torch.testing.assert_close(std, sd, atol=1e-9, rtol=1e-7)
    torch.testing.assert_close(model.fit_info_.log_evidence, ev, atol=1e-7, rtol=1e-9)
    with_noise = model.predict_std(test)
    torch.testing.assert_close(with_noise, (sd**2 + hyper.noise**2).sqrt(), atol=1e-9, rtol=1e-7)


def test_prior_mean_from_nominal_model(small, gen):
    arm, theta, x, hyper = small
    nominal = KBM(2, 3, dtype=F64).init_from(thesis_arm(2, link=0.19, dtype=F64).position)
    test = sample_intra(40, 2, 3.0, generator=gen, dtype=F64)
    model = KBM(2, 3, dtype=F64).fit(theta, x, method="bayes", hyper=hyper, prior_mean=nominal)
    mu, sd, ev = gp_reference(theta, x, test, hyper, prior_mean=nominal.predict)
    torch.testing.assert_close(model.predict(test), mu, atol=1e-9, rtol=0)
    torch.testing.assert_close(model.predict_std(test, include_noise=False), sd, atol=1e-9, rtol=1e-7)
    torch.testing.assert_close(model.fit_info_.log_evidence, ev, atol=1e-7, rtol=1e-9)


def test_evidence_maximisation_improves_on_start_and_on_ridge(gen):
    from kbm_torch.solvers.bayes import initial_hyper, log_evidence

    arm = thesis_arm(3, dtype=F64)
    theta = sample_intra(200, 3, math.radians(45), generator=gen, dtype=F64)
    x = arm.position(joint_noise(theta, math.radians(2), generator=gen))
    model = KBM(3, 3, dtype=F64).fit(theta, x, method="bayes")
    info = model.fit_info_
    assert info.optimised and len(info.history) > 2
    stats = model.trig_statistics(model.fit_statistics(theta, x))
    start = log_evidence(stats, initial_hyper(stats, 3)).sum()
    assert info.log_evidence.sum() > start
    # ridge lambda * n on the trig coefficients == prior scale noise^2 / (lambda n), r_j = 1
    lam, noise = 1e-4, info.hyper.noise
    ridge_hyper = BayesHyper(torch.ones(3, dtype=F64), noise**2 / (lam * 200), noise)
    assert info.log_evidence.sum() >= log_evidence(stats, ridge_hyper).sum()
    ridge = KBM(3, 3, dtype=F64).fit(theta, x, ridge=lam)
    as_bayes = KBM(3, 3, dtype=F64).fit(theta, x, method="bayes", hyper=ridge_hyper)
    torch.testing.assert_close(as_bayes.control_points, ridge.control_points, atol=1e-9, rtol=0)


def test_rls_equals_batch_posterior(small):
    arm, theta, x, hyper = small
    batch = KBM(2, 3, dtype=F64).fit(theta, x, method="bayes", hyper=hyper)
    rls = KBM(2, 3, dtype=F64).set_prior(hyper)
    for i in range(0, 30, 7):  # several calls, samples in order
        rls.partial_fit(theta[i : i + 7], x[i : i + 7], method="rls")
    torch.testing.assert_close(rls.posterior_mean, batch.posterior_mean, atol=1e-10, rtol=0)
    torch.testing.assert_close(rls.posterior_cov, batch.posterior_cov, atol=1e-10, rtol=0)
    torch.testing.assert_close(rls.control_points, batch.control_points, atol=1e-10, rtol=0)
    # continuing a batch posterior with RLS == one batch fit on all samples
    more = (
        KBM(2, 3, dtype=F64)
        .fit(theta[:20], x[:20], method="bayes", hyper=hyper)
        .partial_fit(theta[20:], x[20:], method="rls")
    )
    torch.testing.assert_close(more.posterior_mean, batch.posterior_mean, atol=1e-10, rtol=0)


def test_rls_forgetting_equals_weighted_batch(small):
    arm, theta, x, hyper = small
    lam = 0.9
    rls = KBM(2, 3, dtype=F64).set_prior(hyper).partial_fit(theta, x, method="rls", forgetting=lam)
    # minimiser of sum_i lam^(n-1-i) (x_i - t_i w)^2 / noise^2 + w^T (s S)^-1 w: the data are
    # forgotten, the prior is not (stabilised forgetting, the anti-windup of solvers/rls.py)
    from kbm_torch import basis
    from kbm_torch.solvers.bayes import prior_shape

    rows = basis.tensor_product_rows(basis.trig_features(theta))
    n = theta.shape[0]
    weights = lam ** torch.arange(n - 1, -1, -1, dtype=F64)
    shape = prior_shape(hyper.ratio)
    for o in range(3):
        prec = (rows.T * weights) @ rows / hyper.noise[o] ** 2 + torch.diag(1 / (hyper.scale[o] * shape))
        mean = torch.linalg.solve(prec, (rows.T * weights) @ x[:, o] / hyper.noise[o] ** 2)
        torch.testing.assert_close(rls.posterior_mean[:, o], mean, atol=1e-9, rtol=0)
        torch.testing.assert_close(rls.posterior_cov[o], torch.linalg.inv(prec), atol=1e-9, rtol=1e-7)


def test_posterior_state_dict_roundtrip(small, tmp_path):
    arm, theta, x, hyper = small
    model = KBM(2, 3, dtype=F64).fit(theta, x, method="bayes", hyper=hyper)
    torch.save(model.state_dict(), tmp_path / "b.pt")
    other = KBM(2, 3, dtype=F64)
    other.load_state_dict(torch.load(tmp_path / "b.pt"))
    torch.testing.assert_close(other.predict_std(theta), model.predict_std(theta))
    # a plain fit drops the posterior; loading a plain checkpoint into a Bayesian model too
    plain = KBM(2, 3, dtype=F64).fit(theta, x)
    assert not plain.has_posterior
    other.load_state_dict(plain.state_dict())
    assert not other.has_posterior
    bad = model.state_dict()
    del bad["noise_std"]
    with pytest.raises(ValueError, match="part of a KBM posterior"):
        KBM(2, 3, dtype=F64).load_state_dict(bad)


def test_bayes_errors(small):
    arm, theta, x, hyper = small
    plain = KBM(2, 3, dtype=F64).fit(theta, x)
    with pytest.raises(RuntimeError, match="no posterior"):
        plain.predict(theta, return_std=True)
    with pytest.raises(RuntimeError, match="set_prior"):
        KBM(2, 3, dtype=F64).partial_fit(theta, x, method="rls")
    with pytest.raises(ValueError, match="ridge"):
        KBM(2, 3, dtype=F64).fit(theta, x, method="bayes", ridge=1e-3)
    with pytest.raises(ValueError, match="> 0"):
        bad = BayesHyper(hyper.ratio, hyper.scale, torch.tensor([0.01, -1.0, 0.01], dtype=F64))
        KBM(2, 3, dtype=F64).fit(theta, x, method="bayes", hyper=bad)
    with pytest.raises(ValueError, match="forgetting"):
        KBM(2, 3, dtype=F64).set_prior(hyper).partial_fit(theta, x, method="rls", forgetting=1.5)
    with pytest.raises(ValueError, match="apply to method='bayes'"):
        KBM(2, 3, dtype=F64).fit(theta, x, hyper=hyper)


def coverage(model, robot, test, sigma, gen):
    """Fraction of noisy held-out observations inside the 95% predictive interval."""
    mean, std = model.predict(test, return_std=True)
    obs = robot.position(joint_noise(test, sigma, generator=gen))
    return float(((obs - mean).abs() <= 1.96 * std).double().mean())


def test_calibration_6r_arm_inside_and_outside():
    g = torch.Generator().manual_seed(11)
    arm = thesis_arm(6, dtype=F64)
    delta, sigma = math.radians(45), math.radians(2)
    theta = sample_intra(2187, 6, delta, generator=g, dtype=F64)
    model = KBM(6, 3, dtype=F64).fit(theta, arm.position(joint_noise(theta, sigma, generator=g)), method="bayes")
    inside = coverage(model, arm, sample_intra(3000, 6, delta, generator=g, dtype=F64), sigma, g)
    outside = coverage(model, arm, sample_extra(3000, 6, delta, generator=g, dtype=F64), sigma, g)
    assert abs(inside - 0.95) < 0.03, inside
    assert abs(outside - 0.95) < 0.03, outside


def test_calibration_7dof_urdf_arm():
    from kbm_torch.robots import panda

    try:
        robot = panda(dtype=F64)
    except FileNotFoundError:
        pytest.skip("example-robot-data not installed")
    g = torch.Generator().manual_seed(12)
    sigma = math.radians(1)
    mid = robot.joint_limits.mean(1)
    half = 0.25 * (robot.joint_limits[:, 1] - robot.joint_limits[:, 0])  # central half of each range
    theta = sample_uniform(2 * 3**7, mid - half, mid + half, generator=g, dtype=F64)
    model = KBM(7, 3, dtype=F64).fit(theta, robot.position(joint_noise(theta, sigma, generator=g)), method="bayes")
    inside = coverage(model, robot, sample_uniform(2000, mid - half, mid + half, generator=g, dtype=F64), sigma, g)
    wide = sample_uniform(2000, robot.joint_limits[:, 0], robot.joint_limits[:, 1], generator=g, dtype=F64)
    outside_mask = ((wide - mid).abs() > half).any(1)
    outside = coverage(model, robot, wide[outside_mask], sigma, g)
    assert abs(inside - 0.95) < 0.03, inside
    assert abs(outside - 0.95) < 0.05, outside
