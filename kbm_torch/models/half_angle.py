"""HalfAngleKBM: a KBM-like linear model whose end-effector quaternion is exact for revolute chains.

The thesis's claim that a KBM represents quaternions exactly is false for its basis (KBM_NOTES §1):
the KBM spans ``{1, cos theta_j, sin theta_j}^(x dof)``, functions 2 pi periodic in every joint, while
a chain's quaternion is multilinear in ``(cos(theta_j/2), sin(theta_j/2))`` and changes sign under
``theta_j -> theta_j + 2 pi``. This model uses that half-angle basis (:mod:`kbm_torch.basis.half_angle`):

- quaternion: ``q(theta) = W_q^T phi(theta)``, ``phi`` the ``2**dof`` products of ``(c_j, s_j)``;
- position (optional): ``p(theta) = W_p^T psi(theta)``, ``psi`` the ``3**dof`` products of
  ``(c_j^2, c_j s_j, s_j^2)``, which span the KBM's space, so positions are exact as in a KBM.

Both are fitted in closed form by least squares (QR-based ``torch.linalg.lstsq`` in float64).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from .. import basis
from .._chunks import map_rows
from .._typing import ArrayLike, Device, DType
from .._validation import as_tensor, check_finite, check_last_dim, check_model_dtype
from ..exceptions import FitStatus, NotFittedError
from ..kinematics import PoseKinematics, check_joint_limits
from ..solvers import RankDeficientWarning
from ..transforms import (
    check_poses,
    matrix_to_quaternion,
    orthonormality_tol,
    quaternion_conjugate,
    quaternion_multiply,
    quaternion_to_matrix,
    rotation_defect,
)
from .quaternion_signs import consistent_quaternion_signs

__all__ = ["HalfAngleKBM"]

SIGNS = ("auto", "given")
_MAX_DOF = 12


class HalfAngleKBM(PoseKinematics, nn.Module):
    """Exact forward kinematics with quaternion orientation: ``(..., dof)`` -> unit quaternion (+ position).

    Quaternions are Hamilton, stored ``(w, x, y, z)`` (scalar first, as pytorch-kinematics and pytorch3d;
    roma's order is ``q[..., [1, 2, 3, 0]]``), and rotate base-frame vectors as ``q (0, v) q^*``
    (:func:`kbm_torch.transforms.quaternion_to_matrix`).

    :meth:`quaternion` is the learned smooth function normalised to unit length; it is not folded
    onto ``w >= 0``: like the chain's true quaternion it satisfies ``q(theta + 2 pi e_j) = -q(theta)``
    (one global sign, fixed at fit time by the first sample's ``w >= 0``). Rotations and poses do not
    depend on that sign.

    **Sign consistency** (``fit(..., signs="auto")``, the default): data quaternions have arbitrary signs
    (``q ~ -q``), and least squares needs samples of one smooth function. Exact rule: for two samples
    whose joint vectors differ in exactly one joint j by ``Delta``, the true quaternions satisfy
    ``q_a . q_b = cos(Delta / 2)``; for any two samples with ``sum_j |Delta_j| < pi`` their dot is
    positive (used with the margin ``sum_j |Delta_j| < 0.9 pi``). Both kinds of edges with a measured
    ``|dot| >= 0.1`` form a graph; signs are propagated over it from sample 0 and the fit raises if the
    graph is disconnected (:func:`kbm_torch.models.quaternion_signs.consistent_quaternion_signs`). On a
    tensor grid of 2 (or 3) values per joint (:func:`kbm_torch.basis.half_angle_grid`) neighbours differ
    in one joint, so the rule is exact there. ``signs="given"`` trusts the signs as they come.

    Args:
        dof: number of revolute joints, 1 to 12.
        position: also learn the end-effector position (``3**dof`` coefficients per coordinate); without
            it the model has :meth:`quaternion` / :meth:`rotation` only and the pose methods raise.
        joint_limits: ``(dof, 2)`` ``[lower, upper]`` of the robot it models; default ``[-pi, pi]``.
        dtype, device: of the buffers (predictions use them; fits solve in float64).

    Buffers: ``quaternion_coefficients (2**dof, 4)``, ``position_coefficients (3**dof, 3)`` (with
    ``position``), ``fitted ()``, ``joint_limits (dof, 2)``. Index convention of
    :mod:`kbm_torch.basis.tensor` (joint 0 the least significant digit).

    Kinematics contract (:mod:`kbm_torch.kinematics`, with ``position``): ``pose`` (rotation of the
    normalised quaternion, exactly orthonormal), ``position``, ``pose_and_jacobian`` with the geometric
    Jacobian rows ``(v; w)``, ``w = 2 vec(dq/dtheta q^*)`` in the base frame.

    Example:
        >>> import torch
        >>> from kbm_torch import HalfAngleKBM
        >>> from kbm_torch.basis import half_angle_grid
        >>> from kbm_torch.robots import thesis_arm
        >>> arm = thesis_arm(3, dtype=torch.float64)
        >>> theta = half_angle_grid(3, points=3, dtype=torch.float64)  # 27 samples
        >>> model = HalfAngleKBM(3, dtype=torch.float64).fit(theta, poses=arm.pose(theta))
        >>> test = 6 * torch.rand(100, 3, dtype=torch.float64) - 3
        >>> bool((model.pose(test) - arm.pose(test)).abs().max() < 1e-9)
        True
    """

    # buffers (registered in __init__; position_coefficients only with position=True)
    quaternion_coefficients: torch.Tensor
    position_coefficients: torch.Tensor
    fitted: torch.Tensor
    joint_limits: torch.Tensor

    def __init__(
        self,
        dof: int,
        *,
        position: bool = True,
        joint_limits: ArrayLike | None = None,
        dtype: DType = None,
        device: Device = None,
    ) -> None:
        super().__init__()
        if isinstance(dof, bool) or not isinstance(dof, int) or not 1 <= dof <= _MAX_DOF:
            raise ValueError(f"dof must be an int in 1..{_MAX_DOF}, got {dof!r}")
        if not isinstance(position, bool):
            raise ValueError(f"position must be True or False, got {position!r}")
        dtype = check_model_dtype(dtype)
        self.dof = dof
        self.learns_position = position
        self.register_buffer("quaternion_coefficients", torch.zeros(2**dof, 4, dtype=dtype, device=device))
        if position:
            self.register_buffer("position_coefficients", torch.zeros(3**dof, 3, dtype=dtype, device=device))
        self.register_buffer("fitted", torch.tensor(False, device=device))
        self.register_buffer("joint_limits", check_joint_limits(joint_limits, dof, dtype=dtype, device=device))
        self.fit_info_: HalfAngleFitInfo | None = None

    # ----------------------------------------------------------------- structure
    @property
    def has_orientation(self) -> bool:  # type: ignore[override]  # read-only; PoseKinematics' attribute is True too
        """True: the model has orientation (its pose methods need ``position=True`` as well)."""
        return True

    def extra_repr(self) -> str:
        return f"dof={self.dof}, position={self.learns_position}"

    def get_extra_state(self) -> dict[str, Any]:
        return {"dof": self.dof, "position": self.learns_position}

    def set_extra_state(self, state: Any) -> None:
        if state != self.get_extra_state():
            raise ValueError(
                f"checkpoint is for a HalfAngleKBM with {state}, this model has {self.get_extra_state()}; build a matching one"
            )

    # ----------------------------------------------------------------- checks
    def _like(self) -> torch.Tensor:
        return self.quaternion_coefficients

    def _theta(self, theta: ArrayLike) -> torch.Tensor:
        theta = as_tensor(theta, name="theta", like=self._like())
        check_last_dim(theta, self.dof, "theta", "joint angles in radians")
        check_finite(theta, "theta")
        return theta

    def _require_fitted(self) -> None:
        if not bool(self.fitted):
            raise NotFittedError("HalfAngleKBM is not fitted yet: call fit() first")

    def _require_position(self, what: str) -> None:
        if not self.learns_position:
            raise ValueError(
                f"{what} needs the position part, but this HalfAngleKBM was built with position=False; use "
                "quaternion() / rotation(), or build HalfAngleKBM(dof, position=True) and fit it with positions"
            )

    # ----------------------------------------------------------------- prediction
    def _quaternion_raw(self, flat: torch.Tensor) -> torch.Tensor:
        return basis.contract(self.quaternion_coefficients, basis.half_angle_features(flat))

    def _position_raw(self, flat: torch.Tensor) -> torch.Tensor:
        return basis.contract(self.position_coefficients, basis.half_angle_square_features(flat))

    def _map(
        self, theta: ArrayLike, fn: Callable[[torch.Tensor], torch.Tensor], width: int, per_row: int
    ) -> torch.Tensor:
        theta = self._theta(theta)
        self._require_fitted()
        flat = theta.reshape(-1, self.dof)
        out = map_rows(fn, flat, per_row=per_row, empty=flat.new_zeros(0, width))
        return out.reshape(*theta.shape[:-1], width)

    def quaternion(self, theta: ArrayLike) -> torch.Tensor:
        """Unit quaternions ``(..., dof) -> (..., 4)`` (w, x, y, z), the learned smooth function normalised.

        Raises:
            NotFittedError: before :meth:`fit`.
            ValueError / TypeError: wrong shape, NaN/inf, or a dtype/device other than the model's.
        """
        q = self._map(theta, self._quaternion_raw, 4, 2 ** (self.dof // 2) * 4 + 2**self.dof)
        return q / q.norm(dim=-1, keepdim=True)

    def rotation(self, theta: ArrayLike) -> torch.Tensor:
        """Rotation matrices ``(..., dof) -> (..., 3, 3)`` of :meth:`quaternion` (exactly orthonormal)."""
        return quaternion_to_matrix(self.quaternion(theta))

    def position(self, theta: ArrayLike) -> torch.Tensor:
        """End-effector positions ``(..., dof) -> (..., 3)``.

        Raises:
            ValueError: the model was built with ``position=False`` (and the checks of :meth:`quaternion`).
        """
        self._require_position("position()")
        return self._map(theta, self._position_raw, 3, 3 ** (self.dof // 2) * 3 + 3**self.dof)

    def pose(self, theta: ArrayLike) -> torch.Tensor:
        """Rigid transforms ``(..., dof) -> (..., 4, 4)``: :meth:`rotation` and :meth:`position`."""
        self._require_position("pose()")
        rot, pos = self.rotation(theta), self.position(theta)
        top = torch.cat((rot, pos[..., None]), dim=-1)
        bottom = torch.zeros(*rot.shape[:-2], 1, 4, dtype=rot.dtype, device=rot.device)
        bottom[..., 0, 3] = 1
        return torch.cat((top, bottom), dim=-2)

    def forward(self, theta: ArrayLike) -> torch.Tensor:
        """Raw outputs ``(..., dof) -> (..., 7)``: unit quaternion (w, x, y, z) then position; ``(..., 4)``
        without the position part."""
        q = self.quaternion(theta)
        return torch.cat((q, self.position(theta)), dim=-1) if self.learns_position else q

    # ----------------------------------------------------------------- derivatives
    def quaternion_and_jacobian(self, theta: ArrayLike) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`quaternion` ``(..., 4)`` and its derivative ``d q / d theta`` ``(..., 4, dof)``
        (through the normalisation)."""
        theta = self._theta(theta)
        self._require_fitted()
        flat = theta.reshape(-1, self.dof)
        raw, draw = basis.contract_with_jacobian(
            self.quaternion_coefficients, basis.half_angle_features(flat), basis.half_angle_features_derivative(flat)
        )
        norm = raw.norm(dim=-1, keepdim=True)
        q = raw / norm
        dq = (draw - q[..., None] * (q[..., None] * draw).sum(-2, keepdim=True)) / norm[..., None]
        return q.reshape(*theta.shape[:-1], 4), dq.reshape(*theta.shape[:-1], 4, self.dof)

    def pose_and_jacobian(self, theta: ArrayLike) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`pose` ``(..., 4, 4)`` and the geometric Jacobian ``(..., 6, dof)``, rows ``(v; w)`` in the
        base frame: ``v = d position / d theta``, ``w_j = 2 vec(dq/dtheta_j q^*)`` (= ``vee(dR/dtheta_j R^T)``)."""
        self._require_position("pose_and_jacobian()")
        q, dq = self.quaternion_and_jacobian(theta)
        pos, dpos = self.position_and_jacobian(theta)
        w = 2 * quaternion_multiply(dq.transpose(-1, -2), quaternion_conjugate(q)[..., None, :])[..., 1:]
        jac = torch.cat((dpos, w.transpose(-1, -2)), dim=-2)
        rot = quaternion_to_matrix(q)
        top = torch.cat((rot, pos[..., None]), dim=-1)
        bottom = torch.zeros(*rot.shape[:-2], 1, 4, dtype=rot.dtype, device=rot.device)
        bottom[..., 0, 3] = 1
        return torch.cat((top, bottom), dim=-2), jac

    def position_and_jacobian(self, theta: ArrayLike) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`position` ``(..., 3)`` and ``d position / d theta`` ``(..., 3, dof)``."""
        self._require_position("position_and_jacobian()")
        theta = self._theta(theta)
        self._require_fitted()
        flat = theta.reshape(-1, self.dof)
        pos, dpos = basis.contract_with_jacobian(
            self.position_coefficients,
            basis.half_angle_square_features(flat),
            basis.half_angle_square_features_derivative(flat),
        )
        return pos.reshape(*theta.shape[:-1], 3), dpos.reshape(*theta.shape[:-1], 3, self.dof)

    def position_jacobian(self, theta: ArrayLike) -> torch.Tensor:
        """``d position / d theta``, ``(..., dof) -> (..., 3, dof)``."""
        return self.position_and_jacobian(theta)[1]

    # ----------------------------------------------------------------- fit
    def _orientation_targets(
        self,
        theta: torch.Tensor,
        n: int,
        poses: ArrayLike | None,
        quaternions: ArrayLike | None,
        rotations: ArrayLike | None,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        given = [
            k for k, v in (("poses", poses), ("quaternions", quaternions), ("rotations", rotations)) if v is not None
        ]
        if len(given) != 1:
            raise ValueError(
                "give the orientations exactly one way: fit(theta, poses=(..., 4, 4)), "
                f"fit(theta, quaternions=(..., 4), positions=...) or fit(theta, rotations=(..., 3, 3), positions=...); got {given or 'none'}"
            )
        like = self._like()
        if poses is not None:
            poses = as_tensor(poses, name="poses", like=like)
            if poses.shape[:-2] != theta.shape[:-1]:
                raise ValueError(
                    f"poses {tuple(poses.shape)} must match theta {tuple(theta.shape)} in the leading dimensions"
                )
            poses = check_poses(poses, "poses").reshape(n, 4, 4)
            return matrix_to_quaternion(poses[:, :3, :3]), poses[:, :3, 3]
        if rotations is not None:
            rot = as_tensor(rotations, name="rotations", like=like)
            if rot.shape[-2:] != (3, 3) or rot.shape[:-2] != theta.shape[:-1]:
                raise ValueError(
                    f"expected rotations of shape {(*theta.shape[:-1], 3, 3)} (one 3x3 matrix per sample), got {tuple(rot.shape)}"
                )
            check_finite(rot, "rotations")
            _check_rotations(rot)
            return matrix_to_quaternion(rot.reshape(n, 3, 3)), None
        q = as_tensor(quaternions, name="quaternions", like=like)
        check_last_dim(q, 4, "quaternions", "unit quaternions (w, x, y, z)")
        if q.shape[:-1] != theta.shape[:-1]:
            raise ValueError(
                f"quaternions {tuple(q.shape)} must match theta {tuple(theta.shape)} in the leading dimensions"
            )
        check_finite(q, "quaternions")
        dev = (q.norm(dim=-1) - 1).abs()
        tol = orthonormality_tol(q.dtype)
        if dev.numel() and float(dev.max()) > tol:
            raise ValueError(
                f"quaternions must have unit norm: max | |q| - 1 | = {float(dev.max()):.3g} (tolerance {tol:g}); "
                "normalise them (q / q.norm(dim=-1, keepdim=True)) if they are rotations"
            )
        return q.reshape(n, 4), None

    def fit(
        self,
        theta: ArrayLike,
        *,
        poses: ArrayLike | None = None,
        quaternions: ArrayLike | None = None,
        rotations: ArrayLike | None = None,
        positions: ArrayLike | None = None,
        signs: str = "auto",
        max_path: float = 0.9 * math.pi,
        min_dot: float = 0.1,
    ) -> HalfAngleKBM:
        """Closed-form least-squares fit from samples (float64 QR, ``torch.linalg.lstsq``).

        Orientation targets, exactly one of: ``poses (..., 4, 4)`` (rigid transforms; they also give the
        positions), ``quaternions (..., 4)`` (unit, (w, x, y, z), any signs) or ``rotations (..., 3, 3)``
        (converted by :func:`kbm_torch.transforms.matrix_to_quaternion`). With ``position=True`` the
        positions come from ``poses`` or ``positions (..., 3)``.

        Args:
            theta: ``(..., dof)`` joint angles (radians).
            poses, quaternions, rotations, positions: the targets (above).
            signs: ``"auto"`` makes the quaternion signs consistent (class docstring);
                ``"given"`` uses them as they are (they must already be samples of one smooth ``q(theta)``).
            max_path, min_dot: options of the sign rule
                (:func:`kbm_torch.models.quaternion_signs.consistent_quaternion_signs`).

        Returns:
            ``self``; ``fit_info_`` is a :class:`HalfAngleFitInfo` (``status``, sample count, sign flips,
            ranks and RMS residuals).

        Raises:
            ValueError: wrong shapes, NaN/inf, non-unit quaternions, non-rotations, too few samples
                (``2**dof`` for the quaternion, ``3**dof`` for the position part), missing or surplus
                targets, or signs that cannot be made consistent.
        """
        if signs not in SIGNS:
            raise ValueError(f"signs must be one of {SIGNS}, got {signs!r}")
        theta = self._theta(theta)
        n = theta.reshape(-1, self.dof).shape[0]
        flat = theta.reshape(n, self.dof)
        q, pos = self._orientation_targets(theta, n, poses, quaternions, rotations)
        if positions is not None:
            if poses is not None:
                raise ValueError(
                    "poses already hold the positions: pass positions= only with quaternions= or rotations="
                )
            if not self.learns_position:
                raise ValueError("this HalfAngleKBM was built with position=False: it takes no positions")
            p = as_tensor(positions, name="positions", like=self._like())
            check_last_dim(p, 3, "positions", "end-effector positions")
            if p.shape[:-1] != theta.shape[:-1]:
                raise ValueError(
                    f"positions {tuple(p.shape)} must match theta {tuple(theta.shape)} in the leading dimensions"
                )
            check_finite(p, "positions")
            pos = p.reshape(n, 3)
        if self.learns_position and pos is None:
            raise ValueError(
                "this HalfAngleKBM learns positions too: pass poses= or positions=, or build it with position=False"
            )
        need_q = 2**self.dof
        if n < need_q:
            raise ValueError(
                f"the quaternion part has 2**{self.dof} = {need_q} coefficients per component and needs at least {need_q} "
                f"samples, got {n}; e.g. kbm_torch.basis.half_angle_grid({self.dof}) gives {need_q} well-spread ones"
            )
        if self.learns_position and n < 3**self.dof:
            raise ValueError(
                f"the position part has 3**{self.dof} = {3**self.dof} coefficients per coordinate and needs at least "
                f"{3**self.dof} samples, got {n}; e.g. kbm_torch.basis.half_angle_grid({self.dof}, points=3)"
            )
        q64, flat64 = q.double(), flat.double()
        signed = (
            consistent_quaternion_signs(flat64, q64, max_path=max_path, min_dot=min_dot) if signs == "auto" else q64
        )
        phi = basis.tensor_product_rows(basis.half_angle_features(flat64))
        wq, rank_q = _lstsq(phi, signed, "quaternion")
        info = HalfAngleFitInfo(
            status=FitStatus.SOLVED,
            n_samples=n,
            signs=signs,
            sign_flips=int((signed * q64).sum(-1).lt(0).sum()),
            rank_quaternion=rank_q,
            quaternion_rms=float((phi @ wq - signed).pow(2).mean().sqrt()),
        )
        if self.learns_position:
            assert pos is not None  # refused above
            psi = basis.tensor_product_rows(basis.half_angle_square_features(flat64))
            wp, rank_p = _lstsq(psi, pos.double(), "position")
            info.rank_position = rank_p
            info.position_rms = float((psi @ wp - pos.double()).pow(2).mean().sqrt())
            self.position_coefficients.copy_(wp.to(self.position_coefficients))
        ranks = ((rank_q, phi.shape[1]), (info.rank_position, 3**self.dof))
        if any(rank is not None and rank < width for rank, width in ranks):
            info.status = FitStatus.RANK_DEFICIENT  # the rank-deficiency warning was issued
        self.quaternion_coefficients.copy_(wq.to(self.quaternion_coefficients))
        self.fitted.fill_(True)
        self.fit_info_ = info
        return self


@dataclass
class HalfAngleFitInfo:
    """What :meth:`HalfAngleKBM.fit` did (one least-squares solve per part).

    Attributes:
        status: :attr:`FitStatus.SOLVED`, or ``RANK_DEFICIENT`` when a part's design was singular.
        n_samples: number of samples.
        signs: the sign rule used (``"auto"`` or ``"given"``).
        sign_flips: how many quaternion targets the sign rule negated.
        rank_quaternion: numerical rank of the ``2**dof``-column quaternion design (None off the CPU,
            where the QR has no rank-revealing pivoting).
        quaternion_rms: RMS residual per quaternion entry (of the sign-consistent targets).
        rank_position, position_rms: the same for the ``3**dof``-column position part (None without one).
        method: ``"lstsq"``.
    """

    status: FitStatus
    n_samples: int
    signs: str
    sign_flips: int
    rank_quaternion: int | None
    quaternion_rms: float
    rank_position: int | None = None
    position_rms: float | None = None
    method: str = "lstsq"

    # the record was a dict before it had a status like every other fit_info_: keep item access working
    def __getitem__(self, key: str) -> Any:
        try:
            return getattr(self, key)
        except AttributeError:
            raise KeyError(key) from None

    def __contains__(self, key: object) -> bool:
        return isinstance(key, str) and key in self.__dataclass_fields__ and getattr(self, key) is not None


def _check_rotations(rot: torch.Tensor) -> None:
    if not rot.numel():
        return
    tol = orthonormality_tol(rot.dtype)
    dev, det = rotation_defect(rot)
    if dev > tol or bool((det <= 0).any()):
        raise ValueError(
            f"rotations must be proper rotation matrices: max |R^T R - I| = {dev:.3g} (tolerance {tol:g}), "
            f"min det = {float(det.min()):.3g}; project noisy matrices first (kbm_torch.project_to_so3)"
        )


def _lstsq(a: torch.Tensor, b: torch.Tensor, what: str) -> tuple[torch.Tensor, int | None]:
    """Least squares ``min |a x - b|`` by QR (pivoted QR on the CPU, which also gives the rank)."""
    if a.device.type == "cpu":
        sol = torch.linalg.lstsq(a, b, driver="gelsy")
        rank = int(sol.rank)
        if rank < a.shape[1]:
            warnings.warn(
                f"the {what} design has rank {rank} < {a.shape[1]} basis functions: the fit is not unique and "
                "will not extrapolate exactly; spread the samples (e.g. kbm_torch.basis.half_angle_grid)",
                RankDeficientWarning,
                stacklevel=3,
            )
        return sol.solution, rank
    return torch.linalg.lstsq(a, b).solution, None  # CUDA: QR ('gels'), assumes full rank
