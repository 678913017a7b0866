"""GMR baseline: component selection, the conditional mean, accuracy on a 2-dof arm."""

import math

import pytest
import torch

from kbm_torch.baselines import GMRRegressor
from kbm_torch.data import sample_intra
from kbm_torch.robots import thesis_arm

pytest.importorskip("gmr")
pytest.importorskip("sklearn")


def arm(n, seed=0, delta=math.radians(60)):
    g = torch.Generator().manual_seed(seed)
    theta = sample_intra(n, 2, delta, generator=g, dtype=torch.float64)
    return theta, thesis_arm(2, dtype=torch.float64).position(theta)


def test_more_components_for_a_curved_function_than_for_a_linear_one():
    theta, x_curved = arm(400, delta=math.radians(90))
    g = torch.Generator().manual_seed(1)
    a = torch.randn(2, 3, generator=g, dtype=torch.float64)
    x_linear = theta @ a + 0.3 + 1e-3 * torch.randn(400, 3, generator=g, dtype=torch.float64)
    candidates = (1, 2, 4, 8)
    curved = GMRRegressor(candidates=candidates, n_init=1).fit(theta, x_curved)
    linear = GMRRegressor(candidates=candidates, n_init=1).fit(theta, x_linear)
    assert linear.params_["n_components"] == 1
    assert curved.params_["n_components"] >= 4
    assert set(curved.validation_mse_) == set(candidates)  # 320 training samples allow 16 x 20
    # the validation error of the curved function falls with the number of components
    mse = [curved.validation_mse_[k] for k in candidates]
    assert mse == sorted(mse, reverse=True) and mse[-1] < 0.1 * mse[0]


def test_one_component_is_affine_least_squares():
    # GMR with one Gaussian = the conditional mean of a joint Gaussian = ordinary least squares
    theta, x = arm(300)
    model = GMRRegressor(n_components=1, reg_covar=1e-12).fit(theta, x)
    design = torch.cat((theta, torch.ones(300, 1, dtype=torch.float64)), dim=1)
    coef = torch.linalg.lstsq(design, x).solution
    test, _ = arm(50, seed=4)
    ref = torch.cat((test, torch.ones(50, 1, dtype=torch.float64)), dim=1) @ coef
    torch.testing.assert_close(model.predict(test), ref, rtol=0, atol=1e-8)
    assert model.params_["n_components"] == 1 and not model.params_["selected"]


def test_predictions_close_on_a_two_dof_arm():
    theta, x = arm(500)
    model = GMRRegressor(candidates=(1, 8, 16, 32), n_init=1).fit(theta, x)
    test, truth = arm(500, seed=7)
    err = (model.predict(test) - truth).norm(dim=-1)
    one = GMRRegressor(n_components=1).fit(theta, x)
    err_one = (one.predict(test) - truth).norm(dim=-1)
    assert float(err.mean()) < 0.01  # 1 cm on a 0.4 m reach (measured: 5.6 mm; one Gaussian: 57 mm)
    assert float(err.mean()) < 0.2 * float(err_one.mean())
    # the candidates respect the samples-per-component cap: 400 training samples / 20 = 20
    assert model.params_["max_components_by_samples"] == 400 // 20
    assert sorted(model.validation_mse_) == [1, 8, 16]


def test_gmr_engine_runs():
    theta, x = arm(200)
    model = GMRRegressor(candidates=(1, 2), em="gmr", max_iter=50).fit(theta, x)
    test, truth = arm(100, seed=3)
    assert float((model.predict(test) - truth).norm(dim=-1).mean()) < 0.05
    assert model.params_["em"] == "gmr" and model.params_["reg_covar"] is None
