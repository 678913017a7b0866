"""Rigid-body parameter identification from joint torques: the classical inverse-dynamics baseline.

``tau = Y(q, qd, qdd) theta + F(qd) phi`` is linear in the 10 inertial parameters per body
(``theta``, Pinocchio's joint torque regressor ``Y``, via :meth:`kbm_torch.robots.Robot.torque_regressor`)
and in optional per-joint friction and offset terms ``phi`` (viscous ``qd_j``, Coulomb ``sign(qd_j)``,
a constant). Weighted least squares over all samples and joints (each joint's rows divided by its
torque std, so a 100 N m shoulder does not drown a 1 N m wrist) with a small ridge towards a prior
(the URDF's own parameters by default): the combinations the data cannot identify (a serial chain has
far fewer base parameters than ``10 dof``) stay at the prior and do not change any prediction. The
stacked system is solved by SVD (``gelsd``), not through the normal equations.

Needs a URDF with inertias and Pinocchio (``pip install "kbm_torch[dynamics]"``).
"""

from __future__ import annotations

import time

import torch

from .._validation import as_tensor, check_finite, check_last_dim, check_same_batch
from ..models import NotFittedError

FRICTION_TERMS = ("viscous", "coulomb", "offset")


def friction_columns(qd: torch.Tensor, terms: tuple[str, ...]) -> torch.Tensor:
    """Per-joint friction / offset regressor, block-diagonal over joints.

    Args:
        qd: ``(n, dof)`` joint velocities.
        terms: subset of ``("viscous", "coulomb", "offset")``, in this column order per joint.

    Returns:
        ``(n, dof, dof * len(terms))``: joint j's row has ``[qd_j, sign(qd_j), 1]`` (those asked for)
        in columns ``j * len(terms) ...``, zeros elsewhere.
    """
    n, dof = qd.shape
    k = len(terms)
    feats = {"viscous": qd, "coulomb": torch.sign(qd), "offset": torch.ones_like(qd)}
    per = torch.stack([feats[t] for t in terms], dim=-1)  # (n, dof, k)
    out = qd.new_zeros(n, dof, dof, k)
    idx = torch.arange(dof, device=qd.device)
    out[:, idx, idx, :] = per
    return out.reshape(n, dof, dof * k)


class RigidBodyIdentification:
    """Least-squares identification of a robot's inertial (and friction) parameters from torques.

    Args:
        robot: a :class:`~kbm_torch.robots.Robot` whose URDF has inertias (its joint order must be the
            data's).
        friction: terms per joint from ``("viscous", "coulomb", "offset")``; ``()`` for the rigid body only.
        ridge: weight of ``||theta - prior||^2`` relative to the mean diagonal of the weighted Gram
            matrix (a small value keeps unidentifiable combinations at the prior; 0 gives the
            minimum-change pseudo-inverse solution).
        prior: ``"nominal"`` (the URDF's parameters, friction 0) or ``"zero"``.
        normalise: weight each joint's residuals by ``1 / std(tau_j)`` of the training torques.
        rtol: relative singular-value cut-off of the least-squares solve (default ``1e-10``; directions below it keep the prior).
        chunk_size: samples per regressor evaluation (the stacked ``(n dof, P)`` system is held in memory:
            ~0.6 MB per 1,000 samples of a 6-dof arm with friction).

    Attributes (after fit):
        theta_: ``(10 * dof,)`` inertial parameters (Pinocchio order per body, see
            :func:`kbm_torch.robots.dynamics.inertial_parameters`).
        phi_: ``(dof * len(friction),)`` friction / offset coefficients.
        prior_: ``(P,)`` the prior vector ``[theta; phi]``.
        rank_: numerical rank of the weighted regressor (singular values above ``1e-8`` of the largest):
            the number of identifiable parameter combinations.
        n_parameters: ``P = 10 dof + dof len(friction)``.
        fit_seconds_: wall time of the fit (regressor evaluation included).
    """

    name = "rigid_body_id"

    def __init__(
        self,
        robot,
        *,
        friction=("viscous", "coulomb", "offset"),
        ridge: float = 0.0,
        prior: str = "nominal",
        normalise: bool = True,
        rtol: float = 1e-10,
        chunk_size: int = 4096,
    ):
        bad = [t for t in friction if t not in FRICTION_TERMS]
        if bad or len(set(friction)) != len(tuple(friction)):
            raise ValueError(f"expected friction as distinct terms from {FRICTION_TERMS}, got {friction!r}")
        if not (isinstance(ridge, (int, float)) and ridge >= 0):
            raise ValueError(f"expected ridge >= 0, got {ridge!r}")
        if prior not in ("nominal", "zero"):
            raise ValueError(f"expected prior 'nominal' or 'zero', got {prior!r}")
        if not (isinstance(chunk_size, int) and chunk_size > 0):
            raise ValueError(f"expected chunk_size as an int > 0, got {chunk_size!r}")
        self.robot = robot
        self.friction = tuple(friction)
        self.ridge, self.prior, self.normalise, self.rtol, self.chunk_size = (
            float(ridge),
            prior,
            bool(normalise),
            float(rtol),
            chunk_size,
        )
        self.dof = robot.dof
        self.n_parameters = 10 * self.dof + self.dof * len(self.friction)
        self.theta_ = None
        self.fit_seconds_ = None

    # ------------------------------------------------------------------ helpers
    def nominal_parameters(self) -> torch.Tensor:
        """``(10 dof,)`` float64 inertial parameters of the URDF."""
        from ..robots.dynamics import inertial_parameters

        return inertial_parameters(self.robot, dtype=torch.float64, device="cpu")

    def regressor(self, q, qd, qdd) -> torch.Tensor:
        """Full regressor ``[Y | F]``: ``(n, dof)`` inputs -> ``(n, dof, P)`` float64 (CPU)."""
        y = self.robot.torque_regressor(q, qd, qdd).to(torch.float64).cpu()  # (n, dof, 10 dof)
        if not self.friction:
            return y
        return torch.cat([y, friction_columns(qd.to(torch.float64).cpu(), self.friction)], dim=-1)

    def _inputs(self, **arrays):
        out, first = [], None
        for name, x in arrays.items():
            x = (
                as_tensor(x, name=name, dtype=torch.float64)
                if first is None
                else as_tensor(x, name=name, like=first, owner="q")
            )
            if x.ndim != 2:
                raise ValueError(f"expected {name} of shape (n, {self.dof}), got {tuple(x.shape)}")
            check_last_dim(x, self.dof, name, "one column per joint")
            check_finite(x, name)
            if first is not None:
                check_same_batch(first, x, "q", name)
            first = x if first is None else first
            out.append(x)
        return out

    # ------------------------------------------------------------------ API
    def fit(self, q, qd, qdd, tau) -> RigidBodyIdentification:
        """Identify ``[theta; phi]`` from samples.

        Args:
            q, qd, qdd, tau: ``(n, dof)`` positions, velocities, accelerations, torques.

        Returns:
            ``self``.
        """
        q, qd, qdd, tau = self._inputs(q=q, qd=qd, qdd=qdd, tau=tau)
        n = q.shape[0]
        if n < 2:
            raise ValueError(f"expected at least 2 samples to identify parameters, got {n}")
        start = time.perf_counter()
        tau64 = tau.to(torch.float64).cpu()
        w = 1.0 / tau64.std(0).clamp_min(1e-12) if self.normalise else torch.ones(self.dof, dtype=torch.float64)
        p = self.n_parameters
        rows, rhs = [], []
        for i in range(0, n, self.chunk_size):
            sl = slice(i, i + self.chunk_size)
            rows.append((self.regressor(q[sl], qd[sl], qdd[sl]) * w[:, None]).reshape(-1, p))  # (m dof, P)
            rhs.append((tau64[sl] * w).reshape(-1))
        a, b = torch.cat(rows), torch.cat(rhs)  # (n dof, P), (n dof,)
        prior = torch.zeros(p, dtype=torch.float64)
        if self.prior == "nominal":
            prior[: 10 * self.dof] = self.nominal_parameters()
        # SVD least squares of the stacked system (not the normal equations: they square the condition number)
        lam = self.ridge * float((a * a).sum(0).mean())
        if lam > 0:
            a_aug = torch.cat([a, (lam**0.5) * torch.eye(p, dtype=torch.float64)])
            b_aug = torch.cat([b - a @ prior, torch.zeros(p, dtype=torch.float64)])
        else:
            a_aug, b_aug = a, b - a @ prior
        delta = torch.linalg.lstsq(a_aug, b_aug[:, None], rcond=self.rtol, driver="gelsd").solution[:, 0]
        sol = prior + delta
        sv = torch.linalg.svdvals(a)
        self.rank_ = int((sv > 1e-8 * float(sv.max())).sum())
        self.prior_ = prior
        self.theta_, self.phi_ = sol[: 10 * self.dof], sol[10 * self.dof :]
        self.n_samples_ = n
        self.fit_seconds_ = time.perf_counter() - start
        return self

    def predict(self, q, qd, qdd) -> torch.Tensor:
        """Torques of the identified model.

        Args:
            q, qd, qdd: ``(n, dof)``.

        Returns:
            ``(n, dof)`` in the dtype/device of ``q``.
        """
        if self.theta_ is None:
            raise NotFittedError("RigidBodyIdentification is not fitted yet: call fit(q, qd, qdd, tau) first")
        q, qd, qdd = self._inputs(q=q, qd=qd, qdd=qdd)
        sol = torch.cat([self.theta_, self.phi_])
        out = (
            torch.cat(
                [
                    self.regressor(
                        q[i : i + self.chunk_size], qd[i : i + self.chunk_size], qdd[i : i + self.chunk_size]
                    )
                    @ sol
                    for i in range(0, q.shape[0], self.chunk_size)
                ]
            )
            if q.shape[0]
            else torch.zeros(0, self.dof, dtype=torch.float64)
        )
        return out.to(dtype=q.dtype, device=q.device)

    def describe(self) -> dict:
        """``{"name", "fit_seconds", "params"}`` (params: options, rank, parameter count)."""
        return {
            "name": self.name,
            "fit_seconds": self.fit_seconds_,
            "params": {
                "friction": list(self.friction),
                "ridge": self.ridge,
                "prior": self.prior,
                "normalise": self.normalise,
                "n_parameters": self.n_parameters,
                "rank": getattr(self, "rank_", None),
            },
        }
