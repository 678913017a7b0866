"""Lagrangian Dynamic Bézier Map: one set of parameters for all torques (beyond the thesis).

The thesis's DBM learns every torque on its own, with its own inertia and Coriolis coefficients.
But rigid-body dynamics follow from two functions, the inertia matrix ``M(q)`` and the potential
``V(q)``, through the Euler-Lagrange equations:

    tau_i = sum_k M_ik qdd_k + sum_jk (d_k M_ij - 1/2 d_i M_jk) qd_j qd_k + d_i V

which are *linear* in ``M`` and ``V``. So learning the ``d (d + 1) / 2`` entries ``M_jk``
(``j <= k``) and ``V`` in their Bézier (trigonometric) spaces, with the serial-chain orders of
:func:`~kbm_torch.models.dbm_structure.mass_matrix_orders` and order 1 in every joint for ``V``,
gives an exact model whose parameters are shared by all torques: ``M`` is symmetric by
construction, the Coriolis terms are consistent with it, and every sample gives ``dof`` equations.

======  ==============================  ===========================================
dof     parameters, all torques          thesis DBM (Table 3.1 x dof)
======  ==============================  ===========================================
4       410                              7,324
5       2,013                            63,715
6       9,947                            510,624
7       49,374                           3,843,434
======  ==============================  ===========================================

(``n_parameters`` computes them.) The streamed QR factor is ``P x P`` float64, ~6 such matrices
with its work space: ~4.7 GB at dof 6, ~117 GB at dof 7, which needs :meth:`LagrangianDBM.partial_fit`
(or the kernel fit of :class:`~kbm_torch.DBM`) on a 24 GiB machine. Optional friction columns (viscous ``qd_i`` and Coulomb
``sign(qd_i)`` per joint) are for real robots; rigid-body data do not need them.
"""
from __future__ import annotations

import math

import torch
from torch import nn

from .._locks import atomic
from ..basis.harmonic import ORDER_WIDTH, harmonic_features, harmonic_features_derivative, kron_rows
from ..solvers import StreamingQR
from .._validation import check_model_dtype, check_target_scale
from .dbm import CHUNK_ELEMENTS, MEMORY_BUDGET, QR_WORK, check_weight_memory
from .dbm_structure import mass_matrix_orders
from ._dynamics_checks import check_coulomb_width, check_dof, check_lr, check_ridge, joint_states
from .kbm import NotFittedError


def lagrangian_layout(dof: int) -> list[tuple[int, int, tuple[int, ...]]]:
    """The learned inertia entries ``(j, k, per-joint orders)``, ``j <= k``, row-major."""
    return [(j, k, mass_matrix_orders(dof, j, k)) for j in range(dof) for k in range(j, dof)]


def lagrangian_n_parameters(dof: int, *, friction: bool = False) -> int:
    """Parameters of a :class:`LagrangianDBM` (all torques together).

    >>> [lagrangian_n_parameters(d) for d in range(1, 8)]
    [3, 17, 84, 410, 2013, 9947, 49374]
    """
    m = sum(math.prod(ORDER_WIDTH[o] for o in orders) for _, _, orders in lagrangian_layout(dof))
    return m + 3**dof - 1 + (2 * dof if friction else 0)


class LagrangianDBM(nn.Module):
    """Inverse dynamics from a learned inertia matrix and potential (module docstring).

    Args:
        dof: number of revolute joints.
        friction: add viscous and Coulomb friction per joint (``2 dof`` parameters).
        coulomb_width: the Coulomb term is ``tanh(qd / coulomb_width)`` (a smooth sign; rad/s).
        dtype, device: of the parameters (a real floating dtype).
        max_memory: bytes the parameters may take (default 8 GiB, as :meth:`fit`'s); a larger model
            raises :class:`MemoryError` before allocating (the potential alone has ``3**dof`` terms).

    Attributes:
        n_parameters: all parameters (shared by the torques).
        fit_info_: :class:`~kbm_torch.solvers.SolveInfo` of the last :meth:`fit`.

    Example:
        >>> model = LagrangianDBM(4)
        >>> model.n_parameters
        410
    """

    def __init__(self, dof: int, *, friction: bool = False, coulomb_width: float = 1e-2, dtype=None, device=None,
                 max_memory: int = MEMORY_BUDGET):
        super().__init__()
        check_dof(dof)
        coulomb_width = check_coulomb_width(coulomb_width)
        dtype = check_model_dtype(dtype)
        what, alternatives = f"LagrangianDBM({dof})", "split the arm into models of fewer joints"
        check_weight_memory(what, 3**dof - 1, dtype, max_memory, alternatives, at_least=True)  # the potential alone
        self.dof = dof
        self.friction = bool(friction)
        self.coulomb_width = float(coulomb_width)
        self._entries = lagrangian_layout(dof)
        sizes = [math.prod(ORDER_WIDTH[o] for o in orders) for _, _, orders in self._entries]
        self._offsets = [0]
        for s in sizes:
            self._offsets.append(self._offsets[-1] + s)
        self._n_inertia = self._offsets[-1]
        self._n_potential = 3**dof - 1
        self.n_parameters = lagrangian_n_parameters(dof, friction=friction)
        check_weight_memory(what, self.n_parameters, dtype, max_memory, alternatives)
        self.register_parameter(
            "weights", nn.Parameter(torch.zeros(self.n_parameters, dtype=dtype, device=device), requires_grad=False)
        )
        self.register_buffer("fitted", torch.tensor(False, device=device))
        self.fit_info_ = None

    def extra_repr(self) -> str:
        return f"dof={self.dof}, friction={self.friction}, n_parameters={self.n_parameters}"

    @atomic
    def trainable(self, mode: bool = True) -> "LagrangianDBM":
        """Let gradient-based optimisers update the parameters (``mode=True``) or freeze them."""
        self.weights.requires_grad_(mode)
        return self

    # ------------------------------------------------------------- validation
    def _inputs(self, *arrays, names) -> list[torch.Tensor]:
        return joint_states(arrays, names, like=self.weights, dof=self.dof)

    def _require_fitted(self) -> None:
        if not bool(self.fitted):
            raise NotFittedError("this LagrangianDBM has not been fitted: call fit() or partial_fit() first")

    # ------------------------------------------------------------- regressors
    @staticmethod
    def _kron_and_partials(f, df, orders):
        """Tensor-product functions of one entry and their partial derivatives per active joint."""
        active = [l for l, o in enumerate(orders) if o > 0]
        if not active:
            return torch.ones(f.shape[0], 1, dtype=f.dtype, device=f.device), {}
        parts = [f[:, l, : ORDER_WIDTH[orders[l]]] for l in active]
        value = kron_rows(parts)
        partial = {}
        for i, l in enumerate(active):
            dparts = list(parts)
            dparts[i] = df[:, l, : ORDER_WIDTH[orders[l]]]
            partial[l] = kron_rows(dparts)
        return value, partial

    def _rows(self, q, qd, qdd, *, inertia=True, potential=True, friction=True) -> torch.Tensor:
        """Regressor ``(n, dof, n_parameters)``: ``tau[n, i] = rows[n, i] @ weights`` (unused parts zero)."""
        n, d = q.shape
        f, df = harmonic_features(q), harmonic_features_derivative(q)
        out = q.new_zeros(n, d, self.n_parameters)
        if inertia:
            for e, (a, b, orders) in enumerate(self._entries):
                lo, hi = self._offsets[e], self._offsets[e + 1]
                phi, partial = self._kron_and_partials(f, df, orders)
                phidot = sum((p * qd[:, l, None] for l, p in partial.items()), torch.zeros_like(phi))
                block = out[:, :, lo:hi]
                block[:, a] += phi * qdd[:, b, None] + phidot * qd[:, b, None]
                if a != b:
                    block[:, b] += phi * qdd[:, a, None] + phidot * qd[:, a, None]
                quad = (qd[:, a] * qd[:, b] * (1.0 if a == b else 2.0))[:, None]
                for l, p in partial.items():
                    block[:, l] -= 0.5 * quad * p
        if potential:
            _, partial = self._kron_and_partials(f, df, (1,) * d)
            lo = self._n_inertia
            for l, p in partial.items():
                out[:, l, lo:lo + self._n_potential] = p[:, 1:]  # the constant has no gradient
        if friction and self.friction:
            lo = self._n_inertia + self._n_potential
            idx = torch.arange(d, device=q.device)
            out[:, idx, lo + idx] = qd
            out[:, idx, lo + d + idx] = torch.tanh(qd / self.coulomb_width)
        return out

    def _chunk(self) -> int:
        return max(1, CHUNK_ELEMENTS // (self.dof * self.n_parameters))

    def _evaluate(self, q, qd, qdd, **parts) -> torch.Tensor:
        step = self._chunk()
        outs = [self._rows(q[s:s + step], qd[s:s + step], qdd[s:s + step], **parts) @ self.weights
                for s in range(0, q.shape[0], step)]
        return torch.cat(outs, dim=0) if outs else q.new_zeros(0, self.dof)

    # ------------------------------------------------------------- prediction
    def forward(self, q, qd, qdd) -> torch.Tensor:
        """Predicted torques ``(..., dof)`` from ``(..., dof)`` positions, velocities, accelerations."""
        q, qd, qdd = self._inputs(q, qd, qdd, names=("q", "qd", "qdd"))
        batch = q.shape[:-1]
        flat = [x.reshape(-1, self.dof) for x in (q, qd, qdd)]
        return self._evaluate(*flat).reshape(*batch, self.dof)

    @atomic
    @torch.no_grad()
    def predict(self, q, qd, qdd) -> torch.Tensor:
        """:meth:`forward` without autograd, after a fit."""
        self._require_fitted()
        return self.forward(q, qd, qdd)

    @torch.no_grad()
    def gravity(self, q) -> torch.Tensor:
        """``g(q) = dV/dq``: ``(..., dof) -> (..., dof)``."""
        self._require_fitted()
        (q,) = self._inputs(q, names=("q",))
        flat = q.reshape(-1, self.dof)
        zero = torch.zeros_like(flat)
        return self._evaluate(flat, zero, zero, inertia=False, friction=False).reshape(q.shape)

    @torch.no_grad()
    def coriolis(self, q, qd) -> torch.Tensor:
        """``C(q, qd) qd`` implied by the learned ``M``: ``(..., dof)`` each."""
        self._require_fitted()
        q, qd = self._inputs(q, qd, names=("q", "qd"))
        fq, fqd = q.reshape(-1, self.dof), qd.reshape(-1, self.dof)
        return self._evaluate(fq, fqd, torch.zeros_like(fq), potential=False, friction=False).reshape(q.shape)

    @torch.no_grad()
    def inertia(self, q) -> torch.Tensor:
        """The learned inertia matrix (symmetric by construction): ``(..., dof) -> (..., dof, dof)``."""
        self._require_fitted()
        (q,) = self._inputs(q, names=("q",))
        flat = q.reshape(-1, self.dof)
        f, df = harmonic_features(flat), harmonic_features_derivative(flat)
        m = flat.new_zeros(flat.shape[0], self.dof, self.dof)
        for e, (a, b, orders) in enumerate(self._entries):
            phi, _ = self._kron_and_partials(f, df, orders)
            value = phi @ self.weights[self._offsets[e]:self._offsets[e + 1]]
            m[:, a, b] = value
            m[:, b, a] = value
        return m.reshape(*q.shape, self.dof)

    # ------------------------------------------------------------------- fits
    @atomic
    @torch.no_grad()
    def fit(self, q, qd, qdd, tau, *, ridge: float = 0.0, torque_scale=None,
            max_memory: int = MEMORY_BUDGET) -> "LagrangianDBM":
        """Least squares over all ``n * dof`` torque equations (streamed QR, float64).

        Args:
            q, qd, qdd, tau: ``(..., dof)`` samples.
            ridge: adds ``ridge * ||w||^2`` to the mean squared (scaled) torque error.
            torque_scale: ``(dof,)`` divides each joint's equations (e.g. the torques' standard
                deviations, so that small joints count); default 1.
            max_memory: bound on the bytes of the QR factor and its work space.

        Returns:
            ``self``; ``fit_info_`` holds the solve's details.
        """
        check_ridge(ridge)
        p = self.n_parameters
        if QR_WORK * 8 * p * p > max_memory:
            raise MemoryError(
                f"the QR fit of {p} parameters needs ~{QR_WORK * 8 * p * p / 2**30:.1f} GiB > max_memory "
                f"{max_memory / 2**30:.1f} GiB; use partial_fit, or DBM(structure='serial', ...).fit(method='kernel')"
            )
        q, qd, qdd, tau = self._inputs(q, qd, qdd, tau, names=("q", "qd", "qdd", "tau"))
        check_target_scale(tau, "tau")
        q, qd, qdd, tau = (x.reshape(-1, self.dof).double() for x in (q, qd, qdd, tau))
        n = q.shape[0]
        if n == 0:
            raise ValueError("no samples given: q has zero rows")
        scale = self._scale(torque_scale, q)
        stats = StreamingQR(p, 1, dtype=torch.float64, device=q.device)
        step = max(self._chunk(), p // self.dof + 1)
        for s in range(0, n, step):
            rows = self._rows(q[s:s + step], qd[s:s + step], qdd[s:s + step]) / scale[:, None]
            stats.update(rows.reshape(-1, p), (tau[s:s + step] / scale).reshape(-1, 1))
        w, info = stats.solve(ridge * n * self.dof if ridge else None)
        self.weights.copy_(w[:, 0].to(self.weights))
        self.fitted.fill_(True)
        self.fit_info_ = info
        return self

    def _scale(self, torque_scale, like) -> torch.Tensor:
        if torque_scale is None:
            return torch.ones(self.dof, dtype=torch.float64, device=like.device)
        s = torch.as_tensor(torque_scale, dtype=torch.float64, device=like.device)
        if s.shape != (self.dof,) or not bool((s > 0).all()) or not bool(torch.isfinite(s).all()):
            raise ValueError(f"torque_scale must be {self.dof} finite positive numbers, got {s.tolist()}")
        return s

    @atomic
    @torch.no_grad()
    def partial_fit(self, q, qd, qdd, tau, *, lr: float = 0.5) -> "LagrangianDBM":
        """Normalised block delta rule: per sample, ``w += lr * Phi^T (Phi Phi^T)^+ r``.

        ``Phi`` is the sample's ``(dof, P)`` regressor and ``r`` its torque residuals; with
        ``lr = 1`` the sample is reproduced exactly (affine projection, the NLMS of ``dof``
        equations at once). Memory: the parameters only, so it works at every dof.
        """
        check_lr(lr)
        q, qd, qdd, tau = self._inputs(q, qd, qdd, tau, names=("q", "qd", "qdd", "tau"))
        q, qd, qdd, tau = (x.reshape(-1, self.dof) for x in (q, qd, qdd, tau))
        w = self.weights.detach().clone()
        step = self._chunk()
        for s in range(0, q.shape[0], step):
            rows = self._rows(q[s:s + step], qd[s:s + step], qdd[s:s + step])
            for t in range(rows.shape[0]):
                phi = rows[t]
                r = tau[s + t] - phi @ w
                gram = phi @ phi.T
                if float(gram.diagonal().max()) <= 0:
                    continue
                coef = torch.linalg.lstsq(gram, r[:, None]).solution[:, 0]
                w += lr * (phi.T @ coef)
        self.weights.copy_(w)
        self.fitted.fill_(True)
        return self
