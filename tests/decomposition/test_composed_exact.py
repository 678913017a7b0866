"""Independent learning is exact from end-effector poses only, with the square root of the samples
(thesis ch. 5.4.1, 6.3.1): 8-dof arm from 2 * 3^4 + margin poses, 12-dof arm from 3 * 3^4 + margin."""

import math
import warnings

import pytest
import torch

from kbm_torch import KBM, UnderdeterminedWarning
from kbm_torch.data import sample_extra, sample_intra
from kbm_torch.decomposition import ComposedKBM, exploration_sets
from kbm_torch.robots import thesis_arm

F64 = torch.float64
DELTA = math.radians(45)  # thesis ch. 6.3: Theta_intra(45 deg)
MARGIN = 9


@pytest.fixture(scope="module")
def arm8():
    return thesis_arm(8, dtype=F64)


@pytest.fixture(scope="module")
def composed8(arm8):
    model = ComposedKBM(8, (4, 4), dtype=F64)
    return model.fit_independent(arm8, 3**4 + MARGIN, delta=DELTA, generator=torch.Generator().manual_seed(0))


def regions(dof, n=2000, seed=1):
    g = torch.Generator().manual_seed(seed)
    return {
        "inside": sample_intra(n, dof, DELTA, generator=g, dtype=F64),
        "outside": sample_extra(n, dof, DELTA, generator=g, dtype=F64),  # up to 135 deg
        "whole circle": sample_intra(n, dof, math.radians(175), generator=g, dtype=F64),
    }


# extrapolating +-45 deg data over the whole circle amplifies the rounding (measured here: 6.7e-8 for
# 8 dof, 1.8e-7 for 12 dof)
TOL = {"inside": 1e-8, "outside": 1e-8, "whole circle": 1e-6}


def test_two_part_decomposition_is_exact_from_2x3p4_samples(arm8, composed8):
    info = composed8.fit_info_
    assert info.n_samples == 1 + 2 * (3**4 + MARGIN) == 181
    assert float(info.position_error.max()) < 1e-12  # each part reproduces its targets
    for name, theta in regions(8).items():
        err = (composed8.pose(theta) - arm8.pose(theta)).abs().max()
        assert err < TOL[name], name


def test_a_single_kbm_on_the_same_samples_is_far_off(arm8, composed8):
    # the same number of poses (181), spread over all 8 joints; 3^8 = 6561 would determine it.
    # Below 3^8 samples KBM.fit returns a minimum-norm interpolant (an eigendecomposition of the
    # 6561 x 6561 Gram matrix, minutes here); the minimum-norm solution of the 181 x 6561 basis
    # rows is such an interpolant, computed directly.
    g = torch.Generator().manual_seed(2)
    theta = sample_intra(composed8.fit_info_.n_samples, 8, DELTA, generator=g, dtype=F64)
    single = KBM(8, 3, dtype=F64)
    rows = single.basis_rows(theta)  # (181, 6561)
    cp = torch.linalg.lstsq(rows, arm8.position(theta), driver="gelsd").solution  # (6561, 3)
    assert (rows @ cp - arm8.position(theta)).abs().max() < 1e-9  # it interpolates its samples
    test = regions(8, n=500)["inside"]
    single_err = (single.basis_rows(test) @ cp - arm8.position(test)).norm(dim=-1).mean()
    composed_err = (composed8.position(test) - arm8.position(test)).norm(dim=-1).mean()
    assert single_err > 0.05  # metres: several cm off, inside the training box
    assert composed_err < 1e-9
    assert single_err / composed_err > 1e7


@pytest.mark.slow
def test_single_kbm_with_3p8_samples_is_exact(arm8):
    # the counter-check: what the single model needs (the thesis's comparison, 6561 vs 181)
    g = torch.Generator().manual_seed(3)
    theta = sample_intra(3**8 + 200, 8, DELTA, generator=g, dtype=F64)
    single = KBM(8, 3, dtype=F64).fit(theta, arm8.position(theta))
    test = regions(8, n=500)["inside"]
    assert (single.predict(test) - arm8.position(test)).abs().max() < 1e-6


def test_triple_decomposition_of_a_12_dof_arm():
    arm = thesis_arm(12, dtype=F64)
    model = ComposedKBM(12, (4, 4, 4), dtype=F64)
    model.fit_independent(arm, 3**4 + MARGIN, delta=DELTA, generator=torch.Generator().manual_seed(4))
    assert model.fit_info_.n_samples == 1 + 3 * (3**4 + MARGIN) == 271  # vs 3^12 = 531441 for one KBM
    for name, theta in regions(12, n=1000).items():
        assert (model.pose(theta) - arm.pose(theta)).abs().max() < TOL[name], name


def test_measured_sets_and_fk_forms_agree(arm8, composed8):
    # a real robot: draw the sets, visit them, record poses, fit
    sets = exploration_sets(arm8, (4, 4), 3**4 + MARGIN, delta=DELTA, generator=torch.Generator().manual_seed(0))
    model = ComposedKBM(8, (4, 4), dtype=F64).fit_independent(sets, arm8.pose(sets.theta))
    theta = regions(8, n=200)["outside"]
    assert torch.allclose(model.pose(theta), composed8.pose(theta), atol=1e-12)
    # a plain callable fk works too
    model = ComposedKBM(8, dtype=F64).fit_independent(
        arm8.fk, n_per_part=3**4 + MARGIN, delta=DELTA, generator=torch.Generator().manual_seed(0)
    )
    assert torch.allclose(model.pose(theta), composed8.pose(theta), atol=1e-12)


def test_independent_parts_are_the_thesis_k1_k2(arm8, composed8):
    # k1(xi) = k(xi, mu~), k2(mu) = k(xi~, mu~)^-1 k(xi~, mu) (eq. 5.3, 5.5), reference 0
    theta = regions(8, n=100)["outside"]
    zeros = torch.zeros_like(theta[:, :4])
    n1, n2 = composed8.part_poses(theta)
    k_ref = arm8.pose(torch.zeros(8, dtype=F64))
    assert (n1 - arm8.pose(torch.cat((theta[:, :4], zeros), 1))).abs().max() < 1e-9
    assert (n2 - torch.linalg.inv(k_ref) @ arm8.pose(torch.cat((zeros, theta[:, 4:]), 1))).abs().max() < 1e-9


def test_reference_off_centre_and_uneven_splits():
    arm = thesis_arm(7, dtype=F64)
    ref = torch.linspace(-0.5, 0.4, 7, dtype=F64)
    model = ComposedKBM(7, (3, 4), dtype=F64)
    model.fit_independent(
        arm, (3**3 + 5, 3**4 + 5), reference=ref, delta=DELTA, generator=torch.Generator().manual_seed(5)
    )
    assert torch.equal(model.reference, ref)
    theta = regions(7, n=500)["outside"]
    assert (model.pose(theta) - arm.pose(theta)).abs().max() < 1e-8


@pytest.mark.parametrize("shape", [(), (10,), (4, 5)])
def test_batch_shapes(composed8, arm8, shape):
    g = torch.Generator().manual_seed(6)
    theta = sample_intra(max(1, math.prod(shape)), 8, DELTA, generator=g, dtype=F64).reshape(*shape, 8)
    assert composed8.pose(theta).shape == (*shape, 4, 4)
    assert composed8.position(theta).shape == (*shape, 3)
    assert composed8(theta).shape == (*shape, 3)
    assert composed8.jacobian(theta).shape == (*shape, 3, 8)
    assert composed8.pose_jacobian(theta).shape == (*shape, 6, 8)
    flat = theta.reshape(-1, 8)
    loop = torch.stack([composed8.position(t) for t in flat]).reshape(*shape, 3)
    assert torch.allclose(composed8.position(theta), loop, atol=1e-14)


def test_float32(arm8):
    arm = thesis_arm(8, dtype=torch.float32)
    model = ComposedKBM(8, dtype=torch.float32)
    model.fit_independent(arm, 3**4 + MARGIN, delta=DELTA, generator=torch.Generator().manual_seed(0))
    theta = regions(8, n=500)["inside"].float()
    assert model.pose(theta).dtype == torch.float32
    assert (model.position(theta) - arm.position(theta)).abs().max() < 2e-3  # float32 normal equations
    assert (model.jacobian(theta) - arm.position_jacobian(theta)).abs().max() < 2e-2


def test_fit_kwargs_reach_the_parts(arm8):
    # e.g. PLS-1 (thesis ch. 4.2) for the parts: with e_max = 0 it equals LLMS
    model = ComposedKBM(8, dtype=F64)
    model.fit_independent(
        arm8, 3**4 + MARGIN, delta=DELTA, generator=torch.Generator().manual_seed(0), method="pls", e_max=0.0
    )
    assert all(type(p.fit_info_).__name__ == "PLSInfo" for p in model.parts)
    theta = regions(8, n=200)["inside"]
    # PLS-1 is a Krylov method on B^T B (condition ~5e7 for these 4-joint parts on +-45 deg samples), so it
    # reaches the LLMS solution only to about cond * eps = 1e-8 relative per coefficient, amplified by its
    # loss of orthogonality and the 8-joint composition: measured below 1e-6 on one CPU, 2.2e-6 on
    # another, against 6e-14 for the default exact fit of the same parts.
    assert (model.pose(theta) - arm8.pose(theta)).abs().max() < 1e-5


def test_state_dict_round_trip_and_to(composed8):
    clone = ComposedKBM(8, (4, 4), dtype=F64)
    clone.load_state_dict(composed8.state_dict())
    theta = regions(8, n=50)["outside"]
    assert torch.equal(clone.pose(theta), composed8.pose(theta))
    f32 = clone.to(torch.float32)
    assert f32.reference.dtype == torch.float32 and f32.parts[0].control_points.dtype == torch.float32
    assert (f32.position(theta.float()).double() - composed8.position(theta)).abs().max() < 1e-4


def test_fewer_samples_than_a_part_needs_warns(arm8):
    model = ComposedKBM(8, dtype=F64)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model.fit_independent(arm8, 40, delta=DELTA, generator=torch.Generator().manual_seed(0))
    assert any(issubclass(w.category, UnderdeterminedWarning) for w in caught)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda():
    arm = thesis_arm(8, dtype=F64, device="cuda")
    model = ComposedKBM(8, dtype=F64, device="cuda")
    model.fit_independent(arm, 3**4 + MARGIN, delta=DELTA, generator=torch.Generator(device="cuda").manual_seed(0))
    theta = regions(8, n=200)["outside"].cuda()
    assert model.pose(theta).device.type == "cuda"
    assert (model.pose(theta) - arm.pose(theta)).abs().max() < 1e-8
    assert (model.jacobian(theta) - arm.jacobian(theta)[:, :3]).abs().max() < 1e-8
    th = sample_intra(100, 8, math.radians(45), dtype=F64).cuda()
    model.partial_fit(th, arm.pose(th), parts=[-1])
    assert model.fit_info_.position_error.device.type == "cuda"
