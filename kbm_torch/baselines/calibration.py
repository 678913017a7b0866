"""Model-based kinematic calibration: identify a DH chain's parameters from (theta, position) samples.

The classical approach of a robotics engineer: the structure (a serial chain of revolute joints in
DH form) is known, the parameters are known only roughly (datasheet values), and the real ones are
identified by nonlinear least squares on measured end-effector positions, starting from the
nominal values. Unknowns: ``a, alpha, d, offset`` per joint (:mod:`.dh_kinematics`, standard or
modified convention) and optionally a base transform (translation + rotation vector, 6) and a tool
point in the last frame (3). Solver: ``scipy.optimize.least_squares`` (``method="lm"``, MINPACK's
Levenberg-Marquardt, ``x_scale="jac"``) on

    sum_i ||fk(theta_i; p) - x_i||^2 + prior_weight * n * sum_k (p_k - p0_k)^2,

forward kinematics and the analytic identification Jacobian ``d fk / d p``
(:func:`~kbm_torch.baselines.dh_kinematics.dh_positions_and_jacobian`) in float64.

**Identifiability.** Positions do not determine every parameter. Standard DH with the end effector at
the origin of the last frame: ``alpha_n`` (the last twist) acts after the last translation, so it
never moves the end effector. With a base transform: the base z-translation duplicates ``d_1`` and
the base rotation about z duplicates ``offset_1`` (standard convention). With a tool point: the
tool point absorbs ``a_n, d_n, offset_n, alpha_n`` combinations. Parallel consecutive axes make
their ``d`` redundant. Such directions make the Jacobian rank-deficient. The small prior
(``prior_weight``, default 1e-12 per sample, in m^2 per m^2 or rad^2: 1 rad weighs like 1 m) keeps
the problem well posed: it pins the unidentifiable combinations at their nominal values and biases
the identifiable ones by about ``prior_weight / sigma^2`` relative (``sigma^2`` the per-sample
curvature of that direction), ~1e-9 of the nominal error for a well-spread data set. After the fit,
``params_["identifiability"]`` lists the numerical rank of the data Jacobian at the solution and the
parameters that dominate each null direction.
"""

from __future__ import annotations

import math
import numbers

import torch

from .base import BaselineRegressor, check_choice, check_int, require
from .dh_kinematics import (
    CONVENTIONS,
    PANDA_MODIFIED_DH,
    dh_positions,
    dh_positions_and_jacobian,
    rotvec_left_jacobian,
    rotvec_to_rotmat,
    skew,
)

_DH_KEYS = ("a", "alpha", "d", "offset")
METHODS = ("lm", "trf", "dogbox")


class DHCalibration(BaselineRegressor):
    """DH parameter identification by nonlinear least squares, registry name ``"dh_calibration"``.

    Args:
        nominal: the nominal (datasheet) parameters: a :class:`~kbm_torch.robots.Robot` built by
            ``from_dh`` / ``thesis_arm`` (its ``robot.dh``, with its convention, base and tool point), a
            dict with ``(dof,)`` sequences ``a, alpha, d`` and optionally ``offset`` (and ``convention``,
            ``tool``, ``base``), or ``"panda"`` (:data:`PANDA_MODIFIED_DH`:
            modified convention and the flange as tool point).
        convention: ``"standard"`` or ``"modified"``; None: ``"modified"`` for ``"panda"`` or a dict
            that says so under ``"convention"``, else ``"standard"``.
        base: nominal ``(4, 4)`` world-to-base transform; None: the nominal's (a ``from_dh`` robot's
            ``dh_base``), else identity.
        tool: nominal ``(3,)`` tool point in the last frame; None: the origin (or the dict's ``"tool"``).
        fit_base: identify a base correction (translation and rotation vector, 6 unknowns).
        fit_tool: identify the tool point (3 unknowns).
        prior_weight: weight of the pull towards the nominal values, per sample (>= 0).
        method: ``scipy.optimize.least_squares`` method (``"lm"``, ``"trf"`` or ``"dogbox"``).
        max_nfev: most function evaluations.
        rank_rtol: singular values below ``rank_rtol * max`` count as unidentifiable directions.

    Fixed intermediate frames (``robot.dh_fixed``, or the dict's ``"fixed"``: ``{row: (4, 4)}``) and a
    joint coupling (a coupled ``from_dh`` robot's ``coupling (n, dof)`` / ``coupling_offset (n,)``, or
    the dict's ``"coupling"`` / ``"coupling_offset"``) are known constants, not identified: ``theta`` is
    then the ``dof`` independent joints and the DH angles are ``coupling @ theta + coupling_offset``.

    Attributes (after fit):
        parameters_: identified ``a, alpha, d, offset`` ``(dof,)``, ``base (4, 4)``, ``tool (3,)``
            (float64 tensors).
        nominal_: the same for the nominal values.
        result_: the ``scipy.optimize.OptimizeResult``.
    """

    name = "dh_calibration"

    def __init__(
        self,
        nominal=None,
        *,
        convention: str | None = None,
        base=None,
        tool=None,
        fit_base: bool = False,
        fit_tool: bool = False,
        prior_weight: float = 1e-12,
        method: str = "lm",
        max_nfev: int = 200,
        rank_rtol: float = 1e-7,
    ):
        super().__init__()
        if nominal is None:
            raise ValueError(
                "DH calibration starts from nominal parameters: pass nominal= a Robot from from_dh()/"
                "thesis_arm(), a dict with a, alpha, d (, offset) lists, or 'panda'"
            )
        dh, conv, tool_from_nominal, base_from_nominal = _nominal_dh(nominal)
        self.convention = check_choice(convention or conv, CONVENTIONS, "convention")
        self.nominal_ = dict(dh)
        self.nominal_["base"] = _matrix(base_from_nominal if base is None else base, "base")
        tool = tool_from_nominal if tool is None else tool
        self.nominal_["tool"] = _vector3(tool, "tool")
        self.fit_base, self.fit_tool = bool(fit_base), bool(fit_tool)
        if not (isinstance(prior_weight, (int, float)) and math.isfinite(prior_weight) and prior_weight >= 0):
            raise ValueError(f"expected prior_weight as a finite number >= 0, got {prior_weight!r}")
        self.prior_weight = float(prior_weight)
        self.method = check_choice(method, METHODS, "method")
        self.max_nfev = check_int(max_nfev, "max_nfev", 1)
        if not (isinstance(rank_rtol, (int, float)) and 0 < rank_rtol < 1):
            raise ValueError(f"expected rank_rtol in (0, 1), got {rank_rtol!r}")
        self.rank_rtol = float(rank_rtol)
        self.dof = self.nominal_["a"].numel()
        self.fixed_, self.coupling_, self.coupling_offset_ = _nominal_structure(nominal, self.dof)
        self.input_dof = self.dof if self.coupling_ is None else self.coupling_.shape[1]

    # ---------------------------------------------------------------- parameter vector
    def parameter_names(self) -> list[str]:
        """Names of the unknowns, in the order of the parameter vector."""
        names = [f"{k}[{j}]" for k in _DH_KEYS for j in range(self.dof)]
        if self.fit_base:
            names += [f"base_t[{c}]" for c in "xyz"] + [f"base_r[{c}]" for c in "xyz"]
        if self.fit_tool:
            names += [f"tool[{c}]" for c in "xyz"]
        return names

    def _initial_vector(self) -> torch.Tensor:
        parts = [self.nominal_[k] for k in _DH_KEYS]
        if self.fit_base:
            parts.append(torch.zeros(6, dtype=torch.float64))  # a correction of the nominal base
        if self.fit_tool:
            parts.append(self.nominal_["tool"])
        return torch.cat(parts)

    def _unpack(self, p: torch.Tensor) -> dict:
        n = self.dof
        out = {k: p[i * n : (i + 1) * n] for i, k in enumerate(_DH_KEYS)}
        i = 4 * n
        base = self.nominal_["base"]
        if self.fit_base:
            top = torch.cat((rotvec_to_rotmat(p[i + 3 : i + 6]), p[i : i + 3, None]), dim=1)  # (3, 4) [R(r) | t]
            bottom = torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=p.dtype, device=p.device)
            base = torch.cat((top, bottom), dim=0) @ base.to(p)  # correction applied in the world frame
            i += 6
        out["base"] = base.to(p)
        out["tool"] = p[i : i + 3] if self.fit_tool else self.nominal_["tool"].to(p)
        return out

    def _dh_angles(self, theta: torch.Tensor) -> torch.Tensor:
        """The DH joint angles ``(n, dof)`` of the independent joints ``theta (n, input_dof)``."""
        if self.coupling_ is None:
            return theta
        return theta @ self.coupling_.T.to(theta) + self.coupling_offset_.to(theta)

    def _positions(self, theta: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        q = self._unpack(p)
        return dh_positions(
            self._dh_angles(theta),
            q["a"],
            q["alpha"],
            q["d"],
            q["offset"],
            convention=self.convention,
            base=q["base"],
            tool=q["tool"],
            fixed=self.fixed_,
        )

    def positions_and_jacobian(self, theta: torch.Tensor, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Positions ``(n, 3)`` and their Jacobian ``(n, 3, P)`` w.r.t. the parameter vector ``p (P,)``
        (order of :meth:`parameter_names`), analytic."""
        q = self._unpack(p)
        pos, jac = dh_positions_and_jacobian(
            self._dh_angles(theta),
            q["a"],
            q["alpha"],
            q["d"],
            q["offset"],
            convention=self.convention,
            base=q["base"],
            tool=q["tool"],
            fixed=self.fixed_,
        )
        n4 = 4 * self.dof
        cols = [jac[..., :n4]]
        if self.fit_base:
            t, r = p[n4 : n4 + 3], p[n4 + 3 : n4 + 6]
            cols.append(torch.eye(3, dtype=p.dtype, device=p.device).expand(pos.shape[0], 3, 3))  # d/dt
            # p = R(r) q + t  =>  dp/dr = -[R(r) q]_x J_l(r), with R(r) q = p - t
            cols.append(-skew(pos - t) @ rotvec_left_jacobian(r))
        if self.fit_tool:
            cols.append(jac[..., n4:])
        return pos, torch.cat(cols, dim=-1)

    # ---------------------------------------------------------------- fit / predict
    def min_samples(self, dof: int, out: int) -> int:
        return 1

    def _fit(self, theta: torch.Tensor, x: torch.Tensor) -> None:
        optimize = require("scipy.optimize", "the DH calibration baseline (scipy.optimize.least_squares)")
        if theta.shape[1] != self.input_dof:
            raise ValueError(
                f"expected theta of shape (n, {self.input_dof}) (the nominal chain has {self.input_dof} independent "
                f"joints), got {tuple(theta.shape)}"
            )
        if x.shape[1] != 3:
            raise ValueError(
                f"DH calibration learns end-effector positions: expected x of shape (n, 3), got {tuple(x.shape)}"
            )
        t = theta.detach().cpu().double()
        target = x.detach().cpu().double()
        n = t.shape[0]
        p0 = self._initial_vector()
        sqrt_prior = math.sqrt(self.prior_weight * n)
        n_p = p0.numel()
        cache = {}

        def evaluate(v):  # scipy asks for fun(v) then jac(v) at the same v: compute both once
            key = v.tobytes()
            if key not in cache:
                cache.clear()
                p = torch.from_numpy(v.copy())
                pos, jac = self.positions_and_jacobian(t, p)
                r = (pos - target).reshape(-1)  # (3n,)
                j = jac.reshape(-1, n_p)  # (3n, P)
                if sqrt_prior > 0:
                    r = torch.cat((r, sqrt_prior * (p - p0)))
                    j = torch.cat((j, sqrt_prior * torch.eye(n_p, dtype=torch.float64)))
                cache[key] = (r.numpy(), j.numpy())
            return cache[key]

        if self.method == "lm" and 3 * n + (n_p if sqrt_prior > 0 else 0) < n_p:
            raise ValueError(
                f"method='lm' needs at least as many residuals as unknowns ({n_p}); got {3 * n} "
                "from the data and no prior: collect more samples or set prior_weight > 0"
            )
        tol = 1e-15
        result = optimize.least_squares(
            lambda v: evaluate(v)[0],
            p0.numpy(),
            jac=lambda v: evaluate(v)[1],
            method=self.method,
            x_scale="jac",
            ftol=tol,
            xtol=tol,
            gtol=tol,
            max_nfev=self.max_nfev,
        )
        p = torch.from_numpy(result.x)
        self.result_ = result
        self._p = p
        self.parameters_ = self._unpack(p)
        self.parameters_ = {k: v.detach().clone() for k, v in self.parameters_.items()}
        data_rms = float(((self._positions(t, p) - target) ** 2).sum(1).mean().sqrt())
        nominal_rms = float(((self._positions(t, p0) - target) ** 2).sum(1).mean().sqrt())
        self.params_ = {
            "convention": self.convention,
            **{k: self.parameters_[k].tolist() for k in _DH_KEYS},
            "base": self.parameters_["base"].tolist(),
            "tool": self.parameters_["tool"].tolist(),
            "fit_base": self.fit_base,
            "fit_tool": self.fit_tool,
            "prior_weight": self.prior_weight,
            "method": self.method,
            "nfev": int(result.nfev),
            "status": int(result.status),
            "message": str(result.message),
            "rms_position_error_m": data_rms,
            "nominal_rms_position_error_m": nominal_rms,
            "identifiability": self._identifiability(t, p),
        }

    def _identifiability(self, t: torch.Tensor, p: torch.Tensor) -> dict:
        j = self.positions_and_jacobian(t, p)[1].reshape(-1, p.numel())  # (3n, P) data Jacobian
        _, s, vh = torch.linalg.svd(j, full_matrices=j.shape[0] < j.shape[1])  # all P rows of vh, no big U
        rank = int((s > self.rank_rtol * s[0]).sum()) if s.numel() else 0
        names = self.parameter_names()
        null = []
        for row in vh[rank:]:
            weights = row.abs() / row.abs().max()
            null.append({names[i]: round(float(row[i]), 6) for i in torch.nonzero(weights > 0.05).flatten().tolist()})
        return {
            "rank": rank,
            "n_parameters": len(names),
            "singular_values": s.tolist(),
            "unidentifiable_directions": null,
        }

    def _predict(self, theta: torch.Tensor) -> torch.Tensor:
        if theta.shape[1] != self.input_dof:  # pragma: no cover - caught by the boundary check
            raise ValueError(f"expected theta of shape (..., {self.input_dof}), got {tuple(theta.shape)}")
        return self._positions(theta.detach().cpu().double(), self._p)

    def nominal_positions(self, theta) -> torch.Tensor:
        """Positions ``(..., dof) -> (..., 3)`` of the nominal (uncalibrated) model, in theta's dtype."""
        theta = torch.as_tensor(theta)
        if theta.ndim == 0 or theta.shape[-1] != self.input_dof:
            raise ValueError(f"expected theta of shape (..., {self.input_dof}), got {tuple(theta.shape)}")
        flat = theta.reshape(-1, self.input_dof).detach().cpu().double()
        out = self._positions(flat, self._initial_vector())
        return out.to(dtype=theta.dtype if theta.is_floating_point() else torch.float64, device=theta.device).reshape(
            *theta.shape[:-1], 3
        )


def _nominal_dh(nominal) -> tuple[dict, str, object, object]:
    if isinstance(nominal, str):
        if nominal.lower() != "panda":
            raise ValueError(f"the only named nominal model is 'panda', got {nominal!r}")
        nominal = PANDA_MODIFIED_DH
    if hasattr(nominal, "dh") and not isinstance(nominal, dict):
        if nominal.dh is None:
            raise ValueError(
                "this Robot has no DH parameters (robot.dh is None: it was not built by from_dh); "
                "pass nominal= a dict with a, alpha, d, offset"
            )
        robot = nominal
        nominal = {k: v for k, v in robot.dh.items()}
        # from_dh keeps the convention and the base / tool transforms beside robot.dh
        if getattr(robot, "dh_convention", None) is not None:
            nominal["convention"] = robot.dh_convention
        if getattr(robot, "dh_base", None) is not None:
            nominal["base"] = robot.dh_base
        if getattr(robot, "dh_tool", None) is not None:
            nominal["tool"] = robot.dh_tool[:3, 3]  # positions: the tool point in the flange frame
    if not isinstance(nominal, dict):
        raise TypeError(f"expected nominal as a Robot with .dh, a dict or 'panda', got {type(nominal).__name__}")
    missing = [k for k in ("a", "alpha", "d") if k not in nominal]
    if missing:
        raise ValueError(f"nominal DH parameters lack {missing}: expected keys a, alpha, d (, offset)")
    out = {}
    for k in _DH_KEYS:
        v = nominal.get(k)
        if v is None:
            v = torch.zeros_like(out["a"])
        t = torch.as_tensor(v, dtype=torch.float64).detach().cpu().flatten().clone()
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"nominal {k} contains NaN or inf: {t.tolist()}")
        out[k] = t
    lengths = {k: v.numel() for k, v in out.items()}
    if len(set(lengths.values())) != 1 or lengths["a"] == 0:
        raise ValueError(f"expected nominal a, alpha, d, offset of one common length dof >= 1, got lengths {lengths}")
    tool = nominal.get("tool")
    if tool is not None and tuple(torch.as_tensor(tool).shape) == (4, 4):  # dh_from_robot's (4, 4) transform
        tool = torch.as_tensor(tool)[:3, 3]  # positions: the tool point in the flange frame
    return out, nominal.get("convention", "standard"), tool, nominal.get("base")


def _nominal_structure(nominal, dof: int) -> tuple[dict, torch.Tensor | None, torch.Tensor | None]:
    """The constants of the nominal chain: fixed frames ``{row: (4, 4)}``, coupling ``(dof, m)`` and its
    offset ``(dof,)`` (None without coupling), from a ``from_dh`` robot or a dict."""
    if isinstance(nominal, dict):
        kinds = list(nominal.get("joint_types") or [])
        if any(k != "revolute" for k in kinds):
            raise ValueError(
                f"DH calibration models revolute joints only, but nominal joint_types are {kinds}; "
                "give a nominal with revolute joints only"
            )
        fixed, coupling, offset = nominal.get("fixed"), nominal.get("coupling"), nominal.get("coupling_offset")
    elif hasattr(nominal, "dh"):
        kinds = getattr(nominal, "dh_joint_types", None) or []
        if "prismatic" in kinds:
            raise ValueError(
                f"DH calibration models revolute joints only, but this robot's DH joints are {kinds}; "
                "build the nominal robot with revolute joints"
            )
        fixed = getattr(nominal, "dh_fixed", None)
        coupled = getattr(nominal, "is_coupled", False)
        coupling = nominal.coupling if coupled else None
        offset = nominal.coupling_offset if coupled else None
    else:
        return {}, None, None
    frames = {}
    for k, v in (fixed or {}).items():
        if isinstance(k, bool) or not isinstance(k, numbers.Integral) or not 0 <= k < dof:
            raise ValueError(f"fixed frame keys are 0-based DH rows 0 <= i < {dof} (integers), got {k!r}")
        frames[int(k)] = _matrix(v, f"fixed[{k}]")
    if coupling is None:
        if offset is not None:
            raise ValueError("nominal has a coupling_offset but no coupling: add coupling (n, dof)")
        return frames, None, None
    c = torch.as_tensor(coupling, dtype=torch.float64).detach().cpu().clone()
    if c.ndim != 2 or c.shape[0] != dof or not bool(torch.isfinite(c).all()):
        raise ValueError(f"expected a finite coupling of shape ({dof}, n_independent), got shape {tuple(c.shape)}")
    o = torch.zeros(dof, dtype=torch.float64) if offset is None else torch.as_tensor(offset, dtype=torch.float64)
    if o.shape != (dof,) or not bool(torch.isfinite(o).all()):
        raise ValueError(f"expected a finite coupling_offset of shape ({dof},), got shape {tuple(o.shape)}")
    return frames, c, o.detach().cpu().clone()


def _matrix(value, name: str) -> torch.Tensor:
    if value is None:
        return torch.eye(4, dtype=torch.float64)
    m = torch.as_tensor(value, dtype=torch.float64).detach().cpu()
    if m.shape != (4, 4) or not bool(torch.isfinite(m).all()):
        raise ValueError(f"expected {name} as a finite (4, 4) homogeneous transform, got shape {tuple(m.shape)}")
    r = m[:3, :3]
    if float((r.T @ r - torch.eye(3, dtype=torch.float64)).abs().max()) > 1e-9 or float(torch.linalg.det(r)) < 0:
        raise ValueError(f"{name}[:3, :3] is not a rotation matrix (orthonormal, det +1)")
    return m


def _vector3(value, name: str) -> torch.Tensor:
    if value is None:
        return torch.zeros(3, dtype=torch.float64)
    v = torch.as_tensor(value, dtype=torch.float64).detach().cpu().flatten()
    if v.numel() != 3 or not bool(torch.isfinite(v).all()):
        raise ValueError(f"expected {name} as a finite point of 3 coordinates (metres), got {value!r}")
    return v.clone()


def perturbed(nominal: dict, length_std: float, angle_std: float, *, generator=None) -> dict:
    """A copy of DH parameters with Gaussian errors (for calibration experiments and tests).

    Args:
        nominal: dict with ``(dof,)`` ``a, alpha, d, offset``.
        length_std: std of the errors of ``a`` and ``d`` in metres.
        angle_std: std of the errors of ``alpha`` and ``offset`` in radians.
        generator: optional ``torch.Generator``.

    Returns:
        A new dict of float64 tensors (other keys copied).
    """
    out = dict(nominal)
    for k in _DH_KEYS:
        v = torch.as_tensor(nominal.get(k, torch.zeros(len(nominal["a"]))), dtype=torch.float64).flatten()
        std = length_std if k in ("a", "d") else angle_std
        out[k] = v + std * torch.randn(v.shape, generator=generator, dtype=torch.float64)
    return out


class OffsetCalibration(DHCalibration):
    """Joint-offset calibration: only the joint zeros ``offset (dof,)`` are identified (with the base and
    the tool point where asked), the DH lengths and twists stay nominal; registry-free, the options of
    :class:`DHCalibration`.

    The first calibration a robot usually gets (encoder zeros): ``dof`` unknowns (``+ 6`` with
    ``fit_base``, ``+ 3`` with ``fit_tool``) instead of ``4 dof``, so it needs fewer measurements but
    leaves the length and twist errors in the model. The parameter vector is ``offset (dof)``, then
    the base correction and the tool point as in :class:`DHCalibration`; ``parameters_`` holds the full
    DH set (nominal ``a, alpha, d``).

    Example:
        >>> import torch
        >>> from kbm_torch.baselines.calibration import OffsetCalibration
        >>> from kbm_torch.robots import from_dh
        >>> arm = from_dh([0.3, 0.2], [0.0, 0.0], [0.0, 0.0], [0.01, -0.02], dtype=torch.float64)
        >>> theta = torch.rand(20, 2, dtype=torch.float64)
        >>> model = OffsetCalibration({"a": [0.3, 0.2], "alpha": [0.0, 0.0], "d": [0.0, 0.0]}).fit(theta, arm.position(theta))
        >>> [round(v, 6) for v in model.parameters_["offset"].tolist()]
        [0.01, -0.02]
    """

    name = "offset_calibration"

    def parameter_names(self) -> list[str]:
        return super().parameter_names()[3 * self.dof :]

    def _full(self, p: torch.Tensor) -> torch.Tensor:
        """The :class:`DHCalibration` vector of ``p``: nominal ``a, alpha, d`` before it."""
        fixed = [self.nominal_[k].to(p) for k in ("a", "alpha", "d")]
        return torch.cat((*fixed, p))

    def _initial_vector(self) -> torch.Tensor:
        return super()._initial_vector()[3 * self.dof :]

    def _unpack(self, p: torch.Tensor) -> dict:
        if p.numel() == len(self.parameter_names()):
            p = self._full(p)
        return super()._unpack(p)

    def positions_and_jacobian(self, theta: torch.Tensor, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        pos, jac = super().positions_and_jacobian(theta, self._full(p))
        return pos, jac[..., 3 * self.dof :]
