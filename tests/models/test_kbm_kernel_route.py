"""The KBM's function-space route (issue 16 item 1): equal to the weight-space fits where both fit in
memory, automatic for fewer samples than parameters, any dof, Bayesian evidence and std in O(n^3)."""

from __future__ import annotations

import math
import warnings

import pytest
import torch

from kbm_torch import KBM
from kbm_torch.exceptions import UnderdeterminedWarning
from kbm_torch.robots import thesis_arm
from kbm_torch.solvers import BayesHyper, log_evidence
from kbm_torch.solvers.kernel_bayes import KernelHyper, harmonic_gram
from kbm_torch.solvers.kernel_bayes import log_evidence as kernel_log_evidence
from kbm_torch.solvers.product_kernel import product_gram, weights_from_duals

F64 = torch.float64


def _data(dof=4, n=50, noise=1e-3, seed=0, spread=2.0):
    gen = torch.Generator().manual_seed(seed)
    arm = thesis_arm(dof, dtype=F64)
    theta = (torch.rand(n, dof, generator=gen, dtype=F64) - 0.5) * spread
    x = arm.position(theta) + noise * torch.randn(n, 3, generator=gen, dtype=F64)
    test = (torch.rand(200, dof, generator=gen, dtype=F64) - 0.5) * 4
    return arm, theta, x, test


def _hyper(dof, out=3):
    return BayesHyper(
        torch.linspace(0.4, 1.3, dof, dtype=F64),
        torch.full((out,), 0.01, dtype=F64),
        torch.full((out,), 2e-3, dtype=F64),
    )


def test_product_gram_and_weights_match_materialised_rows():
    gen = torch.Generator().manual_seed(1)
    fa, fb = torch.randn(7, 4, 3, generator=gen, dtype=F64), torch.randn(5, 4, 3, generator=gen, dtype=F64)
    from kbm_torch.basis import tensor_product_rows

    ra, rb = tensor_product_rows(fa), tensor_product_rows(fb)
    torch.testing.assert_close(product_gram(fa, fb), ra @ rb.T, rtol=1e-13, atol=1e-13)
    torch.testing.assert_close(product_gram(fa), ra @ ra.T, rtol=1e-13, atol=1e-13)
    duals = torch.randn(7, 2, generator=gen, dtype=F64)
    torch.testing.assert_close(weights_from_duals(fa, duals, elements=81 * 2), ra.T @ duals, rtol=1e-13, atol=1e-13)


@pytest.mark.parametrize(("ridge", "space"), [(0.0, "trig"), (1e-4, "trig"), (1e-4, "bezier")])
def test_lstsq_and_ridge_equal_weight_space(ridge, space):
    _, theta, x, test = _data()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UnderdeterminedWarning)
        k = KBM(4, 3, dtype=F64).fit(theta, x, ridge=ridge, ridge_space=space, route="kernel")
        w = KBM(4, 3, dtype=F64)  # the P x P solve of the normal equations (pseudo-inverse without ridge)
        w.set_feature_map(theta).fit_from_statistics(w.fit_statistics(theta, x), ridge=ridge, ridge_space=space)
    assert (k.predict(test) - w.predict(test)).abs().max() < 1e-9
    assert (k.control_points - w.control_points).abs().max() < 1e-9 * w.control_points.abs().max()


def test_auto_route_is_kernel_below_p_and_warns_only_without_ridge():
    _, theta, x, _ = _data(n=40)
    with pytest.warns(UnderdeterminedWarning) as rec:
        KBM(4, 3, dtype=F64).fit(theta, x)
    assert rec[0].filename == __file__  # points at the caller
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        m = KBM(4, 3, dtype=F64).fit(theta, x, ridge=1e-6)  # the ridge makes it determined: no warning
    assert m.fit_info_.status.ok


def test_bayes_fixed_hyper_equals_weight_space():
    _, theta, x, test = _data()
    h = _hyper(4)
    k = KBM(4, 3, dtype=F64).fit(theta, x, method="bayes", hyper=h)  # n = 50 < 81: kernel route
    w = KBM(4, 3, dtype=F64).fit(theta, x, method="bayes", hyper=h, route="weight")
    assert k.fit_info_.route == "kernel" and w.fit_info_.route == "weight"
    assert (k.predict(test) - w.predict(test)).abs().max() < 1e-9
    torch.testing.assert_close(k.fit_info_.log_evidence, w.fit_info_.log_evidence, rtol=1e-9, atol=1e-7)
    torch.testing.assert_close(k.predict_std(test), w.predict_std(test), rtol=1e-8, atol=1e-10)
    torch.testing.assert_close(
        k.predict_std(test, include_noise=False), w.predict_std(test, include_noise=False), rtol=1e-7, atol=1e-10
    )
    mean, std = k.predict(test, return_std=True)
    torch.testing.assert_close(std, k.predict_std(test))


def test_bayes_evidence_optimum_equals_weight_space():
    _, theta, x, test = _data()
    k = KBM(4, 3, dtype=F64).fit(theta, x, method="bayes")
    w = KBM(4, 3, dtype=F64).fit(theta, x, method="bayes", route="weight")
    assert k.fit_info_.optimised and k.fit_info_.status.ok
    # the same objective from the same start: the same optimum to the optimiser's tolerance
    torch.testing.assert_close(k.fit_info_.log_evidence, w.fit_info_.log_evidence, rtol=1e-6, atol=1e-3)
    torch.testing.assert_close(k.fit_info_.hyper.ratio, w.fit_info_.hyper.ratio, rtol=1e-4, atol=1e-6)
    assert (k.predict(test) - w.predict(test)).abs().max() < 1e-7


def test_kernel_evidence_equals_weight_space_formula():
    _, theta, x, _ = _data(dof=3, n=30)
    h = _hyper(3)
    m = KBM(3, 3, dtype=F64)
    stats = m.trig_statistics(m.fit_statistics(theta, x))
    feats = m._joint_features(theta)
    parts = torch.einsum("ajk,bjk->jab", feats[..., 1:], feats[..., 1:])[:, None]
    mask = torch.ones(3, 1, dtype=torch.bool)
    kh = KernelHyper(h.ratio[:, None], h.scale, h.noise)
    torch.testing.assert_close(kernel_log_evidence(parts, mask, x, kh), log_evidence(stats, h), rtol=1e-10, atol=1e-8)
    # the product kernel is s prod_j (1 + r_j cos(theta_j - theta'_j))
    direct = (1 + h.ratio * torch.cos(theta[:, None] - theta[None])).prod(-1)
    torch.testing.assert_close(harmonic_gram(parts, kh.ratio, mask), direct, rtol=1e-12, atol=1e-12)


def test_ten_joints_bayes_without_pxp_memory():
    """3**10 = 59,049 parameters per output, 150 samples: the weight route would need a 27.9 GB matrix."""
    dof = 10
    gen = torch.Generator().manual_seed(3)
    arm = thesis_arm(dof, link=0.1, dtype=F64)
    theta = (torch.rand(150, dof, generator=gen, dtype=F64) - 0.5) * 1.5
    x = arm.position(theta) + 2e-4 * torch.randn(150, 3, generator=gen, dtype=F64)
    test = (torch.rand(100, dof, generator=gen, dtype=F64) - 0.5) * 1.5
    m = KBM(dof, 3, dtype=F64).fit(theta, x, method="bayes")
    assert m.fit_info_.route == "kernel" and m.fit_info_.status.ok
    err = (m.predict(test) - arm.position(test)).norm(dim=-1)
    spread = (arm.position(test) - arm.position(test).mean(0)).norm(dim=-1)
    assert err.mean() < 0.3 * spread.mean()  # learns much of the arm from 150 samples without a prior
    std = m.predict_std(test)
    assert std.shape == (100, 3) and bool((std > 0).all())
    # the control points reproduce the kernel-form posterior mean at the samples
    feats = m._joint_features(theta)
    r = m.kernel_ratio
    cross = (1 + r * torch.cos(theta[:, None] - theta[None])).prod(-1)
    resid = x - 0  # no prior
    c = m.kernel_scale[None, None] * cross[..., None]  # (n, n, out)
    alpha = torch.cholesky_solve(resid.T[:, :, None], m.kernel_chol)[..., 0].T
    mean = torch.einsum("abo,bo->ao", c, alpha)
    torch.testing.assert_close(m.predict(theta), mean, rtol=1e-8, atol=1e-9)
    assert feats.shape == (150, dof, 3)


def test_prior_from_robot_learns_residual_and_beats_nominal():
    arm, theta, x, test = _data(n=40)
    nominal = thesis_arm(4, link=0.21, dtype=F64)  # 5 % longer links
    m = KBM(4, 3, dtype=F64).fit(theta, x, method="bayes", prior_mean=nominal)
    w = KBM(4, 3, dtype=F64).fit(theta, x, method="bayes", prior_mean=nominal, route="weight")
    # the same optimum to the optimiser's tolerance (0.01 nats), the same posterior at the same hyperparameters
    assert abs(float(m.fit_info_.log_evidence.sum() - w.fit_info_.log_evidence.sum())) < 0.05
    fixed = KBM(4, 3, dtype=F64).fit(theta, x, method="bayes", prior_mean=nominal, hyper=w.fit_info_.hyper)
    assert (fixed.predict(test) - w.predict(test)).abs().max() < 1e-9
    err = (m.predict(test) - arm.position(test)).norm(dim=-1).mean()
    nominal_err = (nominal.position(test) - arm.position(test)).norm(dim=-1).mean()
    assert err < 0.5 * nominal_err
    # with no data the model is the prior: a callable, a KBM and the robot give the same prior
    kbm_prior = KBM(4, 3, dtype=F64).init_from(nominal.position)
    h = m.fit_info_.hyper
    for prior in (nominal, nominal.position, kbm_prior, lambda q: nominal.position(q)):
        p = KBM(4, 3, dtype=F64).fit(theta, x, method="bayes", prior_mean=prior, hyper=h)
        assert (p.predict(test) - m.predict(test)).abs().max() < 1e-9


def test_prior_with_lstsq_ridge_equal_routes():
    arm, theta, x, test = _data(n=40)
    nominal = thesis_arm(4, link=0.21, dtype=F64)
    k = KBM(4, 3, dtype=F64).fit(theta, x, ridge=1e-5, prior_mean=nominal)
    w = KBM(4, 3, dtype=F64).fit(theta, x, ridge=1e-5, prior_mean=nominal, route="weight")
    assert (k.predict(test) - w.predict(test)).abs().max() < 1e-9
    # enough samples: an exact fit of the residual reproduces the arm whatever the prior
    theta2 = (torch.rand(200, 4, generator=torch.Generator().manual_seed(5), dtype=F64) - 0.5) * 2
    e = KBM(4, 3, dtype=F64).fit(theta2, arm.position(theta2), prior_mean=nominal)
    assert (e.predict(test) - arm.position(test)).abs().max() < 1e-9


def test_prior_outside_the_space_warns():
    from kbm_torch.exceptions import PriorOutsideSpaceWarning

    _, theta, x, _ = _data(n=30)
    with pytest.warns(PriorOutsideSpaceWarning, match="KernelKBM"):
        KBM(4, 3, dtype=F64).fit(theta, x, method="bayes", prior_mean=lambda q: torch.cos(2 * q[:, :3]))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"route": "fast"}, "route must be one of"),
        ({"method": "pls", "route": "kernel"}, "route='kernel' applies to"),
        ({"loss": "huber", "prior_mean": torch.zeros(81, 3)}, "prior_mean applies to"),
        ({"method": "bayes", "prior_mean": torch.zeros(80, 3)}, "control points of shape"),
        ({"method": "bayes", "prior_mean": "nominal"}, "prior must be a Robot"),
        ({"method": "bayes", "prior_mean": lambda q: q}, "returned shape"),
        ({"method": "bayes", "prior_mean": thesis_arm(3, dtype=F64)}, "dof = 3"),
        ({"method": "bayes", "prior_mean": lambda q: q[:, :3] * float("nan")}, "NaN"),
    ],
)
def test_bad_options_and_priors_raise_and_keep_the_model(kwargs, match):
    _, theta, x, _ = _data(n=30)
    m = KBM(4, 3, dtype=F64).fit(theta, x, ridge=1e-3)
    before = m.control_points.clone()
    with pytest.raises((ValueError, TypeError), match=match):
        m.fit(theta, x, **kwargs)
    assert torch.equal(m.control_points, before)


def test_kernel_posterior_checkpoint_round_trip_and_rls_refusal(tmp_path):
    _, theta, x, test = _data(n=40)
    m = KBM(4, 3, dtype=F64).fit(theta, x, method="bayes")
    path = tmp_path / "kbm.pt"
    torch.save(m.state_dict(), path)
    fresh = KBM(4, 3, dtype=F64)
    fresh.load_state_dict(torch.load(path))
    torch.testing.assert_close(fresh.predict(test), m.predict(test))
    torch.testing.assert_close(fresh.predict_std(test), m.predict_std(test))
    with pytest.raises(RuntimeError, match="function"):
        fresh.partial_fit(theta[:2], x[:2], method="rls")
    state = m.state_dict()
    state.pop("kernel_chol")
    with pytest.raises(ValueError, match="corrupt checkpoint"):
        KBM(4, 3, dtype=F64).load_state_dict(state)
    # a weight-space Bayesian fit afterwards replaces the kernel posterior
    w = fresh.fit(theta, x, method="bayes", route="weight")
    assert w.kernel_chol is None and w.posterior_cov is not None


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_float32_and_float64(dtype):
    _, theta, x, test = _data(n=40)
    m = KBM(4, 3, dtype=dtype).fit(theta.to(dtype), x.to(dtype), method="bayes")
    ref = KBM(4, 3, dtype=F64).fit(theta.to(dtype).double(), x.to(dtype).double(), method="bayes")
    assert m.control_points.dtype == dtype
    tol = 1e-9 if dtype == F64 else 1e-4
    assert (m.predict(test.to(dtype)).double() - ref.predict(test)).abs().max() < tol
    for where in (test, theta):  # at the samples the epistemic variance cancels most
        std = m.predict_std(where.to(dtype), include_noise=False)
        assert std.dtype == dtype
        torch.testing.assert_close(std.double(), ref.predict_std(where, include_noise=False), rtol=1e-4, atol=1e-9)


def test_prismatic_joint_kernel_route_equals_weight_space():
    gen = torch.Generator().manual_seed(2)
    q = torch.rand(20, 2, generator=gen, dtype=F64) * 2 - 1
    x = torch.stack((q[:, 0].cos() * (1 + q[:, 1]), q[:, 0].sin() * (1 + q[:, 1]), q[:, 1] ** 2), 1)
    q[:, 1] = 0.4 + 0.3 * q[:, 1]  # on the stroke [0.1, 0.7]: the normalisation is not the identity
    kw = dict(joint_types=("revolute", "prismatic"), stroke=[0.1, 0.7], dtype=F64)
    h = _hyper(2)
    k = KBM(2, 3, **kw).fit(q, x, method="bayes", hyper=h, route="kernel")
    w = KBM(2, 3, **kw).fit(q, x, method="bayes", hyper=h, route="weight")
    assert (k.predict(q * 0.9) - w.predict(q * 0.9)).abs().max() < 1e-9
    torch.testing.assert_close(k.predict_std(q * 0.9), w.predict_std(q * 0.9), rtol=1e-7, atol=1e-10)


def test_angles_far_outside_give_finite_results():
    _, theta, x, _ = _data(n=40)
    m = KBM(4, 3, dtype=F64).fit(theta, x, method="bayes")
    far = torch.full((3, 4), 50 * math.pi, dtype=F64)
    assert bool(torch.isfinite(m.predict(far)).all()) and bool(torch.isfinite(m.predict_std(far)).all())


def test_prior_mean_may_be_the_model_itself():
    """The prior's control points are copied: a model refitted on itself equals one refitted on its copy."""
    import copy

    _, theta, x, test = _data(n=40)
    for kw in (dict(ridge=1e-6), dict(ridge=1e-6, route="weight"), dict(method="bayes")):
        same = KBM(4, 3, dtype=F64).fit(theta, x, ridge=1e-6)
        twin = copy.deepcopy(same)
        same.fit(theta, x, prior_mean=same, **kw)
        twin.fit(theta, x, prior_mean=copy.deepcopy(twin), **kw)
        assert (same.predict(test) - twin.predict(test)).abs().max() < 1e-12, kw


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(method="bayes", prior_mean=lambda q: q[:, :3] * float("nan")),
        dict(
            method="bayes",
            hyper=BayesHyper(torch.ones(4, dtype=F64), -torch.ones(3, dtype=F64), torch.ones(3, dtype=F64)),
        ),
        dict(
            method="bayes",
            route="weight",
            hyper=BayesHyper(torch.ones(4, dtype=F64), -torch.ones(3, dtype=F64), torch.ones(3, dtype=F64)),
        ),
    ],
)
def test_a_failed_fit_leaves_the_whole_model_as_it_was(kwargs):
    _, theta, x, test = _data(n=40)
    m = KBM(4, 3, dtype=F64).fit(theta, x, method="bayes")
    state = {k: v.clone() for k, v in m.state_dict().items() if isinstance(v, torch.Tensor)}
    info = m.fit_info_
    other = theta * 0.3  # another distribution: another feature map
    with pytest.raises((ValueError, TypeError)):
        m.fit(other, x, **kwargs)
    after = m.state_dict()
    assert set(after) == set(state) | {"_extra_state"}
    for k, v in state.items():
        assert torch.equal(after[k], v), k
    assert m.fit_info_ is info
    torch.testing.assert_close(
        m.predict_std(test), KBM(4, 3, dtype=F64).fit(theta, x, method="bayes").predict_std(test)
    )


def test_kernel_checkpoint_of_another_size_loads_into_a_fitted_model():
    _, theta, x, test = _data(n=40)
    small = KBM(4, 3, dtype=F64).fit(theta[:15], x[:15], method="bayes")
    big = KBM(4, 3, dtype=F64).fit(theta, x, method="bayes")
    big.load_state_dict(small.state_dict())
    torch.testing.assert_close(big.predict_std(test), small.predict_std(test))
    assert big.kernel_support.shape == (15, 4)
    bad = small.state_dict()
    bad["kernel_chol"] = bad["kernel_chol"].transpose(-1, -2).clone()  # upper triangular: not a factor
    with pytest.raises(ValueError, match="lower-triangular"):
        big.load_state_dict(bad)
    bad = small.state_dict()
    bad["kernel_scale"] = -bad["kernel_scale"]
    with pytest.raises(ValueError, match="kernel_scale"):
        big.load_state_dict(bad)
    torch.testing.assert_close(big.predict_std(test), small.predict_std(test))  # unchanged by the refusals
