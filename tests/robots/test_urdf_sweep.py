"""Every URDF of example-robot-data: each root-to-leaf chain equals Pinocchio to 1e-12, or is refused by name.

For each ``*.urdf`` the installed example-robot-data ships, Pinocchio (mimic joints as ordinary joints)
gives the placement of every leaf link; ``Robot(path, leaf)`` must reproduce it at random joint values
(Pinocchio's path set through ``robot.coupling``), or refuse the chain with a ValueError that names what it
lacks (a floating/planar joint, a mimic of a joint that does not exist). Run with ``-s`` for the counts.
"""

import collections
import math

import numpy as np
import pytest
import torch

from kbm_torch.robots import Robot, example_robot_data_path
from kbm_torch.robots._urdf_parse import parse_urdf, read_urdf_source

pin = pytest.importorskip("pinocchio")

TOL = 1e-12
CONFIGS = 2
REFUSALS = {  # message fragment -> reason
    "has type 'floating'": "floating joint",
    "has type 'planar'": "planar joint",
    "which is not a joint of this URDF": "mimic of a missing joint",
}


def _files():
    try:
        base = example_robot_data_path("panda_description/urdf/panda.urdf").parents[2]
    except FileNotFoundError:
        pytest.skip("example-robot-data is not installed", allow_module_level=True)
    return base, sorted(base.rglob("*.urdf"))


def _has_movable_joint(tree, leaf):
    link = leaf
    while link in tree.parent_joint:
        joint = tree.joints[tree.parent_joint[link]]
        if joint.type != "fixed":
            return True
        link = joint.parent
    return False


def _pin_config(model, names, values):
    q = pin.neutral(model)
    for name, v in zip(names, values):
        jm = model.joints[model.getJointId(name)]
        if jm.nq == 1:
            q[jm.idx_q] = v
        else:  # continuous: (cos q, sin q)
            q[jm.idx_q], q[jm.idx_q + 1] = math.cos(v), math.sin(v)
    return q


def sweep():
    base, files = _files()
    counts, refused, failures, worst = collections.Counter(), collections.Counter(), [], 0.0
    rng = np.random.default_rng(0)
    for file in files:
        counts["files"] += 1
        try:
            model = pin.buildModelFromUrdf(str(file))
        except Exception:  # noqa: BLE001 - Pinocchio's C++ parser raises assorted errors
            counts["pinocchio refuses"] += 1
            continue
        counts["pinocchio loads"] += 1
        data = model.createData()
        _, xml = read_urdf_source(file)
        tree = parse_urdf(xml)  # must not raise: every file Pinocchio loads, we parse
        for leaf in tree.leaves():
            if not _has_movable_joint(tree, leaf):
                continue
            counts["chains"] += 1
            name = f"{file.relative_to(base)}:{leaf}"
            try:
                robot = Robot(xml, leaf, dtype=torch.float64)
            except ValueError as err:
                reason = next((r for frag, r in REFUSALS.items() if frag in str(err)), None)
                if reason is None:
                    failures.append(f"{name}: refused without a named reason: {err}")
                else:
                    refused[reason] += 1
                continue
            counts["coupled chains"] += robot.is_coupled
            frame = model.getFrameId(leaf, pin.BODY)
            lo, hi = robot.joint_limits.unbind(-1)
            err = 0.0
            for _ in range(CONFIGS):
                q = lo + (hi - lo) * torch.from_numpy(rng.random(robot.dof))
                path = (robot.coupling @ q + robot.coupling_offset).tolist()
                pin.framesForwardKinematics(model, data, _pin_config(model, robot.path_joint_names, path))
                ref = data.oMf[frame].homogeneous
                err = max(err, float(np.abs(robot.pose(q).numpy() - ref).max()))
            worst = max(worst, err)
            if err <= TOL:
                counts["matched"] += 1
            else:
                failures.append(f"{name}: pose differs from Pinocchio by {err:.3g}")
    return counts, refused, failures, worst


def test_every_example_robot_data_chain_matches_pinocchio():
    counts, refused, failures, worst = sweep()
    print(f"\nURDF sweep: {dict(counts)}, refused: {dict(refused)}, worst error {worst:.3g}")
    assert counts["files"] > 0 and counts["chains"] > 0
    assert not failures, "\n".join(failures[:20])
    assert counts["matched"] + sum(refused.values()) == counts["chains"]
    assert worst <= TOL
