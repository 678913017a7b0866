"""The reaching experiment: its true robot, its composite Gaussian learner against the library's RLS,
its summaries, and its quick run."""

import json
import math

import pytest
import torch

from kbm_torch.robots import example_robot_data_path
from kbm_torch.transforms import pose_error, vee
from train.experiments import EXPERIMENTS, compare
from train.experiments import reaching as R
from train.experiments._composite_map import CompositeGaussian

try:
    example_robot_data_path("panda_description/urdf/panda.urdf")
except FileNotFoundError:  # pragma: no cover
    pytest.skip("example-robot-data (the Panda URDF) is not installed", allow_module_level=True)

F64 = torch.float64
VERDICTS = {"yes", "no", "n/a"}


@pytest.fixture(scope="module")
def nominal():
    return R.Nominal()


def _configs(n, robot, seed=0):
    return R.target_configurations(n, robot.joint_limits, torch.Generator().manual_seed(seed))


def test_registered():
    assert "reaching" in EXPERIMENTS and EXPERIMENTS["reaching"][0] == "reaching"
    assert set(R.SETTINGS["quick"]["scenarios"]) <= set(R.SCENARIOS)
    for setting in R.SETTINGS.values():
        for conds in setting["scenarios"].values():
            assert set(conds) <= set(R.CONDITIONS)
        assert set(setting["study"]["learners"]) <= set(R.CONDITIONS) | set(R.STUDY_EXTRA)
    assert set(R.LEARNERS) == set(R.CONDITIONS) | set(R.STUDY_EXTRA)
    assert set(R.STUDY_BASE) == set(R.STUDY_EXTRA) and set(R.STUDY_BASE.values()) <= set(R.CONDITIONS)


def test_true_robot_is_nominal_with_offsets_and_tool(nominal):
    robot = nominal.robot
    truth = R.true_robot("tool+offsets", robot)
    theta = _configs(20, robot)
    offset = torch.zeros(7, dtype=F64)
    offset[[1, 5]] = math.radians(3.0)
    flange = robot.pose(theta + offset)
    pose = truth.pose(theta)
    assert torch.allclose(pose[..., :3, :3], flange[..., :3, :3], atol=1e-14)
    # the tool point lies 150 mm along the flange's z axis
    assert torch.allclose(pose[..., :3, 3], flange[..., :3, 3] + 0.15 * flange[..., :3, 2], atol=1e-14)
    tool_only = R.true_robot("tool", robot).pose(theta)
    assert torch.allclose(tool_only, robot.pose(theta) @ R.true_robot("tool", robot).tool, atol=1e-14)


def test_true_robot_jacobian_by_central_differences(nominal):
    truth = R.true_robot("tool+offsets", nominal.robot)
    theta = _configs(3, nominal.robot, seed=1)
    pose, jac = truth.pose_and_jacobian(theta)
    assert torch.allclose(pose, truth.pose(theta), atol=1e-14)
    h = 1e-6
    for j in range(7):
        step = torch.zeros(7, dtype=F64)
        step[j] = h
        plus, minus = truth.pose(theta + step), truth.pose(theta - step)
        v = (plus[..., :3, 3] - minus[..., :3, 3]) / (2 * h)
        dr = (plus[..., :3, :3] - minus[..., :3, :3]) / (2 * h)
        w = vee(dr @ pose[..., :3, :3].transpose(-1, -2))
        assert torch.allclose(jac[..., :3, j], v, atol=1e-8), j
        assert torch.allclose(jac[..., 3:, j], w, atol=1e-8), j
    p, jp = truth.position_and_jacobian(theta)
    assert torch.allclose(p, pose[..., :3, 3]) and torch.allclose(jp, jac[..., :3, :])


def test_measurement_noise(nominal):
    truth = R.true_robot("tool+offsets, noisy", nominal.robot)
    pose = truth.pose(_configs(1, nominal.robot)[0])
    sp, sr = R.measurement_noise("tool+offsets, noisy")
    assert sp == pytest.approx(5e-4) and sr == pytest.approx(math.radians(0.05))
    assert R.measurement_noise("tool") == (0.0, 0.0)
    assert R.observe(pose, (0.0, 0.0), torch.Generator()) is pose
    g = torch.Generator().manual_seed(0)
    seen = torch.stack([R.observe(pose, (sp, sr), g) for _ in range(400)])
    dp, dr = pose_error(seen, pose.expand_as(seen))
    rot = seen[:, :3, :3]
    assert torch.allclose(rot @ rot.transpose(-1, -2), torch.eye(3, dtype=F64).expand_as(rot), atol=1e-12)
    # |N(0, s^2 I_3)| has mean s * 2 sqrt(2 / pi)
    assert float(dp.mean()) == pytest.approx(sp * 2 * math.sqrt(2 / math.pi), rel=0.1)
    assert float(dr.mean()) == pytest.approx(sr * 2 * math.sqrt(2 / math.pi), rel=0.1)


def test_composite_gaussian_jacobian(nominal):
    model = nominal.decomposition()
    learner = CompositeGaussian(model)
    theta = _configs(3, nominal.robot, seed=2)
    pred, terms = learner.predict_and_jacobian(theta)
    # an exact nominal decomposition predicts the nominal poses (unprojected parts are rotations here)
    assert torch.allclose(pred, nominal.robot.pose(theta)[:, :3].reshape(3, 12), atol=1e-12)
    jac = torch.cat([(t[:, None, :, None] * g[:, :, None, :]).reshape(3, 12, -1) for t, g in terms], dim=-1)
    x = learner.x.clone()
    for k in (0, 7, 500, 971, 972, 1295):  # both parts, both ends of each block
        learner.x = x.clone()
        learner.x[k] += 1e-6
        learner._write()
        plus, _ = learner.predict_and_jacobian(theta)
        learner.x[k] -= 2e-6
        learner._write()
        minus, _ = learner.predict_and_jacobian(theta)
        assert torch.allclose((plus - minus) / 2e-6, jac[:, :, k], atol=1e-7), k


def _learn_n2(nominal, truth, theta, how):
    model = nominal.decomposition()
    if how == "library rls":
        model = nominal.decomposition(part=R._RLSPart)
        model.parts[-1].set_prior(R._hyper(3, torch.full((12,), 1e-4, dtype=F64)))
        model.partial_fit(theta, truth.pose(theta), parts=[-1])
        return model
    learner = CompositeGaussian(model, parts=[-1], sigma=R.SIGMA, ratio=R.RATIO, noise=1e-4)
    for t, p in zip(theta, truth.pose(theta)):
        if how == "ekf":
            learner.ekf_update(t, p)
        else:
            learner.observe(t, p)
    if how == "refit":
        learner.refit(1)
    return model


def test_composite_gaussian_equals_library_rls_when_linear(nominal):
    """Only n2 learning, isotropic noise: the measurement is linear in n2 and the EKF is exact, so it
    must equal the KBM's own RLS on the targets n1^-1 X (the reference), and the one-step MAP refit too."""
    truth = R.true_robot("tool", nominal.robot)
    theta = _configs(12, nominal.robot, seed=3)
    ref = _learn_n2(nominal, truth, theta, "library rls").parts[-1].control_points
    scale = float(ref.abs().max())
    for how in ("ekf", "refit"):
        cp = _learn_n2(nominal, truth, theta, how).parts[-1].control_points
        assert float((cp - ref).abs().max()) < 1e-9 * scale, how


def test_gauss_newton_refit_learns_both_parts(nominal):
    truth = R.true_robot("tool+offsets", nominal.robot)
    theta, test = _configs(130, nominal.robot, seed=4), _configs(100, nominal.robot, seed=5)
    model = nominal.decomposition()
    learner = CompositeGaussian(model, sigma=R.SIGMA, ratio=R.RATIO, noise=1e-4)
    before = pose_error(model.pose(test), truth.pose(test))[0].median()
    for t, p in zip(theta, truth.pose(theta)):
        learner.observe(t, p)
    for _ in range(3):
        learner.refit(2)
    after = pose_error(model.pose(test), truth.pose(test))[0].median()
    # 130 poses x 12 features against 108 x 12 unknowns: determined, and Gauss-Newton gets there
    # (0.37 mm without rigidify(): the non-rigid gauge of the unprojected product, see _composite_map)
    assert float(before) > 0.1 and float(after) < 2e-5
    for part in model.parts:  # rigid parts: rotation blocks orthonormal
        f = part.predict(test[:, : part.dof]).reshape(-1, 3, 4)[:, :, :3]
        assert float((f @ f.transpose(-1, -2) - torch.eye(3, dtype=F64)).abs().max()) < 1e-3


def test_reaches_to_and_smooth():
    assert R.reaches_to([5.0, 2.0, 0.5, 3.0, 0.2, 0.1], 1.0) == 5
    assert R.reaches_to([0.5, 0.2], 1.0) == 1
    assert R.reaches_to([0.5, 2.0], 1.0) is None
    assert R.median_curve([[1.0, 4.0], [3.0, 2.0], [2.0, 9.0]]) == [2.0, 4.0]
    assert R.smooth([1.0, 100.0, 2.0, 3.0, 4.0], 3) == [50.5, 2.0, 3.0, 3.0, 3.5]


def _strict(path):
    def refuse(token):
        raise ValueError(f"non-standard JSON constant {token} in {path}")

    with open(path) as f:
        return json.load(f, parse_constant=refuse)


def test_quick_run(quick, quick_dir):
    record = quick("reaching")
    on_disk = _strict(quick_dir / "reaching.json")
    assert on_disk["name"] == "reaching" and on_disk["quick"] is True
    assert on_disk["command"] == f"kbm reproduce reaching --quick --out {quick_dir}"
    png = quick_dir / "reaching.png"
    assert on_disk["png"] == png.name and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    res = record["results"]
    n = R.SETTINGS["quick"]["reaches"]
    conds = res["reaching"]["tool"]["conditions"]
    assert set(conds) == set(R.SETTINGS["quick"]["scenarios"]["tool"])
    for c in conds.values():
        rep = c["reps"][0]
        assert len(rep["position_mm"]) == len(rep["rotation_deg"]) == len(rep["converged"]) == n
        assert c["summary"]["median_position_mm"] == pytest.approx(rep["position_mm"], rel=1e-3)
    s = {c: v["summary"] for c, v in conds.items()}
    # without learning the unknown tool stays in the error; IK on the true robot is exact
    assert s["no learning"]["final_position_mm"] > 100 and not s["no learning"]["holds"]
    assert s["exact model"]["final_position_mm"] < 0.01 and s["exact model"]["ik_converged_fraction"] == 1.0
    # the tool lies in the last part's 27-dimensional space: its RLS gets below 1 mm and stays there
    assert s["(4, 3), RLS n2"]["holds"] and 27 <= s["(4, 3), RLS n2"]["reaches_to_target"] <= n
    assert s["(4, 3), RLS n2"]["final_position_mm"] < 0.1
    # a single KBM (2187 coefficients per output) does not learn it from a few dozen reaches
    assert not s["KBM, NLMS"]["holds"] and s["KBM, NLMS"]["final_position_mm"] > 50
    study = res["study"]["scenarios"]["tool"]
    assert study["(4, 3), RLS n2"]["position_mm_median"][-1] < 0.01
    assert study["KBM, NLMS"]["position_mm_median"][-1] > 100
    rows = compare(on_disk, {})
    assert rows and all(r["reproduces"] in VERDICTS and r["claim"] and r["ours"] for r in rows)
    assert rows[0]["reproduces"] == "yes" and "(4, 3), RLS n2" in rows[0]["note"]
