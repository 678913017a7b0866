"""Which basis functions a Dynamic Bézier Map needs: the block layout of its regressors.

A DBM torque is a sum of *blocks*. Each block is a scalar factor of the joint velocities or
accelerations (``1`` for gravity, ``qdd_j`` for inertia, ``qd_j qd_k`` for Coriolis/centripetal
terms) times a tensor product over the joints of per-joint trigonometric features of *order*
0, 1 or 2: ``{1}``, ``{1, cos q, sin q}`` or ``{1, cos q, sin q, cos 2q, sin 2q}`` (1, 3 or 5
functions; the rational Bézier bases of degree 0, 2 and 4 span the same spaces, KBM_NOTES §1, §3).

``"full"`` is the thesis's model (ch. 3.2.2, Table 3.1): gravity of order 1 in every joint; every
inertia and Coriolis block of order 2 in every joint but the first (``M`` does not depend on
``q_1``), the same for all torques: ``d (d + 3) / 2 * 5**(d - 1) + 3**d`` functions per torque.

``"serial"`` (beyond the thesis) uses what a serial chain of revolute joints implies for
``M(q)`` (0-based joints, ``i <= j``): ``M_ij`` does not depend on ``q_l`` for ``l <= i``, is of
order 1 in ``q_l`` for ``i < l <= j`` and of order 2 for ``l > j``. (In the frame of joint j the
twist of joint i moves with the joints between them, once; the inertia of the links beyond j
moves with the later joints, twice, as ``Ad^T G Ad``.) Torque ``i`` needs ``M_ij`` for the
``qdd_j`` block, and the Christoffel symbol
``c_ijk = (d_k M_ij + d_j M_ik - d_i M_jk) / 2`` for the ``qd_j qd_k`` block, whose order in each
joint is at most the largest order of the ``M`` entries whose derivative does not vanish.
Gravity keeps order 1 in every joint (it depends on how the base is mounted). The orders were
checked on the Panda's and the PUMA-560's rigid-body models with Pinocchio (tests/models) and the
model is exact on rigid-body data (tests/models/test_dbm_exact.py).
"""

from __future__ import annotations

from dataclasses import dataclass
from math import prod

STRUCTURES = ("full", "serial")
# Number of per-joint functions of each order.
WIDTH = (1, 3, 5)


@dataclass(frozen=True)
class Block:
    """One regressor block: a scalar factor times a per-joint tensor product of trig features.

    Attributes:
        kind: ``"gravity"``, ``"inertia"``, ``"coriolis"``, or (optional) ``"viscous"`` / ``"coulomb"``.
        joints: ``()`` (gravity), ``(j,)`` (factor ``qdd_j``; ``qd_j`` or ``tanh(qd_j / coulomb_width)`` for friction)
            or ``(j, k)`` with ``j <= k`` (factor ``qd_j qd_k``), 0-based.
        orders: per-joint trigonometric order (0, 1 or 2), length ``dof``.
    """

    kind: str
    joints: tuple[int, ...]
    orders: tuple[int, ...]

    @property
    def size(self) -> int:
        """Number of basis functions of the block."""
        return prod(WIDTH[o] for o in self.orders)


def velocity_pairs(dof: int) -> list[tuple[int, int]]:
    """The ``dof (dof + 1) / 2`` unique pairs ``(j, k)``, ``j <= k``, in row-major order."""
    return [(j, k) for j in range(dof) for k in range(j, dof)]


def mass_matrix_orders(dof: int, i: int, j: int) -> tuple[int, ...]:
    """Per-joint trigonometric order of ``M_ij(q)`` for a serial revolute chain (module docstring)."""
    lo, hi = min(i, j), max(i, j)
    return tuple(0 if l <= lo else (1 if l <= hi else 2) for l in range(dof))


def christoffel_orders(dof: int, i: int, j: int, k: int) -> tuple[int, ...] | None:
    """Per-joint order of the ``qd_j qd_k`` coefficient of torque i; None when it is identically zero."""
    terms = [(mass_matrix_orders(dof, i, j), k), (mass_matrix_orders(dof, i, k), j), (mass_matrix_orders(dof, j, k), i)]
    used = [orders for orders, wrt in terms if orders[wrt] > 0]  # d/dq_wrt of a q_wrt-free entry vanishes
    if not used:
        return None
    return tuple(max(o[l] for o in used) for l in range(dof))


def friction_blocks(dof: int) -> tuple[Block, ...]:
    """Viscous ``qd_j`` and Coulomb ``tanh(qd_j / coulomb_width)`` (a smooth sign) columns for every joint
    (constant coefficients).

    Every torque gets all ``2 dof`` of them, so torques keep sharing one layout; the coefficients
    of other joints' friction come out near zero.
    """
    zero = (0,) * dof
    return tuple(Block(kind, (j,), zero) for kind in ("viscous", "coulomb") for j in range(dof))


def blocks_for_torque(dof: int, i: int, structure: str = "full", *, friction: bool = False) -> tuple[Block, ...]:
    """The regressor blocks of torque ``i`` (gravity, inertia, Coriolis, then friction if asked)."""
    if structure not in STRUCTURES:
        raise ValueError(f"structure must be one of {STRUCTURES}, got {structure!r}")
    extra = friction_blocks(dof) if friction else ()
    gravity = Block("gravity", (), (1,) * dof)
    if structure == "full":
        orders = (0,) + (2,) * (dof - 1)
        inertia = [Block("inertia", (j,), orders) for j in range(dof)]
        coriolis = [Block("coriolis", pair, orders) for pair in velocity_pairs(dof)]
        return (gravity, *inertia, *coriolis, *extra)
    inertia = [Block("inertia", (j,), mass_matrix_orders(dof, i, j)) for j in range(dof)]
    coriolis = []
    for j, k in velocity_pairs(dof):
        pair_orders = christoffel_orders(dof, i, j, k)
        if pair_orders is not None:
            coriolis.append(Block("coriolis", (j, k), pair_orders))
    return (gravity, *inertia, *coriolis, *extra)


def layout(dof: int, structure: str = "full", *, friction: bool = False) -> tuple[tuple[Block, ...], ...]:
    """Blocks of every torque, ``dof`` tuples."""
    return tuple(blocks_for_torque(dof, i, structure, friction=friction) for i in range(dof))


def n_parameters(dof: int, structure: str = "full", *, friction: bool = False) -> list[int]:
    """Basis functions (parameters) per torque output.

    >>> [n_parameters(d)[0] for d in range(1, 8)]
    [5, 34, 252, 1831, 12743, 85104, 549062]
    """
    return [sum(b.size for b in blocks) for blocks in layout(dof, structure, friction=friction)]
