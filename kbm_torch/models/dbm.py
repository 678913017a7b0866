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

import math

import torch
from torch import nn

from .._locks import atomic
from ..basis import check_alpha
from ..basis.harmonic import ORDER_WIDTH, harmonic_features, kron_rows, order_matrices
from ..solvers import NormalEquations, SolveInfo, StreamingQR, default_rtol, pinv_eigh_apply, pls1, warn_underdetermined
from .dbm_structure import STRUCTURES, Block, layout
from .._validation import check_model_dtype, check_option, check_target_scale
from ._dynamics_checks import check_coulomb_width, check_dof, check_lr, check_ridge, joint_states
from .kbm import NotFittedError

FIT_METHODS = ("auto", "lstsq", "kernel", "pls")
KINDS = ("gravity", "inertia", "coriolis", "viscous", "coulomb")
# Bound on the elements of one materialised chunk of regressor rows or kernel rows.
CHUNK_ELEMENTS = 2**23
# Default bound on the memory of a fit's big float64 matrices (QR factor and work space, or kernel).
MEMORY_BUDGET = 8 * 2**30
# Work space in units of one float64 P x P (or n x n) matrix: the QR update holds the old factor, the
# stacked chunk (~P rows), Q and the new factor; PLS the Gram and two P x k bases; the kernel fit the
# kernel, its symmetrised copy and the Cholesky factor.
QR_WORK, PLS_WORK, KERNEL_WORK = 6, 3, 4


def check_weight_memory(model: str, n_weights: int, dtype: torch.dtype, max_memory: int, alternatives: str,
                        *, at_least: bool = False) -> None:
    """Refuse a model whose weights alone exceed ``max_memory`` bytes, before allocating them.

    Args:
        model: how the model was asked for, e.g. ``"DBM(12, structure='full')"``.
        n_weights: number of weight elements (a Python int: no overflow).
        dtype: of the weights.
        max_memory: bytes allowed (the fits' ``max_memory`` idea, default :data:`MEMORY_BUDGET`).
        alternatives: what to use instead, for the message.
        at_least: ``n_weights`` is a lower bound (the exact count was too costly to compute).

    Raises:
        MemoryError: with the size needed, the bound, and the alternatives.
    """
    if not (isinstance(max_memory, (int, float)) and not isinstance(max_memory, bool) and max_memory > 0):
        raise ValueError(f"max_memory must be a positive number of bytes, got {max_memory!r}")
    needed = n_weights * dtype.itemsize
    if needed > max_memory:
        bound = "at least " if at_least else ""
        raise MemoryError(
            f"{model} needs {bound}~{needed / 2**30:.3g} GiB for its weights alone ({bound}{n_weights:.3g} parameters in "
            f"{dtype}), before any fit: more than max_memory = {max_memory / 2**30:.3g} GiB; {alternatives}, "
            "or pass a larger max_memory= if the machine has the memory"
        )


class _Group:
    """Torques that share one block layout (all of them for ``"full"``), and their columns."""

    def __init__(self, blocks: tuple[Block, ...], outputs: list[int]):
        self.blocks = blocks
        self.outputs = outputs
        sizes = [b.size for b in blocks]
        self.offsets = [0]
        for s in sizes:
            self.offsets.append(self.offsets[-1] + s)
        self.size = self.offsets[-1]

    def select(self, kinds) -> list[int]:
        return [i for i, b in enumerate(self.blocks) if b.kind in kinds]

    def columns(self, blocks: list[int], device) -> torch.Tensor:
        idx = [torch.arange(self.offsets[i], self.offsets[i + 1]) for i in blocks]
        return torch.cat(idx).to(device) if idx else torch.zeros(0, dtype=torch.long, device=device)


class DBM(nn.Module):
    """Dynamic Bézier Map for ``dof`` revolute joints.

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
        fit_info_: after :meth:`fit`, one :class:`~kbm_torch.solvers.SolveInfo` per group of torques
            sharing a basis (``PLSInfo`` for ``"pls"``).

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

    def __init__(self, dof: int, *, alpha=math.pi / 4, structure: str = "full", friction: bool = False,
                 coulomb_width: float = 1e-2, dtype=None, device=None, max_memory: int = MEMORY_BUDGET):
        super().__init__()
        check_dof(dof)
        if structure not in STRUCTURES:
            raise ValueError(f"structure must be one of {STRUCTURES}, got {structure!r}")
        dtype = check_model_dtype(dtype)
        what = f"DBM({dof}, structure={structure!r})"
        alternatives = ("use LagrangianDBM (one parameter set for all torques)"
                        + (", structure='serial'" if structure == "full" else "")
                        + " or fewer joints per model")
        # Every torque has at least the gravity block, 3**dof functions: refuse hopeless sizes before
        # building the layout (which itself grows as dof**3).
        check_weight_memory(what, dof * 3**dof, dtype, max_memory, alternatives, at_least=True)
        a = torch.as_tensor(alpha, dtype=torch.float64)
        if a.ndim == 0:
            a = a.expand(dof).clone()
        if a.shape != (dof,):
            raise ValueError(f"alpha must be a scalar or have shape ({dof},), got {tuple(a.shape)}")
        check_alpha(a)
        coulomb_width = check_coulomb_width(coulomb_width)
        self.dof = dof
        self.structure = structure
        self.friction = bool(friction)
        self.coulomb_width = float(coulomb_width)
        per_torque = layout(dof, structure, friction=self.friction)
        groups: dict[tuple[Block, ...], list[int]] = {}
        for i, blocks in enumerate(per_torque):
            groups.setdefault(blocks, []).append(i)
        self._groups = [_Group(blocks, outs) for blocks, outs in groups.items()]
        self._group_of = {i: (g, g_.outputs.index(i)) for g, g_ in enumerate(self._groups) for i in g_.outputs}
        self.n_parameters_per_torque = [self._groups[self._group_of[i][0]].size for i in range(dof)]
        self.n_parameters = max(self.n_parameters_per_torque)
        check_weight_memory(what, self.n_parameters_total, dtype, max_memory, alternatives)
        self.register_buffer("alpha", a.to(dtype=dtype, device=device))
        for g, group in enumerate(self._groups):
            w = torch.zeros(group.size, len(group.outputs), dtype=dtype, device=device)
            self.register_parameter(f"weights_{g}", nn.Parameter(w, requires_grad=False))
        self.register_buffer("fitted", torch.tensor(False, device=device))
        # Which blocks the weights hold (primal), and the kernel fits holding the others (dual):
        # per group, dicts with "blocks", the fit's samples "q", "qd", "qdd" and "alpha" (float64).
        self._primal = [set(range(len(g.blocks))) for g in self._groups]
        self._dual = [[] for _ in self._groups]
        self.fit_info_ = None

    def extra_repr(self) -> str:
        return (f"dof={self.dof}, structure={self.structure!r}, friction={self.friction}, "
                f"n_parameters={self.n_parameters}")

    # ------------------------------------------------------------------ state
    def _weights(self, g: int) -> torch.Tensor:
        return getattr(self, f"weights_{g}")

    @property
    def n_parameters_total(self) -> int:
        """All weights of the model (every torque)."""
        return sum(g.size * len(g.outputs) for g in self._groups)

    @atomic
    def trainable(self, mode: bool = True) -> "DBM":
        """Let gradient-based optimisers update the weights (``mode=True``) or freeze them."""
        for g in range(len(self._groups)):
            self._weights(g).requires_grad_(mode)
        return self

    # ------------------------------------------------------------- validation
    def _inputs(self, *arrays, names) -> list[torch.Tensor]:
        return joint_states(arrays, names, like=self.alpha, dof=self.dof)

    def _require_fitted(self) -> None:
        if not bool(self.fitted):
            raise NotFittedError("this DBM has not been fitted: call fit() or partial_fit() first")

    # ------------------------------------------------------------- regressors
    def _joint_factors(self, q: torch.Tensor, *, metric: bool = False) -> list[torch.Tensor]:
        """Per-joint functions by order, each ``(n, dof, width)``.

        ``metric=False``: trigonometric features (the coordinates of the weights).
        ``metric=True``: the Bézier values ``b = A f`` and ``A^T b`` (for the delta rule), as pairs.
        """
        f = harmonic_features(q)  # (n, dof, 5)
        trig = [f[..., : ORDER_WIDTH[o]] for o in range(3)]
        if not metric:
            return trig
        mats = [m.to(q) for m in order_matrices(self.alpha.to(torch.float64))]
        bez = [torch.einsum("jkl,njl->njk", m, t) for m, t in zip(mats, trig)]
        back = [torch.einsum("jlk,njl->njk", m, b) for m, b in zip(mats, bez)]
        return list(zip(bez, back))

    def _scalars(self, block: Block, qd: torch.Tensor, qdd: torch.Tensor) -> torch.Tensor:
        if block.kind == "gravity":
            return torch.ones_like(qd[:, 0])
        if block.kind == "inertia":
            return qdd[:, block.joints[0]]
        if block.kind == "viscous":
            return qd[:, block.joints[0]]
        if block.kind == "coulomb":
            return torch.tanh(qd[:, block.joints[0]] / self.coulomb_width)
        j, k = block.joints
        return qd[:, j] * qd[:, k]

    @staticmethod
    def _tensor_basis(orders, factors, cache: dict) -> torch.Tensor | None:
        """Per-joint tensor product of one order tuple, ``(n, size)`` (None: the constant), cached per call."""
        if orders not in cache:
            parts = [factors[o][:, l] for l, o in enumerate(orders) if o > 0]
            cache[orders] = kron_rows(parts) if parts else None
        return cache[orders]

    def _rows(self, g: int, blocks: list[int], q, qd, qdd) -> torch.Tensor:
        """Regressor rows of group ``g`` restricted to ``blocks``: ``(n, sum of block sizes)``."""
        group = self._groups[g]
        factors, cache = self._joint_factors(q), {}
        rows = []
        for b in blocks:
            block = group.blocks[b]
            basis = self._tensor_basis(block.orders, factors, cache)
            s = self._scalars(block, qd, qdd)[:, None]
            rows.append(s if basis is None else basis * s)
        return torch.cat(rows, dim=1)

    def _primal_apply(self, g: int, blocks: list[int], q, qd, qdd) -> torch.Tensor:
        """``rows @ weights`` without materialising the rows: blocks that share a basis share one
        product with their stacked weights, ``(n, outputs of g)``."""
        group = self._groups[g]
        weights = self._weights(g)
        factors, cache = self._joint_factors(q), {}
        by_orders: dict[tuple[int, ...], list[int]] = {}
        for b in blocks:
            by_orders.setdefault(group.blocks[b].orders, []).append(b)
        out = q.new_zeros(q.shape[0], len(group.outputs))
        for orders, members in by_orders.items():
            basis = self._tensor_basis(orders, factors, cache)
            w = torch.stack([weights[group.offsets[b]:group.offsets[b + 1]] for b in members], dim=1)  # (size, k, out)
            values = w.sum(0, keepdim=True).expand(q.shape[0], -1, -1) if basis is None else \
                (basis @ w.reshape(w.shape[0], -1)).reshape(q.shape[0], len(members), -1)
            scalars = torch.stack([self._scalars(group.blocks[b], qd, qdd) for b in members], dim=1)
            out = out + (values * scalars[..., None]).sum(1)
        return out

    def _chunk(self, width: int) -> int:
        return max(1, CHUNK_ELEMENTS // max(width, 1))

    def _evaluate(self, kinds, q, qd, qdd) -> torch.Tensor:
        """Sum of the selected kinds of terms, ``(n, dof)``, in the inputs' dtype.

        Blocks held as weights (primal) go through their regressor rows; blocks held by a kernel
        fit (dual) through the kernel against that fit's samples.
        """
        n = q.shape[0]
        out = q.new_zeros(n, self.dof)
        for g, group in enumerate(self._groups):
            selected = set(group.select(kinds))
            blocks = sorted(selected & self._primal[g])
            part = q.new_zeros(n, len(group.outputs))
            if blocks:
                step = self._chunk(max(self._groups[g].blocks[b].size for b in blocks) * 4)
                part = part + torch.cat([self._primal_apply(g, blocks, q[s:s + step], qd[s:s + step], qdd[s:s + step])
                                         for s in range(0, n, step)], dim=0)
            for term in self._dual[g]:
                used = sorted(selected & set(term["blocks"]))
                if used:
                    part = part + self._dual_apply(g, used, term, (q, qd, qdd)).to(part)
            out[:, group.outputs] = part
        return out

    def _kernel_chunks(self, g, blocks, xa, xb):
        """:meth:`_kernel` of ``xa`` against ``xb`` in bounded row chunks: yields ``(start, (rows, nb))``."""
        step = self._chunk(xb[0].shape[0] * (self.dof + 2))
        for s in range(0, xa[0].shape[0], step):
            yield s, self._kernel(g, blocks, tuple(t[s:s + step] for t in xa), xb)

    def _dual_apply(self, g, blocks, term, x) -> torch.Tensor:
        """``K(x, X_term) alpha_term`` over ``blocks``, float64."""
        train = (term["q"], term["qd"], term["qdd"])
        chunks = self._kernel_chunks(g, blocks, tuple(t.double() for t in x), train)
        return torch.cat([k @ term["alpha"] for _, k in chunks], dim=0)

    @torch.no_grad()
    def materialize(self) -> "DBM":
        """Turn the terms held by kernel fits into explicit weights (``w = Phi^T alpha``); returns self.

        :meth:`partial_fit` does this first. Costly at large dof (``P`` x samples work), which is
        why kernel fits keep their samples and coefficients instead.
        """
        for g in range(len(self._groups)):
            weights = self._weights(g)
            for term in self._dual[g]:
                blocks = list(term["blocks"])
                cols = self._groups[g].columns(blocks, weights.device)
                x = (term["q"], term["qd"], term["qdd"])
                step = self._chunk(len(cols))
                w = torch.zeros(len(cols), weights.shape[1], dtype=torch.float64, device=weights.device)
                for s in range(0, x[0].shape[0], step):
                    w += self._rows(g, blocks, *(t[s:s + step] for t in x)).T @ term["alpha"][s:s + step]
                weights[cols] = w.to(weights)
                self._primal[g] |= set(blocks)
            self._dual[g] = []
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
        mats = [m.to(torch.float64) for m in order_matrices(self.alpha.to(torch.float64))]
        out = []
        for g, group in enumerate(self._groups):
            w = self._weights(g).detach().to(torch.float64)
            parts = []
            for b, block in enumerate(group.blocks):
                c = w[group.offsets[b]:group.offsets[b + 1]]
                active = [l for l, o in enumerate(block.orders) if o > 0]
                if active:
                    widths = [ORDER_WIDTH[block.orders[l]] for l in active]
                    t = c.reshape(*reversed(widths), -1)  # most significant joint first
                    for axis, l in enumerate(reversed(active)):
                        inv_t = torch.linalg.inv(mats[block.orders[l]][l]).T
                        t = torch.movedim(torch.tensordot(inv_t, t, dims=([1], [axis])), 0, axis)
                    c = t.reshape(block.size, -1)
                parts.append(c)
            out.append(torch.cat(parts).to(self.alpha.dtype))
        return out

    # ------------------------------------------------------ kernel-fit state
    def get_extra_state(self):
        return {"primal": [sorted(p) for p in self._primal],
                "dual": [[dict(t, blocks=list(t["blocks"])) for t in d] for d in self._dual]}

    def set_extra_state(self, state) -> None:
        device = self.alpha.device
        self._primal = [set(p) for p in state["primal"]]
        self._dual = [[{k: (v.to(device=device, dtype=torch.float64) if isinstance(v, torch.Tensor) else tuple(v))
                        for k, v in t.items()} for t in d] for d in state["dual"]]

    def _apply(self, fn, recurse=True):
        super()._apply(fn, recurse)
        device = self.alpha.device
        self._dual = [[{k: (v.to(device) if isinstance(v, torch.Tensor) else v) for k, v in t.items()} for t in d]
                      for d in self._dual]
        return self

    # ------------------------------------------------------------- prediction
    def forward(self, q, qd, qdd) -> torch.Tensor:
        """Predicted joint torques (differentiable in the inputs and, when trainable, the weights).

        Args:
            q, qd, qdd: ``(..., dof)`` joint positions (rad), velocities and accelerations.

        Returns:
            ``(..., dof)`` torques in the units of the training targets.
        """
        q, qd, qdd = self._inputs(q, qd, qdd, names=("q", "qd", "qdd"))
        batch = q.shape[:-1]
        flat = [x.reshape(-1, self.dof) for x in (q, qd, qdd)]
        return self._evaluate(KINDS, *flat).reshape(*batch, self.dof)

    @atomic
    @torch.no_grad()
    def predict(self, q, qd, qdd) -> torch.Tensor:
        """:meth:`forward` without autograd, after a fit."""
        self._require_fitted()
        return self.forward(q, qd, qdd)

    @torch.no_grad()
    def gravity(self, q) -> torch.Tensor:
        """The learned gravity torques ``g(q)``: ``(..., dof) -> (..., dof)``."""
        self._require_fitted()
        (q,) = self._inputs(q, names=("q",))
        zero = q.new_zeros(q.reshape(-1, self.dof).shape)
        return self._evaluate(("gravity",), q.reshape(-1, self.dof), zero, zero).reshape(q.shape)

    @torch.no_grad()
    def coriolis(self, q, qd) -> torch.Tensor:
        """The learned Coriolis and centripetal torques ``C(q, qd) qd``: ``(..., dof)`` each."""
        self._require_fitted()
        q, qd = self._inputs(q, qd, names=("q", "qd"))
        flat_q, flat_qd = q.reshape(-1, self.dof), qd.reshape(-1, self.dof)
        return self._evaluate(("coriolis",), flat_q, flat_qd, torch.zeros_like(flat_q)).reshape(q.shape)

    @torch.no_grad()
    def friction_torque(self, qd) -> torch.Tensor:
        """The learned friction torques (zero without ``friction=True``): ``(..., dof)``."""
        self._require_fitted()
        (qd,) = self._inputs(qd, names=("qd",))
        flat = qd.reshape(-1, self.dof)
        zero = torch.zeros_like(flat)
        return self._evaluate(("viscous", "coulomb"), zero, flat, zero).reshape(qd.shape)

    @torch.no_grad()
    def inertia(self, q) -> torch.Tensor:
        """The learned joint-space inertia matrix: ``(..., dof) -> (..., dof, dof)``.

        Entry ``[i, j]`` is the coefficient of ``qdd_j`` in torque ``i``. It is learned per torque,
        so it is symmetric only as far as the data make it so.
        """
        self._require_fitted()
        (q,) = self._inputs(q, names=("q",))
        flat = q.reshape(-1, self.dof)
        zero = torch.zeros_like(flat)
        cols = []
        for j in range(self.dof):
            unit = torch.zeros_like(flat)
            unit[:, j] = 1
            cols.append(self._evaluate(("inertia",), flat, zero, unit))
        return torch.stack(cols, dim=-1).reshape(*q.shape, self.dof)

    # ------------------------------------------------------------------- fits
    @atomic
    @torch.no_grad()
    def fit(self, q, qd, qdd, tau, *, method: str = "auto", ridge: float = 0.0, e_max: float | None = None,
            max_memory: int = MEMORY_BUDGET) -> "DBM":
        """Batch learning of all terms from samples of the inverse dynamics.

        ``ridge`` adds ``ridge * ||w||^2`` to the *mean* squared error of each torque, ``w`` the
        trigonometric coefficients. ``"lstsq"`` streams the normal equations (Cholesky; with fewer
        samples than parameters or a rank-deficient design, the minimum-norm solution and a
        warning). ``"kernel"`` gives the same solution through the samples' ``n x n`` Gram matrix
        (for large dof). ``"pls"`` is PLS-1 per torque, stopping at RMS residual ``e_max``
        (0: all components, = lstsq). ``"auto"`` takes the smaller of the two matrices, within
        ``max_memory`` bytes.

        Args:
            q, qd, qdd: ``(..., dof)`` joint positions, velocities, accelerations.
            tau: ``(..., dof)`` measured torques.

        Returns:
            ``self``.
        """
        return self._fit_kinds(KINDS, q, qd, qdd, tau, method=method, ridge=ridge, e_max=e_max,
                               max_memory=max_memory)

    @torch.no_grad()
    def fit_staged(self, static=None, no_acceleration=None, dynamic=None, *, method: str = "auto",
                   ridge: float = 0.0, max_memory: int = MEMORY_BUDGET) -> "DBM":
        """The thesis's staged learning: gravity, then Coriolis, then inertia (ch. 3.2.2).

        Args:
            static: ``(q, tau)`` at rest (``qd = qdd = 0``): fits the gravity terms.
            no_acceleration: ``(q, qd, tau)`` with ``qdd = 0``: fits the Coriolis (and friction)
                terms to ``tau - g(q)``.
            dynamic: ``(q, qd, qdd, tau)``: fits the inertia terms to ``tau - g - C qd``.
            Each stage is optional and uses the terms learned before it.

        Returns:
            ``self``.
        """
        kw = dict(method=method, ridge=ridge, e_max=None, max_memory=max_memory)
        if static is not None:
            q, tau = static
            zero = torch.zeros_like(torch.as_tensor(q))
            self._fit_kinds(("gravity",), q, zero, zero, tau, **kw)
        if no_acceleration is not None:
            q, qd, tau = no_acceleration
            self._fit_kinds(("coriolis", "viscous", "coulomb"), q, qd, torch.zeros_like(torch.as_tensor(q)), tau, **kw)
        if dynamic is not None:
            self._fit_kinds(("inertia",), *dynamic, **kw)
        return self

    def _fit_kinds(self, kinds, q, qd, qdd, tau, *, method, ridge, e_max, max_memory) -> "DBM":
        if method not in FIT_METHODS:
            raise ValueError(f"method must be one of {FIT_METHODS}, got {method!r}")
        check_ridge(ridge)
        if method == "pls":
            e_max = 0.0 if e_max is None else check_option(e_max, "e_max", low=0.0, what="RMS residual at which PLS-1 stops")
        elif e_max is not None:
            raise ValueError("e_max applies to method='pls' only")
        q, qd, qdd, tau = self._inputs(q, qd, qdd, tau, names=("q", "qd", "qdd", "tau"))
        check_target_scale(tau, "tau")
        q, qd, qdd, tau = (x.reshape(-1, self.dof) for x in (q, qd, qdd, tau))
        n = q.shape[0]
        if n == 0:
            raise ValueError("no samples given: q has zero rows")
        others = tuple(k for k in KINDS if k not in kinds)
        if others and bool(self.fitted):
            target = tau - self._evaluate(others, q, qd, qdd)
        else:
            target = tau
        infos = []
        for g, group in enumerate(self._groups):
            blocks = group.select(kinds)
            cols = group.columns(blocks, q.device)
            p = len(cols)
            chosen = self._choose(method, n, p, max_memory)
            y = target[:, group.outputs].double()
            weights = self._weights(g)
            if not bool(self.fitted):
                weights.zero_()
                self._primal[g], self._dual[g] = set(range(len(group.blocks))), []
            for term in self._dual[g]:  # the new fit replaces these blocks wherever they were held
                term["blocks"] = tuple(b for b in term["blocks"] if b not in blocks)
            self._dual[g] = [t for t in self._dual[g] if t["blocks"]]
            if chosen == "kernel":
                alpha, info = self._solve_kernel(g, blocks, p, q, qd, qdd, y, ridge)
                weights[cols] = 0
                self._primal[g] -= set(blocks)
                x = [t.detach().double().clone() for t in (q, qd, qdd)]
                self._dual[g].append({"blocks": tuple(blocks), "q": x[0], "qd": x[1], "qdd": x[2], "alpha": alpha})
            else:
                w, info = self._solve_dense(g, blocks, p, q, qd, qdd, y, ridge, chosen, e_max)
                weights[cols] = w.to(weights)
                self._primal[g] |= set(blocks)
            infos.append(info)
        self.fitted.fill_(True)
        self.fit_info_ = infos
        return self

    @staticmethod
    def _choose(method: str, n: int, p: int, max_memory: int) -> str:
        dense_bytes = (PLS_WORK if method == "pls" else QR_WORK) * 8 * p * p
        kernel_bytes = KERNEL_WORK * 8 * n * n
        if method == "pls" or method == "lstsq":
            if dense_bytes > max_memory:
                raise MemoryError(
                    f"method={method!r} with {p} parameters per torque needs ~{dense_bytes / 2**30:.1f} GiB "
                    f"(> max_memory {max_memory / 2**30:.1f} GiB); use method='kernel' (~{kernel_bytes / 2**30:.1f} GiB "
                    f"for {n} samples), structure='serial', LagrangianDBM, partial_fit, or raise max_memory"
                )
            return method
        if method == "kernel":
            if kernel_bytes > max_memory:
                raise MemoryError(
                    f"method='kernel' with {n} samples needs ~{kernel_bytes / 2**30:.1f} GiB (> max_memory "
                    f"{max_memory / 2**30:.1f} GiB); fit on fewer samples or raise max_memory"
                )
            return method
        if min(dense_bytes, kernel_bytes) > max_memory:
            raise MemoryError(
                f"no fit fits into max_memory = {max_memory / 2**30:.1f} GiB: lstsq with {p} parameters per torque "
                f"needs ~{dense_bytes / 2**30:.1f} GiB and the kernel of {n} samples ~{kernel_bytes / 2**30:.1f} GiB; "
                "subsample, use structure='serial', LagrangianDBM or partial_fit, or raise max_memory"
            )
        if dense_bytes <= max_memory and (dense_bytes <= kernel_bytes or kernel_bytes > max_memory):
            return "lstsq"
        return "kernel"

    def _solve_dense(self, g, blocks, p, q, qd, qdd, y, ridge, method, e_max):
        n = q.shape[0]
        if method == "pls" and ridge:
            raise ValueError("method='pls' regularises by stopping early (e_max); it takes no ridge")
        # PLS-1 works on the normal equations; LLMS on a streamed QR factor (the DBM's designs are too
        # ill-conditioned to square, see kbm_torch.solvers.streaming_qr). Chunks of ~P rows keep QR cheap.
        if method == "pls":
            stats = NormalEquations(p, y.shape[1], dtype=torch.float64, device=q.device)
        else:
            stats = StreamingQR(p, y.shape[1], dtype=torch.float64, device=q.device)
        step = max(self._chunk(p), p)
        for s in range(0, n, step):
            rows = self._rows(g, blocks, q[s:s + step].double(), qd[s:s + step].double(), qdd[s:s + step].double())
            stats.update(rows, y[s:s + step])
        if method == "pls":
            return pls1(stats, e_max=e_max)
        return stats.solve(ridge * n if ridge else None)

    def _kernel(self, g, blocks, xa, xb) -> torch.Tensor:
        """Gram matrix of the group's regressors between two sample sets, ``(na, nb)`` float64."""
        group = self._groups[g]
        qa, qda, qdda = xa
        qb, qdb, qddb = xb
        by_orders: dict[tuple[int, ...], list[Block]] = {}
        for b in blocks:
            by_orders.setdefault(group.blocks[b].orders, []).append(group.blocks[b])
        c1 = torch.cos(qa.T[:, :, None] - qb.T[:, None, :])  # (dof, na, nb), contiguous per joint
        per_order = (None, 1 + c1, 1 + c1 + (2 * c1 * c1 - 1))
        k = qa.new_zeros(qa.shape[0], qb.shape[0])
        for orders, members in by_orders.items():
            sa = torch.stack([self._scalars(b, qda, qdda) for b in members], dim=1)
            sb = torch.stack([self._scalars(b, qdb, qddb) for b in members], dim=1)
            part = sa @ sb.T
            for l, o in enumerate(orders):
                if o > 0:
                    part.mul_(per_order[o][l])
            k += part
        return k

    def _solve_kernel(self, g, blocks, p, q, qd, qdd, y, ridge):
        n = q.shape[0]
        x = tuple(t.double() for t in (q, qd, qdd))
        gram = q.new_zeros(n, n, dtype=torch.float64)
        for s, k in self._kernel_chunks(g, blocks, x, x):
            gram[s:s + k.shape[0]] = k
        gram = (gram + gram.T) / 2
        solved = None
        if ridge:
            gram.diagonal().add_(ridge * n)
            # Round-off can leave a tiny ridge short of positive definiteness (e.g. repeated rows): retry
            # with a jitter of up to 1e-10 of the mean diagonal before the (much slower) eigh fallback.
            scale = float(gram.diagonal().mean())
            for jitter in (0.0, 1e-14, 1e-12, 1e-10):
                if jitter:
                    gram.diagonal().add_(jitter * scale)
                chol, info = torch.linalg.cholesky_ex(gram)
                if int(info) == 0:
                    solved = torch.cholesky_solve(y, chol)
                    break
        if solved is None:
            if n < p and not ridge:
                warn_underdetermined(n, p, stacklevel=4)
            solved, _ = pinv_eigh_apply(gram, y, default_rtol(n, torch.float64))
        fitted = gram @ solved - (ridge * n) * solved  # K alpha, with the ridge taken back out
        rms = (y - fitted).pow(2).mean(0).sqrt()
        return solved, SolveInfo("kernel", min(n, p), n, p, rms)

    # ----------------------------------------------------------- incremental
    @atomic
    @torch.no_grad()
    def partial_fit(self, q, qd, qdd, tau, *, lr: float = 0.5) -> "DBM":
        """Delta rule / NLMS (thesis eq. 4.9), one sample after the other.

        The step is taken in the Bézier coordinates (the thesis's metric): for the Bézier regressor
        ``phi``, ``c <- c + lr * phi * r / (phi^T phi)`` with residual ``r``; ``lr = 1`` reproduces
        the sample exactly after the update.

        Args:
            q, qd, qdd, tau: ``(..., dof)`` samples, processed in order.
            lr: learning rate in (0, 1].

        Returns:
            ``self``.
        """
        check_lr(lr)
        q, qd, qdd, tau = self._inputs(q, qd, qdd, tau, names=("q", "qd", "qdd", "tau"))
        q, qd, qdd, tau = (x.reshape(-1, self.dof) for x in (q, qd, qdd, tau))
        self.materialize()  # afterwards the weights hold every block
        for g, group in enumerate(self._groups):
            weights = self._weights(g)
            w = weights.detach().clone()
            step = self._chunk(3 * group.size)
            for s in range(0, q.shape[0], step):
                rows, direction, norm = self._nlms_rows(g, q[s:s + step], qd[s:s + step], qdd[s:s + step])
                target = tau[s:s + step, group.outputs]
                for t in range(rows.shape[0]):
                    if float(norm[t]) <= 0:
                        continue  # an all-zero regressor carries no information
                    r = target[t] - rows[t] @ w
                    w.addr_(direction[t], r, alpha=lr / float(norm[t]))
            weights.copy_(w)
        self.fitted.fill_(True)
        return self

    def _nlms_rows(self, g, q, qd, qdd):
        """Trig rows, NLMS directions ``K^T phi`` and ``phi^T phi`` for a chunk of samples."""
        group = self._groups[g]
        trig = self._joint_factors(q)
        metric = self._joint_factors(q, metric=True)
        back = [m[1] for m in metric]
        caches = ({}, {})
        rows, dirs = [], []
        norm = q.new_zeros(q.shape[0])
        for block in group.blocks:
            s = self._scalars(block, qd, qdd)[:, None]
            for out, factors, cache in ((rows, trig, caches[0]), (dirs, back, caches[1])):
                basis = self._tensor_basis(block.orders, factors, cache)
                out.append(s if basis is None else basis * s)
            sq = s[:, 0] * s[:, 0]
            for l, o in enumerate(block.orders):
                if o > 0:
                    sq = sq * metric[o][0][:, l].pow(2).sum(-1)
            norm += sq
        return torch.cat(rows, 1), torch.cat(dirs, 1), norm
