"""Deprecated: the pose helpers live in :mod:`kbm_torch.transforms` (one module, one name per operation).

``kbm_torch.poses.project_to_so3`` was a plain-SVD projection whose gradient is NaN at an exact
rotation; the name now resolves to the stable :func:`kbm_torch.transforms.project_to_so3`.
"""

from __future__ import annotations

import warnings

from . import transforms as _transforms

_MOVED = ("features_to_pose", "pose_to_features", "project_to_so3")


def __getattr__(name: str):
    if name in _MOVED:
        warnings.warn(
            f"kbm_torch.poses is deprecated: use kbm_torch.transforms.{name}", DeprecationWarning, stacklevel=2
        )
        return getattr(_transforms, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
