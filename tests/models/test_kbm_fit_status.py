"""Every fit_info_ of a KBM carries a FitStatus (issue 14 item 3); iterative fits that stop at their
iteration limit say so with a ConvergenceWarning instead of silently."""

import warnings

import pytest
import torch

from kbm_torch import KBM
from kbm_torch.exceptions import ConvergenceWarning, FitStatus, UnderdeterminedWarning
from kbm_torch.robots import thesis_arm

F64 = torch.float64


@pytest.fixture(scope="module")
def data():
    g = torch.Generator().manual_seed(3)
    th = (torch.rand(120, 3, generator=g, dtype=F64) * 2 - 1) * 0.75
    return th, thesis_arm(3, dtype=F64).position(th)


def quiet_fit(model, *args, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a status of SOLVED / CONVERGED comes without any warning
        return model.fit(*args, **kwargs)


@pytest.mark.parametrize(
    "kw,method",
    [
        (dict(), "cholesky"),
        (dict(ridge=1e-6), "cholesky"),
        (dict(ridge=1e-6, ridge_space="bezier"), "cholesky"),
        (dict(method="pls", e_max=1e-3), "pls"),
        (dict(method="bayes", hyper=None), "bayes"),
    ],
)
def test_direct_fits_are_solved(data, kw, method):
    m = quiet_fit(KBM(3, 3, dtype=F64), *data, **kw)
    assert m.fit_info_.method == method
    expected = FitStatus.CONVERGED if method == "bayes" else FitStatus.SOLVED
    assert m.fit_info_.status is expected and m.fit_info_.status.ok


def test_bayes_with_given_hyper_is_solved(data):
    ref = KBM(3, 3, dtype=F64).fit(*data, method="bayes")
    m = quiet_fit(KBM(3, 3, dtype=F64), *data, method="bayes", hyper=ref.fit_info_.hyper)
    assert m.fit_info_.status is FitStatus.SOLVED and not m.fit_info_.optimised and m.fit_info_.n_iter == 0
    assert ref.fit_info_.n_iter > 0


def test_qr_statistics_are_solved(data):
    m = KBM(3, 3, dtype=F64)
    m.fit_from_statistics(m.fit_statistics(*data, solver="qr"))
    assert m.fit_info_.method == "qr" and m.fit_info_.status is FitStatus.SOLVED


def test_underdetermined_fit_is_rank_deficient(data):
    th, x = data
    with pytest.warns(UnderdeterminedWarning):
        m = KBM(3, 3, dtype=F64).fit(th[:10], x[:10])
    assert m.fit_info_.status is FitStatus.RANK_DEFICIENT and not m.fit_info_.status.ok
    m = KBM(3, 3, dtype=F64).set_feature_map(th)
    with pytest.warns(UnderdeterminedWarning):
        m.fit_from_statistics(m.fit_statistics(th[:10], x[:10]))
    assert m.fit_info_.method == "eigh" and m.fit_info_.status is FitStatus.RANK_DEFICIENT


def test_symmetry_fit_status_and_warning_at_max_iter(data):
    th, x = data
    m = quiet_fit(KBM(3, 3, dtype=F64), th, x, method="symmetry")
    assert m.fit_info_.status is FitStatus.CONVERGED and m.fit_info_.method == "symmetry"
    with pytest.warns(ConvergenceWarning, match="max_iter=2"):
        m = KBM(3, 3, dtype=F64).fit(th, x + 0.01 * torch.sin(7 * th), method="symmetry", max_iter=2)
    assert m.fit_info_.status is FitStatus.MAX_ITERATIONS and not m.fit_info_.converged
    assert bool(m.fitted)  # the last iterate is kept


def test_evidence_optimisation_warns_at_its_iteration_limit(data):
    from kbm_torch.solvers import optimise_evidence

    m = KBM(3, 3, dtype=F64).set_feature_map(data[0])
    trig = m.trig_statistics(m.fit_statistics(*data))
    with pytest.warns(ConvergenceWarning, match="iteration limit"):
        _, info = optimise_evidence(trig, 3, max_iter=1)
    assert info.status is FitStatus.MAX_ITERATIONS and info.n_iter == 1
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _, info = optimise_evidence(trig, 3)
    assert info.status is FitStatus.CONVERGED


def test_robust_fit_status(data):
    th, x = data
    bad = x.clone()
    bad[::10] += 1.0  # mislabelled frames
    m = quiet_fit(KBM(3, 3, dtype=F64), th, bad, loss="huber")
    assert m.fit_info_.status is FitStatus.CONVERGED
    with pytest.warns(ConvergenceWarning):
        m = KBM(3, 3, dtype=F64).fit(th, bad, loss="tukey", max_iter=1)
    assert m.fit_info_.status is FitStatus.MAX_ITERATIONS


@pytest.mark.parametrize("method", ["nlms", "rls"])
def test_partial_fit_is_incremental_and_keeps_the_batch_record(data, method):
    th, x = data
    m = KBM(3, 3, dtype=F64).fit(th[:60], x[:60], method="bayes")
    batch = m.fit_info_
    m.partial_fit(th[60:90], x[60:90], method=method)
    m.partial_fit(th[90:], x[90:], method=method)
    info = m.fit_info_
    assert info.status is FitStatus.INCREMENTAL and info.method == method and info.n_samples == 60
    assert info.previous is batch and info.hyper is batch.hyper  # the prior RLS updates
    m.fit(th, x)
    assert m.fit_info_.status is FitStatus.SOLVED


def test_partial_fit_of_a_new_model(data):
    m = KBM(3, 3, dtype=F64).partial_fit(*data, passes=2)
    assert m.fit_info_.status is FitStatus.INCREMENTAL and m.fit_info_.previous is None
    assert m.fit_info_.passes == 2
    with pytest.raises(AttributeError, match="no batch fit"):
        _ = m.fit_info_.rms_residual
    KBM(3, 3, dtype=F64).partial_fit(data[0][:0], data[1][:0])  # no samples: nothing to record


def test_half_angle_fit_info_has_a_status():
    from kbm_torch import HalfAngleKBM
    from kbm_torch.basis import half_angle_grid

    arm = thesis_arm(2, dtype=F64)
    theta = half_angle_grid(2, points=3).to(F64)
    m = HalfAngleKBM(2, dtype=F64).fit(theta, poses=arm.pose(theta))
    assert m.fit_info_.status is FitStatus.SOLVED


def test_every_record_has_method_and_status(data):
    th, x = data
    records = [
        KBM(3, 3, dtype=F64).fit(th, x, **kw).fit_info_
        for kw in (dict(), dict(method="pls"), dict(method="bayes"), dict(loss="huber"), dict(method="symmetry"))
    ]
    records.append(KBM(3, 3, dtype=F64).partial_fit(th, x).fit_info_)
    for info in records:
        assert isinstance(info.method, str) and isinstance(info.status, FitStatus), info


def test_warnings_point_at_the_caller(data):
    th, x = data
    m = KBM(3, 3, dtype=F64)
    stats, factor = m.fit_statistics(th[:10], x[:10]), m.fit_statistics(th[:10], x[:10], solver="qr")
    calls = [
        lambda: KBM(3, 3, dtype=F64).fit(th[:10], x[:10]),
        lambda: m.fit_from_statistics(stats),
        lambda: m.fit_from_statistics(factor),
        lambda: KBM(3, 3, dtype=F64).fit(th, x + 0.01 * torch.sin(7 * th), method="symmetry", max_iter=2),
        lambda: KBM(3, 3, dtype=F64).fit(th, x + 0.3 * (th[:, :1] > 0.5), loss="tukey", max_iter=1),
    ]
    for call in calls:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            call()
        assert caught and {w.filename for w in caught} == {__file__}, [(w.category, w.filename) for w in caught]
