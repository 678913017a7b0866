"""Pluggable sub-models: any learner with fit / predict (/ partial_fit) works as a part."""

import math

import pytest
import torch

from kbm_torch import KBM
from kbm_torch.data import sample_extra, sample_intra
from kbm_torch.decomposition import ComposedKBM
from kbm_torch.robots import thesis_arm

F64 = torch.float64
DELTA = math.radians(45)


class TrigRegressor:
    """Not an nn.Module, no jacobian / basis_rows / init_from: least squares and NLMS on the
    tensor-product features {1, cos, sin}^d (the KBM's function space in other coordinates)."""

    def __init__(self, dof):
        self.dof = dof
        self.coef = None

    def features(self, theta):
        out = torch.ones(*theta.shape[:-1], 1, dtype=theta.dtype, device=theta.device)
        for j in range(self.dof):
            t = theta[..., j : j + 1]
            trig = torch.cat((torch.ones_like(t), t.cos(), t.sin()), -1)  # (..., 3)
            out = (out[..., :, None] * trig[..., None, :]).flatten(-2)
        return out  # (..., 3**dof)

    def fit(self, theta, x):
        self.coef = torch.linalg.lstsq(self.features(theta), x).solution
        return self

    def predict(self, theta):
        return self.features(theta) @ self.coef

    def partial_fit(self, theta, x, lr=1.0):
        if self.coef is None:
            self.coef = torch.zeros(3**self.dof, x.shape[-1], dtype=x.dtype)
        for phi, target in zip(self.features(theta), x):
            self.coef += lr * torch.outer(phi, target - phi @ self.coef) / (phi @ phi)
        return self


@pytest.fixture(scope="module")
def arm():
    return thesis_arm(6, dtype=F64)


def test_a_plain_learner_decomposes_exactly(arm):
    model = ComposedKBM(6, (3, 3), submodel=TrigRegressor, dtype=F64)
    assert isinstance(model.parts, tuple) and all(isinstance(p, TrigRegressor) for p in model.parts)
    model.fit_independent(arm, 40, delta=DELTA, generator=torch.Generator().manual_seed(0))
    theta = sample_extra(300, 6, DELTA, generator=torch.Generator().manual_seed(1), dtype=F64)
    assert (model.pose(theta) - arm.pose(theta)).abs().max() < 1e-8
    # no analytic Jacobian: central differences of predict, then the product rule
    assert (model.jacobian(theta) - arm.position_jacobian(theta)).abs().max() < 1e-7


def test_a_plain_learner_learns_concurrently_and_from_scratch(arm):
    model = ComposedKBM(6, (3, 3), submodel=TrigRegressor, dtype=F64)
    theta = sample_intra(1500, 6, math.radians(90), generator=torch.Generator().manual_seed(2), dtype=F64)
    model.partial_fit(theta, arm.pose(theta))  # identity start by fit() on a grid; "auto" = equal shares here
    info = model.fit_info_
    assert float(info.position_error[:10].mean()) > 0.3
    assert float(info.position_error[-100:].mean()) < 0.1 * float(info.position_error[:10].mean())  # measured 0.04


def test_kbm_variants_as_parts(arm):
    model = ComposedKBM(6, (3, 3), submodel=lambda d: KBM(d, 12, variant="spline", dtype=F64), dtype=F64)
    model.fit_independent(arm, 40, delta=DELTA, generator=torch.Generator().manual_seed(0))
    theta = sample_extra(200, 6, DELTA, generator=torch.Generator().manual_seed(1), dtype=F64)
    assert (model.pose(theta) - arm.pose(theta)).abs().max() < 1e-8
    assert all(p.variant == "spline" for p in model.parts)


def test_a_baseline_learner_without_partial_fit(arm):
    from kbm_torch.baselines.mlp import MLPRegressor

    model = ComposedKBM(6, (3, 3), submodel=lambda d: MLPRegressor(hidden=16, max_epochs=20, patience=5), dtype=F64)
    model.fit_independent(arm, 40, delta=DELTA, generator=torch.Generator().manual_seed(0))
    theta = sample_intra(20, 6, DELTA, generator=torch.Generator().manual_seed(1), dtype=F64)
    pose = model.pose(theta)
    assert pose.shape == (20, 4, 4) and pose.dtype == F64 and bool(torch.isfinite(pose).all())
    with pytest.raises(TypeError, match="no partial_fit"):
        model.partial_fit(theta, arm.pose(theta))


def test_bad_factories(arm):
    with pytest.raises(TypeError, match=r"without fit\(\) and predict\(\)"):
        ComposedKBM(6, (3, 3), submodel=lambda d: object())
    model = ComposedKBM(6, (3, 3), submodel=lambda d: KBM(d, 3, dtype=F64), dtype=F64)
    with pytest.raises(ValueError, match="12"):  # a 3-output part cannot take pose targets
        model.fit_independent(arm, 40, delta=DELTA)
    model = ComposedKBM(
        6, (3, 3), submodel=lambda d: KBM(d, 3, dtype=F64).init_from(lambda t: t[:, :3].cos()), dtype=F64
    )
    with pytest.raises(ValueError, match="must predict 12 pose features"):
        model.pose(torch.zeros(6, dtype=F64))
