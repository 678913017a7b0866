"""PSOM+: a tensor-product Lagrange polynomial over a knot lattice, fitted by curvature-penalised least squares.

No maintained package implements it, so this module follows the descriptions. Our reading:

- **PSOM** (Ritter 1993; thesis ch. 2.3.3 and eq. 3.1 ff.). A lattice of knots
  ``A = A_1 x ... x A_d`` (``k`` knots ``a_{j,0} < ... < a_{j,k-1}`` per joint) carries one output point
  ``p_a`` per knot, and the map is the multivariate Lagrange interpolant through them,
  ``p(theta) = sum_{a in A} p_a prod_j L_{A_j}(a_j, theta_j)`` with
  ``L_{A_j}(a, theta) = prod_{b in A_j, b != a} (theta - b) / (a - b)``. It is a polynomial of degree
  ``k - 1`` per joint, and ``p(a) = p_a`` at every knot.
- **Least squares** (Walter 1996, as the thesis eq. 3.3 uses it): instead of a Kohonen learning rule
  or a robot moved to every knot, the ``k**d`` points are the least-squares solution for random
  samples ``(theta_i, x_i)``, with the joint angles used directly as lattice coordinates (supervised
  regression; thesis ch. 6.3.2 calls it "a rudimentary implementation of this idea").
- **PSOM+** (Klanke and Ritter 2005, "PSOM+: parametrized self-organizing maps for noisy and
  incomplete data"). It adds a smoothness term weighted by ``lambda`` to the squared error: the
  squared second derivatives of the manifold along each lattice direction, summed over the knots.
  In the unsupervised PSOM+ the lattice coordinates of each sample are latent (best-match search),
  which makes the fit nonlinear (the thesis's "nonlinear optimization"); with the joint angles as
  coordinates, as here, both terms are quadratic in the points and the fit is one penalised
  least-squares solve. We could not consult the paper itself; the penalty implemented is the one
  this paragraph describes (no mixed derivatives).

Concretely, with lattice coordinates ``s_j = (theta_j - a_{j,0}) / h_j`` (knot spacing ``h_j``, knots at
``s = 0, 1, ..., k-1``, so every direction is penalised in the same, dimensionless units), the points
``P (k**d, out)`` minimise

    (1/n) sum_i ||p(theta_i) - x_i||^2 + lambda (1/k**d) sum_{a in A} sum_mu ||d^2 p / d s_mu^2 (a)||^2.

The second derivative along ``mu`` at a knot only involves the points on the lattice line through it:
``D_mu = I (x) ... (x) D (x) ... (x) I`` with ``D[i, l] = L_l''(i)`` (for 3 knots every row of ``D`` is
``(1, -2, 1)``, a second difference), so the penalty is ``tr(P^T S P)`` with the PSD matrix
``S = sum_mu I (x) ... (x) D^T D (x) ... (x) I``, and ``P`` solves ``(B^T B + lambda n / k**d S) P = B^T X``.
The statistics ``B^T B``, ``B^T X`` are streamed in bounded chunks (:class:`~kbm_torch.solvers.NormalEquations`);
``lambda`` is chosen on a seeded validation split from a log grid (0 included: plain least-squares
PSOM), scoring each candidate from the statistics of the held-out part without touching the data
again, then the solve is repeated on all samples. The thesis tuned lambda by hand ("has to be
adjusted manually", ch. 6.3.2). Default: 3 knots per joint spread evenly over the training range
(min, middle, max of each joint), the degree and parameter count ``3**d`` of a KBM.

A KBM spans ``{1, cos theta_j, sin theta_j}^(x d)``; this PSOM spans ``{1, theta_j, theta_j^2}^(x d)``.
A revolute arm's forward kinematics lies in the first space, not the second, so a 3-knot PSOM+
cannot be exact for it (thesis ch. 6.3.2, Fig. 6.5), and its quadratic growth outside the lattice
makes extrapolation poor.
"""

from __future__ import annotations

import math

import torch

from ..basis import contract, kron_apply, tensor_product_rows
from ..solvers import NormalEquations
from .base import BaselineRegressor, check_fraction, check_int, validation_split

DEFAULT_LAMBDAS = (0.0,) + tuple(10.0**e for e in range(-8, 3))
CHUNK_ELEMENTS = 2**22  # elements of one materialised chunk of basis rows


# --------------------------------------------------------------------------- pure maths
def lagrange_coefficients(k: int, *, dtype=torch.float64, device=None) -> torch.Tensor:
    """Monomial coefficients of the Lagrange polynomials on the knots ``s = 0, 1, ..., k-1``.

    Args:
        k: number of knots (>= 2).

    Returns:
        ``(k, k)`` ``C`` with ``L_l(s) = sum_p C[p, l] s**p``.
    """
    s = torch.arange(k, dtype=torch.float64)
    vander = s[:, None] ** torch.arange(k, dtype=torch.float64)  # (k knots, k powers)
    return torch.linalg.inv(vander).to(dtype=dtype, device=device)  # L(knot i) = delta_il


def lagrange_basis(s: torch.Tensor, k: int) -> torch.Tensor:
    """Lagrange polynomials on the knots ``0..k-1`` at lattice coordinates ``s``.

    Args:
        s: ``(n, dof)`` lattice coordinates.
        k: knots per joint.

    Returns:
        ``(n, dof, k)``: ``[..., l] = L_l(s)``.
    """
    c = lagrange_coefficients(k, dtype=s.dtype, device=s.device)
    powers = s[..., None] ** torch.arange(k, dtype=s.dtype, device=s.device)  # (n, dof, k)
    return powers @ c


def lagrange_second_derivatives(k: int, *, dtype=torch.float64, device=None) -> torch.Tensor:
    """``D (k, k)`` with ``D[i, l] = L_l''(i)``: second derivatives of the Lagrange polynomials at the knots."""
    c = lagrange_coefficients(k)
    p = torch.arange(k, dtype=torch.float64)
    s = torch.arange(k, dtype=torch.float64)
    # d^2/ds^2 s**p = p (p-1) s**(p-2); the p < 2 terms vanish (clamp avoids 0**negative)
    d2_powers = p * (p - 1) * s[:, None] ** (p - 2).clamp_min(0)  # (k knots, k powers)
    return (d2_powers @ c).to(dtype=dtype, device=device)


def curvature_penalty(dof: int, k: int, *, dtype=torch.float64, device=None) -> torch.Tensor:
    """The PSD matrix ``S`` of the PSOM+ smoothness term (module docstring), ``(k**dof, k**dof)``.

    ``tr(P^T S P) = sum_{a in A} sum_mu ||d^2 p / d s_mu^2 (a)||^2`` for points ``P (k**dof, out)``
    in the tensor-product order of :func:`~kbm_torch.basis.tensor_product_rows` (joint 0 the least
    significant digit).
    """
    d = lagrange_second_derivatives(k)
    dtd = d.T @ d
    eye = torch.eye(k, dtype=torch.float64)
    identity = torch.eye(k**dof, dtype=torch.float64)
    s = torch.zeros(k**dof, k**dof, dtype=torch.float64)
    for mu in range(dof):
        mats = eye.expand(dof, k, k).clone()
        mats[mu] = dtd
        s += kron_apply(mats, identity)
    return s.to(dtype=dtype, device=device)


# --------------------------------------------------------------------------- the learner
class PSOMPlusRegressor(BaselineRegressor):
    """PSOM+ over a ``k**dof`` knot lattice, registry name ``"psom+"``.

    Args:
        n_knots: knots per joint (>= 2; default 3: quadratic per joint, ``3**dof`` points like a KBM).
        lam: a fixed smoothness weight ``lambda >= 0``, or None to choose it from ``lambdas``.
        lambdas: candidate weights for the validation choice.
        val_fraction: share of the samples held out to choose ``lambda``.
        knots_low, knots_high: ``(dof,)`` range of the lattice in radians; None: the training range
            of each joint.
        seed: seeds the split.

    Attributes (after fit):
        points_: ``(k**dof, out)`` float64 lattice output points (the PSOM's neuron weights).
        knots_: ``(dof, k)`` knot positions in radians.
        validation_mse_: ``{lambda: validation MSE}`` of the candidates.
    """

    name = "psom+"

    def __init__(
        self,
        n_knots: int = 3,
        lam: float | None = None,
        lambdas=DEFAULT_LAMBDAS,
        val_fraction: float = 0.2,
        knots_low=None,
        knots_high=None,
        seed: int = 0,
    ):
        super().__init__()
        self.n_knots = check_int(n_knots, "n_knots", 2)
        if lam is not None and not (isinstance(lam, (int, float)) and math.isfinite(lam) and lam >= 0):
            raise ValueError(f"expected lam as a finite number >= 0 or None (choose by validation), got {lam!r}")
        self.lam = None if lam is None else float(lam)
        grid = tuple(lambdas)
        if not grid or any(not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0) for v in grid):
            raise ValueError(f"expected lambdas as a non-empty list of finite numbers >= 0, got {lambdas!r}")
        self.lambdas = tuple(sorted(float(v) for v in set(grid)))
        self.val_fraction = check_fraction(val_fraction, "val_fraction")
        self.knots_low, self.knots_high = knots_low, knots_high
        self.seed = check_int(seed, "seed", 0)
        self.validation_mse_: dict[float, float] = {}

    def min_samples(self, dof: int, out: int) -> int:
        return 2 if self.lam is not None else 3

    # ---------------------------------------------------------------- geometry
    def _lattice(self, theta: torch.Tensor) -> None:
        dof, k = theta.shape[1], self.n_knots
        t64 = theta.detach().to(torch.float64)
        low = t64.min(0).values if self.knots_low is None else _range_vector(self.knots_low, dof, "knots_low", t64)
        high = t64.max(0).values if self.knots_high is None else _range_vector(self.knots_high, dof, "knots_high", t64)
        if bool((high <= low).any()):
            bad = torch.nonzero(high <= low).flatten().tolist()
            raise ValueError(
                f"PSOM+ needs a lattice range low < high for every joint, but joint(s) {bad} have none "
                f"(low {low[bad].tolist()}, high {high[bad].tolist()}); vary those joints in the "
                "training data or pass knots_low / knots_high"
            )
        self.low_, self.spacing_ = low, (high - low) / (k - 1)  # (dof,), (dof,)
        self.knots_ = low[:, None] + self.spacing_[:, None] * torch.arange(k, dtype=torch.float64, device=low.device)

    def basis(self, theta: torch.Tensor) -> torch.Tensor:
        """Per-joint Lagrange values ``(n, dof) -> (n, dof, k)`` (float64) on the fitted lattice."""
        s = (theta.to(self.low_) - self.low_) / self.spacing_  # (n, dof) lattice coordinates
        return lagrange_basis(s, self.n_knots)

    # ---------------------------------------------------------------- fit
    def _fit(self, theta: torch.Tensor, x: torch.Tensor) -> None:
        self._lattice(theta)
        n, dof = theta.shape
        k_total = self.n_knots**dof
        kw = dict(dtype=torch.float64, device=theta.device)
        penalty = curvature_penalty(dof, self.n_knots, **kw)
        scale = 1.0 / k_total  # mean over the knots
        select = self.lam is None and len(self.lambdas) > 1
        is_val = torch.zeros(n, dtype=torch.bool, device=theta.device)
        if select:
            _, val = validation_split(n, self.val_fraction, self.seed)
            is_val[val.to(theta.device)] = True
        train_ne = NormalEquations(k_total, self.out_, **kw)
        val_ne = NormalEquations(k_total, self.out_, **kw)
        step = max(1, CHUNK_ELEMENTS // k_total)
        for i in range(0, n, step):
            rows = tensor_product_rows(self.basis(theta[i : i + step]))  # (chunk, k**dof)
            xs, v = x[i : i + step], is_val[i : i + step]
            train_ne.update(rows[~v], xs[~v])
            if select and bool(v.any()):
                val_ne.update(rows[v], xs[v])
        self.validation_mse_ = {}
        if select:
            for lam in self.lambdas:
                w, _ = train_ne.solve(lam * train_ne.count * scale * penalty if lam > 0 else None, warn=False)
                self.validation_mse_[lam] = float(val_ne.residual_sq(w).sum()) / (val_ne.count * self.out_)
            best = min(self.validation_mse_.values())
            chosen = min((v, -lam) for lam, v in self.validation_mse_.items() if v <= best)
            lam = -chosen[1]  # ties: the larger (smoother) lambda
            all_ne = train_ne.merge(val_ne)
        else:
            lam = self.lam if self.lam is not None else self.lambdas[0]
            all_ne = train_ne
        self.points_, info = all_ne.solve(lam * all_ne.count * scale * penalty if lam > 0 else None)
        self.lam_ = lam
        self.params_ = {
            "n_knots": self.n_knots,
            "lam": lam,
            "selected": select,
            "validation_mse": dict(self.validation_mse_),
            "knots_rad": self.knots_.tolist(),
            "n_points": k_total,
            "solve": info.method,
            "rank": info.rank,
            "train_rms_residual": info.rms_residual.tolist(),
        }

    def _predict(self, theta: torch.Tensor) -> torch.Tensor:
        theta = theta.to(self.points_.device)
        step = max(
            1,
            CHUNK_ELEMENTS
            // (self.n_knots ** (self.dof_ // 2) * self.out_ + self.n_knots ** (self.dof_ - self.dof_ // 2)),
        )
        parts = [contract(self.points_, self.basis(theta[i : i + step])) for i in range(0, theta.shape[0], step)]
        return torch.cat(parts)

    def curvature(self) -> float:
        """The fitted smoothness term, ``(1/k**d) sum_{a, mu} ||d^2 p / d s_mu^2 (a)||^2`` (x units squared)."""
        self._require_fitted()
        s = curvature_penalty(self.dof_, self.n_knots, device=self.points_.device)
        return float((self.points_ * (s @ self.points_)).sum()) / self.n_knots**self.dof_


def _range_vector(value, dof: int, name: str, like: torch.Tensor) -> torch.Tensor:
    v = torch.as_tensor(value, dtype=torch.float64).to(like.device).flatten()
    if v.numel() == 1:
        v = v.expand(dof).clone()
    if v.numel() != dof or not bool(torch.isfinite(v).all()):
        raise ValueError(f"expected {name} as a finite scalar or ({dof},) radians, got {value!r}")
    return v
