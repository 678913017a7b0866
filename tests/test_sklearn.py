"""kbm_torch.sklearn: KBMRegressor / DBMRegressor are scikit-learn regressors (estimator checks, clone,
GridSearchCV, Pipeline, cross_val_score) and predict exactly what the torch models predict."""

import subprocess
import sys

import numpy as np
import pytest
import torch

pytest.importorskip("sklearn", minversion="1.6")  # validate_data, __sklearn_tags__

from sklearn.base import clone  # noqa: E402
from sklearn.model_selection import GridSearchCV, cross_val_score  # noqa: E402
from sklearn.pipeline import Pipeline  # noqa: E402
from sklearn.preprocessing import FunctionTransformer  # noqa: E402
from sklearn.utils.estimator_checks import parametrize_with_checks  # noqa: E402

from kbm_torch import DBM, KBM  # noqa: E402
from kbm_torch.robots import thesis_arm  # noqa: E402
from kbm_torch.sklearn import DBMRegressor, KBMRegressor  # noqa: E402

# Checks that cannot pass by the models' nature, each with its reason (xfail_strict below: a check
# listed here that starts to pass fails the run, so the list stays true).
KBM_EXPECTED_FAILURES = {
    # sklearn sets ``alpha = 0.01`` on any regressor with an ``alpha`` parameter, taking it for a
    # regularisation strength; KBM's ``alpha`` is the Bézier opening angle (radians), and 0.01 rad gives
    # a per-joint basis map of condition ~4e4, which KBM refuses (test_alpha_is_the_opening_angle).
    # The regularisation strength is ``ridge``.
    "check_regressors_train": "alpha is the Bézier opening angle, not a penalty: alpha=0.01 is refused",
}
# A DBM's X is [q, qd, qdd], 3 * dof columns, and its y one torque per joint (dof columns). The
# checks' data sets have 1, 2, 4, 5 or 10 columns and 1-d targets, which no DBM can take: each of
# these raises DBMRegressor's ValueError on the shape before the check's own assertion is reached.
_DBM_SHAPE = "X must be [q, qd, qdd] (3 * dof columns) with dof torque columns in y; the check's data is not"
DBM_EXPECTED_FAILURES = {
    name: _DBM_SHAPE
    for name in (
        "check_dtype_object",
        "check_estimators_dtypes",
        "check_estimators_fit_returns_self",
        "check_estimators_overwrite_params",
        "check_fit2d_1feature",
        "check_fit2d_1sample",
        "check_fit_check_is_fitted",
        "check_fit_idempotent",
        "check_n_features_in",
        "check_n_features_in_after_fitting",
        "check_positive_only_tag_during_fit",
        "check_readonly_memmap_input",
        "check_regressor_data_not_an_array",
        "check_regressor_multioutput",
        "check_regressors_int",
        "check_regressors_no_decision_function",
        "check_regressors_train",
    )
}


def _expected_failures(estimator):
    return KBM_EXPECTED_FAILURES if isinstance(estimator, KBMRegressor) else DBM_EXPECTED_FAILURES


@parametrize_with_checks([KBMRegressor(), DBMRegressor()], expected_failed_checks=_expected_failures, xfail_strict=True)
def test_sklearn_estimator_checks(estimator, check):
    check(estimator)


# ---------------------------------------------------------------------------- data
def arm_data(dof, n, noise=0.0, seed=0):
    """Joint angles uniform on the circle and the thesis arm's positions (plus Gaussian noise, metres)."""
    arm = thesis_arm(dof, dtype=torch.float64)
    rng = np.random.default_rng(seed)
    X = rng.uniform(-np.pi, np.pi, (n, dof))
    y = arm.position(torch.as_tensor(X)).numpy()
    return X, y + noise * rng.standard_normal(y.shape)


def two_link_dynamics(n, seed=0):
    """``X = [q, qd, qdd]`` of two joints and torques of a model in the DBM's function space."""
    rng = np.random.default_rng(seed)
    q, qd, qdd = rng.standard_normal((3, n, 2))
    tau = np.stack(
        [
            qdd[:, 0] * (2 + np.cos(q[:, 1])) + 0.5 * qd[:, 0] * qd[:, 1] * np.sin(q[:, 1]),
            9.81 * np.sin(q[:, 1]) + qdd[:, 1],
        ],
        axis=1,
    )
    return np.hstack([q, qd, qdd]), tau


# ---------------------------------------------------------------------------- tests
def test_predictions_equal_the_torch_models():
    X, y = arm_data(3, 200, noise=0.01)
    reg = KBMRegressor(ridge=1e-4, variant="spline").fit(X, y)
    model = KBM(3, 3, variant="spline", dtype=torch.float64).fit(torch.as_tensor(X), torch.as_tensor(y), ridge=1e-4)
    Xt = arm_data(3, 500, seed=1)[0]
    pred = reg.predict(Xt)
    assert isinstance(pred, np.ndarray) and pred.shape == (500, 3) and pred.dtype == np.float64
    np.testing.assert_allclose(pred, model.predict(torch.as_tensor(Xt)).numpy(), rtol=0, atol=1e-12)
    assert reg.n_features_in_ == 3 and reg.n_outputs_ == 3 and reg.model_.dof == 3

    Xd, tau = two_link_dynamics(300)
    dreg = DBMRegressor(ridge=1e-8).fit(Xd, tau)
    q, qd, qdd = (torch.as_tensor(a) for a in np.split(Xd, 3, axis=1))
    dbm = DBM(2, dtype=torch.float64).fit(q, qd, qdd, torch.as_tensor(tau), ridge=1e-8)
    np.testing.assert_allclose(dreg.predict(Xd), dbm.predict(q, qd, qdd).numpy(), rtol=0, atol=1e-12)
    np.testing.assert_allclose(dreg.predict(Xd), tau, atol=1e-6)  # and it learned the dynamics
    assert dreg.n_features_in_ == 6 and dreg.n_outputs_ == 2


def test_one_dimensional_targets_give_one_dimensional_predictions():
    X, y = arm_data(2, 100)
    reg = KBMRegressor().fit(X, y[:, 0])
    assert reg.predict(X).shape == (100,) and reg.n_outputs_ == 1
    np.testing.assert_allclose(reg.predict(X), y[:, 0], atol=1e-10)


def test_float32_model():
    X, y = arm_data(3, 200)
    pred = KBMRegressor(dtype="float32").fit(X, y).predict(X)
    assert pred.dtype == np.float32
    np.testing.assert_allclose(pred, y, atol=1e-5)


def test_clone_keeps_the_parameters_and_drops_the_fit():
    reg = KBMRegressor(ridge=1e-3, variant="spline", dtype="float32").fit(*arm_data(2, 50))
    copy = clone(reg)
    assert copy.get_params() == reg.get_params()
    assert not hasattr(copy, "model_")
    assert copy.set_params(ridge=0.5).ridge == 0.5 and reg.ridge == 1e-3
    d = clone(DBMRegressor(structure="serial", friction=True))
    assert d.get_params()["structure"] == "serial" and d.get_params()["friction"] is True


def test_grid_search_over_ridge_beats_no_ridge_on_held_out_data():
    # 110 noisy samples (5 cm, the arm reaches 0.8 m) for 3**4 = 81 control points per output: plain
    # least squares fits the noise; the grid search picks a ridge from the CV folds alone
    X, y = arm_data(4, 110, noise=0.05)
    Xt, yt = arm_data(4, 2000, seed=1)
    search = GridSearchCV(KBMRegressor(), {"ridge": [0.0, 1e-4, 1e-3, 1e-2, 1e-1]}, cv=5).fit(X, y)
    assert search.best_params_["ridge"] > 0
    plain = KBMRegressor(ridge=0.0).fit(X, y)
    # measured: held-out R^2 0.913 (ridge 1e-2) vs 0.826 (ridge 0)
    assert search.score(Xt, yt) > plain.score(Xt, yt) + 0.03


def test_pipeline_and_cross_val_score():
    X, y = arm_data(3, 240)
    pipe = Pipeline([("radians", FunctionTransformer(np.deg2rad)), ("kbm", KBMRegressor())])
    pipe.fit(np.rad2deg(X), y)
    np.testing.assert_allclose(pipe.predict(np.rad2deg(X)), KBMRegressor().fit(X, y).predict(X), atol=1e-12)
    scores = cross_val_score(KBMRegressor(), X, y, cv=4)  # R^2 on held-out folds: the arm is learned exactly
    assert scores.shape == (4,) and scores.min() > 1 - 1e-9
    search = GridSearchCV(pipe, {"kbm__ridge": [0.0, 1e-2]}, cv=3).fit(np.rad2deg(X), y)
    assert search.best_params_["kbm__ridge"] == 0.0  # noise-free data: no penalty wins


def test_alpha_is_the_opening_angle():
    # the reason check_regressors_train is an expected failure
    with pytest.raises(ValueError, match="condition number"):
        KBMRegressor(alpha=0.01).fit(*arm_data(2, 50))


def test_clear_errors():
    X, tau = two_link_dynamics(50)
    with pytest.raises(ValueError, match=r"3 \* dof columns, got 4"):
        DBMRegressor().fit(X[:, :4], tau)
    with pytest.raises(ValueError, match="y with 2 columns"):
        DBMRegressor().fit(X, tau[:, :1])
    with pytest.raises(ValueError, match="dtype must be one of"):
        KBMRegressor(dtype="float16").fit(*arm_data(2, 50))
    reg = KBMRegressor().fit(*arm_data(2, 50))
    with pytest.raises(ValueError, match="features"):
        reg.predict(np.zeros((3, 3)))  # sklearn's own n_features_in_ check


def test_the_core_package_does_not_import_it():
    code = (
        "import sys, kbm_torch\n"
        "assert 'kbm_torch.sklearn' not in sys.modules and 'sklearn' not in sys.modules\n"
        "from kbm_torch import sklearn\n"
        "assert sklearn.__name__ == 'kbm_torch.sklearn' and 'sklearn' in sys.modules\n"
        "assert sys.modules['sklearn'] is not sklearn and hasattr(sys.modules['sklearn'], 'base')\n"
        "assert sklearn.KBMRegressor.__module__ == 'kbm_torch.sklearn'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_a_failed_refit_leaves_the_estimator_unfitted():
    from sklearn.exceptions import NotFittedError

    reg = DBMRegressor().fit(*two_link_dynamics(50))
    with pytest.raises(ValueError, match="multiple of 3"):
        reg.fit(np.zeros((50, 4)), np.zeros((50, 2)))
    with pytest.raises(NotFittedError):
        reg.predict(np.zeros((3, 6)))


def test_dbm_regressor_contract_on_valid_dynamics_data():
    """What the estimator checks cannot test on their data (no DBM takes it), tested on [q, qd, qdd]."""
    X, tau = two_link_dynamics(300)
    Xt, taut = two_link_dynamics(100, seed=5)
    reg = DBMRegressor(ridge=1e-8)
    params = reg.get_params()
    assert reg.fit(X, tau) is reg and reg.get_params() == params  # fit returns self, leaves the parameters
    first = reg.predict(Xt)
    np.testing.assert_array_equal(reg.fit(X, tau).predict(Xt), first)  # idempotent
    assert reg.score(Xt, taut) > 1 - 1e-9
    with pytest.raises(ValueError, match="features"):  # sklearn's feature-count check at predict
        reg.predict(Xt[:, :3])
    one = DBMRegressor().fit(X[:, [0, 2, 4]], tau[:, 0])  # one joint: 1-d torques in, 1-d predictions out
    assert one.predict(Xt[:, [0, 2, 4]]).shape == (100,)
    pred32 = DBMRegressor(dtype="float32", ridge=1e-8).fit(X, tau).predict(Xt)
    assert pred32.dtype == np.float32
    np.testing.assert_allclose(pred32, first, atol=1e-3 * np.abs(taut).max())
    search = GridSearchCV(DBMRegressor(), {"ridge": [0.0, 1e-6]}, cv=3).fit(X, tau)
    assert search.best_score_ > 1 - 1e-6
    assert cross_val_score(DBMRegressor(ridge=1e-8), X, tau, cv=3).min() > 1 - 1e-9
