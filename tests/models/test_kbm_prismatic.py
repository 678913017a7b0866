"""KBMs with prismatic joints (issue 14, item 5): exactness on mixed R/P robots, Jacobians, every
learner, export, checkpoints, decomposition and the error messages."""

import math

import pytest
import torch

from kbm_torch import KBM
from kbm_torch.robots import check_kbm_representable, from_urdf, kbm_joint_types
from kbm_torch.transforms import pose_to_features

F64 = torch.float64


def _joint(name, kind, parent, child, xyz, rpy="0 0 0", axis="0 0 1", limit=(-3.14159, 3.14159)):
    lim = f'<limit lower="{limit[0]}" upper="{limit[1]}" effort="10" velocity="1"/>'
    return (
        f'<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
        f'<origin xyz="{xyz}" rpy="{rpy}"/><axis xyz="{axis}"/>{lim}</joint>'
    )


def _urdf(name, links, joints):
    body = "".join(f'<link name="{link}"/>' for link in links) + "".join(joints)
    return f'<?xml version="1.0"?><robot name="{name}">{body}</robot>'


# SCARA RRPR with a prismatic z axis (offsets and angles exact in float32, so pytorch-kinematics,
# which rounds URDF origins to float32, is float64-exact on it too).
SCARA = _urdf(
    "scara",
    ["base", "l1", "l2", "l3", "l4", "tool"],
    [
        _joint("j1", "revolute", "base", "l1", "0 0 0.5", limit=(-2.5, 2.5)),
        _joint("j2", "revolute", "l1", "l2", "0.375 0 0", limit=(-2.0, 2.0)),
        _joint("j3", "prismatic", "l2", "l3", "0.25 0 0", axis="0 0 -1", limit=(0.0, 0.25)),
        _joint("j4", "revolute", "l3", "l4", "0 0 -0.125", limit=(-3.0, 3.0)),
        _joint("tool_fixed", "fixed", "l4", "tool", "0.0625 0.03125 -0.03125"),
    ],
)

# Gantry PPP (one slanted axis) + 3R wrist.
GANTRY = _urdf(
    "gantry",
    ["base", "x", "y", "z", "w1", "w2", "w3", "tool"],
    [
        _joint("px", "prismatic", "base", "x", "0.1 0 0.8", axis="1 0 0", limit=(-0.5, 0.5)),
        _joint("py", "prismatic", "x", "y", "0 0.2 0", rpy="0 0 0.3", axis="0 1 0", limit=(0.0, 1.2)),
        _joint("pz", "prismatic", "y", "z", "0 0 -0.1", axis="0.0 0.6 -0.8", limit=(-0.3, 0.1)),
        _joint("r1", "revolute", "z", "w1", "0 0 -0.05", axis="0 0 1"),
        _joint("r2", "revolute", "w1", "w2", "0 0.03 -0.1", rpy="0.2 0 0", axis="0 1 0", limit=(-2.0, 2.0)),
        _joint("r3", "revolute", "w2", "w3", "0.02 0 -0.08", axis="1 0 0"),
        _joint("tool_fixed", "fixed", "w3", "tool", "0.0 0.01 -0.12", rpy="0 0.4 0"),
    ],
)

ROBOTS = {"scara": SCARA, "gantry": GANTRY}


def _robot(name, tmp_path=None):
    if tmp_path is None:
        return from_urdf(ROBOTS[name], "tool", dtype=F64)
    path = tmp_path / f"{name}.urdf"  # the fixture as a URDF file
    path.write_text(ROBOTS[name])
    return from_urdf(str(path), "tool", dtype=F64)


def _inside(robot, n, gen):
    lim = robot.joint_limits
    return lim[:, 0] + (lim[:, 1] - lim[:, 0]) * torch.rand(n, robot.dof, generator=gen, dtype=F64)


def _outside(robot, n, gen):
    """Prismatic joints over twice their stroke (centred), revolute joints over the full circle."""
    lim = robot.joint_limits
    c, h = lim.mean(1), (lim[:, 1] - lim[:, 0]) / 2
    u = 2 * torch.rand(n, robot.dof, generator=gen, dtype=F64) - 1
    prismatic = torch.tensor([k == "prismatic" for k in robot.joint_types])
    return torch.where(prismatic, c + 2 * h * u, math.pi * u)


def _features(robot, theta):
    return pose_to_features(robot.pose(theta))


@pytest.fixture(scope="module")
def fitted():
    out = {}
    for name in ROBOTS:
        robot = _robot(name)
        theta = _inside(robot, 3**robot.dof, torch.Generator().manual_seed(7))
        out[name] = robot, KBM.for_robot(robot, 12).fit(theta, _features(robot, theta)), theta
    return out


# ------------------------------------------------------------------ exactness
@pytest.mark.parametrize("name", list(ROBOTS))
def test_exact_from_prod_basis_sizes_samples_and_extrapolates(name, tmp_path):
    robot = _robot(name, tmp_path)
    model = KBM.for_robot(robot, 12)
    assert model.joint_types == tuple(robot.joint_types) and model.n_parameters == 3**robot.dof
    assert torch.equal(model.stroke[model.prismatic], robot.joint_limits[model.prismatic])
    gen = torch.Generator().manual_seed(7)
    theta = _inside(robot, 3**robot.dof, gen)  # prod(basis sizes) noiseless samples inside the stroke
    model.fit(theta, _features(robot, theta))
    assert model.fit_info_.n_samples == model.n_parameters
    test = _outside(robot, 2000, gen)
    assert float((model.predict(test) - _features(robot, test)).abs().max()) < 1e-9


def test_scara_matches_pytorch_kinematics_outside_the_stroke(fitted):
    robot, model, _ = fitted["scara"]
    test = _outside(robot, 500, torch.Generator().manual_seed(3))
    chain = robot.chain  # pytorch-kinematics SerialChain of the same path
    pk_pose = chain.forward_kinematics(test).get_matrix()  # (n, 4, 4)
    assert float((pose_to_features(pk_pose) - _features(robot, test)).abs().max()) < 1e-12  # the reference itself
    assert float((model.predict(test) - pose_to_features(pk_pose)).abs().max()) < 1e-9


def test_position_model_init_from_robot_is_exact():
    robot = _robot("scara")
    model = KBM.for_robot(robot, 3).init_from(robot.position)  # grid: low / centre / high of the stroke
    test = _outside(robot, 300, torch.Generator().manual_seed(1))
    assert float((model.predict(test) - robot.position(test)).abs().max()) < 1e-9


def test_quadratic_coefficient_of_a_prismatic_joint_is_learned_as_zero(fitted):
    """FK is affine in the prismatic coordinate: the second difference along it vanishes."""
    robot, model, _ = fitted["scara"]
    theta = _outside(robot, 50, torch.Generator().manual_seed(2))
    step = torch.zeros(robot.dof, dtype=F64)
    step[2] = 0.3
    second = model.predict(theta + step) - 2 * model.predict(theta) + model.predict(theta - step)
    assert float(second.abs().max()) < 1e-9


# ------------------------------------------------------------------ Jacobian
@pytest.mark.parametrize("name", list(ROBOTS))
def test_jacobian_matches_jacrev_and_the_robot(name, fitted):
    robot, model, _ = fitted[name]
    theta = _outside(robot, 7, torch.Generator().manual_seed(5))
    jac = model.jacobian(theta)  # (7, 12, dof)
    ref = torch.stack([torch.func.jacrev(model.forward)(t) for t in theta])
    assert float((jac - ref).abs().max()) < 1e-9
    assert float((model.position_jacobian(theta) - robot.position_jacobian(theta)).abs().max()) < 1e-8
    assert float((model.pose_jacobian(theta) - robot.pose_jacobian(theta)).abs().max()) < 1e-7


# ------------------------------------------------------------------ other learners
def test_qr_statistics_ridge_and_pls_work_with_mixed_joints(fitted):
    robot, exact, theta = fitted["scara"]
    x = _features(robot, theta)
    test = _outside(robot, 300, torch.Generator().manual_seed(4))
    qr = KBM.for_robot(robot, 12)
    qr.fit_from_statistics(qr.fit_statistics(theta, x, solver="qr"))
    assert float((qr.predict(test) - _features(robot, test)).abs().max()) < 1e-9
    pls = KBM.for_robot(robot, 12).fit(theta, x, method="pls", e_max=0.0)
    assert float((pls.predict(test) - _features(robot, test)).abs().max()) < 1e-6
    ridge = KBM.for_robot(robot, 12).fit(theta, x, ridge=1e-10)
    assert float((ridge.predict(test) - exact.predict(test)).abs().max()) < 1e-3
    ridge_cp = KBM.for_robot(robot, 12).fit(theta, x, ridge=1e-10, ridge_space="bezier")
    assert float((ridge_cp.predict(theta) - x).abs().max()) < 1e-3  # biased off the samples: control points shrink
    bad = x.clone()
    bad[:3] += 0.5  # three mislabelled frames
    many = torch.cat((theta, _inside(robot, 160, torch.Generator().manual_seed(17))))
    robust = KBM.for_robot(robot, 12).fit(many, torch.cat((bad, _features(robot, many[81:]))), loss="huber")
    assert float((robust.predict(test) - _features(robot, test)).abs().max()) < 1e-4  # the plain fit: ~0.8
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # fewer samples than 3**dof: minimum norm, warned
        few = KBM.for_robot(robot, 12).fit(theta[:40], x[:40])
    assert float((few.predict(theta[:40]) - x[:40]).abs().max()) < 1e-9


def test_nlms_converges_on_a_mixed_robot():
    robot = _robot("scara")
    gen = torch.Generator().manual_seed(11)
    theta = _inside(robot, 400, gen)
    x = robot.position(theta)
    model = KBM.for_robot(robot, 3)
    test = _inside(robot, 200, gen)
    errors = []
    for _ in range(3):
        model.partial_fit(theta, x, passes=20)
        errors.append(float((model.predict(test) - robot.position(test)).norm(dim=-1).max()))
    assert errors[-1] < errors[0] and errors[-1] < 5e-3


def test_bayes_fit_rls_and_active_learning_with_mixed_joints():
    from kbm_torch.active import propose_next
    from kbm_torch.solvers import BayesHyper

    robot = _robot("scara")
    gen = torch.Generator().manual_seed(12)
    theta = _inside(robot, 200, gen)
    x = robot.position(theta) + 1e-4 * torch.randn(200, 3, generator=gen, dtype=F64)
    model = KBM.for_robot(robot, 3).fit(theta, x, method="bayes")
    test = _inside(robot, 100, gen)
    mean, std = model.predict(test, return_std=True)
    assert float((mean - robot.position(test)).norm(dim=-1).max()) < 2e-3
    assert bool((std > 0).all()) and bool(torch.isfinite(std).all())
    # RLS from the prior alone reaches the batch posterior
    rls = KBM.for_robot(robot, 3).set_prior(model.fit_info_.hyper)
    rls.partial_fit(theta, x, method="rls")
    batch = KBM.for_robot(robot, 3).fit(theta, x, method="bayes", hyper=model.fit_info_.hyper)
    assert float((rls.predict(test) - batch.predict(test)).abs().max()) < 1e-8
    lim = robot.joint_limits
    picked = propose_next(model, 3, lim[:, 0], lim[:, 1], n_candidates=200, generator=gen)
    assert picked.shape == (3, 4)
    assert isinstance(model.fit_info_.hyper, BayesHyper)


def test_init_linear_is_exactly_linear_in_a_prismatic_joint():
    robot = _robot("scara")
    model = KBM.for_robot(robot, 3)
    gen = torch.Generator().manual_seed(13)
    theta = robot.joint_limits.mean(1) + 0.01 * torch.randn(50, 4, generator=gen, dtype=F64)
    model.init_linear(theta, robot.position(theta))
    # along the prismatic joint the model is a straight line with the fitted slope, also off the stroke
    base = robot.joint_limits.mean(1)
    d = torch.linspace(-0.5, 0.75, 6, dtype=F64)
    line = base.expand(6, 4).clone()
    line[:, 2] = d
    p = model.predict(line)
    slope = (p[1:] - p[:-1]) / (d[1:] - d[:-1])[:, None]
    assert float((slope - slope[0]).abs().max()) < 1e-10
    # the slope of the linear fit (the robot's z axis moves the tool along -z; x, y: fit error)
    assert float((slope[0] - torch.tensor([0.0, 0.0, -1.0], dtype=F64)).abs().max()) < 1e-2


# ------------------------------------------------------------------ export, checkpoints
def test_export_equals_the_model(fitted):
    from kbm_torch.models.export import export_program, script, to_inference

    robot, model, _ = fitted["scara"]
    test = _outside(robot, 64, torch.Generator().manual_seed(6))
    lean = to_inference(model)
    ref = model.predict(test)
    assert float((lean(test) - ref).abs().max()) < 1e-12
    assert float((script(model)(test) - ref).abs().max()) < 1e-12
    program = export_program(model)
    assert float((program.module()(test) - ref).abs().max()) < 1e-12


def test_onnx_export_of_a_mixed_model(fitted, tmp_path):
    ort = pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    from kbm_torch.models.export import save_onnx

    robot, model, _ = fitted["scara"]
    save_onnx(model, tmp_path / "scara.onnx")
    session = ort.InferenceSession(str(tmp_path / "scara.onnx"), providers=["CPUExecutionProvider"])
    test = _outside(robot, 16, torch.Generator().manual_seed(15))
    out = torch.from_numpy(session.run(None, {"theta": test.numpy()})[0])
    assert float((out - model.predict(test)).abs().max()) < 1e-10


def test_checkpoints_keep_and_check_the_joint_layout(fitted):
    robot, model, _ = fitted["scara"]
    state = model.state_dict()
    assert state["_extra_state"]["joint_types"] == list(robot.joint_types)
    again = KBM.for_robot(robot, 12)
    again.load_state_dict(state)
    test = _outside(robot, 20, torch.Generator().manual_seed(8))
    assert torch.equal(again.predict(test), model.predict(test))
    with pytest.raises(
        ValueError, match=r"joint_types \['revolute', 'revolute', 'prismatic', 'revolute'\].*this model has"
    ):
        KBM(4, 12, dtype=F64).load_state_dict(state)
    other = KBM(4, 12, joint_types=("revolute", "prismatic", "revolute", "revolute"), dtype=F64)
    with pytest.raises(ValueError, match="joint_types"):
        other.load_state_dict(state)
    with pytest.raises(ValueError, match="checkpoint"):  # an all-revolute checkpoint into a mixed model
        KBM.for_robot(robot, 12).load_state_dict(KBM(4, 12, dtype=F64).state_dict())


def test_all_revolute_models_keep_their_state_layout():
    model = KBM(3, 3, dtype=F64)
    assert model.get_extra_state() == {"dof": 3, "out_features": 3, "variant": "bezier"}
    assert "prismatic" not in model.state_dict()
    state = model.state_dict()
    del state["stroke"]  # a checkpoint from before joint types
    KBM(3, 3, dtype=F64).load_state_dict(state)


# ------------------------------------------------------------------ decomposition
def test_composed_kbm_with_a_prismatic_part_is_exact():
    from kbm_torch.decomposition import ComposedKBM

    robot = _robot("gantry")
    model = ComposedKBM.for_robot(robot, (3, 3))
    assert [p.joint_types for p in model.parts] == [("prismatic",) * 3, ("revolute",) * 3]
    assert model.joint_types == tuple(robot.joint_types)
    model.fit_independent(robot, 27, generator=torch.Generator().manual_seed(9))
    test = _inside(robot, 200, torch.Generator().manual_seed(10))
    assert float((model.position(test) - robot.position(test)).abs().max()) < 1e-9
    jac = model.position_jacobian(test[:5])
    assert float((jac - robot.position_jacobian(test[:5])).abs().max()) < 1e-8
    with pytest.raises(ValueError, match="'px' is prismatic"):
        ComposedKBM(6, (3, 3), dtype=F64).fit_independent(robot, 27)
    # subdivision IK on the gantry part, the wrist fixed: the position is affine in (px, py, pz)
    from kbm_torch.ik import subdivision_ik_part

    goal = torch.tensor([0.2, 0.5, -0.1, 0.3, -0.4, 0.6], dtype=F64)
    res = subdivision_ik_part(model, 0, goal[3:], robot.position(goal), tolerance=1e-4, resolution=0.05)
    assert res.solutions.shape[0] == 1 and float((res.solutions[0] - goal[:3]).abs().max()) < 1e-7


# ------------------------------------------------------------------ errors
def test_joint_type_errors():
    with pytest.raises(
        ValueError, match=r"joint 1 has joint type 'helical': expected one of \('revolute', 'prismatic'\)"
    ):
        KBM(2, 3, joint_types=("revolute", "helical"))
    with pytest.raises(ValueError, match="fixed joint has no coordinate"):
        KBM(2, 3, joint_types=("fixed", "revolute"))
    with pytest.raises(ValueError, match="joint_types must have 3 entries"):
        KBM(3, 3, joint_types=("revolute", "prismatic"))
    with pytest.raises(ValueError, match="sequence"):
        KBM(1, 3, joint_types="prismatic")
    with pytest.raises(ValueError, match=r"stroke must be a pair"):
        KBM(3, 3, joint_types=("prismatic", "revolute", "prismatic"), stroke=torch.zeros(3, 3))
    with pytest.raises(ValueError, match="low < high"):
        KBM(2, 3, joint_types=("prismatic", "revolute"), stroke=(0.5, 0.1))


def test_revolute_only_paths_refuse_prismatic_models_clearly(fitted):
    robot, _, theta = fitted["scara"]
    with pytest.raises(ValueError, match="method='symmetry'.*prismatic"):
        KBM.for_robot(robot, 3).fit(theta, robot.position(theta), method="symmetry")
    with pytest.raises(ValueError, match="'j3' is prismatic.*revolute"):
        KBM(4, 3, dtype=F64).init_from(robot.position)  # an all-revolute KBM of a mixed robot
    with pytest.raises(ValueError, match="for_robot takes stroke"):
        KBM.for_robot(robot, 3, stroke=(0, 1))
    assert kbm_joint_types(robot) == ["revolute", "revolute", "prismatic", "revolute"]
    check_kbm_representable(robot, joint_types=kbm_joint_types(robot))


def test_lm_ik_on_a_mixed_model(fitted):
    from kbm_torch.ik import solve_ik

    robot, _, theta = fitted["scara"]
    pos = KBM.for_robot(robot, 3).fit(theta, robot.position(theta))
    goal = _inside(robot, 4, torch.Generator().manual_seed(14))
    sol = solve_ik(
        pos, robot.position(goal), restarts=8, position_tolerance=1e-9, generator=torch.Generator().manual_seed(0)
    )
    err = (robot.position(sol.theta) - robot.position(goal)).norm(dim=-1)
    assert float(err.max()) < 1e-7


def test_subdivision_ik_on_a_mixed_model_finds_both_elbows():
    from kbm_torch.ik import subdivision_ik

    robot = from_urdf(SCARA, "l3", dtype=F64)  # R R P: two solutions (elbow left / right) per position
    assert robot.joint_types == ["revolute", "revolute", "prismatic"]
    model = KBM.for_robot(robot, 3).init_from(robot.position)
    goal = torch.tensor([0.7, -0.9, 0.1], dtype=F64)
    res = subdivision_ik(model, robot.position(goal), tolerance=1e-4, resolution=0.05)
    assert res.solutions.shape[0] == 2 and bool((res.solution_errors < 1e-9).all())
    assert float((robot.position(res.solutions) - robot.position(goal)).abs().max()) < 1e-9
    assert float((res.solutions - goal).abs().amax(-1).min()) < 1e-7  # the configuration itself is one
    assert bool((res.solutions[:, 2] - 0.1).abs().max() < 1e-7)  # the stroke is determined


def _polar(theta):
    """A 1R1P arm: the radius d (prismatic) along the direction of the angle (revolute)."""
    a, d = theta[..., 0], theta[..., 1]
    return torch.stack((d * a.cos(), d * a.sin(), 0.5 * d - 0.2), dim=-1)


@pytest.mark.parametrize("dtype", [torch.float32, F64])
@pytest.mark.parametrize("batch", [(), (10,), (4, 5)])
def test_batch_shapes_and_dtypes(dtype, batch):
    gen = torch.Generator().manual_seed(16)
    model = KBM(2, 3, joint_types=("revolute", "prismatic"), stroke=(0.2, 0.6), dtype=dtype)
    theta = torch.stack((torch.rand(9, generator=gen) * 3, 0.2 + 0.4 * torch.rand(9, generator=gen)), -1).to(dtype)
    model.fit(theta, _polar(theta))
    test = torch.stack((6 * torch.rand(batch, generator=gen) - 3, 2 * torch.rand(batch, generator=gen) - 0.5), -1).to(
        dtype
    )
    tol = 1e-10 if dtype == F64 else 1e-4
    assert model.predict(test).shape == (*batch, 3) and model.jacobian(test).shape == (*batch, 3, 2)
    assert float((model.predict(test) - _polar(test)).abs().max()) < tol
    ref = torch.func.jacrev(_polar)(test.reshape(-1, 2)).diagonal(dim1=0, dim2=2).permute(2, 0, 1)
    assert float((model.jacobian(test).reshape(-1, 3, 2) - ref).abs().max()) < 10 * tol


def test_stroke_and_limits_given_as_python_floats_stay_float64_exact():
    # review: Python floats went through the default float32 dtype (0.1 -> 0.10000000149)
    m = KBM(
        2,
        3,
        joint_types=["revolute", "prismatic"],
        stroke=(0.1, 0.7),
        joint_limits=[[-3.0, 3.0], [0.1, 0.7]],
        dtype=torch.float64,
    )
    assert m.stroke[1].tolist() == [0.1, 0.7]
    assert m.joint_limits[1].tolist() == [0.1, 0.7]
