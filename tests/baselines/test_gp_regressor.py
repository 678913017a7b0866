"""GP baseline: the wrapper around scikit-learn (standardisation, shapes, std) and its accuracy."""

import math
import warnings

import numpy as np
import pytest
import torch

from kbm_torch.baselines import GPRegressor
from kbm_torch.data import sample_intra
from kbm_torch.robots import thesis_arm

pytest.importorskip("sklearn")

# noise-free data drive the noise level to its lower bound, where L-BFGS-B's line search may stop
# "ABNORMAL"; the wrapper passes that warning on, these tests do not need to see it
pytestmark = pytest.mark.filterwarnings("ignore:lbfgs failed to converge")


def data(n, seed=0, delta=math.radians(60), noise=0.0):
    g = torch.Generator().manual_seed(seed)
    theta = sample_intra(n, 2, delta, generator=g, dtype=torch.float64)
    x = thesis_arm(2, dtype=torch.float64).position(theta)
    return theta, x + noise * torch.randn(x.shape, generator=g, dtype=torch.float64)


def test_matches_sklearn_on_standardised_inputs():
    from sklearn.gaussian_process import GaussianProcessRegressor

    theta, x = data(40, noise=1e-3)
    model = GPRegressor(n_restarts_optimizer=1, seed=3).fit(theta, x)
    t = theta.numpy()
    mean, std = t.mean(0), t.std(0)
    ref = GaussianProcessRegressor(
        kernel=model.kernel(2), alpha=1e-10, normalize_y=True, n_restarts_optimizer=1, random_state=3
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref.fit((t - mean) / std, x.numpy())
    test, _ = data(30, seed=1, delta=math.radians(90))
    mu_ref, sd_ref = ref.predict((test.numpy() - mean) / std, return_std=True)
    mu, sd = model.predict(test, return_std=True)
    np.testing.assert_allclose(mu.numpy(), mu_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(sd.numpy(), sd_ref, rtol=1e-10, atol=1e-14)
    assert model.params_["kernel"] == str(ref.kernel_)
    np.testing.assert_allclose(
        model.params_["length_scale_rad"], np.asarray(model.params_["length_scale_standardised"]) * std, rtol=1e-12
    )
    assert model.params_["n_train"] == 40 and not model.params_["subsampled"]


def test_learns_a_smooth_two_dof_arm():
    theta, x = data(80)
    model = GPRegressor(n_restarts_optimizer=0).fit(theta, x)
    test, truth = data(400, seed=5)
    assert float((model.predict(test) - truth).norm(dim=-1).max()) < 1e-3  # metres, arm reach 0.4 m
    # noise-free data: the learned noise variance sits at (or near) its lower bound
    assert model.params_["noise_level_standardised"] < 1e-6


def test_std_shapes_and_behaviour():
    theta, x = data(30, noise=1e-3)
    model = GPRegressor(n_restarts_optimizer=0).fit(theta, x)
    near, _ = data(20, seed=2)
    far = near + 3.0  # far outside the training box
    mu, sd = model.predict(near.reshape(4, 5, 2), return_std=True)
    assert mu.shape == sd.shape == (4, 5, 3)
    assert bool((sd > 0).all())
    _, sd_far = model.predict(far, return_std=True)
    assert float(sd_far.min()) > 5 * float(sd.max())
    # one output: std of shape (n, 1), float32 in, float32 out
    single = GPRegressor(n_restarts_optimizer=0).fit(theta.float(), x[:, :1].float())
    mu1, sd1 = single.predict(near.float(), return_std=True)
    assert mu1.shape == sd1.shape == (20, 1) and sd1.dtype == torch.float32
    empty_mu, empty_sd = model.predict(near[:0], return_std=True)
    assert empty_mu.shape == empty_sd.shape == (0, 3)


def test_max_samples_is_enforced_or_subsampled():
    theta, x = data(60)
    with pytest.raises(ValueError, match=r"O\(n\^3\).*max_samples = 50.*subsample=True"):
        GPRegressor(max_samples=50).fit(theta, x)
    with pytest.warns(UserWarning, match="random subset of 50 of the 60"):
        model = GPRegressor(max_samples=50, subsample=True, n_restarts_optimizer=0).fit(theta, x)
    assert model.params_["n_train"] == 50 and model.params_["subsampled"]
