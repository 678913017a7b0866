"""Read a URDF (path, bytes or XML text) and extract one serial joint path in float64.

pytorch-kinematics 0.10 rounds joint origins to float32 while parsing, so the kinematics here are
built from ``urdf_parser_py`` (which keeps Python floats) instead of from its chain.
"""
from __future__ import annotations

import contextlib
import io
import math
import pathlib
import re
from dataclasses import dataclass

import torch
from lxml import etree
from pytorch_kinematics.urdf_parser_py.urdf import URDF

from ._geometry import origin_to_matrix

_MOVABLE = {"revolute": "revolute", "continuous": "revolute", "prismatic": "prismatic"}
_XML_DECL = re.compile(r"^\s*<\?xml[^>]*\?>", re.IGNORECASE)


@dataclass
class SerialPath:
    """A serial joint path ``root_link -> end_link`` with fixed joints folded away.

    FK is ``fixed[0] @ M_1(q_1) @ fixed[1] @ ... @ M_n(q_n) @ fixed[n]`` where ``M_j`` rotates
    about (revolute) or slides along (prismatic) ``axes[j]`` in the joint's own frame.

    Attributes:
        joint_names: the ``dof`` movable joints, root to tip.
        joint_types: ``"revolute"`` or ``"prismatic"`` per joint.
        axes: ``(dof, 3)`` float64 unit axes.
        fixed: ``(dof + 1, 4, 4)`` float64 fixed transforms.
        limits: ``(dof, 2)`` float64 ``[lower, upper]``.
        root_link, end_link: link names.
    """

    joint_names: list[str]
    joint_types: list[str]
    axes: torch.Tensor
    fixed: torch.Tensor
    limits: torch.Tensor
    root_link: str
    end_link: str


def read_urdf_source(urdf) -> tuple[str, bytes]:
    """Turn a path, bytes or XML string into ``(text, xml_bytes)``.

    ``text`` is the document as given (for Pinocchio and friends); ``xml_bytes`` is what lxml-based
    parsers accept (lxml refuses a ``str`` that carries an ``encoding=`` declaration).
    """
    if isinstance(urdf, (bytes, bytearray)):
        data = bytes(urdf)
        root = _parse_xml(data)
        encoding = root.getroottree().docinfo.encoding or "utf-8"
        return data.decode(encoding), data
    if isinstance(urdf, pathlib.Path) or (isinstance(urdf, str) and not urdf.lstrip("\ufeff \t\r\n").startswith("<")):
        path = pathlib.Path(urdf)
        if not path.is_file():
            if isinstance(urdf, str):
                raise ValueError(
                    f"urdf is neither XML text (it does not start with '<') nor an existing file: "
                    f"{urdf[:80]!r}; pass a path to a .urdf file, its bytes, or its XML as a str"
                )
            raise FileNotFoundError(f"URDF file not found: {str(path)!r}")
        return read_urdf_source(path.read_bytes())
    if isinstance(urdf, str):
        data = _XML_DECL.sub("", urdf.lstrip("\ufeff"), count=1).encode("utf-8")
        _parse_xml(data)
        return urdf, data
    raise TypeError(
        f"expected urdf as a path (str or pathlib.Path), bytes, or an XML str, got {type(urdf).__name__}"
    )


def _parse_xml(data: bytes):
    try:
        root = etree.fromstring(data)
    except etree.XMLSyntaxError as err:
        raise ValueError(f"urdf is not well-formed XML: {err}; check the file or string you passed") from None
    if root.tag != "robot":
        raise ValueError(
            f"expected a URDF whose root element is <robot>, got <{root.tag}>; is this a URDF file?"
        )
    return root


def parse_urdf(data: bytes) -> URDF:
    """Parse URDF bytes with ``urdf_parser_py``, silencing its "Unknown tag/attribute" noise."""
    _parse_xml(data)
    sink = io.StringIO()
    try:
        # urdf_parser_py reports unknown tags through sys.stderr.write at call time.
        with contextlib.redirect_stderr(sink), contextlib.redirect_stdout(sink):
            model = URDF.from_xml_string(data)
    except Exception as err:  # ParseError, AssertionError, ... from urdf_parser_py
        detail = " ".join(str(err).split())
        raise ValueError(f"could not parse the URDF: {type(err).__name__}: {detail}") from None
    if not model.links:
        raise ValueError("the URDF has no <link> elements; a robot needs at least a root and an end link")
    return model


def serial_path(model: URDF, end_link: str, root_link: str | None = None) -> SerialPath:
    """Extract the joint path ``root_link -> end_link`` from a parsed URDF.

    Args:
        model: parsed ``urdf_parser_py`` robot.
        end_link: name of the end-effector link.
        root_link: name of the base link; None means the URDF root.

    Raises:
        ValueError: unknown link names (the message lists the available ones), a root that is not an
            ancestor of the end link, unsupported joint types (floating, planar, mimic), zero axes,
            or no movable joint on the path.
    """
    names = [link.name for link in model.links]
    for what, name in (("end_link", end_link), ("root_link", root_link)):
        if name is not None and name not in model.link_map:
            raise ValueError(f"{what} {name!r} is not a link of this URDF; available links: {names}")
    if root_link is None:
        try:
            root_link = model.get_root()
        except AssertionError as err:
            raise ValueError(f"cannot find the URDF root: {err}; pass root_link explicitly") from None

    joints = []
    link = end_link
    while link != root_link:
        if link not in model.parent_map or len(joints) > len(model.joints):
            raise ValueError(
                f"root_link {root_link!r} is not an ancestor of end_link {end_link!r} "
                f"(walking up from {end_link!r} ended at {link!r}); pick links on one branch"
            )
        joint_name, link = model.parent_map[link]
        joints.append(model.joint_map[joint_name])
    joints.reverse()

    names_out, types, axes, fixed, limits = [], [], [], [], []
    acc = torch.eye(4, dtype=torch.float64)
    for joint in joints:
        origin = joint.origin
        acc = acc @ origin_to_matrix(
            None if origin is None else origin.xyz, None if origin is None else origin.rpy
        )
        if joint.type == "fixed":
            continue
        if joint.type not in _MOVABLE:
            raise ValueError(
                f"joint {joint.name!r} on the path {root_link!r} -> {end_link!r} has type {joint.type!r}; "
                f"only revolute, continuous, prismatic and fixed joints are supported"
            )
        if joint.mimic is not None:
            raise ValueError(
                f"joint {joint.name!r} mimics {joint.mimic.joint!r}; mimic joints are not supported"
            )
        axis = torch.tensor([1.0, 0.0, 0.0] if joint.axis is None else joint.axis, dtype=torch.float64)
        norm = float(axis.norm())
        if not norm > 0.0 or not math.isfinite(norm):
            raise ValueError(f"joint {joint.name!r} has axis {joint.axis}; expected a non-zero finite vector")
        lim = joint.limit
        if joint.type == "continuous" or lim is None or lim.lower is None or lim.upper is None:
            limits.append([-math.pi, math.pi])
        else:
            limits.append([float(lim.lower), float(lim.upper)])
        names_out.append(joint.name)
        types.append(_MOVABLE[joint.type])
        axes.append(axis / norm)
        fixed.append(acc)
        acc = torch.eye(4, dtype=torch.float64)
    fixed.append(acc)
    if not names_out:
        raise ValueError(f"no movable joint between {root_link!r} and {end_link!r}; check the link names")
    return SerialPath(
        joint_names=names_out,
        joint_types=types,
        axes=torch.stack(axes),
        fixed=torch.stack(fixed),
        limits=torch.tensor(limits, dtype=torch.float64),
        root_link=root_link,
        end_link=end_link,
    )
