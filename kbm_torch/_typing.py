"""Type aliases of the public signatures: array-like inputs, devices, dtypes and URDF sources.

``ArrayLike`` is what the public boundary accepts and turns into a tensor (a tensor, a NumPy array,
nested sequences of numbers, a scalar); ``Device`` and ``DType`` are torch's optional device and dtype
arguments (``None``: the default); ``UrdfSource`` a URDF as a path, its bytes or its XML text.
"""

from __future__ import annotations

import pathlib
from typing import TypeAlias

import numpy.typing as npt
import torch
from torch.types import Device

__all__ = ["ArrayLike", "DType", "Device", "UrdfSource"]

ArrayLike: TypeAlias = torch.Tensor | npt.ArrayLike
DType: TypeAlias = torch.dtype | None
UrdfSource: TypeAlias = str | pathlib.Path | bytes | bytearray
