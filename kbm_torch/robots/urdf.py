"""Build a :class:`Robot` from a URDF file, bytes or XML string."""

from __future__ import annotations

from .._typing import Device, DType, UrdfSource
from .robot import Robot


def from_urdf(
    urdf: UrdfSource, end_link: str, root_link: str | None = None, *, dtype: DType = None, device: Device = None
) -> Robot:
    """Load the serial chain ``root_link -> end_link`` of a URDF (mimic joints become coupled joints,
    see :class:`Robot`).

    Args:
        urdf: path (str or pathlib.Path) to an existing file, the file's bytes, or the XML as a str.
        end_link: name of the end-effector link.
        root_link: name of the base link; None means the URDF root.
        dtype: floating dtype; default ``torch.get_default_dtype()``.
        device: default CPU.

    Returns:
        A :class:`Robot`.

    Raises:
        ValueError: malformed XML, a document that is not a URDF, a structural error of the URDF
            (duplicate names, two parents, a cycle, non-finite numbers, ``lower > upper``, ...), unknown
            links (the message lists the available ones), unsupported joint types on the path
            (floating, planar), or a mimic joint on the path whose source does not exist.
        FileNotFoundError: a pathlib.Path that does not exist.

    Example:
        >>> import torch
        >>> from kbm_torch.robots import dh_to_urdf, from_urdf
        >>> urdf_text = dh_to_urdf([0.2, 0.2], [0.0, 0.0], [0.0, 0.0])  # a planar 2R arm as URDF
        >>> robot = from_urdf(urdf_text, "ee_link", "base_link", dtype=torch.float64)
        >>> robot.dof, robot.position(torch.zeros(2, dtype=torch.float64)).tolist()
        (2, [0.4, 0.0, 0.0])
    """
    return Robot(urdf, end_link, root_link, dtype=dtype, device=device)
