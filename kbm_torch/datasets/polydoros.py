"""KUKA LWR and Baxter trajectories of Polydoros & Nalpantidis (IROS 2016): q, qd, tau and the next state."""

from __future__ import annotations

import re

import torch

from ._files import load_mat, locate, mat_table, verify
from ._types import DynamicsData
from .differencing import central_difference, estimate_dt

_WHERE = (
    "bitbucket.org/athapoly/datasets (Polydoros & Nalpantidis, IROS 2016), or GitHub "
    "woutervandijk0/Inverse_dynamics_learning, Data/ForwardDynamics/{file} (commit 3e6d5f77a015)"
)
_SETS = {
    "kuka": dict(
        folder="kuka_lwr_fd_polydoros",
        file="KukaDirectDynamics.mat",
        prefix="kukatraj",
        size=1425632,
        sha256="b66131278f6b3e325b614f05d90e6a180a4f658606f1f554d8c832939cb5ff9d",
    ),
    "baxter": dict(
        folder="baxter_fd_polydoros",
        file="BaxterDirectDynamics.mat",
        prefix="baxtertraj",
        size=2376509,
        sha256="19a2e0e28fb4fb85375de36205dbc1272cabdc6f3bad452544fbaf93a6c1f087",
    ),
}


def _load(name: str, root, ends: str, check: bool) -> DynamicsData:
    spec = _SETS[name]
    path = locate(root, spec["folder"], spec["file"], _WHERE.format(file=spec["file"]))
    verified = verify(path, spec["size"], spec["sha256"]) if check else None
    mats = load_mat(path)
    keys = sorted(
        (k for k in mats if re.fullmatch(spec["prefix"] + r"\d+", k)), key=lambda k: int(k[len(spec["prefix"]) :])
    )
    if not keys:
        raise ValueError(f"{str(path)!r} holds no variables named {spec['prefix']}<k>; found {sorted(mats)}")
    blocks = [mat_table(path, mats, k, 35, "q, qd, tau, q(t+1), qd(t+1)") for k in keys]
    a = torch.cat(blocks)  # (n, 35)
    traj = torch.cat(
        [torch.full((b.shape[0],), int(k[len(spec["prefix"]) :]), dtype=torch.int64) for k, b in zip(keys, blocks)]
    )
    q, qd, tau, q_next, qd_next = a[:, 0:7], a[:, 7:14], a[:, 14:21], a[:, 21:28], a[:, 28:35]
    dt, res, pairs = estimate_dt(q, qd, traj, q_next, qd_next)
    qdd, keep = central_difference(qd, dt, traj, qd_next=qd_next, ends=ends)
    info = {
        "dt_estimate_s": dt,
        "dt_relative_residual": res,
        "dt_pairs": pairs,
        "dt_method": "least squares of q(t+1) - q(t) = dt (qd(t) + qd(t+1)) / 2 over all rows (next-state columns)",
        "qdd_method": f"central differences of qd within each trajectory, qd(t+1) from the next-state columns; ends={ends!r}",
        "rows_in_file": int(a.shape[0]),
        "rows_dropped": int((~keep).sum()),
        "trajectories": [int(k[len(spec["prefix"]) :]) for k in keys],
        "sha256_verified": verified,
    }
    return DynamicsData(
        q=q[keep],
        qd=qd[keep],
        qdd=qdd[keep],
        tau=tau[keep],
        trajectory=traj[keep],
        dt=dt,
        name=name,
        joint_names=None,
        source=str(path),
        info=info,
    )


def load_kuka(root, *, ends: str = "drop", verify_checksum: bool = True) -> DynamicsData:
    """KUKA LWR pick-and-place trajectories (10 recordings, 20,068 rows, 7 joints), as inverse dynamics.

    The file gives q, qd, tau and the next q, qd; accelerations are not given. The sample period is
    estimated from the data (:func:`~kbm_torch.datasets.differencing.estimate_dt`; 0.0100 s) and
    ``qdd`` is the central difference of ``qd`` within each trajectory (``qd(t+1)`` from the next-state
    columns, so only each trajectory's first row lacks a neighbour: dropped, or one-sided with
    ``ends="one_sided"``).

    Args:
        root: directory holding ``kuka_lwr_fd_polydoros/KukaDirectDynamics.mat``.
        ends: ``"drop"`` (default) or ``"one_sided"`` for each trajectory's first row.
        verify_checksum: compare size and sha256 with PROVENANCE.txt (warns on mismatch).

    Returns:
        :class:`DynamicsData` (float64), ``trajectory`` = the file's trajectory number (1..10),
        ``info`` with the dt estimate and the rows dropped.
    """
    return _load("kuka", root, ends, verify_checksum)


def load_baxter(root, *, ends: str = "drop", verify_checksum: bool = True) -> DynamicsData:
    """Baxter (one arm, 7 joints) pick-and-place trajectories (10 recordings, 19,295 rows), as inverse dynamics.

    Same layout and processing as :func:`load_kuka` (sample period estimated: 0.0100 s). The file does
    not say which arm; the benchmark compares both arms of the Baxter URDF against the data.

    Args:
        root: directory holding ``baxter_fd_polydoros/BaxterDirectDynamics.mat``.
        ends: ``"drop"`` (default) or ``"one_sided"`` for each trajectory's first row.
        verify_checksum: compare size and sha256 with PROVENANCE.txt (warns on mismatch).

    Returns:
        :class:`DynamicsData` (float64), as :func:`load_kuka`.
    """
    return _load("baxter", root, ends, verify_checksum)
