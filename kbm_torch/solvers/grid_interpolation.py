"""Exact interpolation of a tensor-product model on a tensor grid of 3 nodes per joint, joint by joint.

A KBM is ``x(theta) = sum_i c_i prod_j phi_j(theta_j)[i_j]`` (thesis eq. 3.17, index
``iota = sum_j i_j 3**j``). On the grid whose point ``iota(a)`` has ``theta_j = node_{j, a_j}`` its
values are ``F = (Phi_{d-1} (x) ... (x) Phi_0) C`` with ``Phi_j[a, k] = phi_j(node_{j, a})[k]``, the
``3 x 3`` matrix of joint j's basis at its nodes. So ``C = kron_j(Phi_j^-1) F``: ``O(dof 3**dof out)``
work and memory ``O(3**dof out)``, where least squares on the same points builds ``3**dof x 3**dof``
normal equations (28 GB at dof 10). :meth:`KBM.init_from <kbm_torch.models.KBM.init_from>` uses it.
"""

from __future__ import annotations

import torch

from ..basis.tensor import kron_apply

# A joint's node matrix Phi_j counts as singular (nodes that coincide, e.g. 0 and 2 pi for a revolute
# joint) when its condition number exceeds this times 1 / eps of the working dtype.
SINGULAR_RCOND = 1e-3

# Largest float64 ``P x P`` Gram matrix (bytes) that ``KBM.init_from`` lets a least-squares fit build
# for a ``theta`` that is no tensor grid: 2 GiB (P = 16384; 3**9 = 19683 is past it).
FALLBACK_GRAM_BYTES = 2 * 1024**3


def tensor_grid_index(theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
    """Recognise a full tensor grid of 3 distinct nodes per joint, in any row order.

    Args:
        theta: ``(n, dof)`` sample points.

    Returns:
        ``(nodes, index)``: ``nodes (dof, 3)`` each joint's nodes in ascending order and ``index (n,)``
        the grid index ``iota = sum_j a_j 3**j`` of each row (``a_j``: the position of ``theta[:, j]``
        among joint j's nodes), a permutation of ``0 .. 3**dof - 1``; ``None`` when ``theta`` is not such
        a grid (another count of distinct values in some column, ``n != 3**dof``, repeated points).
    """
    n, dof = theta.shape
    p = 3**dof
    if n != p:
        return None
    nodes, index = [], torch.zeros(n, dtype=torch.long, device=theta.device)
    for j in range(dof):
        values, position = torch.unique(theta[:, j], sorted=True, return_inverse=True)
        if values.numel() != 3:
            return None
        nodes.append(values)
        index += position * 3**j
    if not bool(torch.bincount(index, minlength=p).eq(1).all()):  # every grid point exactly once
        return None
    return torch.stack(nodes), index


def interpolate_on_grid(values: torch.Tensor, node_basis: torch.Tensor) -> torch.Tensor:
    """Coefficients ``C = kron_j(Phi_j^-1) F`` of the tensor-product model through the grid values ``F``.

    Args:
        values: ``(3**dof, out)`` ``F``, row ``iota(a) = sum_j a_j 3**j`` at the grid point with
            ``theta_j = node_{j, a_j}`` (a ``(3,) * dof + (out,)`` array flattened in C order, whose
            axis 0 is joint ``dof - 1``).
        node_basis: ``(dof, 3, 3)`` ``Phi_j[a, k]``: basis function ``k`` of joint ``j`` at its node ``a``
            (e.g. ``KBM._joint_basis(nodes.T, matrices).transpose(0, 1)``), same dtype and device.

    Returns:
        ``(3**dof, out)`` coefficients (control points) with ``kron_j(Phi_j) C = F``.

    Raises:
        ValueError: a shape mismatch, or a singular ``Phi_j`` (its nodes do not determine the joint's
            3 basis functions, e.g. two revolute nodes that coincide modulo 2 pi).

    Example:
        >>> import torch
        >>> phi = torch.eye(3, dtype=torch.float64).expand(2, 3, 3)  # a nodal basis: C = F
        >>> f = torch.arange(9.0, dtype=torch.float64)[:, None]
        >>> bool((interpolate_on_grid(f, phi) == f).all())
        True
    """
    if node_basis.ndim != 3 or node_basis.shape[1:] != (3, 3):
        raise ValueError(f"expected node_basis of shape (dof, 3, 3), got {tuple(node_basis.shape)}")
    dof = node_basis.shape[0]
    if values.ndim != 2 or values.shape[0] != 3**dof:
        raise ValueError(
            f"expected values of shape (3**{dof} = {3**dof}, out) (one row per grid point), got {tuple(values.shape)}"
        )
    cond = torch.linalg.cond(node_basis)  # (dof,)
    limit = SINGULAR_RCOND / torch.finfo(node_basis.dtype).eps
    bad = ~(cond < limit)  # also NaN / inf
    if bool(bad.any()):
        j = int(bad.nonzero()[0, 0])
        raise ValueError(
            f"the 3 nodes of joint {j} do not determine its basis (condition number {float(cond[j]):.3g} of "
            "its 3x3 node matrix): give each joint 3 nodes that are distinct (modulo 2 pi for a revolute "
            "joint) and well spread, e.g. the default grid {-2pi/3, 0, 2pi/3}"
        )
    return kron_apply(torch.linalg.inv(node_basis), values)
