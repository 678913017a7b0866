"""Read a URDF (path, bytes or XML text) and extract one serial joint path in float64.

The XML is read by :mod:`._urdf_xml` (lxml, kinematic elements only), so a URDF whose visuals,
textures or transmissions trip other parsers still loads, and the origins stay Python floats
(pytorch-kinematics 0.10 rounds them to float32). Mimic joints on the path become coupled joints,
``q_path = coupling @ q + coupling_offset`` over the independent joints ``q``.
"""

from __future__ import annotations

import math
import pathlib
import re
from dataclasses import dataclass

import torch
from lxml import etree

from .._typing import UrdfSource
from ._geometry import origin_to_matrix
from ._urdf_xml import UrdfJoint, UrdfModel, parse_root, xml_parser

_MOVABLE = {"revolute": "revolute", "continuous": "revolute", "prismatic": "prismatic"}
_XML_DECL = re.compile(r"^\s*<\?xml[^>]*\?>", re.IGNORECASE)


@dataclass
class SerialPath:
    """A serial joint path ``root_link -> end_link`` with fixed joints folded away.

    FK is ``fixed[0] @ M_1(p_1) @ fixed[1] @ ... @ M_n(p_n) @ fixed[n]`` where ``M_j`` rotates
    about (revolute) or slides along (prismatic) ``axes[j]`` in the joint's own frame, and the path
    joint values are ``p = coupling @ q + coupling_offset`` for the ``dof`` independent joints ``q``.

    Attributes:
        joint_names: the ``dof`` independent joints (mimic sources resolved), in order of first use on
            the path, root to tip.
        joint_types: ``"revolute"`` or ``"prismatic"`` per independent joint.
        limits: ``(dof, 2)`` float64 ``[lower, upper]`` of the independent joints (their own URDF limits).
        path_joint_names: the ``n_path`` movable joints on the path, root to tip.
        path_joint_types: ``"revolute"`` or ``"prismatic"`` per path joint.
        axes: ``(n_path, 3)`` float64 unit axes.
        fixed: ``(n_path + 1, 4, 4)`` float64 fixed transforms.
        coupling: ``(n_path, dof)`` float64, ``coupling[i, k]`` = multiplier of independent joint k in
            path joint i (identity without mimic joints).
        coupling_offset: ``(n_path,)`` float64 offsets.
        root_link, end_link: link names.
        path_limits: ``(n_path, 2)`` float64 ``[lower, upper]`` of each path joint (its own URDF limit).
    """

    joint_names: list[str]
    joint_types: list[str]
    limits: torch.Tensor
    path_joint_names: list[str]
    path_joint_types: list[str]
    axes: torch.Tensor
    fixed: torch.Tensor
    coupling: torch.Tensor
    coupling_offset: torch.Tensor
    root_link: str
    end_link: str
    path_limits: torch.Tensor


def read_urdf_source(urdf: UrdfSource) -> tuple[str, bytes]:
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
    raise TypeError(f"expected urdf as a path (str or pathlib.Path), bytes, or an XML str, got {type(urdf).__name__}")


def _parse_xml(data: bytes):
    try:
        root = etree.fromstring(data, xml_parser())
    except etree.XMLSyntaxError as err:
        raise ValueError(f"urdf is not well-formed XML: {err}; check the file or string you passed") from None
    if root.tag != "robot":
        raise ValueError(f"expected a URDF whose root element is <robot>, got <{root.tag}>; is this a URDF file?")
    return root


def parse_urdf(data: bytes) -> UrdfModel:
    """Parse URDF bytes into the kinematic tree (see :mod:`._urdf_xml`).

    Raises:
        ValueError: malformed XML, a root element other than ``<robot>``, or a structural error of the
            URDF (duplicate names, two parents, a cycle, unknown joint type, non-finite numbers, ...).
    """
    return parse_root(_parse_xml(data))


def _find_root(model: UrdfModel) -> str:
    if len(model.roots) != 1:
        raise ValueError(
            f"the URDF has {len(model.roots)} root links {model.roots[:10]} (links without a parent joint), "
            "expected exactly one; pass root_link explicitly"
        )
    return model.roots[0]


def _path_joints(model: UrdfModel, end_link: str, root_link: str) -> list[UrdfJoint]:
    joints, link = [], end_link
    while link != root_link:
        if link not in model.parent_joint:
            raise ValueError(
                f"root_link {root_link!r} is not an ancestor of end_link {end_link!r} "
                f"(walking up from {end_link!r} ended at {link!r}); pick links on one branch"
            )
        joint = model.joints[model.parent_joint[link]]
        joints.append(joint)
        link = joint.parent
    joints.reverse()
    return joints


def _own_limit(joint: UrdfJoint) -> list[float]:
    if joint.type == "continuous" or joint.limit is None:
        return [-math.pi, math.pi]
    return [float(joint.limit[0]), float(joint.limit[1])]


def resolve_mimic(model: UrdfModel, joint: UrdfJoint) -> tuple[UrdfJoint, float, float]:
    """Follow ``<mimic>`` links to the independent joint that drives ``joint``.

    Returns:
        ``(source, multiplier, offset)`` with ``q_joint = multiplier * q_source + offset``;
        ``(joint, 1.0, 0.0)`` for a joint without ``<mimic>``.

    Raises:
        ValueError: the mimicked joint does not exist, is not revolute/continuous/prismatic, or the
            mimic relations form a cycle.
    """
    mult, offset, current, seen = 1.0, 0.0, joint, [joint.name]
    while current.mimic is not None:
        name = current.mimic.joint
        if name not in model.joints:
            raise ValueError(
                f"joint {current.name!r} mimics {name!r}, which is not a joint of this URDF; "
                "fix its <mimic joint=...> or remove the <mimic>"
            )
        if name in seen:
            raise ValueError(
                f"the mimic joints {' -> '.join(seen + [name])} form a cycle; one of them must be independent"
            )
        mult, offset = mult * current.mimic.multiplier, mult * current.mimic.offset + offset
        current = model.joints[name]
        seen.append(name)
        if current.type not in _MOVABLE:
            raise ValueError(
                f"joint {seen[-2]!r} mimics {name!r} of type {current.type!r}; a mimic source must be "
                "revolute, continuous or prismatic"
            )
    return current, mult, offset


def serial_path(model: UrdfModel, end_link: str, root_link: str | None = None) -> SerialPath:
    """Extract the joint path ``root_link -> end_link`` from a parsed URDF.

    Args:
        model: parsed URDF (:func:`parse_urdf`).
        end_link: name of the end-effector link.
        root_link: name of the base link; None means the URDF root.

    Returns:
        a :class:`SerialPath`; mimic joints on the path are coupled to their (root) source joints.

    Raises:
        ValueError: unknown link names (the message lists the available ones), a URDF without a unique
            root when ``root_link`` is None, a root that is not an ancestor of the end link, unsupported
            joint types (floating, planar), zero axes, a broken mimic, or no movable joint on the path.
    """
    for what, name in (("end_link", end_link), ("root_link", root_link)):
        if name is not None and name not in model.child_joints:
            raise ValueError(f"{what} {name!r} is not a link of this URDF; available links: {model.link_names}")
    if root_link is None:
        root_link = _find_root(model)

    path_names, path_types, axes, fixed, rows, path_limits = [], [], [], [], [], []
    sources: dict[str, UrdfJoint] = {}
    acc = torch.eye(4, dtype=torch.float64)
    for joint in _path_joints(model, end_link, root_link):
        acc = acc @ origin_to_matrix(joint.xyz, joint.rpy)
        if joint.type == "fixed":
            continue
        if joint.type not in _MOVABLE:
            raise ValueError(
                f"joint {joint.name!r} on the path {root_link!r} -> {end_link!r} has type {joint.type!r}; "
                f"only revolute, continuous, prismatic and fixed joints are supported"
            )
        axis = torch.tensor(joint.axis, dtype=torch.float64)
        norm = float(axis.norm())
        if not norm > 0.0:
            raise ValueError(f"joint {joint.name!r} has axis {list(joint.axis)}; expected a non-zero vector")
        source, mult, offset = resolve_mimic(model, joint)
        sources.setdefault(source.name, source)
        rows.append((source.name, mult, offset))
        path_names.append(joint.name)
        path_types.append(_MOVABLE[joint.type])
        path_limits.append(_own_limit(joint))
        axes.append(axis / norm)
        fixed.append(acc)
        acc = torch.eye(4, dtype=torch.float64)
    fixed.append(acc)
    if not path_names:
        raise ValueError(f"no movable joint between {root_link!r} and {end_link!r}; check the link names")
    names = list(sources)
    coupling = torch.zeros(len(path_names), len(names), dtype=torch.float64)
    for i, (source_name, mult, _) in enumerate(rows):
        coupling[i, names.index(source_name)] = mult
    return SerialPath(
        joint_names=names,
        joint_types=[_MOVABLE[sources[n].type] for n in names],
        limits=torch.tensor([_own_limit(sources[n]) for n in names], dtype=torch.float64),
        path_joint_names=path_names,
        path_joint_types=path_types,
        axes=torch.stack(axes),
        fixed=torch.stack(fixed),
        coupling=coupling,
        coupling_offset=torch.tensor([r[2] for r in rows], dtype=torch.float64),
        root_link=root_link,
        end_link=end_link,
        path_limits=torch.tensor(path_limits, dtype=torch.float64),
    )
