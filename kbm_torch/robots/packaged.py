"""Robot descriptions that ship inside pip packages (no download at run time)."""

from __future__ import annotations

import importlib.metadata
import pathlib
import site
import sysconfig

from .._typing import Device, DType
from .robot import Robot
from .urdf import from_urdf

_ERD_PREFIX = pathlib.Path("cmeel.prefix/share/example-robot-data/robots")


def example_robot_data_path(relative: str) -> pathlib.Path:
    """Path of a file of the ``example-robot-data`` package, e.g. ``"panda_description/urdf/panda.urdf"``.

    example-robot-data (>= 5, cmeel build) installs its files under
    ``site-packages/cmeel.prefix/share/example-robot-data/robots/`` and no Python module.

    Raises:
        FileNotFoundError: package not installed (``pip install example-robot-data``) or no such file.
    """
    rel = _ERD_PREFIX / relative
    candidates = []
    try:
        candidates.append(pathlib.Path(str(importlib.metadata.distribution("example-robot-data").locate_file(rel))))
    except importlib.metadata.PackageNotFoundError:
        pass
    bases = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"], *site.getsitepackages()}
    candidates += [pathlib.Path(b) / rel for b in sorted(bases)]
    for c in candidates:
        if c.is_file():
            return c
    raise FileNotFoundError(
        f"{relative!r} of example-robot-data not found (looked in {[str(c) for c in candidates]}); "
        "install it with `pip install example-robot-data` or `pip install 'kbm_torch[robots]'`"
    )


def panda(*, end_link: str = "panda_link8", dtype: DType = None, device: Device = None) -> Robot:
    """Franka Emika Panda (7 revolute joints, ``panda_link0`` -> ``end_link``) from example-robot-data."""
    path = example_robot_data_path("panda_description/urdf/panda.urdf")
    return from_urdf(path, end_link, "panda_link0", dtype=dtype, device=device)


_ICUB_SIDES = ("left", "right")


def icub_urdf_bytes() -> bytes:
    """The iCub URDF of example-robot-data (``icub_description/robots/icub.urdf``) without its textures.

    The file has 28 ``<texture />`` elements without the ``filename`` attribute, which
    ``urdf_parser_py`` requires. :class:`~kbm_torch.robots.Robot` reads the raw file fine (its own
    parser ignores textures), so this is only for other tools built on ``urdf_parser_py``; the
    kinematics are untouched.

    Returns:
        the cleaned URDF as XML bytes.
    """
    from lxml import etree

    from ._urdf_xml import xml_parser

    root = etree.parse(str(example_robot_data_path("icub_description/robots/icub.urdf")), xml_parser()).getroot()
    for texture in list(root.iter("texture")):
        if texture.get("filename") is None:
            texture.getparent().remove(texture)
    return etree.tostring(root, xml_declaration=True, encoding="utf-8")


def icub_arm(
    side: str = "left", *, torso: bool = True, end_link: str | None = None, dtype: DType = None, device: Device = None
) -> Robot:
    """The iCub humanoid's torso + arm (10 revolute joints) from example-robot-data's URDF.

    Root link ``base_link`` (the URDF root, at the pelvis) with ``torso=True``, else ``chest``;
    end link ``{l,r}_hand`` (the palm frame; ``l_hand_dh_frame`` and ``l_gripper`` hang off it by
    fixed joints). The fixed joints on the path (``torso_joint``, the force/torque-sensor and DH-frame
    joints) are folded away. Joint order, base first, with the URDF's limits in degrees (left arm;
    the right arm has the same limits)::

        0 torso_pitch       [-22, 84]      5 l_shoulder_yaw    [-37, 100]
        1 torso_roll        [-39, 39]      6 l_elbow           [5.5, 106]
        2 torso_yaw         [-59, 59]      7 l_wrist_prosup    [-50, 50]
        3 l_shoulder_pitch  [-95, 5]       8 l_wrist_pitch     [-65, 10]
        4 l_shoulder_roll   [0, 160.8]     9 l_wrist_yaw       [-25, 25]

    (``tests/robots/test_packaged_humanoid.py`` checks names and limits against the URDF.)

    Args:
        side: ``"left"`` or ``"right"``.
        torso: include the 3 torso joints (10 dof); False gives the 7-dof arm from ``chest``.
        end_link: another end link on the same branch (e.g. ``"l_gripper"``); default the hand.
        dtype, device: of the kinematics (see :class:`~kbm_torch.robots.Robot`).

    Returns:
        a :class:`~kbm_torch.robots.Robot` with ``dof == 10`` (``7`` without the torso); poses in
        the root link's frame, metres.

    Raises:
        ValueError: ``side`` not ``"left"``/``"right"``; FileNotFoundError: example-robot-data missing.
    """
    if side not in _ICUB_SIDES:
        raise ValueError(f"expected side 'left' or 'right', got {side!r}")
    if not isinstance(torso, bool):
        raise TypeError(f"expected torso as a bool, got {type(torso).__name__}")
    end = f"{side[0]}_hand" if end_link is None else end_link
    path = example_robot_data_path("icub_description/robots/icub.urdf")
    return from_urdf(path, end, "base_link" if torso else "chest", dtype=dtype, device=device)
