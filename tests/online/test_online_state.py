"""The learners and the model stay consistent: trainable models, in-place loads and fits, pending
RLS downdates seen by every reader, refused samples inside run_stream."""

import copy
import gc
import math

import pytest
import torch

from kbm_torch import KBM
from kbm_torch.data import sample_intra
from kbm_torch.exceptions import NotFittedError
from kbm_torch.online import OnlineNLMS, OnlineRLS, run_stream
from kbm_torch.robots import thesis_arm

F64 = torch.float64


@pytest.fixture(scope="module")
def data():
    arm = thesis_arm(3, dtype=F64)
    theta = sample_intra(160, 3, 1.0, generator=torch.Generator().manual_seed(2), dtype=F64)
    x = arm.position(theta) + 1e-3 * torch.randn(160, 3, dtype=F64, generator=torch.Generator().manual_seed(3))
    return arm, theta, x


@pytest.fixture(scope="module")
def posterior(data):
    arm, theta, x = data
    return KBM(3, 3, dtype=F64).fit(theta[:80], x[:80], method="bayes", route="weight")


def test_trainable_models_learn_online(data, posterior):
    arm, theta, x = data
    model = KBM(3, 3, dtype=F64).init_from(arm.position).trainable()
    ref = copy.deepcopy(model)
    learner = OnlineNLMS(model)
    for i in range(10):
        learner.step(theta[i], x[i])
        ref.partial_fit(theta[i], x[i])
    torch.testing.assert_close(model.control_points.detach(), ref.control_points.detach(), atol=1e-12, rtol=0)
    rls = copy.deepcopy(posterior).trainable()
    OnlineRLS(rls).step(theta[90], x[90])  # no "replaced" error for a parameter


def test_nlms_follows_in_place_loads_and_refits(data, posterior):
    arm, theta, x = data
    model = KBM(3, 3, dtype=F64).init_from(arm.position)
    learner = OnlineNLMS(model)
    learner.step(theta[0], x[0])
    model.load_state_dict(copy.deepcopy(posterior).state_dict())  # copies into the same tensors
    assert model.posterior_cov is not None
    ref = copy.deepcopy(model)
    learner.step(theta[1], x[1])
    ref.partial_fit(theta[1], x[1])
    torch.testing.assert_close(model.control_points, ref.control_points, atol=1e-12, rtol=0)
    assert model.posterior_cov is None and ref.posterior_cov is None  # the update leaves the posterior behind
    unfitted = KBM(3, 3, dtype=F64)
    model.load_state_dict(unfitted.state_dict())
    with pytest.raises(NotFittedError):
        model.predict(theta[:1])
    learner.step(theta[2], x[2])
    assert bool(model.fitted)  # fitted again after the step, as partial_fit
    model.predict(theta[:1])


def test_rls_refuses_a_posterior_changed_outside(data, posterior):
    arm, theta, x = data
    model = copy.deepcopy(posterior)
    checkpoint = copy.deepcopy(posterior).state_dict()
    learner = OnlineRLS(model)
    for i in range(5):
        learner.step(theta[80 + i], x[80 + i])
    model.load_state_dict(checkpoint)  # in place: the learner's pending downdates are stale
    with pytest.raises(RuntimeError, match="changed in place outside this learner"):
        learner.step(theta[90], x[90])
    torch.testing.assert_close(model.posterior_cov, checkpoint["posterior_cov"], atol=0, rtol=0)


@pytest.mark.parametrize("reader", ["predict_std", "state_dict", "partial_fit", "drop"])
def test_pending_downdates_reach_every_reader(data, posterior, reader):
    arm, theta, x = data
    model, ref = copy.deepcopy(posterior), copy.deepcopy(posterior)
    learner = OnlineRLS(model, pending=32)
    for i in range(7):
        learner.step(theta[80 + i], x[80 + i])
        ref.partial_fit(theta[80 + i], x[80 + i], method="rls")
    assert learner.n_pending == 7
    if reader == "predict_std":
        torch.testing.assert_close(model.predict_std(theta[:4]), ref.predict_std(theta[:4]), atol=1e-12, rtol=0)
    elif reader == "state_dict":
        torch.testing.assert_close(model.state_dict()["posterior_cov"], ref.posterior_cov, atol=1e-13, rtol=0)
    elif reader == "partial_fit":
        model.partial_fit(theta[100], x[100], method="rls")
        ref.partial_fit(theta[100], x[100], method="rls")
    else:
        del learner
        gc.collect()
    torch.testing.assert_close(model.posterior_cov, ref.posterior_cov, atol=1e-13, rtol=0)


def test_run_stream_refused_samples(data):
    arm, theta, x = data
    bad = x[:30].clone()
    bad[10, 1] = math.nan
    model = KBM(3, 3, dtype=F64)
    with pytest.raises(ValueError, match="finite"):
        run_stream(OnlineNLMS(model), theta[:30], bad)
    assert model.fit_info_.n_samples == 10  # synced before the error left run_stream
    report = run_stream(OnlineNLMS(KBM(3, 3, dtype=F64)), theta[:30], bad, on_invalid="skip")
    assert (report.updated, report.refused) == (30, 1) and report.error.shape == (29, 3)
    assert "1 refused" in str(report)
    with pytest.raises(ValueError, match="on_invalid"):
        run_stream(OnlineNLMS(KBM(3, 3, dtype=F64)), theta[:3], x[:3], on_invalid="ignore")


def test_float32_model_computes_in_float32(data):
    arm, theta, x = data
    model = KBM(3, 3, dtype=torch.float32).init_from(lambda t: arm.position(t.double()).float())
    err = OnlineNLMS(model).step(theta[0], x[0])  # float64 inputs
    assert err.dtype == torch.float32


def test_run_stream_records_the_composed_errors():
    from kbm_torch.decomposition import ComposedKBM
    from kbm_torch.online import OnlineComposed

    arm = thesis_arm(4, dtype=F64)
    model = ComposedKBM(4, (2, 2), dtype=F64).fit_independent(
        arm, 15, delta=math.radians(60), generator=torch.Generator().manual_seed(0)
    )
    theta = sample_intra(20, 4, math.radians(60), generator=torch.Generator().manual_seed(1), dtype=F64)
    report = run_stream(OnlineComposed(model), theta, arm.pose(theta), budget_s=1.0)
    assert report.error.shape == (20, 2)  # position and rotation error per sample
    torch.testing.assert_close(report.error[:, 0], model.fit_info_.position_error, atol=1e-12, rtol=0)
