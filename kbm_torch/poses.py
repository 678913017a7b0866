"""Deprecated: the pose helpers live in :mod:`kbm_torch.transforms` (one module, one name per operation).

``kbm_torch.poses.project_to_so3`` was a plain-SVD projection whose gradient is NaN at an exact
rotation; the name now resolves to the stable :func:`kbm_torch.transforms.project_to_so3`.
"""

from __future__ import annotations

from ._deprecation import moved_names

__getattr__ = moved_names(
    __name__, {name: "kbm_torch.transforms" for name in ("features_to_pose", "pose_to_features", "project_to_so3")}
)
