"""Laser-tracker poses of an industrial arm for kinematic identification (Boby & Klimchik).

36 poses of a FANUC R-2000iC/165F-class 6-axis arm, each with the positions of three SMR targets
(spherically mounted retroreflectors) on the end effector, measured by a laser tracker in its own frame,
and the six joint values of the controller. The robot: the authors' scripts read the controller's poses in
FANUC's W, P, R convention, and the distances between the axes of :func:`sweep_axes` (312.6 mm J1-J2,
1075.0 mm J2-J3, 225.9 mm J3-J4, 1280.2 mm along J4; ``benchmarks/bench_laser_tracker.py``) are the
R-2000iC/165F catalogue's 312, 1075, 225 and 1280 mm. The poses are single-axis sweeps (one joint, or J2 with J3 = -J2, moved at a
time), designed for circle-point axis identification rather than as a random workspace sample.

**The elbow coupling.** FANUC controllers report J3 as the forearm's angle to the horizontal, not to the
upper arm: the angle between the two is ``q2 + q3`` (up to the sign convention of the chain). The J2
sweep of this file moves J2 with ``q3 = -q2`` and the targets turn rigidly about the J2 axis, which
is what that coupling predicts; a kinematic model of this arm must use it (e.g. a
:class:`~kbm_torch.robots.Robot` with ``coupling=``). The file itself holds no nominal geometric model;
the authors' identified flange-to-targets and tracker-to-robot transforms (``TransFlangtoNest0.csv``,
``TransTractoWorld0.csv``) are beside it and are not loaded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import torch

from ..calibration.registration import kabsch
from ._files import locate, verify

__all__ = ["LaserTrackerData", "load_laser_tracker", "find_sweeps", "sweep_axes", "FOLDER", "FILENAME"]

FOLDER = "laser_tracker_boby_klimchik"
FILENAME = "N1N2N3Jval.csv"
_WHERE = (
    "GitHub RABKKK/LaserTrackerPoseData4KinIdent, N1N2N3Jval.csv (commit e143dda2bf52); R. A. Boby, A. Klimchik, "
    '"Combination of Geometric and Parametric Approaches for Kinematic Identification of an Industrial Robot", RCIM'
)
_SIZE, _SHA256 = 19142, "7d3d2a860cc79ce31162e2756618f32182aad418ebd26d822c1cfac0bb36385e"
_COLUMNS = 21  # 9 target coordinates, 6 zero columns, 6 joint values
_TARGETS, _ZEROS, _JOINTS = slice(0, 9), slice(9, 15), slice(15, 21)


@dataclass(frozen=True)
class LaserTrackerData:
    """Joint values and measured target positions of a laser-tracker identification set, in file order.

    Attributes:
        theta: ``(n, 6)`` joint values of the controller [rad] (FANUC convention: see the module notes).
        targets: ``(n, 3, 3)`` positions [m] of the three targets, ``targets[i, k]`` = target ``k`` at
            pose ``i``, in the tracker's frame.
        sweep: ``(n,)`` int64 id of the sweep each pose belongs to (0, 1, ... in file order, by
            :func:`find_sweeps`): a maximal run of consecutive poses on one straight line in joint space.
        sweep_direction: ``(n_sweeps, 6)`` unit joint-space direction of each sweep (sign: towards the
            sweep's later poses); zeros for a sweep of one pose.
        name: ``"laser_tracker"``.
        source: the file the rows were read from.
        info: what the loader checked (target pair distances, checksum).
    """

    theta: torch.Tensor
    targets: torch.Tensor
    sweep: torch.Tensor
    sweep_direction: torch.Tensor
    name: str
    source: str
    info: dict = field(default_factory=dict)

    @property
    def n(self) -> int:
        """Number of poses."""
        return self.theta.shape[0]

    @property
    def dof(self) -> int:
        """Number of joints."""
        return self.theta.shape[1]

    @property
    def n_sweeps(self) -> int:
        """Number of sweeps."""
        return self.sweep_direction.shape[0]

    @property
    def positions(self) -> torch.Tensor:
        """``(n, 9)`` the three targets' positions side by side (x, y, z of target 0, then 1, then 2)."""
        return self.targets.reshape(self.n, 9)

    def swept_joint(self, sweep: int) -> int:
        """Index of the joint that moves most in sweep ``sweep`` (J2 for the J2 / J3 = -J2 sweep)."""
        return int(self.sweep_direction[sweep].abs().argmax())

    def subset(self, index: torch.Tensor) -> LaserTrackerData:
        """The poses ``index`` (``(m,)`` int or ``(n,)`` bool tensor); sweep ids and directions unchanged."""
        index = torch.as_tensor(index)
        if index.dtype == torch.bool:
            if index.shape != (self.n,):
                raise ValueError(f"expected a boolean mask of shape ({self.n},), got {tuple(index.shape)}")
        elif index.dtype not in (torch.int64, torch.int32) or index.ndim != 1:
            raise TypeError(f"expected a 1-D int64 index or a boolean mask, got {index.dtype} {tuple(index.shape)}")
        index = index.to(self.theta.device)
        return replace(self, theta=self.theta[index], targets=self.targets[index], sweep=self.sweep[index])

    def to(self, dtype=None, device=None) -> LaserTrackerData:
        """A copy with the float tensors in ``dtype`` and all tensors on ``device``."""
        f = dict(dtype=dtype, device=device)
        return replace(
            self,
            theta=self.theta.to(**f),
            targets=self.targets.to(**f),
            sweep=self.sweep.to(device=device),
            sweep_direction=self.sweep_direction.to(**f),
        )

    def __repr__(self) -> str:
        return f"LaserTrackerData(n={self.n}, dof={self.dof}, sweeps={self.n_sweeps}, source={self.source!r})"


def _check_units(path, pairs, joints_deg) -> None:
    """Refuse a whole file in other units, which the relative checks pass: targets on one end
    effector are centimetres to metres apart (in this set ~244, 245 and 349 mm), and the sweeps turn
    joints by tens of degrees."""
    got = np.asarray(pairs, dtype=float).ravel()
    if not bool(((got > 10.0) & (got < 1e4)).all()):
        raise ValueError(
            f"{path}: the median target pair distances are {np.round(got, 4).tolist()} in file units, expected "
            "millimetres (10 mm to 10 m; this set's are about 244, 245 and 349 mm): the target columns are not in mm"
        )
    if float(np.abs(joints_deg).max()) < 7.0:  # radians stay within 2 pi (J4, J6 turn +-360 deg here)
        raise ValueError(
            f"{path}: the joint columns stay within +-{float(np.abs(joints_deg).max()):.3g}, expected degrees (the "
            "sweeps turn joints by tens of degrees): the joint columns look like radians"
        )


def load_laser_tracker(
    root, *, verify_checksum: bool = True, pair_tolerance: float = 0.5e-3, dtype: torch.dtype = torch.float64
) -> LaserTrackerData:
    """The 36 laser-tracker poses of ``N1N2N3Jval.csv``: joints in radians, three targets in metres.

    The file is whitespace separated, 21 columns per pose: the x, y, z of the three targets [mm,
    tracker frame] (columns 0-8), six columns of zeros (9-14; the source's README counts them as joint
    columns) and the six joint values [deg] (15-20). The three targets sit on one rigid body, so their
    pairwise distances are the same at every pose (about 244.1, 245.1 and 349.0 mm, constant to
    0.1 mm): a pose whose distances differ from the median over all poses by more than
    ``pair_tolerance`` is a corrupt row (a mislabelled or mistyped target, a unit slip) and the loader
    raises instead of returning it.

    Args:
        root: directory holding ``laser_tracker_boby_klimchik/N1N2N3Jval.csv`` (in this repository's
            CI: ``../shared/data/external``).
        verify_checksum: compare the file's size and sha256 with the recorded ones (warns on mismatch).
        pair_tolerance: largest accepted deviation [m] of a pose's target pair distances from their
            medians (the data's own spread is 0.1 mm).
        dtype: float dtype of the returned tensors.

    Returns:
        A :class:`LaserTrackerData` (``n = 36``, six sweeps of six poses: J1, J2 with J3 = -J2, J3, J4,
        J5, J6). ``info`` holds the median pair distances and their largest deviation.

    Raises:
        FileNotFoundError: the root or the file is missing (the message says where to get it).
        ValueError: the file cannot be read as a table of 21 numeric columns, holds NaN / inf, has
            non-zero values in columns 9-14, or target pair distances that are not constant.

    Example:
        >>> d = load_laser_tracker("../shared/data/external")  # doctest: +SKIP
        >>> d.theta.shape, d.targets.shape, d.n_sweeps  # doctest: +SKIP
        (torch.Size([36, 6]), torch.Size([36, 3, 3]), 6)
    """
    if not (isinstance(pair_tolerance, (int, float)) and math.isfinite(pair_tolerance) and pair_tolerance > 0):
        raise ValueError(f"expected pair_tolerance as a finite distance > 0 in metres, got {pair_tolerance!r}")
    if not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
        raise TypeError(f"expected dtype as a floating torch.dtype, got {dtype!r}")
    path = locate(root, FOLDER, FILENAME, _WHERE)
    verified = verify(path, _SIZE, _SHA256) if verify_checksum else None
    table = _read_table(path)
    mm = torch.from_numpy(table[:, _TARGETS]).reshape(-1, 3, 3)  # (n, 3, 3) [mm]
    pairs, spread = _check_pair_distances(path, mm, pair_tolerance * 1e3)
    _check_units(path, pairs, table[:, _JOINTS])
    theta = torch.from_numpy(np.radians(table[:, _JOINTS]))  # (n, 6)
    sweep, direction = find_sweeps(theta)
    return LaserTrackerData(
        theta=theta.to(dtype),
        targets=(mm * 1e-3).to(dtype),
        sweep=sweep,
        sweep_direction=direction.to(dtype),
        name="laser_tracker",
        source=str(path),
        info={
            "rows_in_file": int(table.shape[0]),
            "sha256_verified": verified,
            "pair_distances_mm": pairs,
            "pair_distance_max_deviation_mm": spread,
            "units": "theta rad (file: deg), targets m (file: mm), tracker frame",
        },
    )


def _read_table(path) -> np.ndarray:
    try:
        table = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as err:
        raise ValueError(
            f"could not read {str(path)!r} as a whitespace-separated numeric table ({err}); it may be truncated "
            "or corrupt: get the file again (see load_laser_tracker's docstring for the source)"
        ) from err
    if table.shape[1] != _COLUMNS or table.shape[0] < 2:
        raise ValueError(
            f"expected {str(path)!r} to hold rows of {_COLUMNS} columns (9 target coordinates, 6 zeros, 6 joint "
            f"values) and at least 2 rows, got shape {table.shape}"
        )
    if not np.isfinite(table).all():
        rows = sorted({int(r) for r in np.nonzero(~np.isfinite(table))[0]})
        raise ValueError(f"{str(path)!r} holds NaN or inf in rows {rows}")
    if np.any(table[:, _ZEROS] != 0):
        rows = sorted({int(r) for r in np.nonzero(table[:, _ZEROS])[0]})
        raise ValueError(
            f"expected zeros in columns 9-14 of {str(path)!r} (the joint values are columns 15-20), got non-zero "
            f"values in rows {rows}: this is not the recorded layout"
        )
    return table


def _check_pair_distances(path, mm: torch.Tensor, tolerance_mm: float) -> tuple[list[float], float]:
    """Median distances of the target pairs (0-1, 0-2, 1-2) [mm] and their largest deviation; raises
    where a pose's distances differ from the medians by more than ``tolerance_mm``."""
    dist = torch.stack([(mm[:, i] - mm[:, j]).norm(dim=-1) for i, j in ((0, 1), (0, 2), (1, 2))], dim=1)  # (n, 3)
    median = dist.median(dim=0).values  # (3,)
    dev = (dist - median).abs()  # (n, 3)
    bad = torch.nonzero(dev.max(dim=1).values > tolerance_mm).flatten().tolist()
    if bad:
        worst = [f"row {r}: {[round(v, 3) for v in dist[r].tolist()]}" for r in bad[:5]]
        raise ValueError(
            f"the three targets of {str(path)!r} are one rigid body, but the pair distances of rows {bad} differ "
            f"from their medians {[round(v, 3) for v in median.tolist()]} mm by more than {tolerance_mm:g} mm "
            f"({'; '.join(worst)}): the file is corrupt (a mistyped or swapped target); get it again, or drop "
            "those rows from your copy"
        )
    return median.tolist(), float(dev.max())


def find_sweeps(theta: torch.Tensor, tol: float = 1e-6) -> tuple[torch.Tensor, torch.Tensor]:
    """Group poses into sweeps: maximal runs of consecutive poses whose steps all point the same way in joint space.

    Calibration data are often taken as sweeps, one joint (or one fixed combination of joints) moved at a time
    with the others still; splitting by sweep (hold one out) tests a model on a motion it has not seen.

    Args:
        theta: ``(n, dof)`` joint values in the order they were measured.
        tol: largest distance between the unit step directions of two steps of one sweep (float32 data,
            or joint values rounded in a file, may need a larger one: about 1e-4).

    Returns:
        ``sweep (n,)`` int64 ids ``0, 1, ...`` in order, and ``direction (n_sweeps, dof)``: each sweep's unit
        step direction (zeros for a sweep of one pose).

    Example:
        >>> q = torch.tensor([[0.0, 0.0], [0.1, 0.0], [0.2, 0.0], [0.2, 0.3], [0.2, 0.6]], dtype=torch.float64)
        >>> find_sweeps(q)[0].tolist()
        [0, 0, 0, 1, 1]
    """
    theta = torch.as_tensor(theta)
    if theta.ndim != 2 or theta.shape[0] < 1 or not theta.is_floating_point():
        raise ValueError(f"expected theta as a float tensor of shape (n, dof), got {theta.dtype} {tuple(theta.shape)}")
    n = theta.shape[0]
    ids = torch.zeros(n, dtype=torch.int64, device=theta.device)
    directions: list[torch.Tensor] = []
    current = None  # direction of the running sweep, None until its second pose
    for i in range(1, n):
        step = theta[i] - theta[i - 1]
        norm = float(step.norm())
        unit = step / norm if norm > 0 else step
        if current is None:
            current = unit
        elif not (norm > 0 and float((unit - current).norm()) <= tol):
            directions.append(current)
            current = None
        ids[i] = len(directions)
    directions.append(current if current is not None else torch.zeros_like(theta[0]))
    return ids, torch.stack(directions)


def sweep_axes(data: LaserTrackerData) -> dict:
    """The rotation axis of each sweep in the tracker frame, from the rigid motion of the three targets.

    Circle-point analysis, per sweep: the rigid transform ``(R_i, t_i)`` that carries the targets of the
    sweep's first pose to those of pose ``i`` (:func:`~kbm_torch.calibration.kabsch`), its axis
    direction, and the point of the axis nearest the origin (least squares of ``(I - R_i) c = t_i`` over
    the sweep, with ``w . c = 0``). The distances between consecutive axes are the arm's link lengths and offsets.

    Args:
        data: a :class:`LaserTrackerData`; sweeps of one pose are skipped (zeros).

    Returns:
        dict of ``(n_sweeps, 3)`` ``direction`` (unit, turning positively with the swept joint),
        ``(n_sweeps, 3)`` ``point`` [m] and ``(n,)`` ``rigid_residual`` [m]: the largest distance of a
        target from its rigid fit (measurement noise plus target deformation; 0 at a sweep's first pose).
    """
    f64: dict[str, Any] = dict(dtype=torch.float64, device=data.targets.device)
    t = data.targets.to(**f64)
    theta = data.theta.to(**f64)
    n_s = data.n_sweeps
    direction, point = torch.zeros(n_s, 3, **f64), torch.zeros(n_s, 3, **f64)
    residual = torch.zeros(data.n, **f64)
    eye = torch.eye(3, **f64)
    for s in range(n_s):
        rows = torch.nonzero(data.sweep == s).flatten().tolist()
        if len(rows) < 2:
            continue
        j, first = data.swept_joint(s), rows[0]
        a_rows, b_rows, axis_sum = [], [], torch.zeros(3, **f64)
        for i in rows[1:]:
            rot, trans = kabsch(t[first], t[i])
            residual[i] = (t[first] @ rot.T + trans - t[i]).norm(dim=-1).max()
            w = torch.stack((rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]))  # 2 sin(a) axis
            turn = math.sin(float(theta[i, j] - theta[first, j]))
            if abs(turn) > 0.1:  # away from 0 / 180 deg the axis direction is well determined
                axis_sum += math.copysign(1.0, turn) * w / w.norm()
            a_rows.append(eye - rot)
            b_rows.append(trans)
        direction[s] = axis_sum / axis_sum.norm()
        # (I - R_i) is singular along the axis: the extra row w . c = 0 picks the point nearest the origin
        a = torch.cat(a_rows + [direction[s][None]])  # (3 m + 1, 3)
        b = torch.cat(b_rows + [torch.zeros(1, **f64)])
        point[s] = torch.linalg.lstsq(a, b[:, None]).solution[:, 0]
    return {"direction": direction, "point": point, "rigid_residual": residual}
