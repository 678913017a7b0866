"""KernelKBM (issue 16 items 2-3): a prior of any kind plus a function-space residual of per-joint
harmonic order; gravity compliance J(q) C tau_g(q) is exact with order 2 and not with order 1."""

from __future__ import annotations

import pytest
import torch

from kbm_torch import KBM
from kbm_torch.exceptions import NotFittedError
from kbm_torch.models import KernelKBM
from kbm_torch.robots import thesis_arm
from kbm_torch.solvers.kernel_bayes import KernelHyper

F64 = torch.float64


def _compliance(arm, compliance=(0.02, 0.03, 0.05), mass=2.0):
    """Tool deflection of joint compliance under the gravity torque of a point mass at the tool:
    ``dp = J(q) C tau_g(q)``, ``tau_g = J(q)^T m g`` (exact for a point mass; order 1 per joint each)."""
    c = torch.tensor(compliance, dtype=F64)
    g = torch.tensor([0.0, 0.0, -9.81 * mass], dtype=F64)

    def residual(q):
        jac = arm.position_jacobian(q)  # (n, 3, dof)
        tau = torch.einsum("nkj,k->nj", jac, g)
        return torch.einsum("nkj,nj->nk", jac, c * tau)

    return residual


@pytest.fixture(scope="module")
def compliance_data():
    arm = thesis_arm(3, dtype=F64)
    residual = _compliance(arm)
    gen = torch.Generator().manual_seed(0)
    q = (torch.rand(300, 3, generator=gen, dtype=F64) - 0.5) * 3  # +-86 deg
    far = (torch.rand(200, 3, generator=gen, dtype=F64) - 0.5) * 6  # +-172 deg
    return arm, residual, q, far


def test_gravity_compliance_exact_with_order_2_not_order_1(compliance_data):
    arm, residual, q, far = compliance_data
    y = residual(q)
    assert y.norm(dim=-1).mean() > 0.01  # a centimetre-scale deflection
    two = KernelKBM(3, 3, order=2, dtype=F64).fit(q, y, method="lstsq")  # 125 weights per output, 300 samples
    one = KernelKBM(3, 3, order=1, dtype=F64).fit(q, y, method="lstsq")
    assert (two.predict(far) - residual(far)).abs().max() < 1e-9  # exact far outside the samples
    assert (one.predict(far) - residual(far)).abs().max() > 0.05  # outside the order-1 model class
    # the order-1 weight-space KBM fails the same way: the model class, not the route
    kbm = KBM(3, 3, dtype=F64).fit(q, y)
    assert (kbm.predict(far) - residual(far)).abs().max() > 0.05


def test_order_2_residual_on_a_robot_prior(compliance_data):
    arm, residual, q, far = compliance_data
    measured = arm.position(q) + residual(q)
    model = KernelKBM(3, 3, order=2, prior=arm, dtype=F64).fit(q, measured, method="lstsq")
    assert (model.predict(far) - (arm.position(far) + residual(far))).abs().max() < 1e-9
    torch.testing.assert_close(model.residual(far), residual(far), rtol=1e-8, atol=1e-9)


def test_bayes_order_2_with_noise_beats_order_1_and_reports_std(compliance_data):
    arm, residual, q, far = compliance_data
    gen = torch.Generator().manual_seed(1)
    y = residual(q) + 2e-4 * torch.randn(q.shape[0], 3, generator=gen, dtype=F64)
    inside = q[:100] * 0.9
    two = KernelKBM(3, 3, order=2, dtype=F64).fit(q, y)
    one = KernelKBM(3, 3, order=1, dtype=F64).fit(q, y)
    e2 = (two.predict(inside) - residual(inside)).norm(dim=-1).mean()
    e1 = (one.predict(inside) - residual(inside)).norm(dim=-1).mean()
    assert e2 < 1e-3 and e2 < 0.2 * e1
    assert two.fit_info_.log_evidence.sum() > one.fit_info_.log_evidence.sum()  # the evidence prefers order 2
    mean, std = two.predict(inside, return_std=True)
    noise = two.noise_std
    assert bool((std >= noise).all()) and float(noise.max()) < 1e-3
    # calibrated: the noise-free truth lies mostly within 3 epistemic std
    epi = two.predict_std(inside, include_noise=False)
    assert float(((mean - residual(inside)).abs() < 3 * epi + 1e-12).double().mean()) > 0.9


def test_order_1_equals_the_kbm_kernel_route_with_the_same_prior():
    arm = thesis_arm(3, dtype=F64)
    nominal = thesis_arm(3, link=0.21, dtype=F64)
    gen = torch.Generator().manual_seed(4)
    q = (torch.rand(20, 3, generator=gen, dtype=F64) - 0.5) * 2
    x = arm.position(q) + 1e-3 * torch.randn(20, 3, generator=gen, dtype=F64)
    test = (torch.rand(50, 3, generator=gen, dtype=F64) - 0.5) * 4
    k = KernelKBM(3, 3, prior=nominal, dtype=F64).fit(q, x)
    b = KBM(3, 3, dtype=F64).fit(q, x, method="bayes", prior_mean=nominal)
    assert (k.predict(test) - b.predict(test)).abs().max() < 1e-9
    torch.testing.assert_close(k.predict_std(test), b.predict_std(test), rtol=1e-8, atol=1e-12)
    h = KernelHyper(
        torch.full((3, 2), 0.5, dtype=F64), torch.full((3,), 0.01, dtype=F64), torch.full((3,), 1e-3, dtype=F64)
    )
    fixed = KernelKBM(3, 3, prior=nominal, dtype=F64).fit(q, x, hyper=h)
    assert not fixed.fit_info_.optimised


def test_position_jacobian_matches_finite_differences(compliance_data):
    arm, residual, q, far = compliance_data
    model = KernelKBM(3, 3, order=2, prior=arm, dtype=F64).fit(q, arm.position(q) + residual(q), method="lstsq")
    t = far[:5]
    p, jac = model.position_and_jacobian(t)
    eps = 1e-6
    for j in range(3):
        d = torch.zeros(3, dtype=F64)
        d[j] = eps
        fd = (model.position(t + d) - model.position(t - d)) / (2 * eps)
        torch.testing.assert_close(jac[..., j], fd, rtol=1e-6, atol=1e-8)
    torch.testing.assert_close(p, model.position(t))


def test_checkpoint_round_trip_with_module_prior(tmp_path):
    arm = thesis_arm(3, dtype=F64)
    gen = torch.Generator().manual_seed(6)
    q = (torch.rand(40, 3, generator=gen, dtype=F64) - 0.5) * 2
    prior = KBM(3, 3, dtype=F64).init_from(thesis_arm(3, link=0.21, dtype=F64).position)
    m = KernelKBM(3, 3, order=(2, 1, 2), prior=prior, dtype=F64).fit(q, arm.position(q))
    torch.save(m.state_dict(), tmp_path / "m.pt")
    fresh = KernelKBM(3, 3, order=(2, 1, 2), prior=KBM(3, 3, dtype=F64), dtype=F64)
    fresh.load_state_dict(torch.load(tmp_path / "m.pt"))  # the KBM prior is saved with it
    torch.testing.assert_close(fresh.predict(q), m.predict(q))
    torch.testing.assert_close(fresh.predict_std(q), m.predict_std(q))
    with pytest.raises(ValueError, match="orders"):
        KernelKBM(3, 3, order=1, prior=KBM(3, 3, dtype=F64), dtype=F64).load_state_dict(torch.load(tmp_path / "m.pt"))


@pytest.mark.parametrize(
    ("build", "call", "match"),
    [
        (dict(order=3), None, "order must be 1 or 2"),
        (dict(order=(1, 2)), None, "order must be 1 or 2"),
        (dict(order=2, joint_types=("revolute", "prismatic", "revolute")), None, "prismatic"),
        (dict(prior="robot"), None, "prior must be"),
        (dict(prior=thesis_arm(4, dtype=F64)), None, "dof = 4"),
        ({}, dict(method="gp"), "method must be one of"),
        ({}, dict(method="bayes", ridge=1e-3), "takes no ridge"),
        ({}, dict(method="lstsq", ridge=-1.0), "ridge must be"),
        (dict(prior=lambda q: q[:, :2]), dict(), "returned shape"),
    ],
)
def test_bad_input_raises(build, call, match):
    q = torch.rand(10, 3, dtype=F64)
    x = torch.rand(10, 3, dtype=F64)
    with pytest.raises((ValueError, TypeError), match=match):
        KernelKBM(3, 3, dtype=F64, **build).fit(q, x, **(call or {}))


def test_bad_samples_and_unfitted():
    m = KernelKBM(3, 3, dtype=F64)
    with pytest.raises(NotFittedError):
        m.predict(torch.zeros(2, 3, dtype=F64))
    with pytest.raises(ValueError, match="NaN|finite"):
        m.fit(torch.full((4, 3), float("nan"), dtype=F64), torch.zeros(4, 3, dtype=F64))
    with pytest.raises(ValueError):
        m.fit(torch.zeros(4, 2, dtype=F64), torch.zeros(4, 3, dtype=F64))
    with pytest.raises((ValueError, TypeError)):
        m.fit(torch.zeros(4, 3, dtype=torch.float32), torch.zeros(4, 3, dtype=F64))
    from kbm_torch.exceptions import UnderdeterminedWarning

    with pytest.warns(UnderdeterminedWarning):  # 8 samples, 27 weights per output
        fitted = KernelKBM(3, 3, dtype=F64).fit(
            torch.rand(8, 3, dtype=F64), torch.rand(8, 3, dtype=F64), method="lstsq"
        )
    with pytest.raises(RuntimeError, match="no posterior"):
        fitted.predict_std(torch.zeros(1, 3, dtype=F64))


def test_float32_model_and_batch_shapes(compliance_data):
    arm, residual, q, far = compliance_data
    m = KernelKBM(3, 3, order=2, dtype=torch.float32).fit(q.float(), residual(q).float(), method="lstsq")
    out = m.predict(far.float().reshape(20, 10, 3))
    assert out.shape == (20, 10, 3) and out.dtype == torch.float32
    assert (out.reshape(-1, 3).double() - residual(far)).abs().max() < 1e-3
    assert m.predict(torch.zeros(0, 3)).shape == (0, 3)


def test_ten_joints_order_2_prior_and_std():
    """At dof 10 order 2 has 5**10 ~ 9.8 million weights per output: never formed."""
    arm = thesis_arm(10, link=0.1, dtype=F64)
    gen = torch.Generator().manual_seed(8)
    q = (torch.rand(120, 10, generator=gen, dtype=F64) - 0.5) * 1.5
    real = thesis_arm(10, link=0.102, dtype=F64)
    x = real.position(q) + 2e-4 * torch.randn(120, 3, generator=gen, dtype=F64)
    test = (torch.rand(60, 10, generator=gen, dtype=F64) - 0.5) * 1.5
    m = KernelKBM(10, 3, order=2, prior=arm, dtype=F64).fit(q, x)
    err = (m.predict(test) - real.position(test)).norm(dim=-1).mean()
    nominal = (arm.position(test) - real.position(test)).norm(dim=-1).mean()
    assert err < 0.5 * nominal
    assert m.predict_std(test).shape == (60, 3)


def test_prismatic_joint_with_an_order_2_revolute_joint():
    gen = torch.Generator().manual_seed(9)
    q = torch.rand(80, 2, generator=gen, dtype=F64) * 2 - 1
    q[:, 0] *= 3

    def f(t):
        c2 = torch.cos(2 * t[:, 0])
        return torch.stack((c2 * (1 + t[:, 1]), torch.sin(t[:, 0]) * t[:, 1] ** 2, t[:, 1]), 1)

    m = KernelKBM(2, 3, order=(2, 1), joint_types=("revolute", "prismatic"), stroke=[-1.0, 1.0], dtype=F64)
    m.fit(q, f(q), method="lstsq")  # 5 * 3 = 15 weights per output
    test = torch.rand(30, 2, generator=gen, dtype=F64) * 2 - 1
    test[:, 0] *= 6
    assert (m.predict(test) - f(test)).abs().max() < 1e-9


def test_pickle_deepcopy_and_prior_checks_of_checkpoints(tmp_path):
    import copy
    import pickle

    arm = thesis_arm(3, dtype=F64)
    gen = torch.Generator().manual_seed(10)
    q = (torch.rand(30, 3, generator=gen, dtype=F64) - 0.5) * 2
    m = KernelKBM(3, 3, prior=arm, dtype=F64).fit(q, arm.position(q) * 1.01)
    again = pickle.loads(pickle.dumps(m))
    torch.testing.assert_close(again.predict(q), m.predict(q))
    torch.testing.assert_close(copy.deepcopy(m).predict(q), m.predict(q))
    state = m.state_dict()
    with pytest.raises(ValueError, match="on a prior"):
        KernelKBM(3, 3, dtype=F64).load_state_dict(state)  # the prior is missing: refused, not 0.5 m off
    fresh = KernelKBM(3, 3, prior=arm, dtype=F64).fit(q[:5], arm.position(q[:5]))
    before = fresh.predict(q)
    for key, value in (
        ("chol", state["chol"][:, :4, :4]),
        ("duals", state["duals"][:7]),
        ("duals", state["duals"] * float("nan")),
    ):
        bad = dict(state)
        bad[key] = value
        with pytest.raises(ValueError, match="corrupt checkpoint"):
            fresh.load_state_dict(bad)
        torch.testing.assert_close(fresh.predict(q), before)  # all or nothing


def test_float32_model_keeps_a_float64_posterior():
    arm = thesis_arm(3, dtype=F64)
    gen = torch.Generator().manual_seed(11)
    q = (torch.rand(60, 3, generator=gen, dtype=F64) - 0.5) * 2
    x = arm.position(q) + 1e-4 * torch.randn(60, 3, generator=gen, dtype=F64)
    ref = KernelKBM(3, 3, order=2, dtype=F64).fit(q, x)
    m32 = KernelKBM(3, 3, order=2, dtype=torch.float32).fit(q.float(), x.float())
    assert m32.duals.dtype == F64 and m32.predict(q.float()).dtype == torch.float32
    torch.testing.assert_close(
        m32.predict_std(q.float(), include_noise=False).double(),
        ref.predict_std(q.float().double(), include_noise=False),
        rtol=1e-3,
        atol=1e-9,
    )
