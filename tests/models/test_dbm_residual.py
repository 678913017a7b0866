"""ResidualDynamics: a DBM prior plus a residual learnt from out-of-fold residuals, chosen on validation only."""

import math

import pytest
import torch

from kbm_torch import DBM
from kbm_torch.exceptions import NotFittedError
from kbm_torch.metrics import nmse
from kbm_torch.models.dbm_residual import ResidualDynamics, ResidualMLP

F64 = torch.float64


def _arm(n, seed, extra=True):
    """Two joints: torque 0 = a DBM-exact rigid-body part + 2 sin(3 q0) (a third harmonic, outside the DBM's
    trigonometric basis); torque 1 exactly representable."""
    g = torch.Generator().manual_seed(seed)
    q = (torch.rand(n, 2, generator=g, dtype=F64) * 2 - 1) * math.pi
    qd, qdd = (torch.randn(n, 2, generator=g, dtype=F64) for _ in range(2))
    tau = torch.stack(
        [
            (2 + torch.cos(q[:, 1])) * qdd[:, 0] + 9.81 * torch.cos(q[:, 0]),
            0.5 * qdd[:, 1] + 3 * torch.sin(q[:, 0] + q[:, 1]),
        ],
        1,
    )
    if extra:
        tau[:, 0] += 2 * torch.sin(3 * q[:, 0])
    return q, qd, qdd, tau


def _mlp():
    return ResidualMLP(48, lr=1e-2, max_epochs=200, patience=30, seed=0)


class _Offset:
    """A 'residual' that predicts a large constant: never helpful."""

    n_parameters = 0

    def fit(self, x, y):
        self.fitted = True
        return self

    def predict(self, x):
        return torch.full((x.shape[0], 2), 20.0, dtype=x.dtype)


@pytest.fixture(scope="module")
def data():
    return _arm(900, 0), _arm(250, 1), _arm(400, 2)


@pytest.fixture(scope="module")
def fitted(data):
    train, val, _ = data
    model = ResidualDynamics(DBM(2, dtype=F64), {"mlp": _mlp(), "offset": _Offset()}, n_folds=3)
    return model.fit(*train, validation=val, ridges=[1e-8, 1e3])


def test_residual_learns_an_additive_term_the_dbm_cannot_represent(data, fitted):
    train, _, test = data
    prior = DBM(2, dtype=F64).fit(*train, ridge=1e-8)
    e_prior = nmse(prior.predict(*test[:3]), test[3])
    e = nmse(fitted.predict(*test[:3]), test[3])
    assert e_prior[0] > 0.02  # the third harmonic is visibly outside the DBM
    assert e[0] < 0.2 * e_prior[0]
    # torque 1 is exact for the prior: no residual there, its torques are the prior's
    assert fitted.choice_ == ["mlp", None] and float(fitted.shrink_[1]) == 0.0
    assert e[1] < 1e-8


def test_every_choice_is_made_on_validation(fitted):
    rec = fitted.validation_
    # the heavy ridge visibly hurts on validation
    assert (
        fitted.ridge_ == 1e-8 and rec["ridge_validation_mean_nmse"][1e3] > 10 * rec["ridge_validation_mean_nmse"][1e-8]
    )
    # the constant-offset candidate is never picked: it is worse than the prior alone on validation
    assert all(v > 1.0 for v in rec["residual_validation_nmse"]["offset"][1.0])
    assert "offset" not in fitted.choice_
    # the chosen combination is the per-torque best of the table (the prior alone included)
    for j in range(2):
        candidates = [rec["prior_validation_nmse"][j]] + [
            v[j] for table in rec["residual_validation_nmse"].values() for v in table.values()
        ]
        assert rec["validation_nmse"][j] == pytest.approx(min(candidates))
    assert rec["n_folds"] == 3


def test_a_residual_that_does_not_hold_on_validation_is_switched_off(data):
    """Train with the extra term, validate without it: the residual learns it, validation turns it off (the full
    residual; a small factor could still pay, since the prior absorbed part of the term)."""
    train, _, test = data
    val = _arm(250, 1, extra=False)
    model = ResidualDynamics(DBM(2, dtype=F64), _mlp(), shrink=(0.0, 1.0))
    model.fit(*train, validation=val, prior_options=dict(ridge=1e-8))
    assert model.choice_ == [None, None] and torch.all(model.shrink_ == 0)
    assert torch.allclose(model.predict(*test[:3]), model.prior.predict(*test[:3]))


def test_out_of_fold_residuals_are_larger_than_in_sample_ones(data):
    """A kernel prior with more parameters than rows nearly interpolates its rows: in-sample residuals understate."""
    q, qd, qdd, tau = (x[:30] for x in data[0])  # fewer rows than parameters (38)
    val = data[1]
    kw = dict(prior_options=dict(method="kernel", ridge=1e-6))
    prior = DBM(2, structure="full", friction=True, dtype=F64)
    inside = ResidualDynamics(prior, _Offset(), n_folds=1).fit(q, qd, qdd, tau, validation=val, **kw)
    oof = ResidualDynamics(prior, _Offset(), n_folds=4).fit(q, qd, qdd, tau, validation=val, **kw)
    assert inside.validation_["n_folds"] == 0 and oof.validation_["n_folds"] == 4
    assert oof.validation_["residual_train_rms"][0] > 10 * inside.validation_["residual_train_rms"][0]


def test_terms_are_the_priors_and_shapes_follow_the_inputs(data, fitted):
    _, _, test = data
    q, qd, qdd = (x[:12].reshape(3, 4, 2) for x in test[:3])
    assert fitted.predict(q, qd, qdd).shape == (3, 4, 2)
    assert torch.allclose(fitted.gravity(q), fitted.prior.gravity(q))
    assert torch.allclose(fitted.mass_matrix(q), fitted.prior.mass_matrix(q))
    assert fitted.n_parameters == fitted.prior.n_parameters + fitted.residuals["mlp"].n_parameters
    with pytest.raises(NotFittedError):
        ResidualDynamics(DBM(2, dtype=F64)).predict(q, qd, qdd)


def test_bad_arguments():
    with pytest.raises(TypeError):
        ResidualDynamics(torch.nn.Linear(2, 2))
    with pytest.raises(TypeError):
        ResidualDynamics(DBM(2), object())
    with pytest.raises(ValueError):
        ResidualDynamics(DBM(2), shrink=(-1.0,))
    with pytest.raises(ValueError):
        ResidualDynamics(DBM(2), combine="mean")


def test_blend_weights_a_learner_of_the_torques_against_the_prior(data):
    """A blend candidate is fitted to the torques: shrink a gives (1 - a) prior + a f."""

    class _Truth:
        """'learns' the exact torques of the arm (a stand-in for a perfect regressor)."""

        n_parameters = 0

        def fit(self, x, y):
            return self

        def predict(self, x):
            q, qdd = x[:, :2], x[:, 4:]
            t0 = (2 + torch.cos(q[:, 1])) * qdd[:, 0] + 9.81 * torch.cos(q[:, 0]) + 2 * torch.sin(3 * q[:, 0])
            return torch.stack([t0, 0.5 * qdd[:, 1] + 3 * torch.sin(q[:, 0] + q[:, 1])], 1)

    train, val, test = data
    model = ResidualDynamics(DBM(2, dtype=F64), {"truth": _Truth()}, blend=["truth"])
    model.fit(*train, validation=val, prior_options=dict(ridge=1e-8))
    assert model.choice_[0] == "truth" and float(model.shrink_[0]) == 1.0
    assert nmse(model.predict(*test[:3]), test[3])[0] < 1e-20
    with pytest.raises(ValueError):
        ResidualDynamics(DBM(2), blend=["nope"])
    # linear stacking on validation: weight 1 on the exact learner, 0 on a useless constant
    stacked = ResidualDynamics(
        DBM(2, dtype=F64), {"truth": _Truth(), "offset": _Offset()}, blend=["truth"], combine="stack"
    )
    stacked.fit(*train, validation=val, prior_options=dict(ridge=1e-8))
    assert stacked.choice_[0] == "stack" and stacked.choice_[1] is None
    assert stacked.coef_[:, 0].tolist() == pytest.approx([1.0, 0.0], abs=1e-4)
    assert nmse(stacked.predict(*test[:3]), test[3])[0] < 1e-8
    # the convex version: weights on a grid of tenths, >= 0, summing to at most 1
    convex = ResidualDynamics(
        DBM(2, dtype=F64), {"truth": _Truth(), "offset": _Offset()}, blend=["truth"], combine="simplex"
    )
    convex.fit(*train, validation=val, prior_options=dict(ridge=1e-8))
    assert convex.choice_ == ["simplex", None] and convex.coef_[:, 0].tolist() == [1.0, 0.0]
    assert convex.coef_[:, 1].tolist() == [0.0, 0.0]
