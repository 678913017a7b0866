"""Every registry name honours the common interface: shapes, dtypes, checks, errors."""

import math
import subprocess
import sys

import pytest
import torch

from conftest import DTYPES
from kbm_torch import NotFittedError
from kbm_torch.baselines import BASELINES, Regressor, make_baseline, perturbed
from kbm_torch.baselines.base import require
from kbm_torch.data import sample_intra
from kbm_torch.robots import thesis_arm

FAST = {
    "mlp": dict(hidden=32, max_epochs=300, patience=50),
    "gp": dict(n_restarts_optimizer=0),
    "gmr": dict(candidates=(1, 2), n_init=1),
    "psom+": dict(),
    "dh_calibration": dict(),
}


def make(name, dof=2):
    options = dict(FAST[name])
    if name == "dh_calibration":
        nominal = perturbed(
            thesis_arm(dof, dtype=torch.float64).dh, 0.005, math.radians(1), generator=torch.Generator().manual_seed(3)
        )
        options["nominal"] = nominal
    return make_baseline(name, **options)


def arm_data(n=60, dof=2, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    theta = sample_intra(n, dof, math.radians(60), generator=g, dtype=torch.float64)
    x = thesis_arm(dof, dtype=torch.float64).position(theta)
    return theta.to(dtype), x.to(dtype)


def test_registry_names():
    assert sorted(BASELINES) == sorted(["mlp", "gp", "gmr", "psom+", "dh_calibration"])
    with pytest.raises(ValueError, match="unknown baseline 'svm'.*expected one of"):
        make_baseline("svm")
    with pytest.raises(TypeError, match="options of 'gp'"):
        make_baseline("gp", n_restarts=3)
    with pytest.raises(ValueError, match="nominal"):
        make_baseline("dh_calibration")


@pytest.mark.parametrize("name", sorted(BASELINES))
@pytest.mark.parametrize("dtype", DTYPES)
def test_fit_predict_shapes_dtype_and_metadata(name, dtype):
    theta, x = arm_data(dtype=dtype)
    model = make(name)
    assert isinstance(model, Regressor)
    assert model.describe()["fit_seconds"] is None
    assert model.fit(theta, x) is model
    assert model.name == name
    assert isinstance(model.fit_seconds_, float) and model.fit_seconds_ > 0
    assert isinstance(model.params_, dict) and model.params_
    d = model.describe()
    assert d["name"] == name and d["fit_seconds"] == model.fit_seconds_ and d["params"] == model.params_
    pred = model.predict(theta)
    assert pred.shape == x.shape and pred.dtype == dtype
    # a sensible fit of a smooth arm on its own training data (not a constant)
    assert float((pred - x).norm(dim=-1).mean()) < 0.5 * float((x - x.mean(0)).norm(dim=-1).mean())
    for batch in [(), (4, 5)]:
        t = theta[: max(1, math.prod(batch))].reshape(*batch, 2)
        assert model.predict(t).shape == (*batch, 3)
    assert model.predict(theta[:0]).shape == (0, 3)
    # the other dtype in predict: the output follows the input
    other = torch.float32 if dtype == torch.float64 else torch.float64
    assert model.predict(theta.to(other)).dtype == other


@pytest.mark.parametrize("name", sorted(BASELINES))
def test_rejects_bad_input(name):
    theta, x = arm_data(n=40)
    model = make(name)
    with pytest.raises(NotFittedError, match="not fitted yet"):
        model.predict(theta)
    bad = theta.clone()
    bad[3, 1] = float("nan")
    with pytest.raises(ValueError, match="theta contains 1 non-finite"):
        model.fit(bad, x)
    bad = x.clone()
    bad[0, 0] = float("inf")
    with pytest.raises(ValueError, match="x contains 1 non-finite"):
        model.fit(theta, bad)
    with pytest.raises(ValueError, match="same leading"):
        model.fit(theta, x[:-1])
    with pytest.raises(ValueError, match=r"expected theta of shape \(n, dof\)"):
        model.fit(theta[:, 0], x)
    with pytest.raises(TypeError, match="dtype"):
        model.fit(theta, x.float())
    model.fit(theta, x)
    with pytest.raises(ValueError, match=r"expected theta of shape \(\.\.\., 2\)"):
        model.predict(theta[:, :1])
    bad = theta.clone()
    bad[0, 0] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        model.predict(bad)


@pytest.mark.parametrize("name", ["mlp", "gmr", "psom+"])
def test_too_few_samples(name):
    theta, x = arm_data(n=2)
    with pytest.raises(ValueError, match="needs at least"):
        make(name).fit(theta, x)


@pytest.mark.parametrize(
    "name, options, match",
    [
        ("gp", dict(n_restarts_optimizer=-1), "n_restarts_optimizer"),
        ("gp", dict(length_scale_bounds=(1.0, 0.1)), "low < high"),
        ("gmr", dict(em="bogus"), "em"),
        ("gmr", dict(candidates=()), "candidates"),
        ("psom+", dict(n_knots=1), "n_knots"),
        ("psom+", dict(lam=-1.0), "lam"),
        ("mlp", dict(val_fraction=1.5), "val_fraction"),
        ("dh_calibration", dict(nominal={"a": [0.2], "alpha": [0.0]}), "lack"),
        ("dh_calibration", dict(nominal="kuka"), "panda"),
    ],
)
def test_invalid_options(name, options, match):
    with pytest.raises((ValueError, TypeError), match=match):
        make_baseline(name, **options)


def test_missing_package_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "sklearn.gaussian_process", None)
    with pytest.raises(ImportError, match=r'pip install "kbm_torch\[baselines\]"'):
        require("sklearn.gaussian_process", "the GP baseline")
    theta, x = arm_data(n=40)
    with pytest.raises(ImportError, match=r'pip install "kbm_torch\[baselines\]"'):
        make_baseline("gp").fit(theta, x)
    monkeypatch.setitem(sys.modules, "gmr", None)
    with pytest.raises(ImportError, match="kbm_torch\\[baselines\\]"):
        make_baseline("gmr").fit(theta, x)
    monkeypatch.setitem(sys.modules, "scipy.optimize", None)
    with pytest.raises(ImportError, match="kbm_torch\\[baselines\\]"):
        make("dh_calibration").fit(theta, x)


def test_importing_the_baselines_loads_no_heavy_library():
    code = (
        "import sys, kbm_torch, kbm_torch.baselines\n"
        "from kbm_torch.baselines import make_baseline\n"
        "[make_baseline(n, **({'nominal': 'panda'} if n == 'dh_calibration' else {})) for n in "
        "('mlp', 'gp', 'gmr', 'psom+', 'dh_calibration')]\n"
        "bad = [m for m in ('sklearn', 'gmr', 'scipy') if m in sys.modules]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_mlp_learns_and_keeps_its_attributes():
    theta, x = arm_data(n=200, seed=1)
    model = make_baseline("mlp", hidden=32, max_epochs=300, patience=50).fit(theta, x)
    assert model.epochs_run == model.params_["epochs_run"] > 0
    test, truth = arm_data(n=200, seed=2)
    err = float((model.predict(test) - truth).norm(dim=-1).mean())
    assert err < 0.1 * float((truth - truth.mean(0)).norm(dim=-1).mean())


def test_a_failed_refit_leaves_the_model_unfitted():
    theta, x = arm_data(n=40)
    model = make("psom+").fit(theta, x)
    const = theta.clone()
    const[:, 1] = 0.3  # no range on joint 1: the PSOM+ lattice cannot be built
    with pytest.raises(ValueError, match="lattice range"):
        model.fit(const, x)
    with pytest.raises(NotFittedError):
        model.predict(theta)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("name", sorted(BASELINES))
def test_cuda_tensors_in_and_out(name):
    theta, x = arm_data(n=60)
    model = make(name).fit(theta.cuda(), x.cuda())
    pred = model.predict(theta.cuda())
    assert pred.device.type == "cuda" and pred.dtype == torch.float64
    torch.testing.assert_close(pred.cpu(), make(name).fit(theta, x).predict(theta), rtol=1e-4, atol=1e-4)


def test_perturbed_keeps_the_other_keys():
    from kbm_torch.baselines import PANDA_MODIFIED_DH

    p = perturbed(PANDA_MODIFIED_DH, 0.005, 0.01, generator=torch.Generator().manual_seed(0))
    assert p["convention"] == "modified" and p["tool"] == PANDA_MODIFIED_DH["tool"]
    assert 0 < float((p["a"] - torch.tensor(PANDA_MODIFIED_DH["a"], dtype=torch.float64)).abs().max()) < 0.05
