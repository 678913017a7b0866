"""URDF fuzzing: random well-formed trees load and agree with Pinocchio; malformed ones raise
ValueError (never a Robot with NaN positions)."""

from __future__ import annotations

import copy
import math

import pytest
import torch
from hypothesis import event, given
from hypothesis import strategies as st
from prop_strategies import UTree, floats, prop, seeds, uniform, urdf_trees

from kbm_torch.robots import from_urdf

pin = pytest.importorskip("pinocchio")

F64 = torch.float64


def _pinocchio(xml: str, robot, q: torch.Tensor, end_link: str):
    """Pose ``(4, 4)`` and geometric Jacobian ``(6, dof)`` of ``end_link`` by Pinocchio, with ``robot``'s
    joint values mapped by joint name (continuous joints take ``(cos, sin)``; joints off the path stay
    at the neutral configuration). The Jacobian is LOCAL_WORLD_ALIGNED: ``(v; w)`` of the frame origin
    in base axes, the convention of kbm_torch.kinematics."""
    model = pin.buildModelFromXML(xml)
    data = model.createData()
    qp = pin.neutral(model)
    cols = []
    for name, v in zip(robot.joint_names, q.tolist()):
        joint = model.joints[model.getJointId(name)]
        if joint.nq == 2:
            qp[joint.idx_q : joint.idx_q + 2] = [math.cos(v), math.sin(v)]
        else:
            qp[joint.idx_q] = v
        cols.append(joint.idx_v)
    frame = model.getFrameId(end_link, pin.BODY)
    pin.framesForwardKinematics(model, data, qp)
    pose = torch.tensor(data.oMf[frame].homogeneous, dtype=F64)
    jac = pin.computeFrameJacobian(model, data, qp, frame, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
    jac = torch.tensor(jac, dtype=F64).reshape(6, model.nv)  # eigenpy returns a vector when nv == 1
    return pose, jac[:, cols]


@pytest.mark.parametrize("chain", [True, False], ids=["chain", "tree"])
@prop(40)
@given(data=st.data(), seed=seeds)
def test_random_trees_match_pinocchio(chain, data, seed):
    tree = data.draw(urdf_trees(chain=chain), label="tree")
    xml = tree.xml()
    end = data.draw(st.sampled_from(tree.movable_ends()), label="end_link")
    robot = from_urdf(xml, end, dtype=F64)
    path = [j for j in tree.path(end) if j.kind != "fixed"]
    event(f"{len(path)} movable joints on the path")
    event("branched" if len({j.parent for j in tree.joints}) < len(tree.joints) else "chain")
    for j in path:
        event(f"path has {j.kind}")
    assert robot.joint_names == [j.name for j in path]
    assert robot.joint_types == ["prismatic" if j.kind == "prismatic" else "revolute" for j in path]
    for j, lim in zip(path, robot.joint_limits.tolist()):
        assert lim == ([-math.pi, math.pi] if j.kind == "continuous" else j.limit)
    q = uniform((4, robot.dof), -math.pi, math.pi, seed)
    poses, jacs = robot.pose_and_jacobian(q)
    assert bool(torch.isfinite(poses).all())
    for k in range(q.shape[0]):
        pose, jac = _pinocchio(xml, robot, q[k], end)
        torch.testing.assert_close(poses[k], pose, atol=1e-12, rtol=0)
        torch.testing.assert_close(jacs[k], jac, atol=1e-12, rtol=0)
    # XML normalises tabs and newlines in attribute values to spaces (urdfdom does not): same robot
    other = copy.deepcopy(tree)
    other.sep = data.draw(st.sampled_from(("\t", "\n", " \t\n ")), label="separator")
    assert torch.equal(from_urdf(other.xml(), end, dtype=F64).pose(q), poses)


# ------------------------------------------------------------------ malformed documents
DEFECTS = (
    "nonfinite origin",
    "nonfinite axis",
    "nonfinite limit",
    "missing parent element",
    "missing child element",
    "unknown parent link",
    "unknown child link",
    "duplicate link name",
    "duplicate joint name",
    "two parents",
    "cycle",
    "lower > upper",
    "zero axis on the path",
    "unknown joint type",
    "garbage XML",
    "wrong root tag",
    "unknown end link",
)
NONFINITE = ("nan", "NaN", "inf", "-inf", "Infinity", "1e999")


def _nonfinite_triple(data, label):
    v = ["0.1", "0.2", "0.3"]
    v[data.draw(st.integers(0, 2), label=f"{label} slot")] = data.draw(st.sampled_from(NONFINITE), label=label)
    return " ".join(v)


def _malformed(tree: UTree, data, defect: str) -> tuple[str, str, str]:
    """(defect, xml, end_link) of one defect injected into a well-formed tree."""
    end = data.draw(st.sampled_from(tree.movable_ends()), label="end_link")
    path = tree.path(end)
    n = len(tree.joints)
    pick = lambda label: data.draw(st.integers(0, n - 1), label=label)
    on_path = lambda label: tree.joints.index(data.draw(st.sampled_from(path), label=label))
    o = {}
    t = copy.deepcopy(tree)
    if defect == "nonfinite origin":
        o[(pick("joint"), data.draw(st.sampled_from(("xyz", "rpy")), label="attr"))] = _nonfinite_triple(data, "value")
    elif defect == "nonfinite axis":
        o[(pick("joint"), "axis")] = _nonfinite_triple(data, "value")
    elif defect == "nonfinite limit":
        o[(pick("joint"), data.draw(st.sampled_from(("lower", "upper")), label="attr"))] = data.draw(
            st.sampled_from(NONFINITE), label="value"
        )
    elif defect in ("missing parent element", "missing child element"):
        o[(pick("joint"), "no_parent" if "parent" in defect else "no_child")] = True
    elif defect in ("unknown parent link", "unknown child link"):
        o[(pick("joint"), "parent" if "parent" in defect else "child")] = "no_such_link"
    elif defect == "duplicate link name":
        t.links.append(t.links[data.draw(st.integers(0, len(t.links) - 1), label="link")])
        t.order.append(("link", len(t.links) - 1))
    elif defect == "duplicate joint name":
        i = pick("joint")
        o[(i, "name")] = t.joints[(i + 1) % n].name if n > 1 else t.joints[i].name
        if n == 1:  # a second joint of that name to a new leaf
            t.links.append("extra_leaf")
            t.order.append(("link", len(t.links) - 1))
            t.joints.append(copy.deepcopy(t.joints[0]))
            t.joints[-1].parent, t.joints[-1].child = t.links[0], "extra_leaf"
            t.order.append(("joint", len(t.joints) - 1))
    elif defect == "two parents":
        child = data.draw(st.sampled_from(t.links[1:]), label="child")
        extra = copy.deepcopy(t.joints[0])
        extra.name, extra.parent, extra.child = "extra_joint", t.links[0], child
        t.joints.append(extra)
        t.order.append(("joint", len(t.joints) - 1))
    elif defect == "cycle":
        # a joint from a link back to the root: every link then has one parent, and there is a loop
        extra = copy.deepcopy(t.joints[0])
        extra.name, extra.parent, extra.child = (
            "closing_joint",
            data.draw(st.sampled_from(t.links), label="from"),
            t.links[0],
        )
        t.joints.append(extra)
        t.order.append(("joint", len(t.joints) - 1))
    elif defect == "lower > upper":
        movable = [i for i, j in enumerate(t.joints) if j.kind in ("revolute", "prismatic")]
        if not movable:
            i = on_path("joint")
            t.joints[i].kind = "revolute"
        else:
            i = data.draw(st.sampled_from(movable), label="joint")
        lo = data.draw(floats(-3.0, 3.0), label="lower")
        t.joints[i].limit = [lo, lo - data.draw(floats(1e-6, 2.0), label="gap")]
    elif defect == "zero axis on the path":
        i = tree.joints.index(data.draw(st.sampled_from([j for j in path if j.kind != "fixed"]), label="joint"))
        o[(i, "axis")] = "0 0 0"
    elif defect == "unknown joint type":
        o[(pick("joint"), "type")] = data.draw(st.sampled_from(("revolut", "hinge", "", "Fixed")), label="type")
    elif defect == "unknown end link":
        end = "no_such_link"
    xml = t.xml(o)
    if defect == "garbage XML":
        how = data.draw(st.sampled_from(("truncate", "insert", "not xml")), label="how")
        if how == "truncate":
            xml = xml[: data.draw(st.integers(1, xml.rindex("</robot>")), label="cut")]
        elif how == "insert":
            k = data.draw(st.integers(0, len(xml) - 1), label="at")
            xml = xml[:k] + data.draw(st.sampled_from(("<&", "<<", "&;<")), label="junk") + xml[k:]
        else:
            xml = data.draw(
                st.sampled_from(("<", "<robot", "<robot name='x'>", "<robot><link name='a'/>")), label="text"
            )
    elif defect == "wrong root tag":
        tag = data.draw(st.sampled_from(("robott", "sdf", "Robot", "model")), label="tag")
        xml = xml.replace("<robot ", f"<{tag} ", 1).replace("</robot>", f"</{tag}>")
    return defect, xml, end


@pytest.mark.parametrize("defect", DEFECTS)
@prop(10)
@given(tree=urdf_trees(), data=st.data(), seed=seeds)
def test_malformed_urdf_raises_value_error(defect, tree, data, seed):
    defect, xml, end = _malformed(tree, data, defect)
    try:
        robot = from_urdf(xml, end, dtype=F64)
    except ValueError:
        return
    q = uniform((3, robot.dof), -math.pi, math.pi, seed)
    pos = robot.position(q)
    pytest.fail(f"{defect}: from_urdf returned {robot!r} (positions finite: {bool(torch.isfinite(pos).all())})\n{xml}")


@prop(80)
@given(tree=urdf_trees(max_joints=4), data=st.data(), seed=seeds)
def test_mutated_urdf_raises_value_error_or_has_finite_positions(tree, data, seed):
    """Random character edits of a well-formed document: ValueError, or a Robot with finite poses."""
    xml = tree.xml()
    for _ in range(data.draw(st.integers(1, 3), label="edits")):
        k = data.draw(st.integers(0, len(xml) - 1), label="at")
        ch = data.draw(st.sampled_from(list("0123456789.-+eE naif\"'<>/=&;") + ["nan", "inf", "1e999"]), label="char")
        if data.draw(st.booleans(), label="replace"):
            xml = xml[:k] + ch + xml[k + 1 :]
        else:
            xml = xml[:k] + ch + xml[k:]
    end = data.draw(st.sampled_from(tree.links), label="end_link")
    try:
        robot = from_urdf(xml, end, dtype=F64)
    except ValueError:
        event("ValueError")
        return
    event("loaded")
    q = uniform((3, robot.dof), -math.pi, math.pi, seed)
    pose = robot.pose(q)
    assert bool(torch.isfinite(pose).all()), f"non-finite pose from\n{xml}"
