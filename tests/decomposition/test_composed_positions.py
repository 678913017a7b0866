"""Learning a decomposition from end-effector positions only: alternating least squares
(``fit_positions``) and concurrent NLMS (``partial_fit(..., measured="positions")``)."""

import copy
import math

import pytest
import torch

from kbm_torch import KBM
from kbm_torch.decomposition import ComposedKBM, PositionFitInfo
from kbm_torch.decomposition.positions import affine_poses, position_operator, ridge_update, rigidify
from kbm_torch.exceptions import ConvergenceWarning, FitStatus, NotFittedError, UnderdeterminedWarning
from kbm_torch.robots import from_dh
from kbm_torch.transforms import features_to_pose

F64 = torch.float64


def arms(dof, dtype=F64, seed=0):
    """A nominal arm (the thesis's geometry: a = 0.2 m, alpha = 90 deg) and a 'real' one whose DH
    parameters differ by ~1 cm / ~1 deg: the calibration case."""
    g = torch.Generator().manual_seed(seed)
    a, alpha, zero = (
        torch.full((dof,), 0.2, dtype=F64),
        torch.full((dof,), math.pi / 2, dtype=F64),
        torch.zeros(dof, dtype=F64),
    )

    def noise(scale):
        return scale * torch.randn(dof, generator=g, dtype=F64)

    nominal = from_dh(a, alpha, zero, zero, dtype=dtype)
    real = from_dh(a + noise(0.01), alpha + noise(0.02), zero + noise(0.01), zero + noise(0.02), dtype=dtype)
    return nominal, real


def configurations(n, dof, seed, dtype=F64, delta=math.pi):
    g = torch.Generator().manual_seed(seed)
    return ((2 * torch.rand(n, dof, generator=g, dtype=F64) - 1) * delta).to(dtype)


def max_error(model, robot, theta):
    return float((model.position(theta) - robot.position(theta)).norm(dim=-1).max())


def rms_error(model, robot, theta):
    return float((model.position(theta) - robot.position(theta)).pow(2).sum(-1).mean().sqrt())


def affine_end_points(model, theta):
    """The end points of the affine chain (raw rotations, not projected), the loss's model."""
    out = None
    for i, (part, sl) in enumerate(zip(model.parts, model.slices)):
        e = model.gauge_left[i] @ affine_poses(part(theta[:, sl])) @ model.gauge_right[i]
        out = e if out is None else out @ e
    return out[:, :3, 3]


@pytest.fixture(scope="module")
def arm6():
    return arms(6)


@pytest.fixture(scope="module")
def fitted6(arm6):
    nominal, real = arm6
    theta = configurations(300, 6, 1)
    model = ComposedKBM.for_robot(nominal, (3, 3)).init_from_robot(nominal)
    return model.fit_positions(theta, real.position(theta))


@pytest.fixture(scope="module")
def arm4():
    return arms(4, seed=5)


def nominal_model(nominal, splits, dtype=F64):
    return ComposedKBM.for_robot(nominal, splits, dtype=dtype).init_from_robot(nominal)


# ----------------------------------------------------------------------------- the nominal start
def test_init_from_robot_reproduces_the_robot(arm6):
    nominal, _ = arm6
    theta = configurations(200, 6, 2)
    model = nominal_model(nominal, (3, 3))
    assert (model.pose(theta) - nominal.pose(theta)).abs().max() < 1e-12  # exact: a revolute chain
    ref = torch.tensor([0.3, -0.2, 0.1, 0.5, -0.4, 0.2], dtype=F64)
    other = ComposedKBM.for_robot(nominal, (3, 3)).init_from_robot(nominal, reference=ref)
    assert torch.equal(other.reference, ref)
    assert (other.part_poses(ref)[1] - torch.eye(4, dtype=F64)).abs().max() < 1e-12  # the normal form
    assert (other.pose(theta) - nominal.pose(theta)).abs().max() < 1e-12


# ----------------------------------------------------------------------------- alternating least squares
@pytest.mark.parametrize("n", [40, 3])  # the primal normal equations (3n > 12P) and the dual form
@pytest.mark.parametrize("ridge", [1e-3, 0.0])
def test_the_block_step_is_the_exact_least_squares_solution(n, ridge):
    g = torch.Generator().manual_seed(30)
    p = 9
    phi = torch.rand(n, p, generator=g, dtype=F64)
    a, b = torch.randn(n, 4, 4, generator=g, dtype=F64), torch.randn(n, 4, generator=g, dtype=F64)
    k = position_operator(a, b)  # (n, 3, 12)
    residual = torch.randn(n, 3, generator=g, dtype=F64)
    step = ridge_update(phi, k, residual, ridge)  # (P, 12)
    # reference: torch.linalg.lstsq of the explicit design phi_s (x) K_s[r], ridge as extra rows
    design = torch.einsum("sp,srj->srpj", phi, k).reshape(3 * n, p * 12)
    assert torch.allclose(design @ step.reshape(-1), torch.einsum("sp,srj,pj->sr", phi, k, step).reshape(-1))
    if ridge > 0:
        design = torch.cat((design, math.sqrt(n * ridge) * torch.eye(p * 12, dtype=F64)))
        want = torch.linalg.lstsq(design, torch.cat((residual.reshape(-1), torch.zeros(p * 12, dtype=F64)))).solution
    else:  # the minimum-norm solution
        want = torch.linalg.pinv(design) @ residual.reshape(-1)
    assert (step.reshape(-1) - want).abs().max() < 1e-9 * want.abs().max()


def test_als_calibrates_a_perturbed_arm_to_machine_precision(arm6, fitted6):
    nominal, real = arm6
    test = configurations(500, 6, 3)  # held out, the whole torus
    assert max_error(nominal_model(nominal, (3, 3)), real, test) > 0.05  # the nominal start is off by cm
    info = fitted6.fit_info_
    assert isinstance(info, PositionFitInfo) and info.status is FitStatus.CONVERGED
    assert info.n_samples == 300 and info.parts == (0, 1) and info.n_iter == len(info.loss_history) - 1
    assert max_error(fitted6, real, test) < 1e-12  # measured: 7e-15 (the robot from pytorch-kinematics)
    assert float(info.position_error.max()) < 1e-12  # on the training samples, the projected model
    history = info.loss_history
    assert float(history[0]) > 1e-4 and float(history[-1]) < 1e-26
    assert bool((history[1:] <= history[:-1] * (1 + 1e-9) + 1e-28).all())  # monotonically non-increasing


def test_the_fit_is_the_real_arm_up_to_the_unobserved_rotation(arm6, fitted6):
    # after normalise(), the parts are the real arm's sub-kinematics (independent learning's normal form)
    # up to one constant rotation Q: positions do not observe the end effector's orientation, so
    # n_1 = k_1 Q, n_2 = Q^T k_2 compose to the same end points for any Q
    _, real = arm6
    exact = copy.deepcopy(fitted6).init_from_robot(real)
    model = copy.deepcopy(fitted6).normalise()
    theta = configurations(100, 6, 4)
    (got1, got2), (want1, want2) = model.part_poses(theta), exact.part_poses(theta)
    assert (got1[:, :3, 3] - want1[:, :3, 3]).abs().max() < 1e-10
    q = want1[:, :3, :3].transpose(-1, -2) @ got1[:, :3, :3]  # (n, 3, 3): one constant Q
    assert (q - q[0]).abs().max() < 1e-10
    assert (q[0] @ got2[:, :3, 3, None] - want2[:, :3, 3, None]).abs().max() < 1e-10


def test_rigidify_removes_a_stretched_gauge_without_moving_end_points(arm4):
    nominal, _ = arm4
    model = nominal_model(nominal, (2, 2))
    theta = configurations(100, 4, 6)
    cps = [p.control_points.clone() for p in model.parts]
    stretch = torch.tensor(
        [[1.05, 0.02, 0.0], [0.02, 0.97, 0.01], [0.0, 0.01, 1.02]], dtype=F64
    )  # SPD: E_1 M, M^-1 E_2
    with torch.no_grad():
        b0 = model.parts[0].control_points.view(-1, 3, 4)
        b0[..., :3] = b0[..., :3] @ stretch
        b1 = model.parts[1].control_points.view(-1, 3, 4)
        b1.copy_(torch.linalg.inv(stretch) @ b1)
    before = affine_end_points(model, theta)
    assert (before - nominal.position(theta)).abs().max() < 1e-12  # the valley: end points unchanged ...
    assert max_error(model, nominal, theta) > 1e-3  # ... but the parts are no rotations: the projected model is off
    stretched = [p.control_points.clone() for p in model.parts]
    phi_ref = [p.basis_rows(model.reference[None, sl])[0] for p, sl in zip(model.parts, model.slices)]
    eye = torch.eye(4, dtype=F64)
    rigidify(stretched, phi_ref, 0, eye, eye)
    with torch.no_grad():
        for p, c in zip(model.parts, stretched):
            p.control_points.copy_(c)
    assert (affine_end_points(model, theta) - before).abs().max() < 1e-12
    assert max_error(model, nominal, theta) < 1e-12
    assert max(float((p.control_points - c).abs().max()) for p, c in zip(model.parts, cps)) < 1e-12


def test_a_model_with_gauges_also_converges(arm4):
    # normalise() at another reference leaves rigid gauges L_i, R_i != I: the steps and the stretch fix use them
    nominal, real = arm4
    theta, test = configurations(150, 4, 31), configurations(200, 4, 32)
    model = nominal_model(nominal, (2, 2)).normalise(torch.tensor([0.4, -0.3, 0.8, 0.2], dtype=F64))
    assert (model.gauge_left[1] - torch.eye(4, dtype=F64)).abs().max() > 0.1
    model.fit_positions(theta, real.position(theta))
    assert model.fit_info_.status is FitStatus.CONVERGED
    assert max_error(model, real, test) < 1e-11


def test_underdetermined_five_plus_five_joints():
    # 300 samples, parts of 243 x 12 unknowns each: the ridge keeps the rest at the nominal start
    nominal, real = arms(10, seed=7)
    theta, test = configurations(300, 10, 8), configurations(300, 10, 9)
    model = nominal_model(nominal, (5, 5))
    start = rms_error(model, real, test)
    with pytest.warns(UnderdeterminedWarning, match="900 equations for part 0's 2916 observable unknowns"):
        model.fit_positions(theta, real.position(theta), ridge=1e-6)
    info = model.fit_info_
    assert info.status is FitStatus.CONVERGED
    assert float(info.loss_history[-1]) < 1e-8 * float(info.loss_history[0])  # the training positions are fitted
    assert bool(torch.isfinite(model.parts[0].control_points).all())
    # 900 equations for 2916 + 729 observable unknowns do not determine the arm away from the samples:
    # measured 1.3x the nominal RMS error on held-out configurations (2.7x with ridge_space="bezier")
    assert rms_error(model, real, test) < 1.35 * start  # worse than the start: documented


def test_only_the_last_part_learns_and_its_rotation_is_kept(arm4):
    nominal, real = arm4
    theta, test = configurations(200, 4, 10), configurations(200, 4, 11)
    model = nominal_model(nominal, (2, 2))
    first = model.parts[0].control_points.clone()
    rotation = model.parts[1].control_points.view(-1, 3, 4)[..., :3].clone()
    start = rms_error(model, real, test)
    model.fit_positions(theta, real.position(theta), parts=[-1])
    assert model.fit_info_.parts == (1,)
    assert torch.equal(model.parts[0].control_points, first)  # a fixed part is not touched
    assert torch.equal(model.parts[1].control_points.view(-1, 3, 4)[..., :3], rotation)  # not observed: kept
    assert rms_error(model, real, test) < start  # the tool-like part alone absorbs some of the error


@pytest.mark.parametrize("ridge, ridge_space", [(0.0, "trig"), (1e-8, "bezier")])
def test_other_ridges_also_converge(arm4, ridge, ridge_space):
    nominal, real = arm4
    theta, test = configurations(150, 4, 12), configurations(200, 4, 13)
    model = nominal_model(nominal, (2, 2)).fit_positions(
        theta, real.position(theta), ridge=ridge, ridge_space=ridge_space
    )
    assert model.fit_info_.status is FitStatus.CONVERGED
    assert max_error(model, real, test) < 1e-11


@pytest.mark.filterwarnings("ignore::kbm_torch.exceptions.ConvergenceWarning")
def test_batched_samples_equal_flat_ones(arm4):
    nominal, real = arm4
    theta = configurations(120, 4, 14)
    flat = nominal_model(nominal, (2, 2)).fit_positions(theta, real.position(theta), max_iter=3, tol=0.0)
    batched = nominal_model(nominal, (2, 2)).fit_positions(
        theta.reshape(4, 30, 4), real.position(theta).reshape(4, 30, 3), max_iter=3, tol=0.0
    )
    for p, q in zip(flat.parts, batched.parts):
        assert torch.equal(p.control_points, q.control_points)


def test_max_iterations_warns(arm4):
    nominal, real = arm4
    theta = configurations(120, 4, 15)
    model = nominal_model(nominal, (2, 2))
    with pytest.warns(ConvergenceWarning, match="max_iter = 1"):
        model.fit_positions(theta, real.position(theta), max_iter=1)
    assert model.fit_info_.status is FitStatus.MAX_ITERATIONS and model.fit_info_.n_iter == 1


def test_float32(arm4):
    nominal, real = arms(4, dtype=torch.float32, seed=5)
    theta = configurations(150, 4, 16, dtype=torch.float32)
    test = configurations(200, 4, 17, dtype=torch.float32)
    model = nominal_model(nominal, (2, 2), dtype=torch.float32)
    start = max_error(model, real, test)
    model.fit_positions(theta, real.position(theta))
    assert model.parts[0].control_points.dtype == torch.float32
    assert model.fit_info_.position_error.dtype == torch.float32
    assert max_error(model, real, test) < 1e-4 * start  # measured: 3e-6 m, float32 rounding


# ----------------------------------------------------------------------------- concurrent NLMS
def test_one_nlms_step_of_the_last_part_reproduces_its_sample(arm4):
    # the end point is linear in the last part's translation: lr = 1 removes the error exactly
    nominal, real = arm4
    model = nominal_model(nominal, (2, 2))
    theta = configurations(1, 4, 18)
    target = real.position(theta)
    assert float((model.position(theta) - target).norm()) > 1e-3
    model.partial_fit(theta, target, measured="positions", parts=[-1])
    assert float((model.position(theta) - target).norm()) < 1e-12


def test_partial_fit_with_positions_reduces_the_held_out_error(arm4):
    nominal, real = arm4
    theta, test = configurations(400, 4, 19), configurations(300, 4, 20)
    model = nominal_model(nominal, (2, 2))
    start = rms_error(model, real, test)
    model.partial_fit(theta, real.position(theta), measured="positions")
    info = model.fit_info_
    assert info.targets == "positions" and info.shares == "auto" and info.n_samples == 400
    assert bool(info.rotation_error.isnan().all())  # positions do not observe the orientation
    assert rms_error(model, real, test) < 0.5 * start  # measured: 0.18x
    assert float(info.position_error[-100:].mean()) < 0.6 * float(info.position_error[:100].mean())  # 0.36x


def test_partial_fit_with_positions_float32():
    nominal, real = arms(4, dtype=torch.float32, seed=5)
    theta, test = configurations(200, 4, 21, dtype=torch.float32), configurations(200, 4, 22, dtype=torch.float32)
    model = nominal_model(nominal, (2, 2), dtype=torch.float32)
    start = rms_error(model, real, test)
    model.partial_fit(theta, real.position(theta), measured="positions", ratio=0.5, lr=0.5)
    assert model.fit_info_.position_error.dtype == torch.float32
    assert rms_error(model, real, test) < 0.6 * start  # measured: 0.31x


def test_the_pose_path_is_the_default(arm4):
    nominal, real = arm4
    theta = configurations(50, 4, 23)
    a = nominal_model(nominal, (2, 2)).partial_fit(theta, real.pose(theta))
    b = nominal_model(nominal, (2, 2)).partial_fit(theta, real.pose(theta), measured="poses")
    assert a.fit_info_.targets == "poses"
    for p, q in zip(a.parts, b.parts):
        assert torch.equal(p.control_points, q.control_points)


# ----------------------------------------------------------------------------- bad input
@pytest.fixture(scope="module")
def start4(arm4):
    return nominal_model(arm4[0], (2, 2))


@pytest.mark.parametrize("call", ["fit_positions", "partial_fit"])
def test_bad_positions(start4, arm4, call):
    model = copy.deepcopy(start4)
    theta = configurations(5, 4, 24)
    x = arm4[1].position(theta)
    kw = {"measured": "positions"} if call == "partial_fit" else {}
    fit = getattr(model, call)
    with pytest.raises(ValueError, match=r"expected positions of shape \(\.\.\., 3\).*got \(5, 4\)"):
        fit(theta, torch.zeros(5, 4, dtype=F64), **kw)
    with pytest.raises(ValueError, match="same leading"):
        fit(theta, x[:4], **kw)
    bad = x.clone()
    bad[2, 1] = float("nan")
    with pytest.raises(ValueError, match="positions contains 1 non-finite"):
        fit(theta, bad, **kw)
    with pytest.raises(TypeError, match=r"positions has dtype torch.float32 but the model has dtype torch.float64"):
        fit(theta, x.float(), **kw)
    with pytest.raises(TypeError, match="theta has dtype"):
        fit(theta.float(), x, **kw)


def test_positions_given_as_poses_get_a_hint(start4, arm4):
    theta = configurations(5, 4, 25)
    with pytest.raises(ValueError, match=r"\(\.\.\., 4, 4\).*measured='positions'"):
        copy.deepcopy(start4).partial_fit(theta, arm4[1].position(theta))
    with pytest.raises(ValueError, match="'poses' or 'positions'"):
        copy.deepcopy(start4).partial_fit(theta, arm4[1].position(theta), measured="points")


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(max_iter=0), "max_iter as an int >= 1"),
        (dict(ridge=-1.0), "ridge as a finite number >= 0"),
        (dict(tol=float("nan")), "tol as a finite number >= 0"),
        (dict(ridge_space="pls"), "'trig' or 'bezier'"),
        (dict(parts=[2]), r"part indices in \[0, 2\)"),
    ],
)
def test_bad_fit_positions_options(start4, arm4, kwargs, match):
    theta = configurations(5, 4, 26)
    with pytest.raises(ValueError, match=match):
        copy.deepcopy(start4).fit_positions(theta, arm4[1].position(theta), **kwargs)


@pytest.mark.filterwarnings("ignore::kbm_torch.exceptions.ConvergenceWarning")
@pytest.mark.filterwarnings("ignore::kbm_torch.exceptions.UnderdeterminedWarning")
def test_fit_positions_needs_a_start_and_kbm_parts(arm4):
    theta = configurations(5, 4, 27)
    x = arm4[1].position(theta)
    with pytest.raises(NotFittedError, match="init_from_robot"):
        ComposedKBM(4, (2, 2), dtype=F64).fit_positions(theta, x)
    other = ComposedKBM(4, (2, 2), submodel=lambda d: KBM(d, 12, variant="spline", dtype=F64), dtype=F64)
    other.init_identity()
    other.fit_positions(theta, x, max_iter=2, tol=0.0)  # any 12-output KBM works
    with pytest.raises(TypeError, match="KBM parts with 12 outputs"):
        ComposedKBM(4, (2, 2), submodel=lambda d: KBM(d, 3, dtype=F64), dtype=F64).fit_positions(theta, x)
    with pytest.raises(ValueError, match="no samples"):
        nominal_model(arm4[0], (2, 2)).fit_positions(theta[:0], x[:0])


def test_init_from_robot_checks_the_robot(arm6):
    with pytest.raises(ValueError, match="the robot has 6"):
        ComposedKBM(4, (2, 2), dtype=F64).init_from_robot(arm6[0])
    with pytest.raises(TypeError, match="Robot or a callable"):
        ComposedKBM(4, (2, 2), dtype=F64).init_from_robot(42)


def test_the_last_parts_rotation_keeps_its_start_when_all_parts_learn(arm4):
    # rigidify moves the stretch of part 0 into the last part: only into its (observed) translation
    nominal, real = arm4
    theta = configurations(150, 4, 40)
    model = nominal_model(nominal, (2, 2))
    rotation = model.parts[1].control_points.view(-1, 3, 4)[..., :3].clone()
    model.fit_positions(theta, real.position(theta))
    assert model.fit_info_.status is FitStatus.CONVERGED
    assert (model.parts[1].control_points.view(-1, 3, 4)[..., :3] - rotation).abs().max() < 1e-12
    test = configurations(200, 4, 41)
    assert max_error(model, real, test) < 1e-11  # and the positions are still those of the real arm


@pytest.fixture(scope="module")
def noisy6(arm6):
    # 1 mm noise: the raw rotations drift off SO(3), the projected model's error exceeds the sweeps' loss
    nominal, real = arm6
    theta = configurations(300, 6, 1)
    x = real.position(theta) + 1e-3 * torch.randn(300, 3, generator=torch.Generator().manual_seed(0), dtype=F64)
    model = nominal_model(nominal, (3, 3))
    with pytest.warns(UserWarning, match="rotations projected onto SO"):
        model.fit_positions(theta, x)
    return model, theta, x


def test_projected_loss_is_reported(noisy6):
    model, theta, x = noisy6
    info = model.fit_info_
    projected = float((model.position(theta) - x).pow(2).sum(-1).mean())
    assert info.projected_loss == pytest.approx(projected, rel=1e-12)
    assert info.projected_loss > 2 * info.loss  # the warning's condition; measured 2.8x (4.7x without the final step)


def projected_translation_gradient(model, theta, x):
    """Autograd gradient of the projected training MSE in the last part's translation control points."""
    last = model.parts[-1]
    cps = last.control_points.detach().clone().requires_grad_(True)
    first = model.pose(theta) @ torch.linalg.inv(model.part_poses(theta)[-1])  # the parts before the last
    feats = last.basis_rows(theta[:, model.slices[-1]]) @ cps  # (n, 12)
    end = (first @ model.gauge_left[-1] @ features_to_pose(feats) @ model.gauge_right[-1])[:, :3, 3]
    assert (end - model.position(theta)).abs().max() < 1e-12
    (grad,) = torch.autograd.grad((end - x).pow(2).sum(-1).mean(), cps)
    return float(grad.view(-1, 3, 4)[..., 3].abs().max())


def test_the_final_step_makes_the_last_translation_stationary_for_the_projected_loss(arm6, noisy6):
    # outside check by autograd: after the final step the projected training loss is stationary in the
    # variables that step solves for (ridge 1e-10: a tiny pull); at the nominal start it is not
    model, theta, x = noisy6
    start = projected_translation_gradient(nominal_model(arm6[0], (3, 3)), theta, x)
    assert start > 1e-5
    assert projected_translation_gradient(model, theta, x) < 1e-7 * start


def test_a_float32_model_from_a_float64_robot(arm4):
    nominal, _ = arm4
    model = ComposedKBM.for_robot(nominal, (2, 2), dtype=torch.float32).init_from_robot(nominal)
    theta = configurations(100, 4, 42)
    assert model.parts[0].control_points.dtype == torch.float32
    assert float((model.position(theta.float()) - nominal.position(theta).float()).norm(dim=-1).max()) < 1e-5


def test_a_block_step_too_large_for_the_device_is_refused(monkeypatch):
    import kbm_torch._validation as validation

    monkeypatch.setattr(validation, "device_memory_bytes", lambda device: 1 << 20)  # a 1 MiB device
    phi = torch.rand(400, 27, dtype=F64)  # primal: 324 x 324 Gram, 3 copies = 2.5 MB
    k = torch.rand(400, 3, 12, dtype=F64)
    with pytest.raises(MemoryError, match="block step"):
        ridge_update(phi, k, torch.rand(400, 3, dtype=F64), 1e-6)


def test_partial_fit_accepts_the_deprecated_poses_keyword(arm4):
    nominal, real = arm4
    theta = configurations(30, 4, 43)
    new = nominal_model(nominal, (2, 2)).partial_fit(theta, real.pose(theta))
    with pytest.warns(DeprecationWarning, match="poses=...\\) is deprecated"):
        old = nominal_model(nominal, (2, 2)).partial_fit(theta, poses=real.pose(theta))
    for p, q in zip(new.parts, old.parts):
        assert torch.equal(p.control_points, q.control_points)
    with pytest.raises(TypeError, match="both targets and poses"):
        nominal_model(nominal, (2, 2)).partial_fit(theta, real.pose(theta), poses=real.pose(theta))
