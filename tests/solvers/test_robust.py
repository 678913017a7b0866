"""Robust fitting (issue 13): IRLS with Huber / Tukey on streamed statistics, clipped NLMS."""

import math
import warnings

import pytest
import torch

from kbm_torch.solvers import NormalEquations
from kbm_torch.solvers.robust import (
    ConvergenceWarning,
    RunningScale,
    check_robust_options,
    irls,
    mad_scale,
    robust_nlms_sequence,
    robust_weights,
)

F64 = torch.float64


def _data(gen, n=400, p=6, out=3, noise=0.01, outliers=0):
    f = torch.randn(n, p, generator=gen, dtype=F64)
    w = torch.randn(p, out, generator=gen, dtype=F64)
    clean = f @ w + noise * torch.randn(n, out, generator=gen, dtype=F64)
    x = clean.clone()
    idx = torch.randperm(n, generator=gen)[:outliers]
    x[idx] += 10.0
    return f, x, w, idx


def _one_shot(f, x):
    return lambda: [(f, x)]


def _chunked(f, x, size):
    return lambda: [(f[i : i + size], x[i : i + size]) for i in range(0, f.shape[0], size)]


def _ls(f, x):
    return NormalEquations(f.shape[1], x.shape[1]).update(f, x).solve()[0]


@pytest.mark.parametrize("loss", ["huber", "tukey"])
def test_irls_equals_ls_without_residuals_beyond_the_threshold(gen, loss):
    f, x, _, _ = _data(gen)
    w, info = irls(_one_shot(f, x), n_features=6, n_outputs=3, loss=loss, loss_scale=1e9)
    torch.testing.assert_close(w, _ls(f, x), rtol=1e-10, atol=1e-12)
    assert bool((info.weights > 1 - 1e-12).all())
    if loss == "huber":
        assert info.n_iter == 0 and info.converged and info.n_downweighted == 0


@pytest.mark.parametrize("loss", ["huber", "tukey"])
def test_irls_downweights_injected_outliers(gen, loss):
    f, x, w_true, idx = _data(gen, n=600, outliers=12)
    w_plain = _ls(f, x)
    w, info = irls(_one_shot(f, x), n_features=6, n_outputs=3, loss=loss)
    clean_rows = torch.ones(600, dtype=torch.bool)
    clean_rows[idx] = False
    w_clean = _ls(f[clean_rows], x[clean_rows])
    err_clean = float((w_clean - w_true).abs().max())
    assert float((w_plain - w_true).abs().max()) > 50 * err_clean  # the outliers do break plain LS
    assert float((w - w_true).abs().max()) < 2 * err_clean + 1e-3
    assert info.converged and info.n_iter >= 1
    assert float(info.weights[idx].max()) < 0.01  # mislabelled frames down to < 1 %
    assert float(info.weights[clean_rows].median()) > (0.9 if loss == "tukey" else 1 - 1e-15)  # inliers kept
    if loss == "tukey":
        assert float(info.weights[idx].max()) == 0.0


def test_weights_use_the_residual_norm():
    # Two samples with the same largest coordinate error: the one whose other coordinates are off too
    # gets the smaller weight; the weights are a function of ||r|| only.
    r = torch.tensor([[3.0, 0.0, 0.0], [3.0, 3.0, 3.0], [0.0, 0.0, 1.0]], dtype=F64)
    norms = r.norm(dim=1)
    w = robust_weights(norms, "huber", 1.0)
    torch.testing.assert_close(w, torch.tensor([1 / 3, 1 / math.sqrt(27), 1.0], dtype=F64))
    # In the fit: an outlier on one coordinate downweights the whole row (all outputs share a weight).
    gen = torch.Generator().manual_seed(0)
    f, x, _, _ = _data(gen, n=300)
    x[5, 0] += 10.0
    _, info = irls(_one_shot(f, x), n_features=6, n_outputs=3, loss="huber")
    assert info.weights.shape == (300,) and float(info.weights[5]) < 0.01
    t = torch.tensor([0.0, 3.0, 4.0], dtype=F64)
    assert float(robust_weights(t.norm().reshape(1), "tukey", 10.0)) == pytest.approx((1 - 0.25) ** 2)


def test_mad_scale_is_of_the_norms():
    norms = torch.tensor([1.0, 2.0, 3.0, 100.0, 2.0], dtype=F64)
    assert mad_scale(norms) == pytest.approx(1.4826 * 2.0)


@pytest.mark.parametrize("loss", ["huber", "tukey"])
def test_streamed_in_chunks_equals_one_shot(gen, loss):
    f, x, _, _ = _data(gen, n=500, outliers=7)
    w1, i1 = irls(_one_shot(f, x), n_features=6, n_outputs=3, loss=loss)
    w2, i2 = irls(_chunked(f, x, 37), n_features=6, n_outputs=3, loss=loss)
    torch.testing.assert_close(w1, w2, rtol=1e-9, atol=1e-11)
    torch.testing.assert_close(i1.weights, i2.weights, rtol=1e-9, atol=1e-11)
    assert i1.n_iter == i2.n_iter


def test_convergence_warning_at_the_iteration_limit(gen):
    f, x, _, _ = _data(gen, n=400, outliers=20)
    with pytest.warns(ConvergenceWarning, match="max_iter=1"):
        _, info = irls(_one_shot(f, x), n_features=6, n_outputs=3, loss="huber", max_iter=1, tol=1e-14)
    assert not info.converged and info.n_iter == 1
    assert issubclass(ConvergenceWarning, RuntimeWarning)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConvergenceWarning)
        irls(_one_shot(f, x), n_features=6, n_outputs=3, loss="huber")


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(loss="cauchy"), "loss must be one of"),
        (dict(loss="huber", loss_scale=float("nan")), "positive finite"),
        (dict(loss="huber", loss_scale=float("inf")), "positive finite"),
        (dict(loss="huber", loss_scale=-1.0), "positive finite"),
        (dict(loss="huber", loss_scale=0.0), "positive finite"),
        (dict(loss="huber", loss_scale="big"), "positive finite"),
        (dict(loss="squared", loss_scale=1.0), "applies to loss='huber' or 'tukey'"),
        (dict(loss="huber", max_iter=0), "max_iter"),
        (dict(loss="huber", tol=-1.0), "tol"),
    ],
)
def test_bad_options_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        check_robust_options(**kwargs)
    f = torch.eye(3, dtype=F64)
    with pytest.raises(ValueError, match=match):
        irls(_one_shot(f, f), n_features=3, n_outputs=3, **kwargs)


def test_running_scale_bad_options():
    with pytest.raises(ValueError, match="positive finite"):
        RunningScale("huber", -2.0)
    with pytest.raises(ValueError, match="loss must be one of"):
        RunningScale("l1")
    with pytest.raises(ValueError, match="rate"):
        RunningScale("huber", rate=0.0)


def test_running_scale_tracks_the_median_and_ignores_outlier_size():
    gen = torch.Generator().manual_seed(3)
    s = RunningScale("huber", rate=0.005)
    values = torch.rand(5000, generator=gen, dtype=F64) * 2.0  # median 1
    values[::100] = 1e6  # 1 % gross outliers
    for v in values.tolist():
        s.update(v)
    assert 0.8 < s.median < 1.25  # the estimate wanders by ~sqrt(rate) relative
    assert s.threshold == pytest.approx(1.345 * 1.4826 * s.median)
    fixed = RunningScale("huber", 0.5)
    fixed.update(1e9)
    assert fixed.threshold == pytest.approx(1.345 * 0.5)


def test_robust_nlms_step_bounded_by_the_clip(gen):
    p, out, lr = 20, 3, 0.7
    coeffs = torch.randn(p, out, generator=gen, dtype=F64)
    phi = torch.rand(1, p, generator=gen, dtype=F64)
    target = phi @ coeffs + torch.tensor([[10.0, -10.0, 10.0]], dtype=F64)
    scale = RunningScale("huber", 0.01)
    c = scale.threshold
    before = (phi @ coeffs).clone()
    robust_nlms_sequence(coeffs, phi, target, scale, lr)
    moved = float((phi @ coeffs - before).norm())
    assert moved == pytest.approx(lr * c, rel=1e-10)  # clipped: exactly lr * c along the error
    direction = (phi @ coeffs - before) / moved
    torch.testing.assert_close(direction, (target - before) / (target - before).norm())
    # a small error is not clipped: the plain NLMS step
    small = phi @ coeffs + 1e-4
    before = (phi @ coeffs).clone()
    robust_nlms_sequence(coeffs, phi, small, scale, 1.0)
    torch.testing.assert_close(phi @ coeffs, small)


def test_robust_nlms_recovers_from_outliers(gen):
    n, p = 3000, 8
    w_true = torch.randn(p, 3, generator=gen, dtype=F64)
    phis = torch.randn(n, p, generator=gen, dtype=F64)
    x = phis @ w_true + 1e-3 * torch.randn(n, 3, generator=gen, dtype=F64)
    x[::100, 0] += 10.0
    plain = torch.zeros(p, 3, dtype=F64)
    from kbm_torch.solvers import nlms_sequence

    nlms_sequence(plain, phis, x, 0.1)
    robust = torch.zeros(p, 3, dtype=F64)
    robust_nlms_sequence(robust, phis, x, RunningScale("huber"), 0.1)
    assert float((robust - w_true).abs().max()) < 0.002 and float((plain - w_true).abs().max()) > 0.02


# ---- through the model API: KBM.fit(loss=...) and KBM.partial_fit(loss=...)
def _arm_data(gen, n, dof=3, outliers=0.0):
    from kbm_torch.robots import thesis_arm

    arm = thesis_arm(dof, dtype=F64)
    theta = (2 * torch.rand(n, dof, generator=gen, dtype=F64) - 1) * math.radians(45)
    x = arm.position(theta) + 1e-3 * torch.randn(n, 3, generator=gen, dtype=F64)
    bad = torch.rand(n, generator=gen) < outliers
    x[bad, 0] += 10.0
    test = (2 * torch.rand(500, dof, generator=gen, dtype=F64) - 1) * math.radians(45)
    return theta, x, test, arm.position(test)


def test_kbm_fit_huber_and_tukey_resist_outliers(gen):
    from kbm_torch import KBM

    theta, x, test, truth = _arm_data(gen, 300, outliers=0.02)
    err = lambda m: float((m.predict(test) - truth).norm(dim=1).mean())  # noqa: E731
    clean = err(KBM(3, 3, dtype=F64).fit(theta[x[:, 0] < 5], x[x[:, 0] < 5]))
    plain = err(KBM(3, 3, dtype=F64).fit(theta, x))
    for loss in ("huber", "tukey"):
        m = KBM(3, 3, dtype=F64).fit(theta, x, loss=loss)
        assert err(m) < 2 * clean < plain / 10
        assert m.fit_info_.method == "irls" and m.fit_info_.weights.shape == (300,)
    huge = KBM(3, 3, dtype=F64).fit(theta, x, loss="huber", loss_scale=1e9)
    torch.testing.assert_close(
        huge.control_points, KBM(3, 3, dtype=F64).fit(theta, x).control_points, rtol=1e-7, atol=1e-8
    )


def test_kbm_fit_robust_chunked_equals_one_chunk(gen, monkeypatch):
    from kbm_torch import KBM
    from kbm_torch.models import kbm as kbm_module

    theta, x, _, _ = _arm_data(gen, 200, outliers=0.03)
    one = KBM(3, 3, dtype=F64).fit(theta, x, loss="huber")
    monkeypatch.setattr(kbm_module, "CHUNK_ELEMENTS", 27 * 17)  # 17 rows per chunk
    chunked = KBM(3, 3, dtype=F64).fit(theta, x, loss="huber")
    torch.testing.assert_close(one.control_points, chunked.control_points, rtol=1e-9, atol=1e-10)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(loss="l1"), "loss must be one of"),
        (dict(loss="huber", loss_scale=-1.0), "positive finite"),
        (dict(loss="huber", loss_scale=float("nan")), "positive finite"),
        (dict(loss="huber", ridge=1e-3), "applies to method='lstsq' without ridge"),
        (dict(loss="tukey", method="pls"), "applies to method='lstsq' without ridge"),
        (dict(loss="huber", max_iter=0), "max_iter"),
        (dict(max_iter=5), "symmetry"),
    ],
)
def test_kbm_fit_bad_robust_options(gen, kwargs, match):
    from kbm_torch import KBM

    theta, x, _, _ = _arm_data(gen, 60)
    with pytest.raises(ValueError, match=match):
        KBM(3, 3, dtype=F64).fit(theta, x, **kwargs)


def test_kbm_partial_fit_huber_nlms(gen):
    from kbm_torch import KBM

    theta, x, test, truth = _arm_data(gen, 4000, outliers=0.01)
    err = lambda m: float((m.predict(test) - truth).norm(dim=1).mean())  # noqa: E731
    plain = KBM(3, 3, dtype=F64).partial_fit(theta, x, lr=0.5)
    robust = KBM(3, 3, dtype=F64)
    for i in range(0, 4000, 1000):  # the running scale carries over between calls
        robust.partial_fit(theta[i : i + 1000], x[i : i + 1000], lr=0.5, loss="huber")
    assert robust.robust_scale_.count == 4000
    assert err(robust) < err(plain) / 5
    with pytest.raises(ValueError, match="method='nlms' only"):
        KBM(3, 3, dtype=F64).partial_fit(theta, x, method="rls", loss="huber")
    with pytest.raises(ValueError, match="positive finite"):
        KBM(3, 3, dtype=F64).partial_fit(theta, x, loss="huber", loss_scale=float("inf"))
