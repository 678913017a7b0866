"""The simulated real robot (kbm_torch.calibration.RealRobot): its errors against outside truth (the
nominal URDF's FK, Pinocchio's gravity, torch statistics) and its input checks."""

import importlib.util
import math

import pytest
import torch

from conftest import DTYPES
from kbm_torch.baselines.dh_kinematics import PANDA_MODIFIED_DH
from kbm_torch.calibration import RealRobot, compliance_for_deflection, dh_description, register
from kbm_torch.robots import from_dh, panda

F64 = torch.float64
pinocchio = pytest.importorskip("pinocchio")


@pytest.fixture(scope="module")
def arm():
    return panda(dtype=F64)


def exact(arm, **kw):
    """A real robot with no error at all (unless ``kw`` adds some)."""
    opts = dict(length_std=0.0, angle_std=0.0, offset_std=0.0, noise_std=0.0, outlier_fraction=0.0)
    opts.update(kw)
    opts.setdefault("frame", torch.eye(4, dtype=F64))
    opts.setdefault("marker", torch.zeros(3, dtype=F64))
    return RealRobot(arm, PANDA_MODIFIED_DH, generator=torch.Generator().manual_seed(3), **opts)


def homogeneous(point):
    return torch.cat((point, torch.ones(*point.shape[:-1], 1, dtype=point.dtype)), dim=-1)


@pytest.mark.parametrize("dtype", DTYPES)
def test_without_errors_the_real_robot_is_the_nominal_urdf(arm, dtype):
    real = exact(arm)
    q = real.sample(50)
    got = real.true_position(q.to(dtype))
    assert got.dtype == dtype
    tol = 1e-12 if dtype == F64 else 1e-5
    torch.testing.assert_close(got.double(), arm.position(q), atol=tol, rtol=0)
    torch.testing.assert_close(real.measure(q.to(dtype)).double(), arm.position(q), atol=tol, rtol=0)


def test_frame_and_marker_are_applied_and_registration_recovers_them(arm):
    gen = torch.Generator().manual_seed(7)
    frame = torch.eye(4, dtype=F64)
    frame[:3, :3] = torch.linalg.qr(torch.randn(3, 3, generator=gen, dtype=F64))[0]
    if torch.linalg.det(frame[:3, :3]) < 0:
        frame[:3, 0] *= -1
    frame[:3, 3] = torch.tensor([1.5, -0.3, 0.8], dtype=F64)
    marker = torch.tensor([0.02, -0.04, 0.11], dtype=F64)
    real = exact(arm, frame=frame, marker=marker)
    q = real.sample(40)
    expected = (frame @ arm.pose(q) @ homogeneous(marker))[:, :3]  # (40, 3), the URDF's FK
    torch.testing.assert_close(real.true_position(q), expected, atol=1e-12, rtol=0)
    reg = register(arm, q, real.measure(q))
    torch.testing.assert_close(reg.base, frame, atol=1e-9, rtol=0)
    torch.testing.assert_close(reg.marker, marker, atol=1e-9, rtol=0)


def test_random_frame_and_marker_are_a_rigid_transform_and_a_small_point(arm):
    real = RealRobot(arm, PANDA_MODIFIED_DH, generator=torch.Generator().manual_seed(1), marker_std=0.05)
    r = real.frame[:3, :3]
    torch.testing.assert_close(r.T @ r, torch.eye(3, dtype=F64), atol=1e-12, rtol=0)
    assert abs(float(torch.linalg.det(r)) - 1) < 1e-12
    assert 0 < float(real.marker.norm()) < 0.5


def test_geometric_errors_have_the_requested_size(arm):
    real = RealRobot(
        arm,
        PANDA_MODIFIED_DH,
        generator=torch.Generator().manual_seed(2),
        length_std=1e-3,
        angle_std=math.radians(0.3),
        offset_std=math.radians(0.5),
    )
    nominal = dh_description(PANDA_MODIFIED_DH)
    for key, std in (("a", 1e-3), ("d", 1e-3), ("alpha", math.radians(0.3)), ("offset", math.radians(0.5))):
        err = real.true_dh[key] - nominal[key]
        assert bool((err != 0).all()) and float(err.abs().max()) < 5 * std
    q = real.sample(200)
    # the true geometry is a from_dh robot of the perturbed table; it differs from the nominal by mm
    gap = (real.true_robot.position(q) - arm.position(q)).norm(dim=-1)
    assert 1e-3 < float(gap.mean()) < 0.05


def test_gravity_deflection_is_compliance_times_pinocchio_torque_and_lowers_the_tool(arm):
    real = exact(arm, offset_std=math.radians(0.5), tool_deflection=0.01)
    q = real.sample(30)
    offsets = real.true_dh["offset"] - dh_description(PANDA_MODIFIED_DH)["offset"]
    model = pinocchio.buildModelFromXML(arm.urdf)  # the full Panda (fingers locked at 0 below)
    reduced = pinocchio.buildReducedModel(
        model,
        [model.getJointId(n) for n in list(model.names)[1:] if n not in arm.joint_names],
        pinocchio.neutral(model),
    )
    data = reduced.createData()
    g = torch.stack(
        [torch.from_numpy(pinocchio.computeGeneralizedGravity(reduced, data, (qi + offsets).numpy())) for qi in q]
    )
    torch.testing.assert_close(real.deflection(q), -real.compliance * g, atol=1e-12, rtol=1e-10)
    # the frame is the identity: gravity (-z) pulls the tool down on average
    moved = real.true_position(q) - real._position64(q, compliance=False)
    assert float(moved[:, 2].mean()) < 0


def test_compliance_is_scaled_to_the_target_tool_deflection(arm):
    real = exact(arm, tool_deflection=0.01)
    assert bool((real.compliance > 0).all()) and float(real.compliance.std()) < 1e-15  # equal per joint
    q = real.sample(2000, generator=torch.Generator().manual_seed(11))
    rms = float(real.tool_deflection(q).pow(2).mean().sqrt())
    assert 0.009 < rms < 0.011  # new poses of the same range: close to the 10 mm of the scaling set
    theta = real.sample(300)
    c = compliance_for_deflection(real, 0.015, theta, shape=torch.arange(1.0, 8.0))
    ratio = c / torch.arange(1.0, 8.0, dtype=F64)
    torch.testing.assert_close(ratio, ratio[0].expand(7), rtol=1e-12, atol=0)
    real.compliance = c
    assert abs(float(real.tool_deflection(theta).pow(2).mean().sqrt()) - 0.015) < 1e-6 * 0.015


def test_noise_statistics(arm):
    real = exact(arm, noise_std=5e-4)
    q = real.sample(20000)
    e = real.measure(q) - real.true_position(q)  # (20000, 3)
    assert float(e.mean(0).abs().max()) < 4 * 5e-4 / math.sqrt(20000)
    torch.testing.assert_close(e.std(0), torch.full((3,), 5e-4, dtype=F64), rtol=0.03, atol=0)


def test_outliers_are_the_requested_fraction_of_other_poses_measurements(arm):
    real = exact(arm, noise_std=2e-4, outlier_fraction=0.05)
    q = real.sample(400)
    x, bad = real.measure(q, return_outliers=True)
    assert int(bad.sum()) == 20
    truth = real.true_position(q)
    dist = (x - truth).norm(dim=-1)
    assert float(dist[~bad].max()) < 6 * 2e-4  # the others carry only noise
    # each mislabelled sample holds the measurement of some other pose of the call
    to_others = torch.cdist(x[bad], truth)  # (20, 400)
    idx = torch.nonzero(bad).flatten()
    to_others[torch.arange(20), idx] = math.inf
    assert float(to_others.min(dim=1).values.max()) < 6 * 2e-4
    assert float(dist[bad].median()) > 0.05  # and is far from its own pose


def test_seeded_reproducibility(arm):
    def build(seed):
        return RealRobot(arm, PANDA_MODIFIED_DH, generator=torch.Generator().manual_seed(seed), tool_deflection=0.01)

    a, b, c = build(5), build(5), build(6)
    for key in ("a", "alpha", "d", "offset"):
        assert torch.equal(a.true_dh[key], b.true_dh[key]) and not torch.equal(a.true_dh[key], c.true_dh[key])
    assert torch.equal(a.frame, b.frame) and torch.equal(a.marker, b.marker) and torch.equal(a.compliance, b.compliance)
    qa, qb = a.sample(50), b.sample(50)
    assert torch.equal(qa, qb)
    xa, ma = a.measure(qa, return_outliers=True)
    xb, mb = b.measure(qb, return_outliers=True)
    assert torch.equal(xa, xb) and torch.equal(ma, mb)
    g1, g2 = torch.Generator().manual_seed(9), torch.Generator().manual_seed(9)
    assert torch.equal(a.measure(qa, generator=g1), a.measure(qa, generator=g2))


def test_samples_inside_and_outside_the_measured_ranges(arm):
    real = exact(arm, inside_fraction=0.6)
    lo, hi = real.ranges[:, 0], real.ranges[:, 1]
    width = real.limits[:, 1] - real.limits[:, 0]
    torch.testing.assert_close(hi - lo, 0.6 * width, atol=1e-12, rtol=0)
    inside = real.sample(2000)
    assert bool(((inside >= lo) & (inside <= hi)).all())
    outside = real.sample(2000, "outside")
    assert bool(((outside < lo) | (outside > hi)).all())  # every joint outside its sub-range
    assert bool(((outside >= real.limits[:, 0]) & (outside <= real.limits[:, 1])).all())
    assert bool((outside < lo).any(0).all()) and bool((outside > hi).any(0).all())  # both bands used
    assert real.sample(3, dtype=torch.float32).dtype == torch.float32


@pytest.mark.parametrize("batch", [(), (10,), (4, 5)])
def test_batched_calls_equal_the_flat_ones(arm, batch):
    real = RealRobot(arm, PANDA_MODIFIED_DH, generator=torch.Generator().manual_seed(4), tool_deflection=0.01)
    n = math.prod(batch)
    q = real.sample(n).reshape(*batch, 7)
    flat = real.true_position(q.reshape(-1, 7))
    assert real.true_position(q).shape == (*batch, 3)
    torch.testing.assert_close(real.true_position(q).reshape(-1, 3), flat, atol=1e-14, rtol=0)
    assert real.deflection(q).shape == (*batch, 7) and real.tool_deflection(q).shape == batch
    x, mask = real.measure(q, return_outliers=True)
    assert x.shape == (*batch, 3) and mask.shape == batch


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_on_a_cuda_device_the_results_equal_the_cpu_ones(arm):
    def build(device):
        return RealRobot(
            arm, PANDA_MODIFIED_DH, generator=torch.Generator().manual_seed(8), tool_deflection=0.01, device=device
        )

    cpu, gpu = build("cpu"), build("cuda")
    q = cpu.sample(20)
    got = gpu.true_position(q.cuda())
    assert got.device.type == "cuda" and gpu.sample(3).device.type == "cuda"
    torch.testing.assert_close(got.cpu(), cpu.true_position(q), atol=1e-12, rtol=0)
    torch.testing.assert_close(gpu.measure(q.cuda()).cpu(), cpu.measure(q), atol=1e-12, rtol=0)


def test_a_rigid_robot_needs_no_pinocchio(arm, monkeypatch):
    real = RealRobot(arm, PANDA_MODIFIED_DH, generator=torch.Generator().manual_seed(0))
    elastic = RealRobot(arm, PANDA_MODIFIED_DH, generator=torch.Generator().manual_seed(0), compliance=1e-4)
    real_find = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "pinocchio" else real_find(name, *a)
    )
    q = real.sample(5)
    assert real.true_position(q).shape == (5, 3)
    with pytest.raises(ImportError, match="Pinocchio.*compliance=0"):
        elastic.true_position(q)


def test_from_dh_robot_as_its_own_description():
    robot = from_dh(
        [0.3, 0.25, 0.1], [1.2, -0.7, 0.0], [0.1, 0.0, 0.05], convention="modified", tool=[0.0, 0.0, 0.1], dtype=F64
    )
    real = RealRobot(
        robot,
        generator=torch.Generator().manual_seed(0),
        length_std=0.0,
        angle_std=0.0,
        offset_std=0.0,
        noise_std=0.0,
        outlier_fraction=0.0,
        frame=torch.eye(4, dtype=F64),
        marker=torch.zeros(3, dtype=F64),
    )
    q = real.sample(20)
    torch.testing.assert_close(real.true_position(q), robot.position(q), atol=1e-12, rtol=0)


def test_bad_input_is_refused_with_a_clear_message(arm):
    gen = torch.Generator().manual_seed(0)
    with pytest.raises(TypeError, match="Robot"):
        RealRobot("panda", PANDA_MODIFIED_DH)
    wrong = dict(PANDA_MODIFIED_DH, d=(0.3, 0.0, 0.316, 0.0, 0.384, 0.0, 0.0))
    with pytest.raises(ValueError, match="does not reproduce"):
        RealRobot(arm, wrong, generator=gen)
    with pytest.raises(ValueError, match="has 3 joints"):
        RealRobot(arm, {"a": [0.1] * 3, "alpha": [0.0] * 3, "d": [0.0] * 3}, generator=gen)
    with pytest.raises(ValueError, match="lacks"):
        RealRobot(arm, {"a": [0.1] * 7}, generator=gen)
    with pytest.raises(ValueError, match="robot.dh is None"):
        RealRobot(arm, generator=gen)
    for kw, match in (
        (dict(noise_std=-1e-3), "noise_std"),
        (dict(length_std=math.nan), "length_std"),
        (dict(outlier_fraction=0.6), "outlier_fraction"),
        (dict(inside_fraction=1.5), "inside_fraction"),
        (dict(compliance=1e-4, tool_deflection=0.01), "not both"),
        (dict(compliance=[1e-4] * 3), "compliance"),
        (dict(compliance_shape=[1.0] * 7), "pass tool_deflection"),
        (dict(frame=2 * torch.eye(4, dtype=F64)), "not a rotation"),
        (dict(marker=[0.0, 1.0]), "marker"),
        (dict(ranges=torch.zeros(7, 2, dtype=F64)), "low < high"),
        (dict(generator=torch.Generator().manual_seed(0), device=None, angle_std=-0.1), "angle_std"),
    ):
        kw.setdefault("generator", torch.Generator().manual_seed(0))
        with pytest.raises(ValueError, match=match):
            RealRobot(arm, PANDA_MODIFIED_DH, **kw)
    with pytest.raises(TypeError, match="Generator"):
        RealRobot(arm, PANDA_MODIFIED_DH, generator=0)
    real = exact(arm)
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 7\)"):
        real.true_position(torch.zeros(4, 6, dtype=F64))
    with pytest.raises(ValueError, match="non-finite"):
        real.measure(torch.full((2, 7), math.nan, dtype=F64))
    with pytest.raises(ValueError, match="region"):
        real.sample(3, "everywhere")
    with pytest.raises(ValueError, match="n as an int"):
        real.sample(0)
    with pytest.raises(ValueError, match="target_rms > 0"):
        compliance_for_deflection(real, 0.0, real.sample(3))
    full = exact(arm, ranges=real.limits.clone())
    with pytest.raises(ValueError, match="no range outside"):
        full.sample(3, "outside")
