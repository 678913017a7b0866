"""Read the kinematic part of a URDF into plain dataclasses (lxml, no urdf_parser_py).

Only what kinematics needs is read: ``<link name>`` (and whether it has an ``<inertial>``) and per
``<joint>`` its name, type, parent, child, ``<origin xyz rpy>``, ``<axis xyz>``, ``<limit lower upper>``
and ``<mimic joint multiplier offset>``. Everything else (visuals, collisions, materials, textures,
transmissions, gazebo, ros2_control, sensors, unknown extensions) is ignored silently, so a URDF that
urdf_parser_py refuses for an unrelated element still loads.

The document is parsed with an explicit ``etree.XMLParser(resolve_entities=False, no_network=True)``.
Structural errors (duplicate names, a link with two parents, a cycle, dangling parent/child links,
unknown joint types, non-finite or malformed numbers, ``lower > upper``) raise ``ValueError`` here,
before any chain is built.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import NoReturn

from lxml import etree

JOINT_TYPES = ("revolute", "continuous", "prismatic", "fixed", "floating", "planar")
_PREFIX = "could not parse the URDF: "
# Children of <joint> that pytorch-kinematics' urdf_parser_py may see in the stripped document.
_KEEP_IN_JOINT = {"parent", "child", "origin", "axis", "limit", "mimic"}


def xml_parser() -> etree.XMLParser:
    """The lxml parser for URDFs: no entity expansion, no network access."""
    return etree.XMLParser(resolve_entities=False, no_network=True)


@dataclass(frozen=True)
class UrdfMimic:
    """``<mimic joint=... multiplier=... offset=...>``: ``q = multiplier * q_joint + offset``."""

    joint: str
    multiplier: float = 1.0
    offset: float = 0.0


@dataclass(frozen=True)
class UrdfJoint:
    """One ``<joint>``; missing parts take the URDF defaults (origin 0, axis ``(1, 0, 0)``).

    Attributes:
        name, type, parent, child: as in the file (``type`` one of :data:`JOINT_TYPES`).
        xyz, rpy: the ``<origin>`` (metres, radians).
        axis: the ``<axis xyz>`` as given (not normalised).
        limit: ``(lower, upper)`` if the joint has a ``<limit>`` element (missing attributes are 0, the
            URDF default), else None.
        mimic: the ``<mimic>`` element, or None.
    """

    name: str
    type: str
    parent: str
    child: str
    xyz: tuple[float, float, float]
    rpy: tuple[float, float, float]
    axis: tuple[float, float, float]
    limit: tuple[float, float] | None
    mimic: UrdfMimic | None


@dataclass(frozen=True)
class UrdfModel:
    """The kinematic tree of a URDF.

    Attributes:
        name: the ``<robot name>``.
        links: link names in file order.
        joints: joints by name, in file order.
        parent_joint: child link -> the joint whose child it is (a tree: at most one per link).
        child_joints: link -> names of the joints whose parent it is, in file order.
        roots: links without a parent joint, in file order.
    """

    name: str
    links: list[str]
    joints: dict[str, UrdfJoint]
    parent_joint: dict[str, str]
    child_joints: dict[str, list[str]]
    roots: list[str]

    @property
    def link_names(self) -> list[str]:
        return list(self.links)

    def leaves(self) -> list[str]:
        """Links without child joints, in file order."""
        return [link for link in self.links if not self.child_joints[link]]


def _fail(message: str) -> NoReturn:
    raise ValueError(_PREFIX + message)


def _numbers(element: etree._Element | None, attr: str, n: int, default: tuple, where: str) -> tuple:
    text = None if element is None else element.get(attr)
    if text is None:
        return default
    parts = text.replace(",", " ").split()
    try:
        values = tuple(float(v) for v in parts)
    except ValueError:
        _fail(f"{where} {attr}={text!r} is not {n} numbers; write {n} decimal numbers separated by spaces")
    if len(values) != n:
        _fail(f"{where} {attr}={text!r} has {len(values)} numbers, expected {n}; fix the attribute")
    if not all(math.isfinite(v) for v in values):
        _fail(f"{where} {attr}={text!r} is not finite; expected {n} finite numbers (no nan/inf), fix the URDF")
    return values


def _joint(el: etree._Element) -> UrdfJoint:
    name = el.get("name")
    if not name:
        _fail(f"a <joint> (line {el.sourceline}) has no name attribute; every joint needs a unique name")
    where = f"joint {name!r}"
    kind = el.get("type")
    if kind not in JOINT_TYPES:
        _fail(f"{where} has type {kind!r}; expected one of {', '.join(JOINT_TYPES)}; fix its type attribute")
    ends = {}
    for tag in ("parent", "child"):
        sub = el.find(tag)
        link = None if sub is None else sub.get("link")
        if not link:
            _fail(f"{where} has no <{tag} link=...>; every joint needs a parent and a child link")
        ends[tag] = link
    origin = el.find("origin")
    xyz = _numbers(origin, "xyz", 3, (0.0, 0.0, 0.0), f"{where} <origin>")
    rpy = _numbers(origin, "rpy", 3, (0.0, 0.0, 0.0), f"{where} <origin>")
    axis = _numbers(el.find("axis"), "xyz", 3, (1.0, 0.0, 0.0), f"{where} <axis>")
    limit = None
    lim = el.find("limit")
    if lim is not None:
        (lower,) = _numbers(lim, "lower", 1, (0.0,), f"{where} <limit>")
        (upper,) = _numbers(lim, "upper", 1, (0.0,), f"{where} <limit>")
        if lower > upper and kind != "continuous":
            _fail(f"{where} has <limit lower={lower!r} upper={upper!r}>; expected lower <= upper, swap them")
        limit = (lower, upper)
    mimic = None
    mim = el.find("mimic")
    if mim is not None and kind != "fixed":  # a mimic on a fixed joint moves nothing (talos_reduced has some)
        source = mim.get("joint")
        if not source:
            _fail(f"{where} has a <mimic> without joint=...; name the joint it follows")
        (mult,) = _numbers(mim, "multiplier", 1, (1.0,), f"{where} <mimic>")
        (offset,) = _numbers(mim, "offset", 1, (0.0,), f"{where} <mimic>")
        mimic = UrdfMimic(source, mult, offset)
    return UrdfJoint(name, kind, ends["parent"], ends["child"], xyz, rpy, axis, limit, mimic)


def parse_root(root: etree._Element) -> UrdfModel:
    """Build a :class:`UrdfModel` from the ``<robot>`` element of a parsed document.

    Raises:
        ValueError: (message starts with "could not parse the URDF: ") duplicate link or joint names,
            unnamed links/joints, unknown joint types, missing or unknown parent/child links, a link
            with two parent joints, a cycle, malformed or non-finite numbers, ``lower > upper``,
            or no links at all.
    """
    links: list[str] = []
    seen: set[str] = set()
    joints: dict[str, UrdfJoint] = {}
    for el in root:
        if el.tag == "link":
            name = el.get("name")
            if not name:
                _fail(f"a <link> (line {el.sourceline}) has no name attribute; every link needs a unique name")
            if name in seen:
                _fail(f"link name {name!r} appears twice; link names must be unique")
            seen.add(name)
            links.append(name)
        elif el.tag == "joint":
            joint = _joint(el)
            if joint.name in joints:
                _fail(f"joint name {joint.name!r} appears twice; joint names must be unique")
            joints[joint.name] = joint
    if not links:
        raise ValueError("the URDF has no <link> elements; a robot needs at least a root and an end link")
    parent_joint: dict[str, str] = {}
    child_joints: dict[str, list[str]] = {link: [] for link in links}
    for joint in joints.values():
        for what, link in (("parent", joint.parent), ("child", joint.child)):
            if link not in seen:
                _fail(
                    f"joint {joint.name!r} has {what} link {link!r}, which is not a <link> of this URDF; "
                    "add the link or fix the joint"
                )
        if joint.child in parent_joint:
            _fail(
                f"link {joint.child!r} has two parent joints, {parent_joint[joint.child]!r} and {joint.name!r}; "
                "a URDF is a tree: give each link at most one parent joint"
            )
        parent_joint[joint.child] = joint.name
        child_joints[joint.parent].append(joint.name)
    _check_acyclic(links, joints, parent_joint)
    roots = [link for link in links if link not in parent_joint]
    return UrdfModel(root.get("name", ""), links, joints, parent_joint, child_joints, roots)


def _check_acyclic(links: list[str], joints: dict[str, UrdfJoint], parent_joint: dict[str, str]) -> None:
    done: set[str] = set()
    for start in links:
        trail: list[str] = []
        link = start
        while link in parent_joint and link not in done:
            if link in trail:
                loop = trail[trail.index(link) :] + [link]
                _fail(
                    f"the joints form a cycle through links {' -> '.join(reversed(loop))}; "
                    "a URDF must be a tree: remove one joint of the cycle"
                )
            trail.append(link)
            link = joints[parent_joint[link]].parent
        done.update(trail)


def stripped_document(root: etree._Element) -> bytes:
    """A copy of the URDF with only ``<link>`` (with its ``<inertial>``) and ``<joint>`` (parent, child,
    origin, axis, limit, mimic), for parsers such as pytorch-kinematics' urdf_parser_py that refuse
    unrelated elements (``<transmission>``, ``<texture>`` without ``filename``, ...)."""
    out = etree.Element("robot", name=root.get("name", "robot"))
    for el in root:
        if el.tag == "link":
            link = etree.SubElement(out, "link", name=el.get("name"))
            for inertial in el.findall("inertial"):
                link.append(copy.deepcopy(inertial))
        elif el.tag == "joint":
            joint = etree.SubElement(out, "joint", name=el.get("name"), type=el.get("type"))
            for sub in el:
                if sub.tag in _KEEP_IN_JOINT:
                    joint.append(copy.deepcopy(sub))
    return etree.tostring(out, xml_declaration=True, encoding="utf-8")
