"""Concurrent learning (thesis Alg. 16, corrected) and the constant-offset ambiguity (eq. 5.15)."""

import copy
import math

import pytest
import torch

from kbm_torch.data import sample_intra
from kbm_torch.decomposition import ComposedKBM, ConcurrentFitInfo
from kbm_torch.robots import thesis_arm

F64 = torch.float64
WIDE = math.radians(90)  # NLMS of the Bezier parts converges quickly on a wide region


@pytest.fixture(scope="module")
def arm4():
    return thesis_arm(4, dtype=F64)


@pytest.fixture(scope="module")
def independent4(arm4):
    model = ComposedKBM(4, (2, 2), dtype=F64)
    return model.fit_independent(arm4, 15, delta=WIDE, generator=torch.Generator().manual_seed(0))


def samples(arm, n, seed, delta=WIDE):
    theta = sample_intra(n, arm.dof, delta, generator=torch.Generator().manual_seed(seed), dtype=F64)
    return theta, arm.pose(theta)


def max_error(model, arm, seed=99):
    theta, poses = samples(arm, 500, seed)
    return float((model.position(theta) - poses[..., :3, 3]).norm(dim=-1).max())


def part_difference(a, b, arm, seed=98):
    theta, _ = samples(arm, 300, seed)
    return max(float((p - q).abs().max()) for p, q in zip(a.part_poses(theta), b.part_poses(theta)))


def test_identity_start(arm4):
    model = ComposedKBM(4, (2, 2), dtype=F64).init_identity()
    theta, _ = samples(arm4, 5, 1)
    assert torch.allclose(model.pose(theta), torch.eye(4, dtype=F64).expand(5, 4, 4), atol=1e-14)


def test_from_scratch_converges_to_the_decomposition(arm4, independent4):
    # unfitted parts start as the identity pose (zero control points would be singular)
    model = ComposedKBM(4, (2, 2), dtype=F64)
    theta, poses = samples(arm4, 1000, 2)
    model.partial_fit(theta, poses)
    info = model.fit_info_
    assert isinstance(info, ConcurrentFitInfo) and info.n_samples == 1000 and info.parts == (0, 1)
    assert float(info.position_error[0]) > 0.1  # it started far off (identity parts)
    final = max_error(model, arm4)
    assert final < 1e-3 * max_error(ComposedKBM(4, (2, 2), dtype=F64).init_identity(), arm4)  # 3 orders
    assert float(info.position_error[-100:].max()) < 1e-3  # the prequential error fell as well
    # eq. 5.15: the parts are k1 C^-1, C k2 with some C != I ...
    c = model.part_poses(torch.zeros(4, dtype=F64))[1]
    assert float((c - torch.eye(4, dtype=F64)).abs().max()) > 1e-2
    # ... and normalise() removes C without changing the composite
    before = model.pose(theta)
    model.normalise()
    assert (model.pose(theta) - before).abs().max() < 1e-12
    assert (model.part_poses(torch.zeros(4, dtype=F64))[1] - torch.eye(4, dtype=F64)).abs().max() < 1e-12
    assert part_difference(model, independent4, arm4) < 1e-3  # the independent decomposition, found online


@pytest.mark.parametrize("ratio", ["auto", 0.5])
def test_from_a_perturbed_independent_fit(arm4, independent4, ratio):
    model = copy.deepcopy(independent4)
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():
        for p in model.parts:
            p.control_points.add_(0.003 * torch.randn(p.control_points.shape, generator=g, dtype=F64))
    start = max_error(model, arm4)
    theta, poses = samples(arm4, 800, 4)
    model.partial_fit(theta, poses, ratio=ratio)
    assert model.fit_info_.shares == ("auto" if ratio == "auto" else (0.5, 0.5))
    assert max_error(model, arm4) < 1e-2 * start  # measured: 8e-5 (auto), 1.5e-3 (0.5) of the start
    assert part_difference(model.normalise(), independent4, arm4) < 1e-3


def test_constant_offset_ambiguity(arm4, independent4):
    # n1 C^-1, C n2 compose to the same kinematics for any C; normalise restores k1, k2
    model = copy.deepcopy(independent4)
    c = independent4.pose(torch.tensor([0.3, -1.0, 0.7, 2.0], dtype=F64))  # some rigid transform
    with torch.no_grad():
        model.gauge_right[0] = torch.linalg.inv(c)
        model.gauge_left[1] = c
    theta, poses = samples(arm4, 200, 5)
    assert (model.pose(theta) - poses).abs().max() < 1e-9  # n1 n2 = k regardless of C
    assert part_difference(model, independent4, arm4) > 0.1
    model.normalise()
    assert part_difference(model, independent4, arm4) < 1e-9
    assert (model.pose(theta) - poses).abs().max() < 1e-9


def test_normalise_at_another_reference(arm4, independent4):
    ref = torch.tensor([0.2, -0.4, 0.6, -0.8], dtype=F64)
    model = copy.deepcopy(independent4).normalise(ref)
    assert torch.equal(model.reference, ref)
    other = ComposedKBM(4, (2, 2), dtype=F64)
    other.fit_independent(arm4, 15, reference=ref, delta=WIDE, generator=torch.Generator().manual_seed(6))
    assert part_difference(model, other, arm4) < 1e-9


def test_three_parts_learn_concurrently():
    arm = thesis_arm(6, dtype=F64)
    exact = ComposedKBM(6, 3, dtype=F64).fit_independent(
        arm, 15, delta=WIDE, generator=torch.Generator().manual_seed(7)
    )
    model = copy.deepcopy(exact)
    g = torch.Generator().manual_seed(8)
    with torch.no_grad():
        for p in model.parts:
            p.control_points.add_(0.003 * torch.randn(p.control_points.shape, generator=g, dtype=F64))
    start = max_error(model, arm)
    theta, poses = samples(arm, 900, 9)
    model.partial_fit(theta, poses, ratio=(0.4, 0.3, 0.3))
    assert max_error(model, arm) < 2e-2 * start  # measured: 7.5e-3 of the start
    assert part_difference(model.normalise(), exact, arm) < 1e-3


def test_chunks_of_samples_also_converge(arm4, independent4):
    model = ComposedKBM(4, (2, 2), dtype=F64)
    theta, poses = samples(arm4, 1000, 2)
    model.partial_fit(theta, poses, chunk=10)
    assert max_error(model, arm4) < 1e-3


def test_float32(arm4):
    arm = thesis_arm(4, dtype=torch.float32)
    model = ComposedKBM(4, (2, 2), dtype=torch.float32)
    theta = sample_intra(600, 4, WIDE, generator=torch.Generator().manual_seed(2))
    model.partial_fit(theta, arm.pose(theta))
    test = sample_intra(300, 4, WIDE, generator=torch.Generator().manual_seed(3))
    assert model.fit_info_.position_error.dtype == torch.float32
    assert float((model.position(test) - arm.position(test)).norm(dim=-1).max()) < 1e-2


@pytest.mark.slow
def test_fixed_shares_can_diverge_where_auto_converges():
    # 8-dof arm, +-90 deg: |phi|^2 of a 4-joint Bezier part spans 0.015 .. 124 over the region
    arm = thesis_arm(8, dtype=F64)
    g = torch.Generator().manual_seed(0)
    base = ComposedKBM(8, dtype=F64).fit_independent(arm, 90, delta=math.radians(45), generator=g)
    rows = base.parts[0].basis_rows(sample_intra(2000, 4, WIDE, generator=g, dtype=F64)).pow(2).sum(1)
    assert float(rows.max() / rows.min()) > 1e3
    with torch.no_grad():
        for p in base.parts:
            p.control_points.add_(0.001 * torch.randn(p.control_points.shape, generator=g, dtype=F64))
    start = max_error(base, arm)
    theta, poses = samples(arm, 1500, 10)
    fixed = copy.deepcopy(base).partial_fit(theta, poses, ratio=0.5)
    auto = copy.deepcopy(base).partial_fit(theta, poses, ratio="auto")
    assert max_error(fixed, arm) > start  # diverged
    assert max_error(auto, arm) < 0.2 * start
