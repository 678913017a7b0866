"""KBM.fit(method="symmetry"): thesis ch. 4.4 on position models."""

import math
import warnings

import pytest
import torch

from kbm_torch import KBM
from kbm_torch.data import joint_noise, sample_extra, sample_intra
from kbm_torch.robots import from_dh, thesis_arm
from kbm_torch.solvers import SymmetryInfo
from kbm_torch.solvers.symmetry import net_triangles, triangle_residuals

F64 = torch.float64
DELTA = math.radians(45)


def mean_error(model, arm, theta):
    return float((model.predict(theta) - arm.position(theta).to(model.control_points)).norm(dim=-1).mean())


def clean_problem(arm, dof, n, seed):
    g = torch.Generator().manual_seed(seed)
    theta = sample_intra(n, dof, DELTA, generator=g, dtype=F64)
    return theta, arm.position(theta), g


def non_increasing(history):
    return all(b <= a for a, b in zip(history, history[1:]))


@pytest.fixture(scope="module")
def dh_arm():
    g = torch.Generator().manual_seed(21)
    return from_dh(
        0.05 + 0.3 * torch.rand(3, generator=g, dtype=F64),
        (torch.rand(3, generator=g, dtype=F64) - 0.5) * 3,
        0.3 * torch.rand(3, generator=g, dtype=F64),
        (torch.rand(3, generator=g, dtype=F64) - 0.5) * 3,
        dtype=F64,
    )


@pytest.mark.parametrize("case", ["thesis_arm", "random_dh"])
def test_noise_free_lstsq_start_keeps_exact_solution(case, dh_arm):
    arm = thesis_arm(3, dtype=F64) if case == "thesis_arm" else dh_arm
    alpha = math.pi / 4 if case == "thesis_arm" else torch.tensor([0.5, 0.9, 1.2])
    theta, x, g = clean_problem(arm, 3, 100, 0)
    model = KBM(3, 3, alpha=alpha, dtype=F64).fit(theta, x, method="symmetry")
    assert isinstance(model.fit_info_, SymmetryInfo) and model.fit_info_.n_triangles == 19
    inside = sample_intra(2000, 3, DELTA, generator=g, dtype=F64)
    far = sample_intra(2000, 3, math.radians(170), generator=g, dtype=F64)
    assert (model.predict(inside) - arm.position(inside)).norm(dim=-1).max() < 1e-6
    assert (model.predict(far) - arm.position(far)).norm(dim=-1).max() < 1e-6
    # the net in raw coordinates is the well-formed one: isosceles triangles exact (back-transform exact)
    points, joints, iso = net_triangles(3)
    r = triangle_residuals(model.control_points, points[iso], torch.tan(model.alpha)[joints[iso]] ** 2)
    assert float(r.abs().max()) < 1e-6


def test_noise_free_linear_start_converges_to_exact_solution():
    arm = thesis_arm(3, dtype=F64)
    theta, x, g = clean_problem(arm, 3, 100, 1)
    test = sample_extra(2000, 3, DELTA, generator=g, dtype=F64)
    centred = theta - theta.mean(0)
    start = KBM(3, 3, dtype=F64).init_linear(centred, x)  # the start, in raw angles shifted by the mean
    start_err = float((start.predict(test - theta.mean(0)) - arm.position(test)).norm(dim=-1).mean())
    model = KBM(3, 3, dtype=F64).fit(theta, x, method="symmetry", init="linear", symmetry_weight=0.1)
    err = mean_error(model, arm, test)
    assert start_err > 0.1  # metres: the linear start is far off
    assert err < 1e-4 * start_err
    info = model.fit_info_
    assert non_increasing(info.history) and info.history[-1] < 1e-10 * info.history[0]


@pytest.mark.parametrize("init, nu", [("lstsq", 1.0), ("linear", 0.1)])
def test_joint_noise_symmetry_extrapolates_better_than_llms(init, nu):
    """3R thesis arm, Theta_intra(45 deg), 2 deg joint noise, 80 samples (27 control points).

    Measured (seeds 100..107): LLMS 12-21 mm inside / 76-153 mm in Theta_extra; symmetry 8-12 /
    32-55 mm, a ratio of 0.34-0.47 in extrapolation, for both starts.
    """
    arm = thesis_arm(3, dtype=F64)
    for seed in range(100, 104):
        g = torch.Generator().manual_seed(seed)
        theta = sample_intra(80, 3, DELTA, generator=g, dtype=F64)
        x = arm.position(joint_noise(theta, math.radians(2), generator=g))
        inside = sample_intra(2000, 3, DELTA, generator=g, dtype=F64)
        outside = sample_extra(2000, 3, DELTA, generator=g, dtype=F64)
        llms = KBM(3, 3, dtype=F64).fit(theta, x)
        sym = KBM(3, 3, dtype=F64).fit(theta, x, method="symmetry", init=init, symmetry_weight=nu)
        assert mean_error(sym, arm, outside) < 0.6 * mean_error(llms, arm, outside), seed
        assert mean_error(sym, arm, inside) < mean_error(llms, arm, inside), seed
        assert non_increasing(sym.fit_info_.history)


def test_current_start_continues_a_fit():
    arm = thesis_arm(3, dtype=F64)
    g = torch.Generator().manual_seed(2)
    theta = sample_intra(80, 3, DELTA, generator=g, dtype=F64)
    x = arm.position(joint_noise(theta, math.radians(2), generator=g))
    test = sample_extra(500, 3, DELTA, generator=g, dtype=F64)
    ref = KBM(3, 3, dtype=F64).fit(theta, x, method="symmetry", max_iter=6)
    model = KBM(3, 3, dtype=F64).fit(theta, x)  # LLMS in raw coordinates
    model.fit(theta, x, method="symmetry", init="current", max_iter=6)
    # the same start (LLMS is equivariant under the normalisation), hence the same iterates
    torch.testing.assert_close(model.predict(test), ref.predict(test), atol=1e-8, rtol=0)
    assert model.fit_info_.history[0] == pytest.approx(ref.fit_info_.history[0], rel=1e-6)
    # continuing from a result starts exactly where it stopped (the normalisation round-trips)
    model.fit(theta, x, method="symmetry", init="current", max_iter=20)
    assert model.fit_info_.history[0] == pytest.approx(ref.fit_info_.history[-1], rel=1e-8)
    assert model.fit_info_.history[-1] < ref.fit_info_.history[-1]


def test_float32_model_and_batch_shapes():
    arm = thesis_arm(3, dtype=F64)
    g = torch.Generator().manual_seed(3)
    theta = sample_intra(80, 3, DELTA, generator=g, dtype=F64)
    x = arm.position(joint_noise(theta, math.radians(2), generator=g))
    test = sample_extra(500, 3, DELTA, generator=g, dtype=F64)
    m64 = KBM(3, 3, dtype=F64).fit(theta, x, method="symmetry")
    m32 = KBM(3, 3, dtype=torch.float32).fit(theta.float(), x.float(), method="symmetry")
    assert m32.control_points.dtype == torch.float32
    torch.testing.assert_close(m32.predict(test.float()).double(), m64.predict(test), atol=1e-5, rtol=0)
    batched = KBM(3, 3, dtype=F64).fit(theta.reshape(4, 20, 3), x.reshape(4, 20, 3), method="symmetry")
    torch.testing.assert_close(batched.control_points, m64.control_points, atol=1e-9, rtol=0)


def test_bad_inputs():
    theta = sample_intra(40, 3, DELTA, generator=torch.Generator().manual_seed(4), dtype=F64)
    x = thesis_arm(3, dtype=F64).position(theta)
    model = KBM(3, 3, dtype=F64)
    with pytest.raises(ValueError, match="variant='bezier'"):
        KBM(3, 3, variant="spline", dtype=F64).fit(theta, x, method="symmetry")
    with pytest.raises(ValueError, match="out_features=3"):
        KBM(3, 9, dtype=F64).fit(theta, torch.zeros(40, 9, dtype=F64), method="symmetry")
    with pytest.raises(ValueError, match="symmetry_weight"):
        model.fit(theta, x, method="symmetry", symmetry_weight=-0.5)
    with pytest.raises(ValueError, match="max_iter"):
        model.fit(theta, x, method="symmetry", max_iter=0)
    with pytest.raises(ValueError, match="tol"):
        model.fit(theta, x, method="symmetry", tol=float("nan"))
    with pytest.raises(ValueError, match="init must be one of"):
        model.fit(theta, x, method="symmetry", init="zeros")
    for kwargs in (dict(symmetry_weight=1.0), dict(init="lstsq"), dict(max_iter=10), dict(tol=1e-8)):
        with pytest.raises(ValueError, match=r"applies to method='symmetry'(,| only)"):
            model.fit(theta, x, **kwargs)  # method="lstsq"
        with pytest.raises(ValueError, match=r"applies to method='symmetry'(,| only)"):
            model.fit(theta, x, method="pls", **kwargs)
    with pytest.raises(ValueError, match="takes no ridge"):
        model.fit(theta, x, method="symmetry", ridge=1e-3)
    with pytest.raises(ValueError, match="non-finite"):
        model.fit(theta, torch.where(x > 0.3, float("nan"), x), method="symmetry")
    with pytest.raises(ValueError, match="non-finite"):
        model.fit(torch.full_like(theta, float("nan")), x, method="symmetry")
    with pytest.raises(ValueError, match="dof \\+ 1 = 4"):
        model.fit(theta[:3], x[:3], method="symmetry", init="linear")
    with pytest.raises(RuntimeError, match="not fitted"):
        KBM(3, 3, dtype=F64).fit(theta, x, method="symmetry", init="current")
    with pytest.raises(ValueError, match="vary"):
        model.fit(theta, torch.ones_like(x), method="symmetry")
    with pytest.raises(ValueError, match="call fit"):
        model.fit_from_statistics(model.fit_statistics(theta, x), method="symmetry")
    with pytest.raises(ValueError, match="dof <= 7"):
        KBM(8, 3, dtype=F64).fit(torch.zeros(5, 8, dtype=F64), torch.randn(5, 3, dtype=F64), method="symmetry")
    assert not bool(model.fitted)  # nothing above touched the model


def test_underdetermined_start_is_defined():
    """Fewer samples than 3**dof: the LLMS start uses a tiny ridge, no warning; symmetry adds the
    information the data lacks."""
    arm = thesis_arm(3, dtype=F64)
    theta, x, g = clean_problem(arm, 3, 20, 5)
    test = sample_extra(1000, 3, DELTA, generator=g, dtype=F64)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model = KBM(3, 3, dtype=F64).fit(theta, x, method="symmetry")
    assert bool(torch.isfinite(model.control_points).all())
    with pytest.warns(UserWarning, match="underdetermined"):
        llms = KBM(3, 3, dtype=F64).fit(theta, x)
    assert mean_error(llms, arm, test) > 0.1  # metres: 20 samples cannot pin down 27 control points
    assert mean_error(model, arm, test) < 1e-5  # measured 1.8e-9: the symmetric net is the exact one
