"""Rigid transforms as KBM outputs: 12 features = the first three rows of the 4x4 pose.

Rotation-matrix entries and positions lie exactly in the KBM function space (KBM_NOTES §1);
a learned 3x3 block is projected back onto SO(3) by SVD for output.
"""
from __future__ import annotations

import torch


def pose_to_features(pose: torch.Tensor) -> torch.Tensor:
    """``(..., 4, 4)`` (or ``(..., 3, 4)``) -> ``(..., 12)``, row-major ``[R | p]``."""
    if pose.shape[-1] != 4 or pose.shape[-2] not in (3, 4):
        raise ValueError(f"expected poses of shape (..., 4, 4) or (..., 3, 4), got {tuple(pose.shape)}")
    return pose[..., :3, :].reshape(*pose.shape[:-2], 12)


def project_to_so3(matrix: torch.Tensor) -> torch.Tensor:
    """Nearest rotation (Frobenius norm) to each ``(..., 3, 3)`` matrix, with det = +1."""
    u, _, vh = torch.linalg.svd(matrix)
    det = torch.linalg.det(u @ vh)
    d = torch.ones(matrix.shape[:-1], dtype=matrix.dtype, device=matrix.device)
    d[..., -1] = det.sign().where(det != 0, torch.ones_like(det))
    return (u * d[..., None, :]) @ vh


def features_to_pose(features: torch.Tensor) -> torch.Tensor:
    """``(..., 12)`` -> proper SE(3) poses ``(..., 4, 4)`` (rotation projected by SVD)."""
    if features.shape[-1] != 12:
        raise ValueError(
            f"expected pose features of shape (..., 12) (rows of [R | p]), got {tuple(features.shape)}"
        )
    m = features.reshape(*features.shape[:-1], 3, 4)
    pose = torch.zeros(*features.shape[:-1], 4, 4, dtype=features.dtype, device=features.device)
    pose[..., :3, :3] = project_to_so3(m[..., :3])
    pose[..., :3, 3] = m[..., 3]
    pose[..., 3, 3] = 1
    return pose
