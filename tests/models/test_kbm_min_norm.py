"""Fewer samples than control points: fit() takes the (n, n) kernel route; it must give the same
minimum-norm solution as the (P, P) normal equations of fit_from_statistics."""

import math
import warnings

import pytest
import torch

from kbm_torch import KBM, UnderdeterminedWarning
from kbm_torch.data import sample_intra
from kbm_torch.robots import thesis_arm


def _statistics_fit(theta, x, dof, dtype):
    m = KBM(dof, 3, dtype=dtype).set_feature_map(theta)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UnderdeterminedWarning)
        return m.fit_from_statistics(m.fit_statistics(theta, x))


@pytest.mark.parametrize("dof,n", [(3, 5), (3, 26), (4, 40), (5, 200)])
def test_kernel_route_equals_normal_equations(dof, n, gen):
    arm = thesis_arm(dof, dtype=torch.float64)
    theta = sample_intra(n, dof, math.radians(60), generator=gen, dtype=torch.float64)
    x = arm.position(theta)
    with pytest.warns(UnderdeterminedWarning, match=f"{n} samples for {3**dof} parameters"):
        fast = KBM(dof, 3, dtype=torch.float64).fit(theta, x)
    ref = _statistics_fit(theta, x, dof, torch.float64)
    assert fast.fit_info_.method == "eigh" and fast.fit_info_.rank == n
    scale = ref.control_points.abs().max()
    assert (fast.control_points - ref.control_points).abs().max() < 1e-7 * scale
    test = sample_intra(300, dof, math.pi, generator=gen, dtype=torch.float64)
    assert (fast.predict(test) - ref.predict(test)).abs().max() < 1e-7 * scale
    assert (fast.predict(theta) - x).abs().max() < 1e-9  # interpolates its samples
    assert fast.fit_info_.rms_residual.max() < 1e-9


def test_kernel_route_handles_duplicate_samples(gen):
    # Rank below n: repeated configurations; the minimum-norm solution still interpolates.
    arm = thesis_arm(3, dtype=torch.float64)
    theta = sample_intra(8, 3, 1.0, generator=gen, dtype=torch.float64).repeat(2, 1)  # 16 rows, rank 8
    with pytest.warns(UnderdeterminedWarning):
        m = KBM(3, 3, dtype=torch.float64).fit(theta, arm.position(theta))
    assert m.fit_info_.rank == 8
    assert (m.predict(theta) - arm.position(theta)).abs().max() < 1e-9


def test_kernel_route_float32(gen):
    arm = thesis_arm(3, dtype=torch.float64)
    theta = sample_intra(20, 3, 1.0, generator=gen, dtype=torch.float64)
    x = arm.position(theta)
    with pytest.warns(UnderdeterminedWarning):
        m = KBM(3, 3, dtype=torch.float32).fit(theta.float(), x.float())
    assert m.control_points.dtype == torch.float32
    assert (m.predict(theta.float()) - x.float()).abs().max() < 1e-4
