"""Issue 13, case 2: opening angles whose per-joint Bézier map is ill-conditioned are refused.

Before: ``KBM(3, 3, alpha=1e-4).fit`` had a training error of ~1e6 m, 1e-8 gave NaN, pi - 1e-4 gave
3e8 m, and NLMS at alpha = 0.01 did not converge (KBM and DBM).
"""

import math

import pytest
import torch

from kbm_torch import DBM, KBM, basis
from kbm_torch.basis.joint import MAX_ALPHA_CONDITION, accepted_alpha_range, alpha_condition
from kbm_torch.robots import thesis_arm

F64 = torch.float64


@pytest.fixture(scope="module")
def arm_data():
    g = torch.Generator().manual_seed(0)
    th = (torch.rand(200, 3, generator=g, dtype=F64) * 2 - 1) * 0.75
    return th, thesis_arm(3, dtype=F64).position(th)


def test_accepted_range_is_where_the_condition_number_is_bounded():
    (a0, a1), (a2, a3) = accepted_alpha_range()
    assert 0.1 < a0 < 0.15 and 1.56 < a1 < math.pi / 2 < a2 < 1.58 and math.pi - 0.15 < a3 < math.pi - 0.1
    inside = torch.tensor([a0, a1, a2, a3], dtype=F64)
    assert bool((alpha_condition(inside) <= MAX_ALPHA_CONDITION * (1 + 1e-9)).all())
    outside = torch.tensor([a0 * 0.99, (a1 + math.pi / 2) / 2, (a2 + math.pi / 2) / 2, (a3 + math.pi) / 2], dtype=F64)
    assert bool((alpha_condition(outside) > MAX_ALPHA_CONDITION).all())


@pytest.mark.parametrize(
    "alpha", [math.pi / 4, 0.15, math.pi - 0.15, math.pi / 2 - 0.15, math.pi / 2 + 0.15, 0.3, 0.5, 0.7, 1.1, 1.2, 2.0]
)
def test_alphas_in_use_are_accepted(alpha):
    basis.check_alpha(torch.tensor([alpha], dtype=F64))


@pytest.mark.parametrize("alpha", [1e-8, 1e-4, 0.01, 0.1, math.pi - 1e-4, math.pi - 0.05, math.pi / 2 + 1e-3])
def test_ill_conditioned_alpha_is_refused_by_kbm_and_dbm(alpha):
    for build in (lambda: KBM(3, 3, alpha=alpha, dtype=F64), lambda: DBM(2, alpha=alpha, dtype=F64)):
        with pytest.raises(ValueError, match=r"condition number <= 200.*accepted range \[0\.1452, 1\.5672\]"):
            build()
    with pytest.raises(ValueError, match="accepted range"):  # per joint
        KBM(3, 3, alpha=torch.tensor([math.pi / 4, alpha, math.pi / 4]), dtype=F64)


def test_alpha_1e_4_no_longer_fits_garbage(arm_data):
    th, x = arm_data
    with pytest.raises(ValueError, match="alpha"):
        KBM(3, 3, alpha=1e-4, dtype=F64).fit(th, x)


@pytest.mark.parametrize("end", [0, 1])
def test_nlms_with_the_extreme_accepted_alpha_stays_bounded(arm_data, end):
    th, x = arm_data
    (a0, _), (_, a3) = accepted_alpha_range()
    alpha = (a0, a3)[end]
    assert KBM(3, 3, alpha=alpha, dtype=F64).fit(th, x).predict(th).sub(x).abs().max() < 1e-9
    model = KBM(3, 3, alpha=alpha, dtype=F64)
    errors = []
    for _ in range(20):
        model.partial_fit(th, x)
        errors.append(float((model.predict(th) - x).abs().max()))
    assert all(math.isfinite(e) for e in errors)
    assert max(errors) <= errors[0] and errors[-1] < 0.5 * errors[0]
    assert errors[-1] < 1.0  # metres; pi/4 reaches 2e-3 here


def test_dbm_nlms_with_the_smallest_accepted_alpha_stays_bounded():
    g = torch.Generator().manual_seed(0)
    q, qd, qdd = (torch.rand(3, 300, 2, generator=g, dtype=F64) * 2 - 1) * torch.tensor([2.0, 1.0, 2.0], dtype=F64)[
        :, None, None
    ]
    tau = torch.stack(
        [9.81 * torch.cos(q[:, 0]) + (3 + 2 * torch.cos(q[:, 1])) * qdd[:, 0], 9.81 * torch.sin(q[:, 1])], -1
    )
    (a0, _), _ = accepted_alpha_range()
    model = DBM(2, alpha=a0, dtype=F64)
    errors = []
    for _ in range(10):
        model.partial_fit(q, qd, qdd, tau, lr=0.5)
        errors.append(float((model.predict(q, qd, qdd) - tau).abs().max()))
    assert all(math.isfinite(e) for e in errors)
    assert max(errors) <= errors[0] and errors[-1] < errors[0]
