"""The SARCOS inverse-dynamics test set (GPML book, Rasmussen & Williams 2006)."""

from __future__ import annotations

import torch

from ._files import load_mat, locate, mat_table, verify
from ._types import DynamicsData

_WHERE = (
    "www.gaussianprocess.org/gpml/data/ (sarcos_inv_test.mat), or GitHub probml/pmtkdata, "
    "path sarcos_inv_test.mat (commit 1f3ffa3d21a3)"
)


def load_sarcos(root, *, verify_checksum: bool = True) -> DynamicsData:
    """SARCOS 7-dof arm, the 4,449-row inverse-dynamics **test** file (the 44,484-row training file is not included).

    Columns: 0-6 q [rad], 7-13 qd, 14-20 qdd, 21-27 tau. The rows are not a uniformly sampled
    sequence (consecutive rows do not satisfy ``q(t+1) - q(t) ~ dt qd``), so ``dt`` is None; they are
    kept in file order, where neighbouring rows are still correlated.

    Args:
        root: directory holding ``sarcos/sarcos_inv_test.mat``.
        verify_checksum: compare size and sha256 with PROVENANCE.txt (warns on mismatch).

    Returns:
        :class:`DynamicsData` (float64), one trajectory (id 0).
    """
    path = locate(root, "sarcos", "sarcos_inv_test.mat", _WHERE)
    verified = (
        verify(path, 996776, "161a59b5c3b4f4b404584323f181607b2acbe620eb134dc720760dc3f38f5cec")
        if verify_checksum
        else None
    )
    a = mat_table(path, load_mat(path), "sarcos_inv_test", 28)
    return DynamicsData(
        q=a[:, 0:7],
        qd=a[:, 7:14],
        qdd=a[:, 14:21],
        tau=a[:, 21:28],
        trajectory=torch.zeros(a.shape[0], dtype=torch.int64),
        dt=None,
        name="sarcos",
        joint_names=None,
        source=str(path),
        info={
            "rows_in_file": int(a.shape[0]),
            "sha256_verified": verified,
            "note": "test file only; the training file sarcos_inv.mat is not available here",
        },
    )
