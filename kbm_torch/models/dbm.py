"""Dynamic Bézier Map: inverse dynamics ``tau = f(q, qd, qdd)`` as a linear model (thesis ch. 3.2.2).

``tau = M(q) qdd + C(q, qd) qd + g(q)`` (friction neglected). Every torque is a sum of regressor
blocks (:mod:`kbm_torch.models.dbm_structure`): gravity, ``qdd_j`` times a basis in ``q`` (inertia)
and ``qd_j qd_k`` times a basis in ``q`` (Coriolis/centripetal), each basis a tensor product of
per-joint functions of trigonometric order 0, 1 or 2 (rational Bézier functions of degree 0, 2, 4:
the same spaces, :mod:`kbm_torch.basis.harmonic`). The weights are kept in the trigonometric
coordinates, which are safe to evaluate on the whole circle; the Bézier functions of opening angle
``alpha`` define the metric of the delta rule (NLMS), as in the thesis.

Fits stream: ``"lstsq"`` accumulates a ``P x P`` QR factor (``P`` = parameters per torque; the
normal equations would square design condition numbers of ~1e7, :mod:`kbm_torch.solvers.streaming_qr`),
``"kernel"`` solves the same ridge problem through the ``n x n`` Gram matrix of the samples, whose
entries are products of ``1 + cos(q_l - q'_l) [+ cos 2(q_l - q'_l)]`` (no features materialised),
and keeps the samples and their coefficients (predictions cost ``n`` kernel entries, not ``P``
features; :meth:`DBM.materialize` turns them into weights). Which is feasible (float64; the model itself may be float32):

==== ============================ ==============================================================
dof  parameters per torque        feasible on a 24 GiB machine (``max_memory``, default 8 GiB)
==== ============================ ==============================================================
4    1,831 (serial <= 1,070)      lstsq (~0.2 GB), kernel
5    12,743 (serial <= 6,710)     lstsq (~7.8 GB with work space; serial ~2.2 GB), kernel
6    85,104 (serial <= 40,755)    kernel, n <= ~25,000 samples (lstsq would need ~350 / 80 GB)
7    549,062 (serial <= 241,015)  kernel, n <= ~25,000 samples (lstsq: terabytes)
==== ============================ ==============================================================

The kernel fit needs ~``4 * 8 n^2`` bytes; ``LagrangianDBM`` (all torques share ~2,000 parameters at dof 5,
9,947 at dof 6) fits by QR to dof 6.
``partial_fit`` (NLMS) needs only the weights (``P x dof``) at any dof.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from .._chunks import map_rows, row_slices
from .._locks import atomic
from .._typing import ArrayLike, Device, DType
from .._validation import check_model_dtype, check_option
from ..basis import check_alpha
from ..exceptions import FitStatus
from ..solvers import PLSInfo, SolveInfo
from . import _dbm_regressors as reg
from ._dynamics_base import (
    KINDS,
    DynamicsEstimator,
    DynamicsFitInfo,
    FitPart,
    solve_status,
)
from ._dynamics_checks import (
    MEMORY_BUDGET,
    check_coulomb_width,
    check_dof,
    check_fit_options,
    check_lr,
    check_max_memory,
    check_ridge,
    check_weight_memory,
    choose_fit_method,
    one_of,
)
from .dbm_structure import STRUCTURES, Block, layout

__all__ = ["DBM", "KernelTerm", "FIT_METHODS", "FIT_OPTIONS", "check_weight_memory", "choose_fit_method"]

FIT_METHODS = ("auto", "lstsq", "kernel", "pls")
# fit's options, each with its check (fit and fit_staged); partial_fit's.
FIT_OPTIONS: dict[str, Callable[[Any], Any]] = {
    "method": one_of("method", FIT_METHODS),
    "ridge": check_ridge,
    "e_max": lambda v: (
        None if v is None else check_option(v, "e_max", low=0.0, what="RMS residual at which PLS-1 stops")
    ),
    "max_memory": check_max_memory,
}
PARTIAL_FIT_OPTIONS = {"lr": check_lr}


def fit_options(**options: Any) -> dict[str, Any]:
    """``fit``'s options checked against :data:`FIT_OPTIONS` and each other (``e_max`` goes with ``"pls"``)."""
    opts = check_fit_options(FIT_OPTIONS, **options)
    if opts["method"] == "pls":
        if opts["ridge"]:
            raise ValueError("method='pls' regularises by stopping early (e_max); it takes no ridge")
        opts["e_max"] = 0.0 if opts["e_max"] is None else opts["e_max"]
    elif opts["e_max"] is not None:
        raise ValueError("e_max applies to method='pls' only")
    return opts


@dataclass
class KernelTerm:
    """Blocks of one group of torques held by a kernel fit: its samples and dual coefficients.

    The term's torques are ``K(x, X) coef`` with ``K`` the Gram matrix of the blocks' regressors
    (:func:`~kbm_torch.models._dbm_regressors.gram`). float64 whatever the model's dtype; the
    tensors follow the device of the inputs they are evaluated on.

    Attributes:
        blocks: indices of the group's blocks the term holds.
        q, qd, qdd: ``(n, dof)`` the fit's samples.
        coef: ``(n, torques of the group)`` dual coefficients.
    """

    blocks: tuple[int, ...]
    q: torch.Tensor
    qd: torch.Tensor
    qdd: torch.Tensor
    coef: torch.Tensor

    def on(self, device: torch.device | str | int) -> KernelTerm:
        """This term with its tensors on ``device`` (itself if they are there)."""
        if self.q.device == torch.device(device):
            return self
        q, qd, qdd, coef = (t.to(device) for t in (self.q, self.qd, self.qdd, self.coef))
        return KernelTerm(self.blocks, q, qd, qdd, coef)

    def state(self) -> dict[str, Any]:
        return {"blocks": list(self.blocks), "q": self.q, "qd": self.qd, "qdd": self.qdd, "coef": self.coef}

    @classmethod
    def from_state(cls, state: dict[str, Any], device: Device) -> KernelTerm:
        coef = state["coef"] if "coef" in state else state["alpha"]  # "alpha": checkpoints before the record
        tensors = [
            torch.as_tensor(t).to(device=device, dtype=torch.float64)
            for t in (state["q"], state["qd"], state["qdd"], coef)
        ]
        return cls(tuple(int(b) for b in state["blocks"]), *tensors)


class DBM(DynamicsEstimator):
    """Dynamic Bézier Map for ``dof`` revolute joints (a :class:`~kbm_torch.dynamics.DynamicsModel`).

    Args:
        dof: number of joints (>= 1).
        alpha: opening angle of the Bézier functions (scalar or per joint, radians, in (0, pi) and
            away from pi/2); it sets the NLMS metric only (least-squares predictions do not depend on it).
        structure: ``"full"`` (the thesis's Table 3.1 basis) or ``"serial"`` (a smaller basis that is
            still exact for serial revolute chains, :mod:`~kbm_torch.models.dbm_structure`). For
            one parameter set shared by all torques see :class:`~kbm_torch.LagrangianDBM`.
        friction: add viscous ``qd_j`` and Coulomb ``tanh(qd_j / coulomb_width)`` columns of every
            joint to every torque (beyond the thesis; real robots need them).
        coulomb_width: rad/s; the smooth sign of the Coulomb columns.
        dtype, device: of the weights (default ``torch.get_default_dtype()``, CPU); a real floating dtype.
        max_memory: bytes the weights may take (default 8 GiB, as the fits' ``max_memory``); a larger
            model raises :class:`MemoryError` before allocating (the "full" basis grows as ``5**dof``).

    Attributes:
        n_parameters: parameters (basis functions) of the largest torque model; Table 3.1 for "full".
        n_parameters_per_torque: one count per torque.
        kernel_terms: per group of torques sharing a basis, the :class:`KernelTerm` s of kernel fits.
        fit_info_: a :class:`~kbm_torch.models.DynamicsFitInfo` after a fit: ``status``
            and one part per group of torques (and stage), whose ``solve`` is the solver's
            :class:`~kbm_torch.solvers.SolveInfo` (``PLSInfo`` for ``"pls"``).

    Example:
        >>> model = DBM(2, dtype=torch.float64)
        >>> model.n_parameters
        34
        >>> q, qd, qdd = torch.randn(3, 200, 2, dtype=torch.float64)
        >>> tau = torch.stack([qdd[:, 0] * (2 + torch.cos(q[:, 1])), 9.81 * torch.sin(q[:, 1])], -1)
        >>> model = model.fit(q, qd, qdd, tau)
        >>> bool((model.predict(q, qd, qdd) - tau).abs().max() < 1e-9)
        True
    """

    alpha: torch.Tensor  # buffer

    def __init__(
        self,
        dof: int,
        *,
        alpha: ArrayLike = math.pi / 4,
        structure: str = "full",
        friction: bool = False,
        coulomb_width: float = 1e-2,
        dtype: DType = None,
        device: Device = None,
        max_memory: float = MEMORY_BUDGET,
    ) -> None:
        super().__init__()
        check_dof(dof)
        one_of("structure", STRUCTURES)(structure)
        dtype = check_model_dtype(dtype)
        what = f"DBM({dof}, structure={structure!r})"
        alternatives = (
            "use LagrangianDBM (one parameter set for all torques)"
            + (", structure='serial'" if structure == "full" else "")
            + " or fewer joints per model"
        )
        # Every torque has at least the gravity block, 3**dof functions: refuse hopeless sizes before
        # building the layout (which itself grows as dof**3).
        check_weight_memory(what, dof * 3**dof, dtype, max_memory, alternatives, at_least=True)
        a = torch.as_tensor(alpha, dtype=torch.float64)
        a = a.expand(dof).clone() if a.ndim == 0 else a
        if a.shape != (dof,):
            raise ValueError(f"alpha must be a scalar or have shape ({dof},), got {tuple(a.shape)}")
        check_alpha(a)
        self.dof, self.structure, self.friction = dof, structure, bool(friction)
        self.coulomb_width = check_coulomb_width(coulomb_width)
        groups: dict[tuple[Block, ...], list[int]] = {}
        for i, blocks in enumerate(layout(dof, structure, friction=self.friction)):
            groups.setdefault(blocks, []).append(i)
        self._groups = [reg.Group(blocks, outs) for blocks, outs in groups.items()]
        self.n_parameters_per_torque = [next(g.size for g in self._groups if i in g.outputs) for i in range(dof)]
        self.n_parameters = max(self.n_parameters_per_torque)
        check_weight_memory(what, self.n_parameters_total, dtype, max_memory, alternatives)
        self.register_buffer("alpha", a.to(dtype=dtype, device=device))
        for g, group in enumerate(self._groups):
            w = torch.zeros(group.size, len(group.outputs), dtype=dtype, device=device)
            self.register_parameter(f"weights_{g}", nn.Parameter(w, requires_grad=False))
        self.register_buffer("fitted", torch.tensor(False, device=device))
        # The blocks not held by a kernel term are held by the weights.
        self.kernel_terms: list[list[KernelTerm]] = [[] for _ in self._groups]
        self.fit_info_: DynamicsFitInfo | None = None

    def extra_repr(self) -> str:
        return (
            f"dof={self.dof}, structure={self.structure!r}, friction={self.friction}, n_parameters={self.n_parameters}"
        )

    # ------------------------------------------------------------------ state
    @property
    def _like(self) -> torch.Tensor:
        return self.alpha

    def _weights(self, g: int) -> torch.Tensor:
        return getattr(self, f"weights_{g}")

    def _weight_tensors(self) -> list[torch.Tensor]:
        return [self._weights(g) for g in range(len(self._groups))]

    @property
    def n_parameters_total(self) -> int:
        """All weights of the model (every torque)."""
        return sum(g.size * len(g.outputs) for g in self._groups)

    def get_extra_state(self) -> dict[str, Any]:
        return {"kernel_terms": [[t.state() for t in terms] for terms in self.kernel_terms]}

    def set_extra_state(self, state: Any) -> None:
        groups = state["kernel_terms"] if "kernel_terms" in state else state["dual"]  # "dual": older checkpoints
        if len(groups) != len(self._groups):
            raise ValueError(
                f"the checkpoint's kernel terms are for {len(groups)} groups of torques, "
                f"this DBM has {len(self._groups)}: a DBM of another dof, structure or friction"
            )
        self.kernel_terms = [[KernelTerm.from_state(t, self.alpha.device) for t in terms] for terms in groups]
        for g, terms in enumerate(self.kernel_terms):
            for t in terms:
                if (
                    t.q.shape[1:] != (self.dof,)
                    or t.coef.shape != (t.q.shape[0], len(self._groups[g].outputs))
                    or not set(t.blocks) <= set(range(len(self._groups[g].blocks)))
                ):
                    raise ValueError("the checkpoint's kernel terms do not fit this DBM's layout")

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
        method: str = "auto",
        ridge: float = 0.0,
        e_max: float | None = None,
        max_memory: float = MEMORY_BUDGET,
    ) -> DBM:
        """Batch learning of all terms from samples of the inverse dynamics.

        Args:
            q, qd, qdd: ``(..., dof)`` joint positions, velocities, accelerations.
            tau: ``(..., dof)`` measured torques.
            method: ``"lstsq"`` streams a QR factor of the design (with fewer samples than
                parameters or a rank-deficient design, the minimum-norm solution and a warning);
                ``"kernel"`` gives the same solution through the samples' ``n x n`` Gram matrix (for
                large dof); ``"pls"`` is PLS-1 per torque, stopping at RMS residual ``e_max``;
                ``"auto"`` takes the smaller of the two matrices (:func:`choose_fit_method`).
            ridge: adds ``ridge * ||w||^2`` to the *mean* squared error of each torque, ``w`` the
                trigonometric coefficients (not with ``"pls"``, which regularises by stopping early).
            e_max: ``"pls"`` only: the RMS residual at which PLS-1 stops (default 0: all
                components, = lstsq).
            max_memory: bound on the bytes of the fit's float64 matrices.

        Returns:
            ``self``; ``fit_info_`` holds the solves' details.
        """
        opts = fit_options(method=method, ridge=ridge, e_max=e_max, max_memory=max_memory)
        parts, n = self._fit_kinds(KINDS, q, qd, qdd, tau, **opts)
        self.fit_info_ = DynamicsFitInfo.of(parts, n)
        return self

    @atomic
    @torch.no_grad()
    def fit_staged(
        self,
        static: Sequence[ArrayLike] | None = None,
        no_acceleration: Sequence[ArrayLike] | None = None,
        dynamic: Sequence[ArrayLike] | None = None,
        *,
        method: str = "auto",
        ridge: float = 0.0,
        max_memory: float = MEMORY_BUDGET,
    ) -> DBM:
        """The thesis's staged learning: gravity, then Coriolis, then inertia (ch. 3.2.2).

        Args:
            static: ``(q, tau)`` at rest (``qd = qdd = 0``): fits the gravity terms.
            no_acceleration: ``(q, qd, tau)`` with ``qdd = 0``: fits the Coriolis (and friction)
                terms to ``tau - g(q)``.
            dynamic: ``(q, qd, qdd, tau)``: fits the inertia terms to ``tau - g - C qd``.
                Each stage is optional and uses the terms learned before it.
            method, ridge, max_memory: as in :meth:`fit`, for every stage.

        Returns:
            ``self``; ``fit_info_`` has the parts of every stage, ``n_samples`` their sum.
        """
        opts = fit_options(method=method, ridge=ridge, e_max=None, max_memory=max_memory)
        stages: list[tuple[tuple[str, ...], Sequence[ArrayLike]]] = []
        if static is not None:
            q, tau = static
            zero = torch.zeros_like(torch.as_tensor(q))
            stages.append((("gravity",), (q, zero, zero, tau)))
        if no_acceleration is not None:
            q, qd, tau = no_acceleration
            stages.append((("coriolis", "viscous", "coulomb"), (q, qd, torch.zeros_like(torch.as_tensor(q)), tau)))
        if dynamic is not None:
            stages.append((("inertia",), dynamic))
        parts: list[FitPart] = []
        total = 0
        for kinds, samples in stages:
            new, n = self._fit_kinds(kinds, *samples, **opts)
            parts, total = parts + new, total + n
        if parts:
            self.fit_info_ = DynamicsFitInfo.of(parts, total)
        return self

    def _fit_kinds(
        self,
        kinds: Sequence[str],
        q: ArrayLike,
        qd: ArrayLike,
        qdd: ArrayLike,
        tau: ArrayLike,
        *,
        method: str,
        ridge: float,
        e_max: float | None,
        max_memory: float,
    ) -> tuple[list[FitPart], int]:
        """Fit the blocks of ``kinds`` of every group to ``tau`` minus the other terms; the parts and ``n``."""
        q, qd, qdd, tau = self._samples(q, qd, qdd, tau)
        n = q.shape[0]
        others = tuple(k for k in KINDS if k not in kinds)
        target = tau - self._evaluate(others, q, qd, qdd) if others and bool(self.fitted) else tau
        if not bool(self.fitted):
            self.kernel_terms = [[] for _ in self._groups]
            for w in self._weight_tensors():
                w.zero_()
        x = [t.double() for t in (q, qd, qdd)]
        parts: list[FitPart] = []
        for g, group in enumerate(self._groups):
            blocks = group.select(kinds)
            cols = group.columns(blocks, q.device)
            chosen = choose_fit_method(method, n, len(cols), max_memory)
            y = target[:, group.outputs].double()
            weights = self._weights(g)
            # the new fit replaces these blocks wherever they were held
            terms = [
                KernelTerm(tuple(b for b in t.blocks if b not in blocks), t.q, t.qd, t.qdd, t.coef)
                for t in self.kernel_terms[g]
            ]
            self.kernel_terms[g] = [t for t in terms if t.blocks]
            solve: SolveInfo | PLSInfo
            if chosen == "kernel":
                coef, solve = reg.fit_kernel(group, blocks, x, y, ridge, self.coulomb_width)
                weights[cols] = 0
                self.kernel_terms[g].append(KernelTerm(tuple(blocks), x[0].clone(), x[1].clone(), x[2].clone(), coef))
            else:
                w, solve = reg.fit_dense(group, blocks, x, y, ridge, chosen, e_max, self.coulomb_width)
                weights[cols] = w.to(weights)
            parts.append(FitPart(tuple(group.outputs), tuple(kinds), chosen, solve, solve_status(solve)))
        self.fitted.fill_(True)
        return parts, n

    @atomic
    @torch.no_grad()
    def partial_fit(self, q: ArrayLike, qd: ArrayLike, qdd: ArrayLike, tau: ArrayLike, *, lr: float = 0.5) -> DBM:
        """Delta rule / NLMS (thesis eq. 4.9), one sample after the other.

        The step is taken in the Bézier coordinates (the thesis's metric): for the Bézier regressor
        ``phi``, ``c <- c + lr * phi * r / (phi^T phi)`` with residual ``r``; ``lr = 1`` reproduces
        the sample exactly after the update. Kernel-held terms are materialised first.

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
        self.materialize()  # afterwards the weights hold every block
        for g, group in enumerate(self._groups):
            weights = self._weights(g)
            w = weights.detach().clone()
            for s in row_slices(q.shape[0], 3 * group.size):
                rows, direction, norm = reg.nlms_rows(group, q[s], qd[s], qdd[s], self.alpha, self.coulomb_width)
                target = tau[s, group.outputs]
                for t in range(rows.shape[0]):
                    if float(norm[t]) <= 0:
                        continue  # an all-zero regressor carries no information
                    r = target[t] - rows[t] @ w
                    w.addr_(direction[t], r, alpha=lr / float(norm[t]))
            weights.copy_(w)
        self.fitted.fill_(True)
        parts = [FitPart(tuple(g.outputs), KINDS, "nlms", None, FitStatus.INCREMENTAL) for g in self._groups]
        self.fit_info_ = DynamicsFitInfo.of(parts, q.shape[0])
        return self

    # ------------------------------------------------------------- prediction
    def _evaluate(self, kinds: Sequence[str], q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor) -> torch.Tensor:
        """Sum of the selected kinds of terms, ``(n, dof)``, in the inputs' dtype.

        Blocks held as weights go through their regressor rows; blocks held by a kernel term
        through the kernel against that term's samples.
        """
        n = q.shape[0]
        out = q.new_zeros(n, self.dof)
        for g, group in enumerate(self._groups):
            selected = set(group.select(kinds))
            held = {b for t in self.kernel_terms[g] for b in t.blocks}
            blocks = sorted(selected - held)
            part = q.new_zeros(n, len(group.outputs))
            if blocks:
                # block sizes from the offsets, in a list: torch.compile traces no generator into max()
                weights, width = self._weights(g), 4 * max([group.offsets[b + 1] - group.offsets[b] for b in blocks])
                fn = functools.partial(reg.apply_weights, group, blocks, weights, coulomb_width=self.coulomb_width)
                part = part + map_rows(fn, q, qd, qdd, per_row=width, empty=part)
            for i, term in enumerate(self.kernel_terms[g]):
                used = sorted(selected & set(term.blocks))
                if used:
                    term = self.kernel_terms[g][i] = term.on(q.device)
                    part = part + self._kernel_apply(group, used, term, (q, qd, qdd)).to(part)
            out[:, group.outputs] = part
        return out

    def _kernel_apply(
        self, group: reg.Group, blocks: Sequence[int], term: KernelTerm, x: Sequence[torch.Tensor]
    ) -> torch.Tensor:
        """``K(x, X_term) coef_term`` over ``blocks``, float64 ``(n, torques of the group)``."""
        train = (term.q, term.qd, term.qdd)
        x = [t.double() for t in x]
        return map_rows(
            lambda *xa: reg.gram(group, blocks, xa, train, self.coulomb_width) @ term.coef,
            *x,
            per_row=term.q.shape[0] * (self.dof + 2),
            empty=term.coef[:0],
        )

    @torch.no_grad()
    def materialize(self) -> DBM:
        """Turn the terms held by kernel fits into explicit weights (``w = Phi^T alpha``); returns self.

        :meth:`partial_fit` does this first. Costly at large dof (``P`` x samples work), which is
        why kernel fits keep their samples and coefficients instead.
        """
        for g, group in enumerate(self._groups):
            weights = self._weights(g)
            for term in self.kernel_terms[g]:
                term = term.on(weights.device)
                cols = group.columns(term.blocks, weights.device)
                w = torch.zeros(len(cols), weights.shape[1], dtype=torch.float64, device=weights.device)
                for s in row_slices(term.q.shape[0], len(cols)):
                    rows = reg.regressor_rows(
                        group, term.blocks, term.q[s], term.qd[s], term.qdd[s], self.coulomb_width
                    )
                    w += rows.T @ term.coef[s]
                weights[cols] = w.to(weights)
            self.kernel_terms[g] = []
        return self

    @torch.no_grad()
    def control_points(self) -> list[torch.Tensor]:
        """The weights in the Bézier coordinates of the thesis: one ``(P_group, torques of the group)``
        tensor per group of torques sharing a basis (one group for ``"full"``), rows in block order.

        For each block, ``c = kron_l A_l^{-T} w`` with ``A_l`` the per-joint map from the trigonometric
        functions to the normalised Bézier functions of its order (degree 2 or 4), so that the Bézier
        regressor times ``c`` equals the prediction. Kernel-fitted terms are materialised first.
        """
        self.materialize()
        return [
            reg.trig_to_bezier(group, self._weights(g).detach().double(), self.alpha).to(self.alpha.dtype)
            for g, group in enumerate(self._groups)
        ]
