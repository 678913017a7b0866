"""The lean online learners equal the batch-of-one updates they replace, and refuse bad samples."""

import copy
import math

import pytest
import torch

from kbm_torch import KBM
from kbm_torch.data import sample_intra
from kbm_torch.decomposition import ComposedKBM, ConcurrentFitInfo
from kbm_torch.exceptions import FitStatus
from kbm_torch.online import OnlineComposed, OnlineNLMS, OnlineRLS
from kbm_torch.robots import thesis_arm
from kbm_torch.solvers import BayesHyper, IncrementalInfo

F64 = torch.float64


def stream(dof, n, seed, dtype=F64, delta=1.0):
    arm = thesis_arm(dof, dtype=dtype)
    theta = sample_intra(n, dof, delta, generator=torch.Generator().manual_seed(seed), dtype=dtype)
    return arm, theta


@pytest.mark.parametrize("backend", ["numpy", "torch"])
@pytest.mark.parametrize("dof", [1, 2, 5, 7])
def test_nlms_equals_partial_fit(dof, backend):
    arm, theta = stream(dof, 40, dof)
    x = arm.position(theta)
    start = KBM(dof, 3, dtype=F64).init_from(lambda t: 0.9 * arm.position(t))
    lean, ref = copy.deepcopy(start), copy.deepcopy(start)
    learner = OnlineNLMS(lean, lr=0.7, backend=backend)
    for i in range(40):
        err = learner.step(theta[i], x[i])
        expected = x[i] - ref.predict(theta[i])
        torch.testing.assert_close(err, expected, atol=1e-12, rtol=0)
        ref.partial_fit(theta[i], x[i], lr=0.7)
    torch.testing.assert_close(lean.control_points, ref.control_points, atol=1e-12, rtol=0)
    assert learner.n_samples == 40


def test_nlms_float32_prismatic_and_pose_outputs():
    types = ["revolute", "prismatic", "revolute"]
    model = KBM(3, 12, joint_types=types, stroke=[(0, 0), (0.0, 0.5), (0, 0)], dtype=torch.float32)
    ref = copy.deepcopy(model)
    gen = torch.Generator().manual_seed(3)
    theta = torch.rand(30, 3, generator=gen) * torch.tensor([2.0, 0.5, 2.0]) - torch.tensor([1.0, 0.0, 1.0])
    x = torch.randn(30, 12, generator=gen)
    learner = OnlineNLMS(model)
    for i in range(30):
        learner.step(theta[i], x[i])
        ref.partial_fit(theta[i], x[i])
    torch.testing.assert_close(model.control_points, ref.control_points, atol=2e-4, rtol=1e-4)
    assert model.control_points.dtype == torch.float32
    # right after an lr=1 step the sample is reproduced
    torch.testing.assert_close(model.predict(theta[-1]), x[-1], atol=1e-4, rtol=1e-4)


def test_nlms_refuses_bad_samples_and_changes_nothing():
    arm, theta = stream(3, 5, 0)
    model = KBM(3, 3, dtype=F64).init_from(arm.position)
    learner = OnlineNLMS(model)
    before = model.control_points.clone()
    bad = theta[0].clone()
    bad[1] = math.nan
    with pytest.raises(ValueError, match="finite joint angles"):
        learner.step(bad, arm.position(theta[0]))
    with pytest.raises(ValueError, match="x \\["):
        learner.step(theta[0], torch.tensor([0.0, math.inf, 0.0], dtype=F64))
    with pytest.raises(ValueError, match="theta of shape \\(3,\\)"):
        learner.step(theta[:2], arm.position(theta[:2]))
    assert torch.equal(model.control_points, before)
    assert learner.n_samples == 0
    with pytest.raises(ValueError, match="NLMS step size"):
        OnlineNLMS(model, lr=2.5)
    with pytest.raises(TypeError, match="learns a KBM"):
        OnlineNLMS(torch.nn.Linear(2, 3))
    with pytest.raises(ValueError, match="backend='numpy' needs"):
        OnlineNLMS(KBM(2, 3, dtype=torch.float16), backend="numpy")


def test_nlms_detects_a_replaced_model_and_records_its_updates():
    arm, theta = stream(3, 60, 1)
    x = arm.position(theta)
    model = KBM(3, 3, dtype=F64).fit(theta, x)
    learner = OnlineNLMS(model)
    assert isinstance(model.fit_info_, IncrementalInfo) and model.fit_info_.status is FitStatus.INCREMENTAL
    for i in range(5):
        learner.step(theta[i], x[i] + 0.01)
    learner.sync()
    assert model.fit_info_.n_samples == 5 and model.fit_info_.method == "nlms"
    assert model.fit_info_.previous is not None  # the batch record is kept
    model.to(torch.float32)  # replaces the buffers
    with pytest.raises(RuntimeError, match="build a new OnlineNLMS"):
        learner.step(theta[0], x[0])


def test_nlms_unfitted_model_becomes_fitted():
    model = KBM(2, 3, dtype=F64)
    learner = OnlineNLMS(model)
    learner.step(torch.tensor([0.1, 0.2], dtype=F64), torch.tensor([1.0, 0.0, 0.0], dtype=F64))
    assert bool(model.fitted)
    torch.testing.assert_close(model.predict(torch.tensor([0.1, 0.2], dtype=F64)), torch.tensor([1.0, 0, 0], dtype=F64))


# ----------------------------------------------------------------------------- RLS
@pytest.fixture(scope="module")
def posterior3():
    arm, theta = stream(3, 200, 5)
    x = arm.position(theta) + 1e-3 * torch.randn(200, 3, dtype=F64, generator=torch.Generator().manual_seed(1))
    model = KBM(3, 3, dtype=F64).fit(theta[:100], x[:100], method="bayes", route="weight")
    return model, theta[100:], x[100:]


@pytest.mark.parametrize("pending", [1, 7, 32])
def test_rls_equals_partial_fit_rls(posterior3, pending):
    start, theta, x = posterior3
    lean, ref = copy.deepcopy(start), copy.deepcopy(start)
    learner = OnlineRLS(lean, pending=pending)
    for i in range(60):
        err = learner.step(theta[i], x[i])
        torch.testing.assert_close(err, x[i] - ref.predict(theta[i]), atol=1e-12, rtol=0)
        ref.partial_fit(theta[i], x[i], method="rls")
        # mean and control points are exact after every step; the covariance after flush
        torch.testing.assert_close(lean.posterior_mean, ref.posterior_mean, atol=1e-12, rtol=0)
        torch.testing.assert_close(lean.control_points, ref.control_points, atol=1e-11, rtol=0)
    learner.sync()
    torch.testing.assert_close(lean.posterior_cov, ref.posterior_cov, atol=1e-13, rtol=0)
    torch.testing.assert_close(lean.predict_std(theta[:5]), ref.predict_std(theta[:5]), atol=1e-12, rtol=0)
    assert lean.fit_info_.method == "rls" and lean.fit_info_.n_samples == 60


def test_rls_needs_a_weight_space_posterior_and_finite_samples(posterior3):
    with pytest.raises(RuntimeError, match="fit\\(method='bayes'\\) or set_prior"):
        OnlineRLS(KBM(2, 3, dtype=F64))
    start, theta, x = posterior3
    model = copy.deepcopy(start)
    learner = OnlineRLS(model)
    learner.step(theta[0], x[0])
    mean = model.posterior_mean.clone()
    with pytest.raises(ValueError, match="finite joint angles"):
        learner.step(theta[1], torch.tensor([math.nan, 0, 0], dtype=F64))
    assert torch.equal(model.posterior_mean, mean)
    ref = copy.deepcopy(start).partial_fit(theta[0], x[0], method="rls")
    learner.flush()
    torch.testing.assert_close(model.posterior_cov, ref.posterior_cov, atol=1e-13, rtol=0)


def test_rls_from_a_prior_equals_the_batch_posterior():
    arm, theta = stream(2, 30, 7)
    x = arm.position(theta)
    hyper = BayesHyper(torch.ones(2, dtype=F64), torch.full((3,), 0.1, dtype=F64), torch.full((3,), 1e-2, dtype=F64))
    batch = KBM(2, 3, dtype=F64).fit(theta, x, method="bayes", hyper=hyper)
    model = KBM(2, 3, dtype=F64).set_prior(hyper)
    learner = OnlineRLS(model)
    for i in range(30):
        learner.step(theta[i], x[i])
    learner.flush()
    torch.testing.assert_close(model.posterior_mean, batch.posterior_mean, atol=1e-10, rtol=0)
    torch.testing.assert_close(model.posterior_cov, batch.posterior_cov, atol=1e-10, rtol=0)


# ----------------------------------------------------------------------------- composed
@pytest.fixture(scope="module")
def composed4():
    arm = thesis_arm(4, dtype=F64)
    model = ComposedKBM(4, (2, 2), dtype=F64).fit_independent(
        arm, 9, delta=math.radians(60), generator=torch.Generator().manual_seed(0)
    )
    theta = sample_intra(50, 4, math.radians(80), generator=torch.Generator().manual_seed(4), dtype=F64)
    return model, theta, arm.pose(theta)


@pytest.mark.parametrize("ratio, parts", [("auto", None), (0.3, None), (None, [-1]), ("auto", [0])])
def test_composed_equals_partial_fit_chunk_one(composed4, ratio, parts):
    start, theta, poses = composed4
    start = copy.deepcopy(start)
    with torch.no_grad():  # perturb so that learning has something to do
        start.parts[0].control_points.mul_(1.01)
        start.parts[1].control_points.add_(0.002)
    lean, ref = copy.deepcopy(start), copy.deepcopy(start)
    learner = OnlineComposed(lean, lr=0.8, ratio=ratio, parts=parts)
    errors = [learner.step(theta[i], poses[i]) for i in range(theta.shape[0])]
    ref.partial_fit(theta, poses, lr=0.8, ratio=ratio, parts=parts, chunk=1)
    for a, b in zip(lean.parts, ref.parts):
        torch.testing.assert_close(a.control_points, b.control_points, atol=1e-11, rtol=0)
    learner.sync()
    info = lean.fit_info_
    assert isinstance(info, ConcurrentFitInfo) and info.n_samples == theta.shape[0]
    torch.testing.assert_close(info.position_error, ref.fit_info_.position_error, atol=1e-12, rtol=0)
    torch.testing.assert_close(info.rotation_error, ref.fit_info_.rotation_error, atol=1e-9, rtol=0)
    assert errors[0][0] == pytest.approx(float(ref.fit_info_.position_error[0]), abs=1e-12)


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")  # NumPy on the inf angle
def test_composed_refuses_bad_samples_and_other_parts(composed4):
    start, theta, poses = composed4
    model = copy.deepcopy(start)
    learner = OnlineComposed(model)
    before = [p.control_points.clone() for p in model.parts]
    bad = poses[0].clone()
    bad[0, 3] = math.nan
    with pytest.raises(ValueError, match="finite"):
        learner.step(theta[0], bad)
    bad_theta = theta[0].clone()
    bad_theta[2] = math.inf
    with pytest.raises(ValueError, match="finite"):
        learner.step(bad_theta, poses[0])
    with pytest.raises(ValueError, match="a pose \\(4, 4\\)"):
        learner.step(theta[0], poses[0, :3])
    assert all(torch.equal(p.control_points, b) for p, b in zip(model.parts, before))
    with pytest.raises(ValueError, match="lr in \\(0, 2\\)"):
        OnlineComposed(model, lr=0)
    with pytest.raises(TypeError, match="parts are KBMs"):
        OnlineComposed(torch.nn.Linear(2, 2))


def test_composed_follows_a_gauge_that_changes_between_samples(composed4):
    start, theta, poses = composed4
    start = copy.deepcopy(start)
    with torch.no_grad():
        start.parts[0].control_points.mul_(1.02)
    start.normalise()  # a non-identity gauge
    assert not torch.equal(start.gauge_left[1], torch.eye(4, dtype=F64))
    lean, ref = copy.deepcopy(start), copy.deepcopy(start)
    learner = OnlineComposed(lean, lr=0.8)
    for i in range(20):
        learner.step(theta[i], poses[i])
    ref.partial_fit(theta[:20], poses[:20], lr=0.8, chunk=1)
    c = torch.eye(4, dtype=F64)  # a new base frame: n_0 -> C n_0 (a gauge pair n_0 C, C^-1 n_1 would cancel)
    c[:3, :3] = torch.linalg.matrix_exp(torch.tensor([[0, -0.3, 0.1], [0.3, 0, -0.2], [-0.1, 0.2, 0]], dtype=F64))
    c[:3, 3] = torch.tensor([0.05, -0.02, 0.1], dtype=F64)
    for m in (lean, ref):  # in place, as normalise() writes the gauges
        m.gauge_left[0] = c @ m.gauge_left[0]
    for i in range(20, 40):
        learner.step(theta[i], poses[i])
    ref.partial_fit(theta[20:40], poses[20:40], lr=0.8, chunk=1)
    for a, b in zip(lean.parts, ref.parts):
        torch.testing.assert_close(a.control_points, b.control_points, atol=1e-11, rtol=0)
    torch.testing.assert_close(lean.gauge_left, ref.gauge_left, atol=1e-12, rtol=0)


def test_composed_polar_factor_equals_the_svd_projection():
    from kbm_torch.online.composed import _bjorck, _polar
    from kbm_torch.transforms import project_to_so3

    gen = torch.Generator().manual_seed(5)
    used = 0
    for _ in range(100):
        q, _ = torch.linalg.qr(torch.randn(3, 3, generator=gen, dtype=F64))
        rot = q * torch.sign(torch.linalg.det(q))
        for eps in (0.5, 0.1, 1e-3, 1e-8, 0.0):
            m = rot + eps * torch.randn(3, 3, generator=gen, dtype=F64)
            used += _bjorck(m.flatten().tolist()) is not None and bool(torch.linalg.det(m) > 0)
            torch.testing.assert_close(torch.from_numpy(_polar(m.numpy())), project_to_so3(m), atol=1e-13, rtol=0)
        refl = torch.randn(3, 3, generator=gen, dtype=F64)
        refl = refl if torch.linalg.det(refl) < 0 else -refl  # det < 0: the SVD route
        torch.testing.assert_close(torch.from_numpy(_polar(refl.numpy())), project_to_so3(refl), atol=1e-12, rtol=0)
    assert used > 300  # the iteration, not the SVD, took most of the near-rotations
