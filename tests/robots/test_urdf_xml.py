"""Our lxml URDF reader: ignores non-kinematic elements, explicit parser, clear errors (issue 13 items 5, 6)."""

import math

import pytest
import torch
from lxml import etree

from kbm_torch.robots import from_urdf
from kbm_torch.robots._urdf_parse import parse_urdf, read_urdf_source
from kbm_torch.robots._urdf_xml import stripped_document


def urdf(joints, links=("a", "b", "c")):
    body = "".join(f'<link name="{n}"/>' for n in links)
    return f'<robot name="r">{body}{joints}</robot>'


def joint(name="j1", parent="a", child="b", kind="revolute", origin="", axis="0 0 1", limit='lower="-1" upper="1"'):
    lim = "" if limit is None else f'<limit {limit} effort="1" velocity="1"/>'
    return (
        f'<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
        f'{origin}<axis xyz="{axis}"/>{lim}</joint>'
    )


GOOD = urdf(joint() + joint("j2", "b", "c"))


def test_non_kinematic_elements_are_ignored_silently(recwarn, capfd):
    extras = """
      <material name="m"><texture/></material>
      <transmission name="t"><type>x</type><joint name="j1"><hardwareInterface>e</hardwareInterface></joint></transmission>
      <gazebo reference="b"><joint name="fake"/></gazebo>
      <ros2_control name="x"/><sensor name="s"/><foo:bar xmlns:foo="urn:x"/>"""
    text = GOOD.replace("</robot>", extras + "</robot>").replace(
        '<link name="b"/>',
        '<link name="b"><visual><geometry><mesh/></geometry><material name="q"><texture/></material></visual></link>',
    )
    robot = from_urdf(text, "c", dtype=torch.float64)
    assert robot.joint_names == ["j1", "j2"]
    assert robot.chain.n_joints == 2  # pytorch-kinematics gets the stripped document
    assert not recwarn.list
    out = capfd.readouterr()
    assert out.out == "" and out.err == ""


def test_stripped_document_keeps_links_joints_and_inertials():
    text = GOOD.replace('<link name="b"/>', '<link name="b"><inertial><mass value="1"/></inertial><visual/></link>')
    stripped = stripped_document(etree.fromstring(read_urdf_source(text)[1]))
    assert b"<inertial>" in stripped and b"<visual" not in stripped
    assert parse_urdf(stripped).joints == parse_urdf(text.encode()).joints


def test_urdf_entities_are_not_resolved(tmp_path):
    secret = tmp_path / "secret.txt"
    secret.write_text("0 0 1")
    text = f'<?xml version="1.0"?><!DOCTYPE robot [<!ENTITY ax SYSTEM "file://{secret}">]>' + urdf(joint(axis="&ax;"))
    # resolve_entities=False: an external entity is never read from disk; libxml2 refuses it in an attribute
    with pytest.raises(ValueError, match=r"not well-formed XML: Attribute references external entity 'ax'"):
        from_urdf(text.encode(), "b")


@pytest.mark.parametrize("where", ["xyz", "rpy"])
@pytest.mark.parametrize("bad", ["nan", "inf", "-inf"])
def test_urdf_rejects_nan_origin(where, bad):
    origin = f'<origin {where}="0 {bad} 0"/>'
    with pytest.raises(ValueError, match=rf"joint 'j1' <origin> {where}='0 {bad} 0' is not finite; expected 3 finite"):
        from_urdf(urdf(joint(origin=origin)), "b")


def test_urdf_rejects_nan_axis_and_limit():
    with pytest.raises(ValueError, match=r"joint 'j1' <axis> xyz='0 nan 1' is not finite"):
        from_urdf(urdf(joint(axis="0 nan 1")), "b")
    with pytest.raises(ValueError, match=r"joint 'j1' <limit> upper='inf' is not finite"):
        from_urdf(urdf(joint(limit='lower="0" upper="inf"')), "b")


def test_urdf_rejects_malformed_numbers():
    with pytest.raises(ValueError, match=r"xyz='0 0' has 2 numbers, expected 3"):
        from_urdf(urdf(joint(axis="0 0")), "b")
    with pytest.raises(ValueError, match=r"xyz='0 zero 1' is not 3 numbers"):
        from_urdf(urdf(joint(axis="0 zero 1")), "b")


def test_urdf_rejects_lower_above_upper():
    with pytest.raises(ValueError, match=r"joint 'j1' has <limit lower=1.0 upper=-1.0>; expected lower <= upper"):
        from_urdf(urdf(joint(limit='lower="1" upper="-1"')), "b")


def test_urdf_rejects_two_parents():
    text = urdf(joint() + joint("j2", "c", "b"))
    with pytest.raises(ValueError, match=r"link 'b' has two parent joints, 'j1' and 'j2'; a URDF is a tree"):
        from_urdf(text, "b")


@pytest.mark.parametrize("root", [None, "a"])
def test_urdf_rejects_cycle(root):
    text = urdf(joint("j0", "a", "b") + joint("j2", "b", "c") + joint("j3", "c", "d"), links=("a", "b", "c", "d"))
    cyclic = urdf(joint("j1", "b", "c") + joint("j2", "c", "d") + joint("j3", "d", "b"), links=("a", "b", "c", "d"))
    from_urdf(text, "d", root)  # the tree loads
    with pytest.raises(ValueError, match=r"the joints form a cycle through links .*; a URDF must be a tree"):
        from_urdf(cyclic, "d", root)


def test_urdf_rejects_duplicate_names():
    with pytest.raises(ValueError, match=r"link name 'b' appears twice"):
        from_urdf(urdf(joint(), links=("a", "b", "b")), "b")
    with pytest.raises(ValueError, match=r"joint name 'j1' appears twice"):
        from_urdf(urdf(joint() + joint("j1", "b", "c")), "b")


def test_urdf_rejects_missing_links():
    with pytest.raises(ValueError, match=r"joint 'j1' has child link 'zz', which is not a <link> of this URDF"):
        from_urdf(urdf(joint(child="zz")), "b")
    with pytest.raises(ValueError, match=r"joint 'j1' has parent link 'zz'"):
        from_urdf(urdf(joint(parent="zz")), "b")
    with pytest.raises(ValueError, match=r"joint 'j1' has no <child link=...>"):
        from_urdf(urdf('<joint name="j1" type="fixed"><parent link="a"/></joint>'), "b")


def test_urdf_rejects_unknown_joint_type():
    with pytest.raises(
        ValueError, match=r"joint 'j1' has type 'hinge'; expected one of revolute, continuous, prismatic"
    ):
        from_urdf(urdf(joint(kind="hinge")), "b")


def test_urdf_needs_a_unique_root_without_root_link():
    text = urdf(joint(), links=("a", "b", "c"))  # c is a second root
    with pytest.raises(ValueError, match=r"the URDF has 2 root links \['a', 'c'\].*pass root_link explicitly"):
        from_urdf(text, "b")
    assert from_urdf(text, "b", "a").dof == 1


def test_limit_defaults():
    # <limit> without lower/upper: the URDF default 0; no <limit>: [-pi, pi]; continuous: [-pi, pi]
    text = urdf(joint(limit="") + joint("j2", "b", "c", limit=None))
    robot = from_urdf(text, "c", dtype=torch.float64)
    torch.testing.assert_close(robot.joint_limits, torch.tensor([[0.0, 0.0], [-math.pi, math.pi]], dtype=torch.float64))
