"""Issue 13 regression tests for the KBM itself: each case named after its number in the issue."""

import pytest
import torch

from kbm_torch import KBM
from kbm_torch.robots import thesis_arm

F64 = torch.float64


@pytest.fixture(scope="module")
def data():
    g = torch.Generator().manual_seed(0)
    th = (torch.rand(200, 3, generator=g, dtype=F64) * 2 - 1) * 0.75
    return th, thesis_arm(3, dtype=F64).position(th)


@pytest.fixture()
def fitted(data):
    th, x = data
    return KBM(3, 3, dtype=F64).fit(th, x)


@pytest.mark.parametrize(
    "corrupt",
    [
        lambda sd: sd["matrices"].mul_(7),
        lambda sd: sd["matrices"].fill_(float("nan")),
        lambda sd: sd["alpha"].mul_(0.5),
        lambda sd: sd["alpha"].fill_(float("inf")),
        lambda sd: sd["feature_map"].fill_(float("nan")),
        lambda sd: sd["joint_limits"].fill_(float("nan")),
    ],
    ids=["matrices_x7", "matrices_nan", "alpha_half", "alpha_inf", "feature_map_nan", "joint_limits_nan"],
)
def test_case04_corrupted_checkpoint_is_refused_and_the_model_kept(fitted, data, corrupt):
    th, _ = data
    sd = {k: v.clone() if isinstance(v, torch.Tensor) else v for k, v in fitted.state_dict().items()}
    corrupt(sd)
    target = KBM(3, 3, dtype=F64).fit(th, fitted.predict(th) * 2)
    before = target.predict(th)
    with pytest.raises(ValueError, match="corrupt checkpoint"):
        target.load_state_dict(sd)
    torch.testing.assert_close(target.predict(th), before, rtol=0, atol=0)  # nothing was half-loaded


def test_case04_state_dict_without_extra_state_is_refused_also_when_not_strict(data):
    th, x = data
    sd = KBM(3, 3, dtype=F64).fit(th, x).state_dict()
    del sd["_extra_state"]
    spline = KBM(3, 3, variant="spline", dtype=F64)
    with pytest.raises(ValueError, match="_extra_state"):
        spline.load_state_dict(sd, strict=False)
    assert not bool(spline.fitted)


def test_case04_spline_alpha_is_fixed(data):
    th, x = data
    m = KBM(3, 3, variant="spline", dtype=F64).fit(th, x)
    sd = m.state_dict()
    sd["alpha"] = sd["alpha"] * 0.9
    with pytest.raises(ValueError, match="spline"):
        KBM(3, 3, variant="spline", dtype=F64).load_state_dict(sd)


def test_case04_intact_checkpoints_round_trip(fitted, data):
    th, _ = data
    for dtype in (F64, torch.float32):
        m = fitted.to(dtype)
        back = KBM(3, 3, dtype=dtype)
        back.load_state_dict(m.state_dict())
        torch.testing.assert_close(back.predict(th.to(dtype)), m.predict(th.to(dtype)), rtol=0, atol=0)
        fitted.to(F64)


def _race(*jobs):
    import threading

    barrier = threading.Barrier(len(jobs))
    errors = []

    def run(job):
        try:
            barrier.wait()
            job()
        except Exception as err:  # noqa: BLE001 - reported below
            errors.append(err)

    threads = [threading.Thread(target=run, args=(j,)) for j in jobs]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors


def test_case03_concurrent_fits_leave_one_complete_fit(data):
    """Two threads fitting one model on different data: the result is one of the two fits, whole."""
    th, x = data
    arm2 = thesis_arm(3, link=0.3, dtype=F64)
    th2 = th.flip(0) * 0.9
    x2 = arm2.position(th2)
    ref_a = KBM(3, 3, dtype=F64).fit(th, x).control_points
    ref_b = KBM(3, 3, dtype=F64).fit(th2, x2).control_points
    for _ in range(12):
        m = KBM(3, 3, dtype=F64)
        _race(lambda: m.fit(th, x), lambda: m.fit(th2, x2))
        cp = m.control_points
        assert torch.equal(cp, ref_a) or torch.equal(cp, ref_b)


def test_case03_concurrent_rls_keeps_a_symmetric_posterior(data):
    th, x = data
    base = KBM(3, 3, dtype=F64).fit(th[:50], x[:50], method="bayes")
    seq = KBM(3, 3, dtype=F64)
    seq.load_state_dict(base.state_dict())
    seq.partial_fit(th[50:125], x[50:125], method="rls").partial_fit(th[125:], x[125:], method="rls")
    for _ in range(4):
        m = KBM(3, 3, dtype=F64)
        m.load_state_dict(base.state_dict())
        _race(
            lambda: m.partial_fit(th[50:125], x[50:125], method="rls"),
            lambda: m.partial_fit(th[125:], x[125:], method="rls"),
        )
        cov = m.posterior_cov
        assert torch.equal(cov, cov.transpose(-1, -2))
        torch.testing.assert_close(m.predict(th), seq.predict(th), rtol=0, atol=1e-9)


def test_case03_predict_during_fit_sees_the_old_or_the_new_model(data):
    th, x = data
    m = KBM(3, 3, dtype=F64).fit(th, x)
    old = m.predict(th)
    new = KBM(3, 3, dtype=F64).fit(th, 2 * x).predict(th)
    seen = []
    _race(lambda: m.fit(th, 2 * x), lambda: [seen.append(m.predict(th)) for _ in range(20)])
    for p in seen:
        assert torch.equal(p, old) or torch.allclose(p, new, rtol=0, atol=1e-12)


def test_case03_models_still_pickle_and_deepcopy(data):
    import copy
    import pickle

    th, x = data
    m = KBM(3, 3, dtype=F64).fit(th, x)
    for clone in (copy.deepcopy(m), pickle.loads(pickle.dumps(m))):
        torch.testing.assert_close(clone.predict(th), m.predict(th), rtol=0, atol=0)
        clone.fit(th, 2 * x)  # its own lock
    torch.testing.assert_close(m.predict(th), m.predict(th))


def test_case08_float16_overflow_raises_and_keeps_the_control_points(data):
    th, x = data
    m = KBM(3, 3, dtype=torch.float16)
    with pytest.raises(ValueError, match="float16"):
        m.fit(th.half(), (x * 6e4).half())
    assert bool((m.control_points == 0).all()) and not bool(m.fitted)


def test_case09_and_unclear_errors_of_the_constructor_and_fit(data):
    th, x = data
    with pytest.raises(ValueError, match="dof must be a positive int"):
        KBM(True)
    with pytest.raises(ValueError, match="out_features"):
        KBM(3, out_features=True)
    with pytest.raises(ValueError, match="no samples"):
        KBM(3, 3, dtype=F64).fit(th[:0], x[:0])
    with pytest.raises(TypeError, match="ridge must be a real number"):
        KBM(3, 3, dtype=F64).fit(th, x, ridge="0.1")


@pytest.mark.parametrize("method", ["lstsq", "pls", "bayes"])
def test_case11_extreme_target_scales_raise_beyond_the_float64_statistics(data, method):
    th, x = data
    with pytest.raises(ValueError, match="rescale the targets"):
        KBM(3, 3, dtype=F64).fit(th, x * 1e150, method=method)


@pytest.mark.parametrize("scale", [1e-150, 1e-9, 1e9, 1e90])
def test_case11_bayes_fit_is_scale_equivariant(data, scale):
    """The evidence optimisation used absolute tolerances and a noise floor: nanometre or 1e90 targets
    gave a 0.6 relative error. It now works in units of each output's RMS."""
    th, x = data
    ref = KBM(3, 3, dtype=F64).fit(th, x, method="bayes")
    m = KBM(3, 3, dtype=F64).fit(th, x * scale, method="bayes")
    mean, std = m.predict(th[:20], return_std=True)
    ref_mean, ref_std = ref.predict(th[:20], return_std=True)
    torch.testing.assert_close(mean / scale, ref_mean, rtol=0, atol=1e-8)
    torch.testing.assert_close(std / scale, ref_std, rtol=1e-3, atol=0)


@pytest.mark.parametrize(
    "kw",
    [
        dict(method="pls", e_max=float("nan")),
        dict(ridge=float("nan")),
        dict(ridge=float("inf")),
        dict(method="symmetry", tol=float("nan")),
        dict(method="symmetry", symmetry_weight=float("inf")),
    ],
)
def test_case12_non_finite_fit_options_are_refused(data, kw):
    th, x = data
    with pytest.raises(ValueError, match="finite"):
        KBM(3, 3, dtype=F64).fit(th, x, **kw)


@pytest.mark.parametrize("kw", [dict(lr=float("nan")), dict(lr="1"), dict(method="rls", forgetting=float("nan"))])
def test_case12_non_finite_incremental_options_are_refused(data, kw):
    th, x = data
    m = KBM(3, 3, dtype=F64).fit(th[:60], x[:60], method="bayes")
    with pytest.raises((ValueError, TypeError)):
        m.partial_fit(th, x, **kw)


def test_case12_dbm_options_and_case11_dbm_target_scale():
    from kbm_torch import DBM, LagrangianDBM

    g = torch.Generator().manual_seed(0)
    q, qd, qdd, tau = (torch.rand(300, 2, generator=g, dtype=F64) for _ in range(4))
    with pytest.raises(ValueError, match="e_max must be a finite"):
        DBM(2, dtype=F64).fit(q, qd, qdd, tau, method="pls", e_max=float("nan"))
    for model in (DBM(2, dtype=F64), LagrangianDBM(2, dtype=F64)):
        with pytest.raises(ValueError, match="rescale the targets"):
            model.fit(q, qd, qdd, tau * 1e150)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32])
@pytest.mark.parametrize("variant", ["bezier", "spline"])
def test_case04_low_precision_models_reload_their_own_state_dict(dtype, variant):
    m = (
        KBM(2, 3, variant=variant, alpha=1.5, dtype=dtype)
        if variant == "bezier"
        else KBM(2, 3, variant=variant, dtype=dtype)
    )
    back = (
        KBM(2, 3, variant=variant, alpha=1.5, dtype=dtype)
        if variant == "bezier"
        else KBM(2, 3, variant=variant, dtype=dtype)
    )
    back.load_state_dict(m.state_dict())
    sd = m.state_dict()
    sd["matrices"] = sd["matrices"] * 7
    with pytest.raises(ValueError, match="corrupt checkpoint"):
        back.load_state_dict(sd)


def test_case04_a_refused_posterior_leaves_the_model_as_it_was(data):
    th, x = data
    bayes = KBM(3, 3, dtype=F64).fit(th, x, method="bayes")
    sd = bayes.state_dict()
    sd["noise_std"] = torch.ones(4, dtype=F64)
    fresh = KBM(3, 3, dtype=F64).fit(th, x)
    before = fresh.predict(th)
    with pytest.raises(ValueError, match="noise_std"):
        fresh.load_state_dict(sd)
    assert not fresh.has_posterior
    torch.testing.assert_close(fresh.predict(th), before, rtol=0, atol=0)
    sd = bayes.state_dict()
    sd["feature_map"] = torch.ones(2, 3, 3, dtype=F64)
    with pytest.raises(ValueError, match="feature_map"):
        fresh.load_state_dict(sd)
    torch.testing.assert_close(fresh.predict(th), before, rtol=0, atol=0)


def test_case01_rls_prior_stays_put_across_calls(data):
    """set_prior used to store the prior mean and the posterior mean as one tensor, so each RLS update
    moved the prior too: with forgetting, per-sample calls then missed the closed form."""
    from kbm_torch.solvers import BayesHyper

    th, x = data
    hyper = BayesHyper(torch.ones(3, dtype=F64), torch.full((3,), 0.01, dtype=F64), torch.full((3,), 1e-3, dtype=F64))
    one = KBM(3, 3, dtype=F64).set_prior(hyper)
    assert one.prior_mean.data_ptr() != one.posterior_mean.data_ptr()
    for i in range(40):
        one.partial_fit(th[i], x[i], method="rls", forgetting=0.95)
    assert float(one.prior_mean.abs().max()) == 0.0
    block = KBM(3, 3, dtype=F64).set_prior(hyper).partial_fit(th[:40], x[:40], method="rls", forgetting=0.95)
    torch.testing.assert_close(one.predict(th), block.predict(th), rtol=0, atol=1e-9)
