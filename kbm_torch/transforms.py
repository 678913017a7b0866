"""Rigid transforms: a projection onto SO(3) with a stable derivative, the SO(3) log / exp maps,
inverses, checks of measured poses, pose errors and the geometric Jacobian of a pose derivative.

The projection is the polar factor ``R = U D V^T`` of ``M = U S V^T`` (``D = diag(1, 1, det(U V^T))``),
the nearest rotation in the Frobenius norm. Its derivative is written out (:func:`project_to_so3_jvp`)
instead of going through the SVD's own autograd, which divides by ``s_i^2 - s_j^2`` and so is NaN at
an exact rotation (all ``s_i = 1``), the normal case for a model that reproduces a kinematics
exactly. :func:`project_to_so3_naive` is that plain-autograd version, kept as the tested reference
(roma's ``procrustes`` / ``procrustes_naive`` pattern). With ``M = R H``,
``H = V D S V^T``, the tangent is ``dR = R Omega`` where the skew ``Omega`` solves
``H Omega + Omega H = A - A^T``, ``A = R^T dM``; in the basis of V that is
``Omega'_ij = B_ij / (h_i + h_j)``, defined whenever ``h_i + h_j != 0`` (always near a rotation).
"""

from __future__ import annotations

import torch

from ._deprecation import moved_names
from ._validation import check_finite

FEATURES = 12  # rows of [R | p], row-major (pose_to_features)
POSITION_FEATURES = (3, 7, 11)  # the translation's entries among those 12 features


def _polar(m: torch.Tensor):
    """``(..., 3, 3) -> R (..., 3, 3), V (..., 3, 3), h (..., 3)`` with ``M = R V diag(h) V^T``."""
    u, s, vh = torch.linalg.svd(m)
    det = torch.linalg.det(u @ vh)
    sign = torch.where(det < 0, -torch.ones_like(det), torch.ones_like(det))
    d = torch.cat((torch.ones_like(s[..., :2]), sign[..., None]), dim=-1)  # (..., 3) no in-place: vmap
    rot = (u * d[..., None, :]) @ vh
    return rot, vh.transpose(-1, -2), s * d


def _pair_sums(h: torch.Tensor) -> torch.Tensor:
    return h[..., :, None] + h[..., None, :]  # (..., 3, 3): h_i + h_j


class _ProjectSO3(torch.autograd.Function):
    """Polar projection onto SO(3) with the closed-form derivative (module docstring).

    Returns ``(R, V, h)``; only ``R`` is differentiable (``V, h`` are kept for the derivative)."""

    generate_vmap_rule = True  # torch.func.jacrev / jacfwd / vmap

    @staticmethod
    def forward(m):
        return _polar(m)

    @staticmethod
    def setup_context(ctx, inputs, output):
        rot, v, h = output
        ctx.mark_non_differentiable(v, h)
        ctx.save_for_backward(rot, v, h)
        ctx.save_for_forward(rot, v, h)

    @staticmethod
    def backward(ctx, grad, _grad_v, _grad_h):
        rot, v, h = ctx.saved_tensors
        # <G, R Omega> = <R Z, dM> with Z = V (W - W^T) V^T, W_ij = (V^T R^T G V)_ij / (h_i + h_j)
        k = v.transpose(-1, -2) @ rot.transpose(-1, -2) @ grad @ v
        w = k / _pair_sums(h)
        return rot @ v @ (w - w.transpose(-1, -2)) @ v.transpose(-1, -2)

    @staticmethod
    def jvp(ctx, dm):  # forward-mode AD (torch.func.jacfwd)
        rot, v, h = ctx.saved_tensors
        return _tangent(rot, v, h, dm), None, None


def _tangent(rot, v, h, dm):
    a = rot.transpose(-1, -2) @ dm
    b = v.transpose(-1, -2) @ (a - a.transpose(-1, -2)) @ v
    omega = v @ (b / _pair_sums(h)) @ v.transpose(-1, -2)
    return rot @ omega


def project_to_so3(m: torch.Tensor) -> torch.Tensor:
    """Nearest rotation to each ``(..., 3, 3)`` matrix (polar factor, det +1), differentiable also
    at exact rotations.

    Args:
        m: ``(..., 3, 3)``.

    Returns:
        ``(..., 3, 3)`` rotations; autograd (reverse and forward mode) uses the closed form above.

    Example:
        >>> import torch
        >>> from kbm_torch import project_to_so3
        >>> m = torch.tensor([[1.0, 0.1, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.9]], dtype=torch.float64)
        >>> rot = project_to_so3(m)
        >>> bool(torch.allclose(rot @ rot.mT, torch.eye(3, dtype=torch.float64)))
        True
        >>> round(float(torch.linalg.det(rot)), 12)
        1.0
    """
    return _ProjectSO3.apply(m)[0]


def project_to_so3_naive(m: torch.Tensor) -> torch.Tensor:
    """Reference for :func:`project_to_so3`: the same polar factor through ``torch.linalg.svd``'s own
    autograd. Equal in value; its gradient is NaN at exact rotations (repeated singular values), which
    is why :func:`project_to_so3` has a closed-form derivative. For tests and comparisons only."""
    u, _, vh = torch.linalg.svd(m)
    det = torch.linalg.det(u @ vh)
    sign = torch.where(det < 0, -torch.ones_like(det), torch.ones_like(det))
    one = torch.ones_like(det)
    d = torch.stack((one, one, sign), dim=-1)  # (..., 3)
    return (u * d[..., None, :]) @ vh


def project_to_so3_jvp(m: torch.Tensor, dm: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The projection and its directional derivatives.

    Args:
        m: ``(..., 3, 3)`` matrices.
        dm: ``(..., k, 3, 3)`` directions (k of them per matrix, e.g. one per joint).

    Returns:
        ``R (..., 3, 3)`` and ``dR (..., k, 3, 3)``, the derivative of the projection along each ``dm``.
    """
    rot, v, h = _polar(m)
    return rot, _tangent(rot[..., None, :, :], v[..., None, :, :], h[..., None, :], dm)


def features_to_pose(features: torch.Tensor) -> torch.Tensor:
    """``(..., 12)`` rows of ``[R | p]`` -> proper ``(..., 4, 4)`` poses, the rotation projected by
    :func:`project_to_so3` (differentiable, also at exact rotations).

    Example:
        >>> import torch
        >>> from kbm_torch import features_to_pose, pose_to_features
        >>> pose = torch.eye(4, dtype=torch.float64)
        >>> pose[:3, 3] = torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64)
        >>> features = pose_to_features(pose)  # rows of [R | p]
        >>> features.shape
        torch.Size([12])
        >>> features[1] += 0.05  # a learned model's rotation entries are close to, not on, SO(3)
        >>> projected = features_to_pose(features)
        >>> rot = projected[:3, :3]
        >>> bool(torch.allclose(rot @ rot.T, torch.eye(3, dtype=torch.float64))), projected[:3, 3].tolist()
        (True, [0.1, 0.2, 0.3])
    """
    if features.shape[-1:] != (FEATURES,):
        raise ValueError(f"expected pose features of shape (..., 12) (rows of [R | p]), got {tuple(features.shape)}")
    m = features.reshape(*features.shape[:-1], 3, 4)
    top = torch.cat((project_to_so3(m[..., :3]), m[..., 3:]), dim=-1)  # (..., 3, 4)
    bottom = torch.zeros(*features.shape[:-1], 1, 4, dtype=features.dtype, device=features.device)
    bottom[..., 0, 3] = 1
    return torch.cat((top, bottom), dim=-2)


def features_to_pose_derivatives(features: torch.Tensor, jac: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Poses of ``[R | p]`` features and their derivatives through the projection onto SO(3).

    Args:
        features: ``(B, 12)`` rows of ``[R | p]``.
        jac: ``(B, 12, d)`` their derivatives with respect to d variables.

    Returns:
        ``pose (B, 4, 4)`` (:func:`features_to_pose`) and ``dpose (B, d, 4, 4)``, its derivative
        (the exact derivative of the projection, :func:`project_to_so3_jvp`).
    """
    b, d = jac.shape[0], jac.shape[-1]
    m = features.reshape(b, 3, 4)
    dm = jac.reshape(b, 3, 4, d).permute(0, 3, 1, 2)  # (B, d, 3, 4)
    rot, drot = project_to_so3_jvp(m[..., :3], dm[..., :3])  # (B, 3, 3), (B, d, 3, 3)
    pose = torch.zeros(b, 4, 4, dtype=features.dtype, device=features.device)
    pose[:, :3, :3], pose[:, :3, 3], pose[:, 3, 3] = rot, m[..., 3], 1
    dpose = torch.zeros(b, d, 4, 4, dtype=features.dtype, device=features.device)
    dpose[..., :3, :3], dpose[..., :3, 3] = drot, dm[..., 3]
    return pose, dpose


def pose_to_features(pose: torch.Tensor) -> torch.Tensor:
    """``(..., 4, 4)`` (or ``(..., 3, 4)``) poses -> ``(..., 12)`` features, row-major ``[R | p]``
    (rotation-matrix entries and positions lie exactly in the KBM function space, KBM_NOTES §1)."""
    if pose.ndim < 2 or pose.shape[-1] != 4 or pose.shape[-2] not in (3, 4):
        raise ValueError(f"expected poses of shape (..., 4, 4) or (..., 3, 4), got {tuple(pose.shape)}")
    return pose[..., :3, :].reshape(*pose.shape[:-2], FEATURES)


def identity_features(dtype=None, device=None) -> torch.Tensor:
    """The identity pose as ``(12,)`` features."""
    return pose_to_features(torch.eye(4, dtype=dtype, device=device))


def inverse_se3(pose: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid transforms ``(..., 4, 4)``: ``[R^T | -R^T p]``."""
    rt = pose[..., :3, :3].transpose(-1, -2)
    top = torch.cat((rt, -(rt @ pose[..., :3, 3:])), dim=-1)  # (..., 3, 4)
    return torch.cat((top, pose[..., 3:, :]), dim=-2)


def orthonormality_tol(dtype: torch.dtype) -> float:
    """How far ``R^T R`` of a measured pose may be from I (max abs entry)."""
    return 1e-4 if dtype in (torch.float16, torch.bfloat16, torch.float32) else 1e-6


def rotation_defect(rot: torch.Tensor) -> tuple[float, torch.Tensor]:
    """``max |R^T R - I|`` over a non-empty batch ``(..., 3, 3)`` and the determinants ``(...)``."""
    gram = rot.transpose(-1, -2) @ rot
    dev = float((gram - torch.eye(3, dtype=rot.dtype, device=rot.device)).abs().max())
    return dev, torch.linalg.det(rot)


def check_poses(pose: torch.Tensor, name: str = "poses") -> torch.Tensor:
    """Validate rigid transforms given as ``(..., 4, 4)`` or ``(..., 3, 4)``; returns ``(..., 4, 4)``.

    Raises:
        ValueError: wrong shape, NaN/inf, a rotation block that is not orthonormal with det +1
            (within :func:`orthonormality_tol`), or a bottom row other than ``(0, 0, 0, 1)``.
    """
    if pose.ndim < 2 or pose.shape[-1] != 4 or pose.shape[-2] not in (3, 4):
        raise ValueError(
            f"expected {name} as rigid transforms of shape (..., 4, 4) (or (..., 3, 4)), got {tuple(pose.shape)}"
        )
    check_finite(pose, name)
    tol = orthonormality_tol(pose.dtype)
    if pose.shape[-2] == 4:
        bottom = pose[..., 3, :]
        want = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=pose.dtype, device=pose.device)
        if bottom.numel() and float((bottom - want).abs().max()) > tol:
            raise ValueError(f"{name} are not homogeneous transforms: the bottom row must be (0, 0, 0, 1)")
    else:
        pose = torch.cat((pose, _bottom_like(pose)), dim=-2)
    rot = pose[..., :3, :3]
    if rot.numel():
        dev, det = rotation_defect(rot)
        if dev > tol or bool((det <= 0).any()):
            raise ValueError(
                f"{name} must be rigid transforms (SE(3)): their rotation blocks must be orthonormal with "
                f"det +1, but max |R^T R - I| = {dev:.3g} (tolerance {tol:g}) and min det = {float(det.min()):.3g}; "
                "project noisy measurements first, e.g. with kbm_torch.transforms.project_to_so3"
            )
    return pose


def _bottom_like(pose: torch.Tensor) -> torch.Tensor:
    bottom = torch.zeros(*pose.shape[:-2], 1, 4, dtype=pose.dtype, device=pose.device)
    bottom[..., 0, 3] = 1
    return bottom


def pose_error(pose: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Position and rotation errors between rigid transforms.

    Args:
        pose, target: ``(..., 4, 4)``.

    Returns:
        ``(..., )`` position error (Euclidean, units of the poses) and ``(...,)`` rotation angle of
        ``R_pose^T R_target`` in radians.
    """
    dp = (pose[..., :3, 3] - target[..., :3, 3]).norm(dim=-1)
    rel = pose[..., :3, :3].transpose(-1, -2) @ target[..., :3, :3]
    cos = ((rel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
    # acos is ill-conditioned near 0: use atan2 of the skew part's norm
    skew = rel - rel.transpose(-1, -2)
    sin = torch.stack((skew[..., 2, 1], skew[..., 0, 2], skew[..., 1, 0]), -1).norm(dim=-1) / 2
    return dp, torch.atan2(sin, cos)


# ---------------------------------------------------------------------------- SO(3) log / exp
def skew(v: torch.Tensor) -> torch.Tensor:
    """``(..., 3) -> (..., 3, 3)`` cross-product matrices ``[v]_x`` (``[v]_x w = v x w``)."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack((o, -z, y, z, o, -x, -y, x, o), dim=-1).reshape(*v.shape, 3)


def vee(m: torch.Tensor) -> torch.Tensor:
    """``(..., 3, 3) -> (..., 3)``: the vector of the skew part of ``m`` (inverse of :func:`skew`)."""
    return torch.stack((m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]), -1) / 2


def so3_exp(rotvec: torch.Tensor) -> torch.Tensor:
    """Rotation vectors ``(..., 3)`` (axis times angle, radians) -> rotations ``(..., 3, 3)`` (Rodrigues)."""
    angle = rotvec.norm(dim=-1)[..., None, None]
    small = angle < 1e-4
    a2 = angle * angle
    safe = torch.where(small, torch.ones_like(angle), angle)
    s = torch.where(small, 1 - a2 / 6, torch.sin(safe) / safe)  # sin(t)/t
    c = torch.where(small, 0.5 - a2 / 24, (1 - torch.cos(safe)) / (safe * safe))  # (1 - cos t)/t^2
    k = skew(rotvec)
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device)
    return eye + s * k + c * (k @ k)


def so3_log(rot: torch.Tensor) -> torch.Tensor:
    """Rotations ``(..., 3, 3)`` -> rotation vectors ``(..., 3)`` with angle in ``[0, pi]``.

    Accurate over the whole range: ``atan2`` of the skew and trace parts for the angle, and the
    symmetric part for the axis near ``pi`` (where the skew part vanishes). At exactly ``pi`` the
    sign of the axis is arbitrary (both are logs).
    """
    s = vee(rot)  # sin(t) * axis
    sin = s.norm(dim=-1)
    cos = ((rot.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
    angle = torch.atan2(sin, cos)
    # regular and small angles: axis * angle = s * t / sin(t)
    safe_sin = torch.where(sin > 1e-12, sin, torch.ones_like(sin))
    factor = torch.where(angle < 1e-4, 1 + angle * angle / 6, angle / safe_sin)
    regular = s * factor[..., None]
    # near pi: (R + R^T)/2 - cos I = (1 - cos) a a^T; take the column of the largest diagonal
    sym = (rot + rot.transpose(-1, -2)) / 2 - cos[..., None, None] * torch.eye(3, dtype=rot.dtype, device=rot.device)
    outer = sym / (1 - cos).clamp_min(1e-12)[..., None, None]
    col = outer.diagonal(dim1=-2, dim2=-1).argmax(-1)  # (...)
    axis = torch.take_along_dim(outer, col[..., None, None].expand(*col.shape, 3, 1), dim=-1)[..., 0]
    axis = axis / axis.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    sign = torch.where((axis * s).sum(-1) < 0, -torch.ones_like(sin), torch.ones_like(sin))
    near_pi = (axis * sign[..., None]) * angle[..., None]
    return torch.where((cos < -0.99)[..., None], near_pi, regular)


def so3_right_jacobian_inverse(rotvec: torch.Tensor) -> torch.Tensor:
    """``J_r^{-1}(phi)``, ``(..., 3) -> (..., 3, 3)``: ``log(exp(phi) exp(d)) = phi + J_r^{-1}(phi) d + O(d^2)``."""
    angle = rotvec.norm(dim=-1)[..., None, None]
    small = angle < 1e-4
    safe = torch.where(small, torch.ones_like(angle), angle)
    half = safe / 2
    # 1/t^2 - (1 + cos t) / (2 t sin t) = (1 - (t/2) cot(t/2)) / t^2; series 1/12 + t^2/720
    coef = torch.where(small, 1 / 12 + angle * angle / 720, (1 - half / torch.tan(half)) / (safe * safe))
    k = skew(rotvec)
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device)
    return eye + k / 2 + coef * (k @ k)


def twist_jacobian(pose: torch.Tensor, dpose: torch.Tensor) -> torch.Tensor:
    """Geometric Jacobian from a pose and its partial derivatives.

    Args:
        pose: ``(..., 4, 4)`` end-effector pose ``T = [R | p]`` in the base frame.
        dpose: ``(..., dof, 4, 4)`` partial derivatives ``dT / dtheta_j``.

    Returns:
        ``(..., 6, dof)``, rows ``(v; w)``: ``v_j = dp / dtheta_j`` (linear velocity of the end point)
        and ``w_j = vee(dR/dtheta_j R^T)`` (angular velocity), both in the base frame.
    """
    rot = pose[..., None, :3, :3]
    omega = dpose[..., :3, :3] @ rot.transpose(-1, -2)  # (..., dof, 3, 3), skew for a proper dR
    return torch.cat((dpose[..., :3, 3], vee(omega)), dim=-1).transpose(-1, -2)


# ---------------------------------------------------------------------------- quaternions
# Convention: Hamilton quaternions stored (w, x, y, z), scalar first, as pytorch-kinematics (and
# pytorch3d) store them; roma stores (x, y, z, w): ``q_roma = q[..., [1, 2, 3, 0]]``. A unit q
# rotates v as q (0, v) q*; ``q`` and ``-q`` give the same rotation.
def quaternion_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Quaternions ``(..., 4)`` (w, x, y, z) -> rotation matrices ``(..., 3, 3)``.

    Non-unit quaternions are normalised implicitly (the formula divides by ``|q|^2``), so the
    result is a rotation for any nonzero ``q``; ``q`` and ``-q`` give the same matrix.

    Args:
        q: ``(..., 4)`` quaternions, scalar first.

    Returns:
        ``(..., 3, 3)`` rotations (pytorch-kinematics' ``quaternion_to_matrix``).
    """
    w, x, y, z = q.unbind(-1)
    two_s = 2.0 / (q * q).sum(-1)
    m = torch.stack(
        (
            1 - two_s * (y * y + z * z),
            two_s * (x * y - z * w),
            two_s * (x * z + y * w),
            two_s * (x * y + z * w),
            1 - two_s * (x * x + z * z),
            two_s * (y * z - x * w),
            two_s * (x * z - y * w),
            two_s * (y * z + x * w),
            1 - two_s * (x * x + y * y),
        ),
        dim=-1,
    )
    return m.reshape(*q.shape[:-1], 3, 3)


def matrix_to_quaternion(rot: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``(..., 3, 3)`` -> unit quaternions ``(..., 4)`` (w, x, y, z) with ``w >= 0``.

    Shepperd's method: of the four equivalent formulas, each solving for one component from the
    largest of ``1 + tr R``, ``1 + R_00 - R_11 - R_22``, ... , the one with the largest pivot is
    used, so the result is accurate over the whole of SO(3) (no cancellation near 180 degrees).
    At exactly ``w = 0`` (half-turns) both signs are valid; the one with the pivot component
    positive is returned.

    Args:
        rot: ``(..., 3, 3)`` rotations (proper, orthonormal).

    Returns:
        ``(..., 4)`` unit quaternions.
    """
    r = rot
    r00, r11, r22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    pivots = torch.stack((1 + r00 + r11 + r22, 1 + r00 - r11 - r22, 1 - r00 + r11 - r22, 1 - r00 - r11 + r22), -1)
    # candidate k: 4 q_k * q = row k below (each row is q scaled by 4 q_k)
    d21, d02, d10 = r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]
    s01, s02, s12 = r[..., 0, 1] + r[..., 1, 0], r[..., 0, 2] + r[..., 2, 0], r[..., 1, 2] + r[..., 2, 1]
    rows = torch.stack(
        (
            torch.stack((pivots[..., 0], d21, d02, d10), -1),
            torch.stack((d21, pivots[..., 1], s01, s02), -1),
            torch.stack((d02, s01, pivots[..., 2], s12), -1),
            torch.stack((d10, s02, s12, pivots[..., 3]), -1),
        ),
        dim=-2,
    )  # (..., 4, 4)
    k = pivots.argmax(-1)
    row = torch.take_along_dim(rows, k[..., None, None].expand(*k.shape, 1, 4), dim=-2)[..., 0, :]
    q = row / row.norm(dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


def quaternion_multiply(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product ``a b`` of ``(..., 4)`` quaternions (w, x, y, z), broadcast."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        (
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ),
        dim=-1,
    )


def quaternion_conjugate(q: torch.Tensor) -> torch.Tensor:
    """``(w, x, y, z) -> (w, -x, -y, -z)``; the inverse of a unit quaternion."""
    return q * torch.tensor([1.0, -1.0, -1.0, -1.0], dtype=q.dtype, device=q.device)


def quaternion_distance(q: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``min(|q - t|, |q + t|)``, ``(..., 4) x2 -> (...)``: the Euclidean error up to the sign ``q ~ -q``."""
    return torch.minimum((q - target).norm(dim=-1), (q + target).norm(dim=-1))


# the old names of three functions: a DeprecationWarning, then the one current function
__getattr__ = moved_names(
    __name__,
    {
        "features_to_se3": (__name__, "features_to_pose"),
        "features_to_se3_derivatives": (__name__, "features_to_pose_derivatives"),
        "se3_to_features": (__name__, "pose_to_features"),
    },
)
