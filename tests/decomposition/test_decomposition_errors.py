"""Bad input gets a clear error: what was expected, what came, what to do."""

import pytest
import torch

from kbm_torch import NotFittedError
from kbm_torch.data import sample_intra
from kbm_torch.decomposition import ComposedKBM, exploration_sets
from kbm_torch.robots import thesis_arm

F64 = torch.float64


@pytest.fixture(scope="module")
def arm():
    return thesis_arm(4, dtype=F64)


@pytest.fixture(scope="module")
def fitted(arm):
    return ComposedKBM(4, (2, 2), dtype=F64).fit_independent(
        arm, 12, delta=0.8, generator=torch.Generator().manual_seed(0)
    )


@pytest.mark.parametrize(
    "dof, splits, match",
    [
        (8, (4, 3), "sum to 7 joints, but dof = 8"),
        (8, (4, 0, 4), "empty part"),
        (8, (8,), "at least two parts"),
        (8, 9, r"number of parts in \[2, dof = 8\]"),
        (1, None, "dof as an int >= 2"),
        (8, (4.0, 4.0), TypeError),
        (8, "44", TypeError),
    ],
)
def test_bad_splits(dof, splits, match):
    error = match if isinstance(match, type) else ValueError
    with pytest.raises(error, match=None if isinstance(match, type) else match):
        ComposedKBM(dof, splits)


def test_default_splits():
    assert ComposedKBM(8).splits == (4, 4)
    assert ComposedKBM(7).splits == (4, 3)
    assert ComposedKBM(12, 3).splits == (4, 4, 4)


def test_bad_theta(fitted):
    with pytest.raises(ValueError, match=r"expected theta of shape \(\.\.\., 4\)"):
        fitted.pose(torch.zeros(3, 5, dtype=F64))
    with pytest.raises(ValueError, match="non-finite"):
        fitted.position(torch.tensor([0.0, float("nan"), 0.0, 0.0], dtype=F64))
    with pytest.raises(TypeError, match="dtype"):
        fitted.jacobian(torch.zeros(4, dtype=torch.float32))


def test_unfitted_model_says_so():
    with pytest.raises(NotFittedError, match="not fitted"):
        ComposedKBM(4, (2, 2)).pose(torch.zeros(4))


def test_bad_poses_for_partial_fit(fitted, arm):
    theta = sample_intra(5, 4, 0.5, generator=torch.Generator().manual_seed(1), dtype=F64)
    poses = arm.pose(theta)
    with pytest.raises(ValueError, match="same leading"):
        fitted.partial_fit(theta, poses[:4])
    with pytest.raises(ValueError, match=r"\(\.\.\., 4, 4\)"):
        fitted.partial_fit(theta, poses[..., :3, 3])
    scaled = poses.clone()
    scaled[:, :3, :3] *= 1.1
    with pytest.raises(ValueError, match="orthonormal"):
        fitted.partial_fit(theta, scaled)
    bad = poses.clone()
    bad[0, 0, 0] = float("inf")
    with pytest.raises(ValueError, match="non-finite"):
        fitted.partial_fit(theta, bad)
    with pytest.raises(TypeError, match="dtype"):
        fitted.partial_fit(theta, poses.float())


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        (dict(lr=0.0), ValueError, "lr as a finite number > 0"),
        (dict(lr=float("nan")), ValueError, "lr as a finite number > 0"),
        (dict(lr=2.5), ValueError, r"\(0, 2\)"),  # the KBM's own NLMS check
        (dict(ratio=1.5), ValueError, r"nu in \(0, 1\)"),
        (dict(ratio="half"), ValueError, "'auto'"),
        (dict(ratio=(0.5, 0.6)), ValueError, "summing to 1"),
        (dict(ratio=(1.0,)), ValueError, "one share per learning part"),
        (dict(parts=[]), ValueError, "parts is empty"),
        (dict(parts=[2]), ValueError, r"part indices in \[0, 2\)"),
        (dict(parts=[0, 0]), ValueError, "twice"),
        (dict(parts=[1], ratio=0.3), ValueError, "whole error"),
        (dict(chunk=0), ValueError, "chunk as an int >= 1"),
    ],
)
def test_bad_learning_options(fitted, arm, kwargs, error, match):
    theta = sample_intra(3, 4, 0.5, generator=torch.Generator().manual_seed(2), dtype=F64)
    with pytest.raises(error, match=match):
        fitted.partial_fit(theta, arm.pose(theta), **kwargs)


def test_a_scalar_ratio_needs_two_learning_parts():
    arm = thesis_arm(6, dtype=F64)
    model = ComposedKBM(6, 3, dtype=F64).init_identity()
    theta = sample_intra(3, 6, 0.5, dtype=F64)
    with pytest.raises(ValueError, match="between two parts"):
        model.partial_fit(theta, arm.pose(theta), ratio=0.5)
    model.partial_fit(theta, arm.pose(theta), ratio=0.5, parts=[0, 2])  # two of three learn: fine
    assert model.fit_info_.shares == (0.5, 0.5)


def test_an_unfitted_part_that_does_not_learn(arm):
    theta = sample_intra(3, 4, 0.5, dtype=F64)
    with pytest.raises(RuntimeError, match="part 0 is not fitted"):
        ComposedKBM(4, (2, 2), dtype=F64).partial_fit(theta, arm.pose(theta), parts=[1])


def test_bad_fit_independent_calls(arm, fitted):
    sets = exploration_sets(arm, (2, 2), 12, delta=0.8)
    model = ComposedKBM(4, (2, 2), dtype=F64)
    with pytest.raises(ValueError, match="needs the poses"):
        model.fit_independent(sets)
    with pytest.raises(ValueError, match="pass them with an fk"):
        model.fit_independent(sets, arm.pose(sets.theta), delta=0.5)
    with pytest.raises(ValueError, match="needs n_per_part"):
        model.fit_independent(arm, delta=0.5)
    with pytest.raises(TypeError, match="ExplorationSets"):
        model.fit_independent(42, 10, delta=0.5)
    with pytest.raises(ValueError, match="splits"):
        ComposedKBM(4, (1, 3), dtype=F64).fit_independent(sets, arm.pose(sets.theta))
    with pytest.raises(TypeError, match="fk must return a tensor"):
        model.fit_independent(lambda t: t.tolist(), 12, delta=0.5)
    with pytest.raises(ValueError, match="give delta or low/high"):
        model.fit_independent(arm.fk, 12)  # a bare callable has no joint limits
    noisy = arm.pose(sets.theta)
    noisy[:, :3, :3] += 1e-3
    with pytest.raises(ValueError, match="project noisy measurements"):
        model.fit_independent(sets, noisy)


def test_normalise_checks_the_reference(fitted):
    with pytest.raises(ValueError, match=r"theta of shape \(\.\.\., 4\)|reference of shape"):
        fitted.normalise(torch.zeros(3, dtype=F64))
    with pytest.raises(ValueError, match=r"reference of shape \(4,\)"):
        fitted.normalise(torch.zeros(2, 4, dtype=F64))
