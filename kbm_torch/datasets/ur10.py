"""UR10 pick-and-place of a 5 kg object (Polydoros, Nalpantidis & Krueger, IROS 2015)."""

from __future__ import annotations

import torch

from ._files import load_mat, locate, mat_table, verify
from ._types import DynamicsData
from .differencing import estimate_dt

_WHERE = (
    "bitbucket.org/athapoly/datasets (Polydoros et al., IROS 2015), or GitHub "
    "woutervandijk0/Inverse_dynamics_learning, Data/InverseDynamics/URpickNplace.mat (commit 3e6d5f77a015)"
)
UR_JOINT_NAMES = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
)


def load_ur10(root, *, verify_checksum: bool = True) -> DynamicsData:
    """UR10, 12,349 rows of one pick-and-place recording: q [rad], qd, qdd, tau (columns 0-5, 6-11, 12-17, 18-23).

    The file's second variable ``urPicknPlaceHyper`` (2,000 rows) is a subset of these rows and is
    not loaded. ``dt`` is estimated from consecutive rows (trapezoidal identity, ~0.008 s = 125 Hz,
    the UR controller rate).

    Args:
        root: directory holding ``ur10_pickplace_polydoros/URpickNplace.mat``.
        verify_checksum: compare size and sha256 with PROVENANCE.txt (warns on mismatch).

    Returns:
        :class:`DynamicsData` (float64), one trajectory (id 0), ``joint_names`` of the UR URDF.
    """
    path = locate(root, "ur10_pickplace_polydoros", "URpickNplace.mat", _WHERE)
    verified = (
        verify(path, 2755288, "47aa0fab415c8a7d835901efd3caeb8554e7a80e53a1609bf99fbacc52863c7a")
        if verify_checksum
        else None
    )
    a = mat_table(path, load_mat(path), "urPicknPlace", 24)
    traj = torch.zeros(a.shape[0], dtype=torch.int64)
    dt, res, pairs = estimate_dt(a[:, 0:6], a[:, 6:12], traj)
    return DynamicsData(
        q=a[:, 0:6],
        qd=a[:, 6:12],
        qdd=a[:, 12:18],
        tau=a[:, 18:24],
        trajectory=traj,
        dt=dt,
        name="ur10",
        joint_names=UR_JOINT_NAMES,
        source=str(path),
        info={
            "rows_in_file": int(a.shape[0]),
            "sha256_verified": verified,
            "dt_estimate_s": dt,
            "dt_relative_residual": res,
            "dt_pairs": pairs,
            "dt_method": "least squares of q(t+1) - q(t) = dt (qd(t) + qd(t+1)) / 2 over consecutive rows",
        },
    )
