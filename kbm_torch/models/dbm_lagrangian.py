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
with its work space: ~4.7 GB at dof 6, ~117 GB at dof 7. :meth:`LagrangianDBM.fit` therefore
switches to a matrix-free conjugate-gradient solve (``solver="cg"``, the default ``"auto"`` picks it
when the QR does not fit ``max_memory``): the design is applied through its Kronecker blocks, chunk
by chunk, never formed, so dof 7 fits in ~2 GB (:meth:`LagrangianDBM.fit`). Optional friction
columns (viscous ``qd_i`` and Coulomb ``tanh(qd_i / coulomb_width)``, a smooth sign, per joint) are
for real robots; rigid-body data do not need them.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Collection, Sequence
from typing import Any

import torch
from torch import nn

from .._chunks import chunk_rows, map_rows, row_slices
from .._locks import atomic
from .._typing import ArrayLike, Device, DType
from .._validation import check_model_dtype
from ..basis.harmonic import (
    ORDER_WIDTH,
    harmonic_features,
    harmonic_features_derivative,
    kron_rows,
)
from ..exceptions import FitStatus
from ..solvers import StreamingQR
from ..solvers.iterative_lstsq import IterativeSolveInfo, check_max_iter, check_tol, pcg_normal_equations
from ._dynamics_base import (
    KINDS,
    DynamicsEstimator,
    DynamicsFitInfo,
    FitPart,
    solve_status,
)
from ._dynamics_checks import (
    MEMORY_BUDGET,
    QR_WORK,
    check_coulomb_width,
    check_dof,
    check_fit_options,
    check_lr,
    check_max_memory,
    check_qr_memory,
    check_ridge,
    check_weight_memory,
    one_of,
)
from ._lagrangian_design import _LagrangianDesign
from .dbm_structure import mass_matrix_orders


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


def _check_torque_scale(scale: ArrayLike | None) -> torch.Tensor | None:
    if scale is None:
        return None
    s = torch.as_tensor(scale, dtype=torch.float64)
    if s.ndim != 1 or not bool((s > 0).all()) or not bool(torch.isfinite(s).all()):
        raise ValueError(f"torque_scale must be one finite positive number per joint, got {s.tolist()}")
    return s


def check_flag(value: bool) -> bool:
    if not isinstance(value, bool):
        raise ValueError(f"warm_start must be True or False, got {value!r}")
    return value


SOLVERS = ("auto", "qr", "cg")
PRECONDITIONERS = ("auto", "kronecker", "none")
# fit's options, each with its check; partial_fit's.
FIT_OPTIONS: dict[str, Callable[[Any], Any]] = {
    "ridge": check_ridge,
    "torque_scale": _check_torque_scale,
    "max_memory": check_max_memory,
    "solver": one_of("solver", SOLVERS),
    "tol": check_tol,
    "max_iter": check_max_iter,
    "preconditioner": one_of("preconditioner", PRECONDITIONERS),
    "warm_start": check_flag,
}
PARTIAL_FIT_OPTIONS = {"lr": check_lr}


def kron_and_partials(
    f: torch.Tensor, df: torch.Tensor, orders: Sequence[int]
) -> tuple[torch.Tensor, dict[int, torch.Tensor]]:
    """Tensor-product functions of one entry ``(n, size)`` and their partial derivatives per active joint."""
    active = [l for l, o in enumerate(orders) if o > 0]
    if not active:
        return torch.ones(f.shape[0], 1, dtype=f.dtype, device=f.device), {}
    parts = [f[:, l, : ORDER_WIDTH[orders[l]]] for l in active]
    partial: dict[int, torch.Tensor] = {}
    for i, l in enumerate(active):
        dparts = list(parts)
        dparts[i] = df[:, l, : ORDER_WIDTH[orders[l]]]
        partial[l] = kron_rows(dparts)
    return kron_rows(parts), partial


class LagrangianDBM(DynamicsEstimator):
    """Inverse dynamics from a learned inertia matrix and potential (module docstring); a
    :class:`~kbm_torch.dynamics.DynamicsModel`.

    Args:
        dof: number of revolute joints.
        friction: add viscous ``qd`` and Coulomb ``tanh(qd / coulomb_width)`` friction per joint
            (``2 dof`` parameters).
        coulomb_width: rad/s; the smooth sign of the Coulomb term.
        dtype, device: of the parameters (a real floating dtype).
        max_memory: bytes the parameters may take (default 8 GiB, as :meth:`fit`'s); a larger model
            raises :class:`MemoryError` before allocating (the potential alone has ``3**dof`` terms).

    Attributes:
        n_parameters: all parameters (shared by the torques).
        fit_info_: a :class:`~kbm_torch.models.DynamicsFitInfo` after a fit, with one
            part (all torques), whose ``solve`` is the QR's :class:`~kbm_torch.solvers.SolveInfo`
            (method ``"lstsq"``) or CG's :class:`~kbm_torch.solvers.iterative_lstsq.IterativeSolveInfo`
            (method ``"cg"``).

    Example:
        >>> model = LagrangianDBM(4)
        >>> model.n_parameters
        410
    """

    weights: nn.Parameter

    def __init__(
        self,
        dof: int,
        *,
        friction: bool = False,
        coulomb_width: float = 1e-2,
        dtype: DType = None,
        device: Device = None,
        max_memory: float = MEMORY_BUDGET,
    ) -> None:
        super().__init__()
        check_dof(dof)
        coulomb_width = check_coulomb_width(coulomb_width)
        dtype = check_model_dtype(dtype)
        what, alternatives = f"LagrangianDBM({dof})", "split the arm into models of fewer joints"
        check_weight_memory(what, 3**dof - 1, dtype, max_memory, alternatives, at_least=True)  # the potential alone
        self.dof, self.friction, self.coulomb_width = dof, bool(friction), coulomb_width
        self._entries = lagrangian_layout(dof)
        self._offsets = [0]
        for _, _, orders in self._entries:
            self._offsets.append(self._offsets[-1] + math.prod(ORDER_WIDTH[o] for o in orders))
        self._n_inertia = self._offsets[-1]
        self._n_potential = 3**dof - 1
        self.n_parameters = lagrangian_n_parameters(dof, friction=friction)
        check_weight_memory(what, self.n_parameters, dtype, max_memory, alternatives)
        self.register_parameter(
            "weights", nn.Parameter(torch.zeros(self.n_parameters, dtype=dtype, device=device), requires_grad=False)
        )
        self.register_buffer("fitted", torch.tensor(False, device=device))
        self.fit_info_: DynamicsFitInfo | None = None

    @property
    def _like(self) -> torch.Tensor:
        return self.weights

    def _weight_tensors(self) -> list[torch.Tensor]:
        return [self.weights]

    # ------------------------------------------------------------- regressors
    def _rows(
        self, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor, kinds: Collection[str] = KINDS
    ) -> torch.Tensor:
        """Regressor ``(n, dof, n_parameters)`` of the selected kinds: ``tau[n, i] = rows[n, i] @ weights``."""
        n, d = q.shape
        f, df = harmonic_features(q), harmonic_features_derivative(q)
        out = q.new_zeros(n, d, self.n_parameters)
        inertia, coriolis = "inertia" in kinds, "coriolis" in kinds
        for e, (a, b, orders) in enumerate(self._entries if inertia or coriolis else ()):
            phi, partial = kron_and_partials(f, df, orders)
            block = out[:, :, self._offsets[e] : self._offsets[e + 1]]
            pairs = ((a, b), (b, a)) if a != b else ((a, b),)
            if inertia:  # d/dt (dL/dqd): M qdd ...
                for i, k in pairs:
                    block[:, i] += phi * qdd[:, k, None]
            if coriolis:  # ... + (dM/dt) qd - 1/2 d(qd^T M qd)/dq
                phidot = sum((p * qd[:, l, None] for l, p in partial.items()), torch.zeros_like(phi))
                for i, k in pairs:
                    block[:, i] += phidot * qd[:, k, None]
                quad = (qd[:, a] * qd[:, b] * (1.0 if a == b else 2.0))[:, None]
                for l, p in partial.items():
                    block[:, l] -= 0.5 * quad * p
        if "gravity" in kinds:  # dV/dq
            _, partial = kron_and_partials(f, df, (1,) * d)
            lo = self._n_inertia
            for l, p in partial.items():
                out[:, l, lo : lo + self._n_potential] = p[:, 1:]  # the constant has no gradient
        if self.friction:
            lo, idx = self._n_inertia + self._n_potential, torch.arange(d, device=q.device)
            if "viscous" in kinds:
                out[:, idx, lo + idx] = qd
            if "coulomb" in kinds:
                out[:, idx, lo + d + idx] = torch.tanh(qd / self.coulomb_width)
        return out

    def _evaluate(self, kinds: Sequence[str], q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor) -> torch.Tensor:
        if self.dof >= 5 and q.shape[0] > 0 and not torch.is_grad_enabled():
            # large models without autograd: the matrix-free design (~15x faster at dof 7 than the dense rows)
            design = _LagrangianDesign(
                self, q, qd, qdd, torch.ones(self.dof, dtype=q.dtype, device=q.device), kinds=kinds
            )
            return torch.cat([design._forward(design._chunk(s), s, self.weights) for s in design.slices])
        return map_rows(
            lambda a, b, c: self._rows(a, b, c, kinds) @ self.weights,
            q,
            qd,
            qdd,
            per_row=self.dof * self.n_parameters,
            empty=q.new_zeros(0, self.dof),
        )

    def _mass_matrix(self, q: torch.Tensor) -> torch.Tensor:
        """The learned ``M(q)``, symmetric by construction: ``(n, dof) -> (n, dof, dof)``."""
        f, df = harmonic_features(q), harmonic_features_derivative(q)
        m = q.new_zeros(q.shape[0], self.dof, self.dof)
        for e, (a, b, orders) in enumerate(self._entries):
            value = kron_and_partials(f, df, orders)[0] @ self.weights[self._offsets[e] : self._offsets[e + 1]]
            m[:, a, b] = value
            m[:, b, a] = value
        return m

    # ------------------------------------------------------------------- fits
    @atomic
    @torch.no_grad()
    def fit(
        self,
        q: ArrayLike,
        qd: ArrayLike,
        qdd: ArrayLike,
        tau: ArrayLike,
        *,
        ridge: float = 0.0,
        torque_scale: ArrayLike | None = None,
        max_memory: float = MEMORY_BUDGET,
        solver: str = "auto",
        tol: float = 1e-10,
        max_iter: int | None = None,
        preconditioner: str = "auto",
        warm_start: bool = False,
    ) -> LagrangianDBM:
        """Least squares over all ``n * dof`` torque equations, float64: a streamed QR or matrix-free CG.

        ``solver="qr"`` streams the dense ``(n dof, P)`` design through a QR factor: direct, but its
        ``~6 P^2`` float64 work space is ~117 GB at dof 7 (``P = 49,374``). A chunked normal-equations
        accumulation with Cholesky would be as exact but does not fit 8 GB either: the ``P x P``
        Gram matrix alone is 19.5 GB at dof 7 (9.8 GB in float32). So ``solver="cg"`` forms neither
        the design nor the Gram matrix: it runs preconditioned conjugate gradients on the (ridged)
        normal equations ``(A^T A + ridge n dof I) w = A^T y``
        (:func:`~kbm_torch.solvers.iterative_lstsq.pcg_normal_equations`), applying ``A^T A`` in
        chunks of samples through the rows' tensor-product structure (each inertia entry and the
        potential is a Kronecker block: ``~4 n P`` flops a product instead of the ``n dof P``
        entries of the dense rows), with a Kronecker-factored block-Jacobi preconditioner (per
        block ``c (x)_j S_j + ridge``, ``S_j`` the block's per-joint feature moments). Memory: a few
        vectors of ``P``, the samples, a bounded chunk work space and, when they fit half of
        ``max_memory``, the chunks' features kept between iterations (dof 7, 21,161 samples: peak
        RSS 2.2 GB with them, 0.64 GB without; 8-13 min on one shared CPU thread). It solves the
        QR's problem to a relative normal-equations residual ``tol`` (recomputed at the end and
        recorded), so on rigid-body data from exciting samples it is exact up to that tolerance:
        the Panda at dof 7, 111 iterations, held-out relative RMS error 7.5e-10
        (tests/models/test_lagrangian_iterative.py).
        The iterations grow with the conditioning: samples that barely excite the joints (e.g.
        ``|q| <= 45 deg``, where the trigonometric features are nearly collinear) need many more,
        or the QR. ``solver="auto"`` takes the QR when its work space fits ``max_memory``, else CG.

        Args:
            q, qd, qdd, tau: ``(..., dof)`` samples.
            ridge: adds ``ridge * ||w||^2`` to the mean squared (scaled) torque error.
            torque_scale: ``(dof,)`` divides each joint's equations (e.g. the torques' standard
                deviations, so that small joints count); default 1.
            max_memory: bound on the bytes of the QR factor and its work space (of CG's vectors,
                samples and chunks).
            solver: ``"auto"``, ``"qr"`` or ``"cg"``.
            tol: CG's relative residual test, in (0, 1).
            max_iter: CG's iteration limit (default ``max(100, min(2 P, 1000))``); reaching it warns
                :class:`~kbm_torch.exceptions.ConvergenceWarning` and keeps the last iterate.
            preconditioner: CG's: ``"kronecker"`` (the blocks above), ``"none"``, or ``"auto"``:
                Kronecker when there are at least as many equations as parameters (``n dof >= P``),
                none otherwise. With fewer equations the normal matrix is ``ridge I`` on the
                ``P - n dof`` directions no sample sees, one eigenvalue that plain CG settles at
                once; a preconditioner spreads it (on 500 SARCOS rows at dof 7 plain CG reached a
                10x smaller residual in 400 iterations than the Kronecker one).
            warm_start: CG starts from the current weights when the model is fitted (e.g. along a
                ridge path from large to small ridges), else from zeros.

        Returns:
            ``self``; ``fit_info_`` holds the solve's details: method ``"lstsq"`` with the QR's
            :class:`~kbm_torch.solvers.SolveInfo`, or ``"cg"`` with an
            :class:`~kbm_torch.solvers.iterative_lstsq.IterativeSolveInfo` (iterations, relative
            residual, status ``CONVERGED`` or ``MAX_ITERATIONS``).
        """
        opts = check_fit_options(
            FIT_OPTIONS,
            ridge=ridge,
            torque_scale=torque_scale,
            max_memory=max_memory,
            solver=solver,
            tol=tol,
            max_iter=max_iter,
            preconditioner=preconditioner,
            warm_start=warm_start,
        )
        p = self.n_parameters
        route = opts["solver"]
        if route == "auto":
            route = "qr" if QR_WORK * 8 * p * p <= opts["max_memory"] else "cg"
        if route == "qr":
            check_qr_memory(
                p,
                opts["max_memory"],
                "use solver='cg', partial_fit, or DBM(structure='serial', ...).fit(method='kernel')",
            )
        q, qd, qdd, tau = (x.double() for x in self._samples(q, qd, qdd, tau))
        n = q.shape[0]
        scale = torch.ones(self.dof, dtype=torch.float64) if opts["torque_scale"] is None else opts["torque_scale"]
        if scale.shape != (self.dof,):
            raise ValueError(f"torque_scale must be {self.dof} finite positive numbers, got {scale.tolist()}")
        scale = scale.to(q.device)
        if route == "cg":
            w, info = self._fit_cg(q, qd, qdd, tau, scale, ridge * n * self.dof, opts)
            part = FitPart(tuple(range(self.dof)), KINDS, "cg", info, info.status)
        else:
            stats = StreamingQR(p, 1, dtype=torch.float64, device=q.device)
            for s in row_slices(n, 1, elements=max(chunk_rows(self.dof * p), p // self.dof + 1)):
                rows = self._rows(q[s], qd[s], qdd[s]) / scale[:, None]
                stats.update(rows.reshape(-1, p), (tau[s] / scale).reshape(-1, 1))
            w, qr_info = stats.solve(ridge * n * self.dof if ridge else None)
            w = w[:, 0]
            part = FitPart(tuple(range(self.dof)), KINDS, "lstsq", qr_info, solve_status(qr_info))
        self.weights.copy_(w.to(self.weights))
        self.fitted.fill_(True)
        self.fit_info_ = DynamicsFitInfo.of([part], n)
        return self

    def _fit_cg(
        self,
        q: torch.Tensor,
        qd: torch.Tensor,
        qdd: torch.Tensor,
        tau: torch.Tensor,
        scale: torch.Tensor,
        penalty: float,
        opts: dict,
    ) -> tuple[torch.Tensor, IterativeSolveInfo]:
        """:meth:`fit`'s matrix-free route (its docstring): refuses before allocating beyond ``max_memory``."""
        design = _LagrangianDesign(self, q, qd, qdd, scale)
        needed = 8 * (10 * self.n_parameters + 8 * q.numel() + 3 * design.work_elements)
        if needed + 8 * design.cache_elements <= opts["max_memory"] / 2:  # keep the chunks: ~1.6x faster
            design._cache = {}
        if needed > opts["max_memory"]:
            raise MemoryError(
                f"the CG fit of {self.n_parameters} parameters on {q.shape[0]} samples needs ~{needed / 2**30:.2g} GiB "
                f"> max_memory {opts['max_memory'] / 2**30:.2g} GiB; fit fewer samples at a time (partial_fit), "
                "or pass a larger max_memory="
            )
        rhs = design.rmatvec(tau / scale)  # A^T y of the scaled equations
        name = opts["preconditioner"]
        if name == "auto":
            name = "kronecker" if q.numel() >= self.n_parameters else "none"
        pre = design.preconditioner(penalty) if name == "kronecker" else None
        x0 = self.weights.detach().double() if opts["warm_start"] and bool(self.fitted) else None
        w, info = pcg_normal_equations(
            design.normal,
            rhs,
            ridge=penalty,
            precondition=pre,
            tol=opts["tol"],
            max_iter=opts.get("max_iter"),
            x0=x0,
            preconditioner_name=name,
        )
        return w, info

    @atomic
    @torch.no_grad()
    def partial_fit(
        self, q: ArrayLike, qd: ArrayLike, qdd: ArrayLike, tau: ArrayLike, *, lr: float = 0.5
    ) -> LagrangianDBM:
        """Normalised block delta rule: per sample, ``w += lr * Phi^T (Phi Phi^T)^+ r``.

        ``Phi`` is the sample's ``(dof, P)`` regressor and ``r`` its torque residuals; with
        ``lr = 1`` the sample is reproduced exactly (affine projection, the NLMS of ``dof``
        equations at once). Memory: the parameters only, so it works at every dof.

        Args:
            q, qd, qdd, tau: ``(..., dof)`` samples, processed in order.
            lr: learning rate in (0, 1].

        Returns:
            ``self``; ``fit_info_`` has status ``INCREMENTAL``.
        """
        lr = check_fit_options(PARTIAL_FIT_OPTIONS, lr=lr)["lr"]
        q, qd, qdd, tau = (
            x.reshape(-1, self.dof) for x in self._inputs(q, qd, qdd, tau, names=("q", "qd", "qdd", "tau"))
        )
        w = self.weights.detach().clone()
        for s in row_slices(q.shape[0], self.dof * self.n_parameters):
            rows = self._rows(q[s], qd[s], qdd[s])
            for phi, target in zip(rows, tau[s]):
                r = target - phi @ w
                gram = phi @ phi.T
                if float(gram.diagonal().max()) <= 0:
                    continue
                w += lr * (phi.T @ torch.linalg.lstsq(gram, r[:, None]).solution[:, 0])
        self.weights.copy_(w)
        self.fitted.fill_(True)
        self.fit_info_ = DynamicsFitInfo.of(
            [FitPart(tuple(range(self.dof)), KINDS, "nlms", None, FitStatus.INCREMENTAL)], q.shape[0]
        )
        return self
