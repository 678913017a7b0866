"""Reaching with a body schema that adapts (beyond the thesis): a Panda with an unknown tool and
joint offsets reaches a sequence of targets by inverse kinematics on its LEARNED model, observes the
pose it actually reached, and updates the model with that one sample before the next reach.

- Nominal robot: the 7-dof Panda of example-robot-data (``panda()``: ``panda_link0 -> panda_link8``,
  the flange), float64, the URDF's joint limits.
- True robot (:class:`DeformedRobot`, ``nominal.pose(theta + offset) @ tool``), per scenario:
  ``"tool"``: an unknown rigid tool, 150 mm along the flange's z axis; ``"tool+offsets"``: that tool
  and +3 deg on panda_joint2 (shoulder, in the first part of the (4, 3) decomposition) and on
  panda_joint6 (wrist, in the second part), so that neither part alone can absorb the change;
  ``"tool+offsets, noisy"``: the same, with measurement noise on the observed poses (0.5 mm per axis,
  0.05 deg per rotation axis).
- Targets: poses (position and orientation) of the TRUE robot at configurations uniform inside the
  joint limits, so each is reachable; the same configurations in every scenario and condition of a
  repetition. The first reach starts from the centre of the limits.
- Each reach: ``solve_ik`` on the model (pose target, warm start from the previous solution plus 16
  uniform restarts), command the solution, measure the true pose (plus noise), record the error of
  the true pose against the target (position mm, rotation deg), update the model with the sample.

Conditions (:data:`CONDITIONS`): no learning; a single ``KBM(7, 12)`` learning by NLMS or by RLS (the
Bayesian KBM's Kalman update, prior centred on the nominal model); a ``ComposedKBM(7, (4, 3))``
learning by concurrent NLMS (both parts or only the distal one, n2), by RLS of n2 only, or of both
parts by an extended Kalman filter or a Gauss-Newton MAP refit over all reaches so far
(:mod:`._composite_map`); and the exact model (IK on the true robot: the floor). Every model starts
exact for the NOMINAL robot. A second study, without IK, measures each learner's model error on
random configurations against the number of i.i.d. samples seen (where the learners differ and why).
"""

from __future__ import annotations

import math
import time

import torch

from kbm_torch.decomposition import ComposedKBM
from kbm_torch.ik import solve_ik
from kbm_torch.kinematics import PoseKinematics
from kbm_torch.models import KBM
from kbm_torch.robots import panda
from kbm_torch.solvers import BayesHyper
from kbm_torch.transforms import pose_error, pose_to_features, so3_exp

from ._common import Progress, generator, pyplot, row, save_figure
from ._composite_map import CompositeGaussian
from ._plots import COLORS

THESIS = {
    "reaching": {
        "figure": "beyond the thesis (reaching with an adapting body schema)",
        "caption": "A 7-dof Panda with an unknown 150 mm tool (and +3 deg joint offsets) reaches random targets by "
        "IK on its learned kinematics and updates the model after every reach; the error of the reached pose on "
        "the true robot against the number of reaches, for several learners. The thesis's motivation (tool use, a "
        "body schema that adapts) on a real arm's URDF; the target is the issue's.",
        "quotes": [
            "To simulate that the robot holds a tool, the length of the last arm element is elongated to its double of "
            "400 mm. (ch. 6.3.2, on an 8-dof DH arm)",
            "when adapting the network that depends on the proximal joints, it is expected that the deformation cannot "
            "be compensated at all. On the other hand, the adaptation should be much faster when adapting the "
            "remaining network only.",
            "the decomposition absorbs the error much more quickly than a single network.",
        ],
        "numbers": {
            "target_mm": 1.0,
            "within_reaches": 100,
            "tool_m": 0.15,
            "offset_deg": 3.0,
            "offset_joints": ["panda_joint2", "panda_joint6"],
            "splits": [4, 3],
        },
    },
}

DTYPE = torch.float64
TOOL_M = 0.15
OFFSET_DEG = 3.0
OFFSET_JOINTS = (1, 5)  # panda_joint2, panda_joint6 (0-based)
SPLITS = (4, 3)
NOISE = {"position_mm": 0.5, "rotation_deg": 0.05}  # the noisy scenario's measurement noise (std per axis)
SCENARIOS = {
    "tool": {"tool": True, "offsets": False, "noise": False},
    "tool+offsets": {"tool": True, "offsets": True, "noise": False},
    "tool+offsets, noisy": {"tool": True, "offsets": True, "noise": True},
}
# learners: NLMS step size (the thesis's Fig. 6.17 rate; 0.3 and 0.5 were slower in the study), the
# Gaussian prior (std SIGMA of every output around the nominal, ratio 1: no preference between a joint's
# constant and its first harmonic) and the assumed observation noise without measurement noise
LR = 1.0
SIGMA = 0.1
RATIO = 1.0
MIN_NOISE = 1e-4
IK = {"restarts": 16, "max_iter": 60, "position_tolerance": 1e-6, "rotation_tolerance": 1e-5}
GN_ITERATIONS = 2

CONDITIONS = {
    "no learning": "the nominal KBM(7, 12), never updated",
    "KBM, NLMS": f"single KBM(7, 12) (3^7 = 2187 control points per output), partial_fit(theta, features, lr={LR:g})",
    "KBM, RLS": "single KBM(7, 12), set_prior(BayesHyper(ratio 1, prior std 0.1 per output, noise)) centred on the "
    "nominal model, then partial_fit(method='rls') per reach",
    "(4, 3), NLMS both": f"ComposedKBM(7, (4, 3)).partial_fit(theta, pose, lr={LR:g}) (concurrent NLMS, ratio 'auto')",
    "(4, 3), NLMS n2": f"ComposedKBM.partial_fit(theta, pose, lr={LR:g}, parts=[-1]): only the distal part (27 "
    "control points per output)",
    "(4, 3), RLS n2": "ComposedKBM.partial_fit(parts=[-1]) with the part's KBM RLS (set_prior centred on the nominal "
    "part): the Kalman update of n2 from the target n1(theta_1..4)^-1 X",
    "(4, 3), EKF both": "extended Kalman filter over both parts' trigonometric coefficients jointly (108 x 12), "
    "linearised at the current parts, one update per reach (_composite_map.CompositeGaussian.ekf_update)",
    "(4, 3), GN refit both": f"MAP of both parts given every reach so far and the prior, {GN_ITERATIONS} Gauss-Newton "
    "steps per reach from the previous estimate (CompositeGaussian.refit): several updates per reach",
    "exact model": "IK on the true robot (the floor: IK precision)",
}
# the random-sample study: learners beyond the reaching conditions (tried while choosing those)
STUDY_EXTRA = {
    "KBM, NLMS, Bezier variant": "single KBM(7, 12) of the Bezier variant (alpha = 45 deg), NLMS lr 1",
    "KBM, NLMS lr 0.3": "single KBM(7, 12), spline variant, NLMS lr 0.3",
    "KBM, RLS ratio 0.1": "single KBM(7, 12), RLS with prior ratio r = 0.1 (favours few-joint interactions)",
    "(4, 3), NLMS both, Bezier variant": "ComposedKBM of Bezier-variant parts, concurrent NLMS lr 1",
    "(4, 3), NLMS both lr 0.5": "concurrent NLMS, lr 0.5",
    "(4, 3), NLMS both lr 0.3": "concurrent NLMS, lr 0.3",
    "(4, 3), RLS both (shares)": "both parts' KBM RLS inside concurrent learning (each part sees its 'auto' share "
    "of the error as a measurement)",
    "(4, 3), EKF both ratio 0.3": "the EKF with prior ratio r = 0.3",
    "(4, 3), NLMS both, replay": "concurrent NLMS lr 1, after each sample one more sweep over every sample so far "
    "(several updates per sample)",
}
# the reaching condition each study variant modifies (its colour in the plot)
STUDY_BASE = {
    "KBM, NLMS, Bezier variant": "KBM, NLMS",
    "KBM, NLMS lr 0.3": "KBM, NLMS",
    "KBM, RLS ratio 0.1": "KBM, RLS",
    "(4, 3), NLMS both, Bezier variant": "(4, 3), NLMS both",
    "(4, 3), NLMS both lr 0.5": "(4, 3), NLMS both",
    "(4, 3), NLMS both lr 0.3": "(4, 3), NLMS both",
    "(4, 3), RLS both (shares)": "(4, 3), RLS n2",
    "(4, 3), EKF both ratio 0.3": "(4, 3), EKF both",
    "(4, 3), NLMS both, replay": "(4, 3), NLMS both",
}
SETTINGS = {
    "full": {
        "scenarios": {
            "tool": list(CONDITIONS),
            "tool+offsets": list(CONDITIONS),
            "tool+offsets, noisy": [
                "no learning",
                "KBM, NLMS",
                "(4, 3), RLS n2",
                "(4, 3), EKF both",
                "(4, 3), GN refit both",
                "exact model",
            ],
        },
        "reaches": 150,
        "reps": 3,
        "study": {
            "scenarios": ["tool", "tool+offsets"],
            "samples": 200,
            "checkpoints": [0, 10, 25, 50, 75, 100, 150, 200],
            "n_test": 300,
            "learners": [c for c in CONDITIONS if c not in ("no learning", "exact model")] + list(STUDY_EXTRA),
            "replay_samples": 100,
        },
    },
    "quick": {
        "scenarios": {"tool": ["no learning", "KBM, NLMS", "(4, 3), RLS n2", "exact model"]},
        "reaches": 35,
        "reps": 1,
        "study": {
            "scenarios": ["tool"],
            "samples": 40,
            "checkpoints": [0, 20, 40],
            "n_test": 100,
            "learners": ["KBM, NLMS", "(4, 3), NLMS n2", "(4, 3), RLS n2"],
            "replay_samples": 0,
        },
    },
}
RECENT = 10  # the "final" error: median over the last RECENT reaches and the repetitions
WINDOW = 5  # plotted: median over the repetitions and a centred window of WINDOW reaches


# ---------------------------------------------------------------- robots
class DeformedRobot(PoseKinematics):
    """The true robot ``nominal.pose(theta + offset) @ tool`` (implements the kinematics contract;
    ``position`` and the Jacobians' other forms come from :class:`~kbm_torch.kinematics.PoseKinematics`).

    Args:
        nominal: a :class:`~kbm_torch.robots.Robot`.
        offset: ``(dof,)`` joint offsets in radians (the encoders read ``theta``, the joints sit at
            ``theta + offset``).
        tool: ``(4, 4)`` rigid transform after the end link.
    """

    def __init__(self, nominal, offset: torch.Tensor, tool: torch.Tensor):
        self.nominal, self.dof = nominal, nominal.dof
        self.offset = torch.as_tensor(offset, dtype=nominal.dtype)
        self.tool = torch.as_tensor(tool, dtype=nominal.dtype)
        self.joint_limits = nominal.joint_limits

    def pose(self, theta: torch.Tensor) -> torch.Tensor:
        """``(..., dof) -> (..., 4, 4)``."""
        return self.nominal.pose(theta + self.offset) @ self.tool

    def pose_and_jacobian(self, theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Pose ``(..., 4, 4)`` and geometric Jacobian ``(..., 6, dof)`` of the tool point: ``v + w x (R t)``."""
        pose, jac = self.nominal.pose_and_jacobian(theta + self.offset)
        lever = pose[..., :3, :3] @ self.tool[:3, 3]  # (..., 3): flange -> tool point, base frame
        w = jac[..., 3:, :]  # (..., 3, dof)
        v = jac[..., :3, :] + torch.linalg.cross(w, lever[..., :, None].expand_as(w), dim=-2)
        return pose @ self.tool, torch.cat((v, w), dim=-2)


def nominal_robot():
    """The nominal Panda (flange ``panda_link8``), float64."""
    return panda(dtype=DTYPE)


def true_robot(scenario: str, nominal=None) -> DeformedRobot:
    """The true robot of a scenario (see :data:`SCENARIOS`)."""
    nominal = nominal_robot() if nominal is None else nominal
    spec = SCENARIOS[scenario]
    tool = torch.eye(4, dtype=DTYPE)
    if spec["tool"]:
        tool[2, 3] = TOOL_M
    offset = torch.zeros(nominal.dof, dtype=DTYPE)
    if spec["offsets"]:
        offset[list(OFFSET_JOINTS)] = math.radians(OFFSET_DEG)
    return DeformedRobot(nominal, offset, tool)


def measurement_noise(scenario: str) -> tuple[float, float]:
    """``(position std in m, rotation std in rad)`` per axis of the observed poses."""
    if not SCENARIOS[scenario]["noise"]:
        return 0.0, 0.0
    return NOISE["position_mm"] / 1000.0, math.radians(NOISE["rotation_deg"])


def observe(pose: torch.Tensor, noise: tuple[float, float], gen: torch.Generator) -> torch.Tensor:
    """The measured pose: ``pose (4, 4)`` with Gaussian position noise and a rotation by ``exp(N(0, s^2 I))``."""
    sp, sr = noise
    if sp == 0 and sr == 0:
        return pose
    out = pose.clone()
    out[:3, 3] += sp * torch.randn(3, generator=gen, dtype=pose.dtype)
    out[:3, :3] = pose[:3, :3] @ so3_exp(sr * torch.randn(3, generator=gen, dtype=pose.dtype))
    return out


# ---------------------------------------------------------------- learners
class _RLSPart(KBM):
    """A KBM part whose ``partial_fit`` (called by ComposedKBM's concurrent learning) is the RLS update."""

    def partial_fit(self, theta, x, *, lr: float = 1.0, passes: int = 1, method: str = "rls", forgetting: float = 1.0):
        return super().partial_fit(theta, x, method="rls", forgetting=forgetting)


def _hyper(dof: int, noise: torch.Tensor, ratio: float = RATIO) -> BayesHyper:
    """Prior std ``SIGMA`` of every output at every theta (``s (1 + r)^dof = SIGMA^2``), noise std ``noise (12,)``."""
    scale = torch.full((12,), SIGMA**2 / (1 + ratio) ** dof, dtype=torch.float64)
    return BayesHyper(torch.full((dof,), float(ratio), dtype=torch.float64), scale, noise)


def _learner_noise(noise: tuple[float, float]) -> torch.Tensor:
    """``(12,)`` observation noise std per pose feature for the Gaussian learners."""
    sp, sr = max(noise[0], MIN_NOISE), max(noise[1], MIN_NOISE)
    return torch.tensor([sr, sr, sr, sp] * 3, dtype=torch.float64)


class Nominal:
    """The nominal models: a single ``KBM(7, 12)`` fitted exactly by ``init_from`` (built once per variant,
    copied by :meth:`kbm`) and the (4, 3) decomposition fitted exactly by ``fit_independent(grid=3)``
    (:meth:`decomposition`, cheap: fitted anew each time)."""

    def __init__(self, nominal=None):
        self.robot = nominal_robot() if nominal is None else nominal
        self._single: dict[str, KBM] = {}
        self.kbm()  # the spline variant every condition uses

    def kbm(self, variant: str = "spline") -> KBM:
        """A fresh copy of the exact single KBM of the nominal robot."""
        lim = self.robot.joint_limits
        if variant not in self._single:
            self._single[variant] = KBM(7, 12, variant=variant, joint_limits=lim, dtype=DTYPE).init_from(
                lambda t: pose_to_features(self.robot.pose(t))
            )
        model = KBM(7, 12, variant=variant, joint_limits=lim, dtype=DTYPE)
        model.load_state_dict(self._single[variant].state_dict())
        return model

    def decomposition(self, variant: str = "spline", part=KBM) -> ComposedKBM:
        """``ComposedKBM(7, (4, 3))`` of ``part(d, 12, variant=variant)`` sub-models, exact for the nominal robot."""
        model = ComposedKBM(
            7,
            SPLITS,
            joint_limits=self.robot.joint_limits,
            dtype=DTYPE,
            submodel=lambda d: part(d, 12, variant=variant, dtype=DTYPE),
        )
        return model.fit_independent(self.robot, grid=3)


class Learner:
    """A model for IK and its update ``update(theta (dof,), pose (4, 4))`` after each reach."""

    def __init__(self, model, update=None):
        self.model, self._update = model, update

    def update(self, theta: torch.Tensor, pose: torch.Tensor) -> None:
        if self._update is not None:
            self._update(theta, pose)


# how each condition learns: the model it starts from, the update, and its options (defaults: spline
# variant, lr LR, prior ratio RATIO, every part)
LEARNERS = {
    "no learning": {"model": "kbm", "update": None},
    "KBM, NLMS": {"model": "kbm", "update": "nlms"},
    "KBM, RLS": {"model": "kbm", "update": "rls"},
    "(4, 3), NLMS both": {"model": "decomposition", "update": "nlms"},
    "(4, 3), NLMS n2": {"model": "decomposition", "update": "nlms", "parts": [-1]},
    "(4, 3), RLS n2": {"model": "decomposition", "update": "rls", "parts": [-1]},
    "(4, 3), EKF both": {"model": "decomposition", "update": "ekf"},
    "(4, 3), GN refit both": {"model": "decomposition", "update": "refit"},
    "exact model": {"model": "truth", "update": None},
    "KBM, NLMS, Bezier variant": {"model": "kbm", "update": "nlms", "variant": "bezier"},
    "KBM, NLMS lr 0.3": {"model": "kbm", "update": "nlms", "lr": 0.3},
    "KBM, RLS ratio 0.1": {"model": "kbm", "update": "rls", "ratio": 0.1},
    "(4, 3), NLMS both, Bezier variant": {"model": "decomposition", "update": "nlms", "variant": "bezier"},
    "(4, 3), NLMS both lr 0.5": {"model": "decomposition", "update": "nlms", "lr": 0.5},
    "(4, 3), NLMS both lr 0.3": {"model": "decomposition", "update": "nlms", "lr": 0.3},
    "(4, 3), RLS both (shares)": {"model": "decomposition", "update": "rls"},
    "(4, 3), EKF both ratio 0.3": {"model": "decomposition", "update": "ekf", "ratio": 0.3},
    "(4, 3), NLMS both, replay": {"model": "decomposition", "update": "nlms", "replay": True},
}


def make_learner(
    condition: str, nominal: Nominal, truth: DeformedRobot, noise: tuple[float, float], samples: list | None = None
) -> Learner:
    """The learner of a condition (:data:`LEARNERS`), starting from the nominal models.

    Args:
        noise: ``(position m, rotation rad)`` std of the measurement noise (sets the Gaussian learners'
            observation noise, at least ``MIN_NOISE``).
        samples: for the replay learner: the ``(theta, pose)`` seen so far, appended by the caller
            before each update.
    """
    if condition not in LEARNERS:
        raise ValueError(f"unknown condition {condition!r}; expected one of {list(LEARNERS)}")
    spec = LEARNERS[condition]
    how, variant = spec["update"], spec.get("variant", "spline")
    lr, ratio, parts = spec.get("lr", LR), spec.get("ratio", RATIO), spec.get("parts")
    sigma_n = _learner_noise(noise)
    if spec["model"] == "truth":
        return Learner(truth)
    if spec["model"] == "kbm":
        model = nominal.kbm(variant)
        if how is None:
            return Learner(model)
        if how == "rls":
            model.set_prior(_hyper(7, sigma_n, ratio))
            return Learner(model, lambda t, p: model.partial_fit(t[None], pose_to_features(p)[None], method="rls"))
        return Learner(model, lambda t, p: model.partial_fit(t[None], pose_to_features(p)[None], lr=lr))
    if how == "nlms":
        model = nominal.decomposition(variant)
        if spec.get("replay"):

            def replay(t, p):
                model.partial_fit(t[None], p[None], lr=lr, parts=parts)
                model.partial_fit(
                    torch.stack([x[0] for x in samples]), torch.stack([x[1] for x in samples]), lr=lr, parts=parts
                )

            return Learner(model, replay)
        return Learner(model, lambda t, p: model.partial_fit(t[None], p[None], lr=lr, parts=parts))
    if how == "rls":
        model = nominal.decomposition(variant, part=_RLSPart)
        for i in [len(SPLITS) - 1] if parts else range(len(SPLITS)):
            model.parts[i].set_prior(_hyper(SPLITS[i], sigma_n, ratio))
        return Learner(model, lambda t, p: model.partial_fit(t[None], p[None], parts=parts))
    model = nominal.decomposition(variant)
    gauss = CompositeGaussian(model, parts=parts, sigma=SIGMA, ratio=ratio, noise=sigma_n)
    if how == "ekf":
        return Learner(model, gauss.ekf_update)

    def refit(t, p):
        gauss.observe(t, p)
        gauss.refit(GN_ITERATIONS)

    return Learner(model, refit)


# ---------------------------------------------------------------- the reaching loop
def target_configurations(n: int, limits: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """``(n, dof)`` configurations uniform inside ``limits (dof, 2)``."""
    u = torch.rand(n, limits.shape[0], generator=gen, dtype=DTYPE)
    return limits[:, 0] + u * (limits[:, 1] - limits[:, 0])


def reach_sequence(
    learner: Learner,
    truth: DeformedRobot,
    targets: torch.Tensor,
    *,
    noise=(0.0, 0.0),
    gen_ik: torch.Generator,
    gen_noise: torch.Generator,
    samples: list | None = None,
    start: torch.Tensor | None = None,
) -> dict:
    """Reach ``targets (n, 4, 4)`` one after the other, updating the learner after each reach.

    Returns:
        per reach: ``position_mm`` and ``rotation_deg`` (the true pose against the target),
        ``model_residual_mm`` (IK's position residual on the model), ``converged``, ``iterations``,
        ``theta`` (the commanded configurations, rad); and the seconds spent in IK and in updates.
    """
    lim = truth.joint_limits
    prev = lim.mean(dim=1) if start is None else start
    out = {
        "position_mm": [],
        "rotation_deg": [],
        "model_residual_mm": [],
        "converged": [],
        "iterations": [],
        "theta": [],
    }
    t_ik = t_up = 0.0
    for target in targets:
        t0 = time.perf_counter()
        sol = solve_ik(learner.model, target, seeds=prev, generator=gen_ik, **IK)
        t1 = time.perf_counter()
        theta = sol.theta.detach()
        reached = truth.pose(theta)
        dp, dr = pose_error(reached, target)
        measured = observe(reached, noise, gen_noise)
        if samples is not None:
            samples.append((theta, measured))
        learner.update(theta, measured)
        t_up += time.perf_counter() - t1
        t_ik += t1 - t0
        out["position_mm"].append(float(dp) * 1000.0)
        out["rotation_deg"].append(math.degrees(float(dr)))
        out["model_residual_mm"].append(float(sol.position_error) * 1000.0)
        out["converged"].append(bool(sol.converged))
        out["iterations"].append(int(sol.iterations))
        out["theta"].append(theta.tolist())
        prev = theta
    out["ik_seconds"], out["update_seconds"] = t_ik, t_up
    return out


# ---------------------------------------------------------------- summaries
def _median(values) -> float:
    """The median of floats (the mean of the two middle ones for an even count)."""
    return float(torch.tensor(values, dtype=torch.float64).quantile(0.5))


def median_curve(per_rep: list[list[float]]) -> list[float]:
    """Median over the repetitions, per reach."""
    return [_median(vals) for vals in zip(*per_rep)]


def reaches_to(curve: list[float], level: float):
    """The first reach count n (1-based) from which ``curve`` stays below ``level`` to its end (None: never)."""
    n = None
    for k in range(len(curve) - 1, -1, -1):
        if curve[k] >= level:
            break
        n = k + 1
    return n


def smooth(curve: list[float], window: int = WINDOW) -> list[float]:
    """Running median over a centred window."""
    h = window // 2
    return [_median(curve[max(0, k - h) : k + h + 1]) for k in range(len(curve))]


def summarise(runs: list[dict], *, target_mm: float, within: int) -> dict:
    pos = [r["position_mm"] for r in runs]
    rot = [r["rotation_deg"] for r in runs]
    med, med_rot = median_curve(pos), median_curve(rot)
    n = len(med)
    lo = max(0, min(within, n) - 10)
    need = reaches_to(med, target_mm)
    per_rep = [reaches_to(p, target_mm) for p in pos]
    return {
        "median_position_mm": med,
        "median_rotation_deg": med_rot,
        "reaches_to_target": need,
        "reaches_to_target_per_rep": per_rep,
        "holds": need is not None and need <= within,
        "position_mm_at_within": _median([v for p in pos for v in p[lo : min(within, n)]]),
        "rotation_deg_at_within": _median([v for p in rot for v in p[lo : min(within, n)]]),
        "final_position_mm": _median([v for p in pos for v in p[-RECENT:]]),
        "final_rotation_deg": _median([v for p in rot for v in p[-RECENT:]]),
        "first_position_mm": _median([p[0] for p in pos]),
        "ik_converged_fraction": sum(map(sum, (r["converged"] for r in runs))) / sum(len(r["converged"]) for r in runs),
        "ik_seconds": sum(r["ik_seconds"] for r in runs),
        "update_seconds": sum(r["update_seconds"] for r in runs),
    }


def _compact(run: dict) -> dict:
    """What the JSON keeps of a run: the per-reach errors (4 significant digits), IK's convergence on the
    model (1 / 0) and the seconds; not the configurations, residuals and iteration counts (the file
    stays below a megabyte)."""
    sig = lambda v: float(f"{v:.4g}")  # noqa: E731
    out = {k: [sig(v) for v in run[k]] for k in ("position_mm", "rotation_deg")}
    out["converged"] = [int(c) for c in run["converged"]]
    out["ik_seconds"], out["update_seconds"] = run["ik_seconds"], run["update_seconds"]
    return out


# ---------------------------------------------------------------- the study without IK
def learning_curve(
    condition: str,
    nominal: Nominal,
    truth: DeformedRobot,
    theta: torch.Tensor,
    test_theta: torch.Tensor,
    checkpoints: list[int],
) -> dict:
    """Model error (median and mean over ``test_theta``, position mm / rotation deg) of the true robot
    after each checkpoint's number of i.i.d. noise-free samples ``theta (n, dof)``."""
    samples: list = []
    learner = make_learner(condition, nominal, truth, (0.0, 0.0), samples)
    poses, test_poses = truth.pose(theta), truth.pose(test_theta)
    out = {"position_mm_median": [], "position_mm_mean": [], "rotation_deg_median": []}
    seen, t0 = 0, time.perf_counter()
    for c in checkpoints:
        while seen < c:
            samples.append((theta[seen], poses[seen]))
            learner.update(theta[seen], poses[seen])
            seen += 1
        with torch.no_grad():
            dp, dr = pose_error(learner.model.pose(test_theta), test_poses)
        out["position_mm_median"].append(float(dp.median()) * 1000.0)
        out["position_mm_mean"].append(float(dp.mean()) * 1000.0)
        out["rotation_deg_median"].append(math.degrees(float(dr.median())))
    out["seconds"] = time.perf_counter() - t0
    return out


# ---------------------------------------------------------------- run
def run(name: str, *, quick: bool, seed: int) -> dict:
    """Run ``reaching``; returns ``{"setup": ..., "results": ...}``."""
    cfg = SETTINGS["quick" if quick else "full"]
    num = THESIS[name]["numbers"]
    nominal = Nominal()
    lim = nominal.robot.joint_limits
    n, reps = cfg["reaches"], cfg["reps"]
    progress = Progress(
        name,
        sum(len(c) for c in cfg["scenarios"].values()) * reps
        + len(cfg["study"]["scenarios"]) * len(cfg["study"]["learners"]),
    )
    reaching = {}
    for scenario, conditions in cfg["scenarios"].items():
        truth = true_robot(scenario, nominal.robot)
        noise = measurement_noise(scenario)
        per_cond = {c: [] for c in conditions}
        for r in range(reps):
            targets = truth.pose(target_configurations(n, lim, generator(seed, "targets", r)))
            for c in conditions:
                learner = make_learner(c, nominal, truth, noise)
                res = reach_sequence(
                    learner,
                    truth,
                    targets,
                    noise=noise,
                    gen_ik=generator(seed, "ik", scenario, c, r),
                    gen_noise=generator(seed, "noise", scenario, c, r),
                )
                per_cond[c].append(res)
                progress.step(
                    f"{scenario}, {c}, rep {r + 1}/{reps}: {res['position_mm'][0]:.3g} -> "
                    f"{_median(res['position_mm'][-RECENT:]):.3g} mm (median of the last {RECENT}), "
                    f"IK {res['ik_seconds']:.0f} s, updates {res['update_seconds']:.0f} s"
                )
        reaching[scenario] = {
            "noise": {"position_m": noise[0], "rotation_rad": noise[1]},
            "conditions": {
                c: {
                    "summary": summarise(runs, target_mm=num["target_mm"], within=num["within_reaches"]),
                    "reps": [_compact(x) for x in runs],
                }
                for c, runs in per_cond.items()
            },
        }
    study = _study(cfg["study"], nominal, seed, progress)
    setup = {
        "robots": {
            "nominal": "panda() of example-robot-data: panda_link0 -> panda_link8 (the flange), 7 revolute joints, URDF limits",
            "true": f"nominal.pose(theta + offset) @ tool: tool {TOOL_M * 1000:g} mm along the flange z axis; offsets "
            f"+{OFFSET_DEG:g} deg on panda_joint2 and panda_joint6 (tool+offsets scenarios); joint 2 lies in the first "
            "part of the (4, 3) decomposition, joint 6 in the second",
            "measurement_noise": f"noisy scenario: {NOISE['position_mm']} mm per position axis, {NOISE['rotation_deg']} "
            "deg per rotation axis (R exp(N(0, s^2 I))) on the observed pose; none otherwise",
        },
        "targets": "poses (position + orientation) of the TRUE robot at configurations uniform inside the joint "
        "limits (reachable); the same configurations for every scenario and condition of a repetition",
        "ik": f"solve_ik(model, pose target, seeds=previous solution, restarts={IK['restarts']}, max_iter={IK['max_iter']}, "
        f"position_tolerance={IK['position_tolerance']} m, rotation_tolerance={IK['rotation_tolerance']} rad, "
        "rotation_weight 0.2 m/rad); the first reach starts from the centre of the limits",
        "initial_models": "KBM(7, 12, variant='spline').init_from(nominal pose features) (exact, 2187 control points "
        "per output); ComposedKBM(7, (4, 3)) of spline KBM(d, 12) parts, fit_independent(nominal, grid=3) (exact, "
        "81 + 27 control points per output)",
        "variant": "spline KBMs everywhere: over the Panda's full joint ranges the Bezier variant's NLMS does not "
        "converge (study: 'Bezier variant' rows); least squares, RLS and the Gaussian learners do not depend on it",
        "conditions": CONDITIONS,
        "study_extra_learners": STUDY_EXTRA,
        "nlms_lr": LR,
        "prior": f"Gaussian prior on the trigonometric coefficients centred on the nominal model: ratio r = {RATIO:g}, "
        f"scale s = {SIGMA}^2 / (1 + r)^d so that every output's prior std is {SIGMA} (m for positions, unitless "
        f"for rotation entries) at every theta; observation noise std {MIN_NOISE} (m and unitless) without "
        "measurement noise, else the measurement noise's std",
        "metric": "position error |p_true(theta) - p_target| in mm and rotation angle in deg of the reached pose on "
        "the true robot",
        "reaches_to_target": f"the first reach n from which the median over the repetitions of the position error "
        f"stays below {num['target_mm']} mm to the end of the run ({n} reaches); holds: n <= {num['within_reaches']}",
        "plot": f"median over the repetitions and a centred window of {WINDOW} reaches",
        "reaches": n,
        "repetitions": reps,
        "study": "model error on test configurations uniform in the limits after i.i.d. noise-free samples uniform in "
        "the limits, no IK; median over the test set",
    }
    return {
        "setup": setup,
        "results": {
            "reaching": reaching,
            "study": study,
            "target_mm": num["target_mm"],
            "within_reaches": num["within_reaches"],
        },
    }


def _study(cfg: dict, nominal: Nominal, seed: int, progress: Progress) -> dict:
    lim = nominal.robot.joint_limits
    out = {"checkpoints": cfg["checkpoints"], "n_test": cfg["n_test"], "scenarios": {}}
    for scenario in cfg["scenarios"]:
        truth = true_robot(scenario, nominal.robot)
        theta = target_configurations(cfg["samples"], lim, generator(seed, "study", scenario))
        test = target_configurations(cfg["n_test"], lim, generator(seed, "study-test", scenario))
        curves = {}
        for c in cfg["learners"]:
            cps = cfg["checkpoints"]
            if "replay" in c:
                cps = [k for k in cps if k <= cfg["replay_samples"]]
                if len(cps) < 2:
                    continue
            curves[c] = learning_curve(c, nominal, truth, theta, test, cps)
            curves[c]["checkpoints"] = cps
            progress.step(
                f"study {scenario}, {c}: {curves[c]['position_mm_median'][0]:.3g} -> "
                f"{curves[c]['position_mm_median'][-1]:.3g} mm after {cps[-1]} samples "
                f"({curves[c]['seconds']:.0f} s)"
            )
        out["scenarios"][scenario] = curves
    return out


# ---------------------------------------------------------------- plot
def _style(condition: str, j: int) -> dict:
    if condition == "exact model":
        return {"color": "k", "ls": ":", "lw": 1.2}
    if condition == "no learning":
        return {"color": "0.5", "ls": "--", "lw": 1.2}
    return {"color": COLORS[j % len(COLORS)], "ls": "-", "lw": 1.4}


def plot(record: dict, path: str) -> bool:
    """Write the figure; returns False when matplotlib is missing."""
    plt = pyplot()
    if plt is None:
        return False
    res = record["results"]
    scenarios = list(res["reaching"])
    study = res["study"]["scenarios"]
    names = list(CONDITIONS)
    cols = max(len(scenarios), len(study))
    fig, axes = plt.subplots(3, cols, figsize=(4.9 * cols, 11.0), squeeze=False)
    for col in range(cols):
        if col >= len(scenarios):
            axes[0][col].axis("off")
            axes[1][col].axis("off")
            continue
        scenario = scenarios[col]
        conds = res["reaching"][scenario]["conditions"]
        for key, row_ax, unit in (
            ("median_position_mm", axes[0][col], "position error [mm]"),
            ("median_rotation_deg", axes[1][col], "rotation error [deg]"),
        ):
            for c, d in conds.items():
                ys = [max(v, 1e-7) for v in smooth(d["summary"][key])]
                xs = list(range(1, len(ys) + 1))
                label = c if key == "median_rotation_deg" else (f"{c} ({d['summary']['reaches_to_target'] or '-'})")
                row_ax.plot(xs, ys, label=label, **_style(c, names.index(c)))
            if key == "median_position_mm":
                row_ax.axhline(res["target_mm"], color="r", lw=0.8, ls="-.")
                if len(xs) >= res["within_reaches"]:
                    row_ax.axvline(res["within_reaches"], color="r", lw=0.6, ls=":")
            row_ax.set_yscale("log")
            row_ax.set_xlabel("reach")
            row_ax.set_ylabel(f"{unit} on the true robot")
            row_ax.grid(alpha=0.3, which="both")
            reps = record["setup"]["repetitions"]
            row_ax.set_title(f"{scenario}: median of {reps} rep., window {WINDOW}", fontsize=9)
            if key == "median_position_mm":
                row_ax.legend(fontsize=6, title="(reaches to stay < 1 mm)", title_fontsize=6)
    for col in range(cols):
        ax = axes[2][col]
        if col >= len(study):
            ax.axis("off")
            if col == cols - 1:  # the numbers behind the first row
                lines = [f"reaches until the median error stays < {res['target_mm']:g} mm; final error"]
                for scenario in scenarios:
                    lines.append(f"\n{scenario}:")
                    for c, d in res["reaching"][scenario]["conditions"].items():
                        sm = d["summary"]
                        lines.append(
                            f"  {c:22s} {str(sm['reaches_to_target'] or '-'):>4s}  {sm['final_position_mm']:9.3g} mm"
                        )
                ax.text(0.0, 1.0, "\n".join(lines), family="monospace", fontsize=6.5, va="top", transform=ax.transAxes)
            continue
        scenario = list(study)[col]
        variants: dict[str, int] = {}
        for c, d in study[scenario].items():
            if c in names:
                style, marker = _style(c, names.index(c)), "."
            else:  # a variant of a reaching condition: its colour, dashed or dash-dotted
                base = STUDY_BASE[c]
                k = variants[base] = variants.get(base, -1) + 1
                style = {**_style(base, names.index(base)), "ls": ("--", "-.", ":")[k % 3], "lw": 1.0}
                marker = "x"
            ax.plot(
                [max(k, 1) for k in d["checkpoints"]],
                [max(v, 1e-7) for v in d["position_mm_median"]],
                marker=marker,
                ms=4,
                label=c,
                **style,
            )
        ax.axhline(res["target_mm"], color="r", lw=0.8, ls="-.")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("i.i.d. samples seen (0 drawn at 1)")
        ax.set_ylabel("median model position error [mm]")
        ax.set_title(f"study without IK, {scenario}: model error on random configurations", fontsize=9)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=5.5, ncol=2)
    fig.suptitle(
        f"Reaching with a learned Panda model: unknown {TOOL_M * 1000:g} mm tool\n(+{OFFSET_DEG:g} deg on joints "
        "2 and 6); IK on the model, one update per reach",
        fontsize=11,
    )
    save_figure(fig, path)
    return True


# ---------------------------------------------------------------- compare
def compare(record: dict, others: dict | None = None) -> list[dict]:
    """Rows for RESULTS.md (``others`` unused): the issue's target and what explains the conditions."""
    res = record["results"]
    target, within = res["target_mm"], res["within_reaches"]
    rows = []
    for scenario, d in res["reaching"].items():
        conds = d["conditions"]
        learned = {c: v["summary"] for c, v in conds.items() if c not in ("no learning", "exact model")}
        fmt = lambda s: (
            str(s["reaches_to_target"]) if s["reaches_to_target"] else f"not within {len(s['median_position_mm'])}"
        )  # noqa: E731
        ours = "; ".join(f"{c}: {fmt(s)} ({s['final_position_mm']:.3g} mm at the end)" for c, s in learned.items())
        ok = [c for c, s in learned.items() if s["holds"]]
        reached = {c: s["reaches_to_target"] for c, s in learned.items() if s["reaches_to_target"]}
        best = min(reached, key=reached.get) if reached else None
        why = (
            "learning both parts identifies 108 x 12 trigonometric coefficients from 12 numbers per reach "
            "(about 107 reaches up to the gauge); n2 alone cannot absorb the offset of joint 2 (in n1), nor a "
            "single KBM 2187 x 12 coefficients"
        )
        rows.append(
            row(
                f"{scenario}: the error on the true robot falls below {target:g} mm within {within} reaches",
                f"< {target:g} mm within {within} reaches (issue)",
                ours,
                bool(ok),
                ("holds for " + ", ".join(ok))
                if ok
                else (
                    f"no learner within {within}; "
                    + (f"the first is {best} at {reached[best]}; " if best else "none within the run; ")
                    + why
                )
                + "; decided on the median over the repetitions, which must stay below to the end of the run",
            )
        )
    first = next(iter(res["reaching"].values()))["conditions"]
    if "no learning" in first and "exact model" in first:
        none, exact = first["no learning"]["summary"], first["exact model"]["summary"]
        rows.append(
            row(
                "without learning the error is the tool's size; IK on the true robot is exact",
                "(sanity)",
                f"no learning {none['final_position_mm']:.3g} mm; exact model {exact['final_position_mm']:.2g} mm",
                none["final_position_mm"] > 50 and exact["final_position_mm"] < 0.01,
                "decided as: no learning > 50 mm, exact < 0.01 mm (median of the last reaches)",
            )
        )
    single = [
        s for s in res["reaching"].values() if "KBM, NLMS" in s["conditions"] and "(4, 3), RLS n2" in s["conditions"]
    ]
    if single:
        c = single[0]["conditions"]
        k, dn = c["KBM, NLMS"]["summary"], c["(4, 3), RLS n2"]["summary"]
        rows.append(
            row(
                "a single KBM (2187 coefficients per output) cannot learn the tool from ~100 reaches; the "
                "(4, 3) decomposition's last part (27) can",
                "decomposition much quicker (thesis ch. 6.3.2)",
                f"{next(iter(res['reaching']))}: KBM NLMS {k['position_mm_at_within']:.3g} mm, (4, 3) RLS n2 "
                f"{dn['position_mm_at_within']:.3g} mm at reaches {within - 9}-{within}",
                k["position_mm_at_within"] > 10 * max(dn["position_mm_at_within"], target / 10),
                "decided as: the single KBM's error at least 10x the decomposition's (or 10x below 1 mm)",
            )
        )
    return rows
