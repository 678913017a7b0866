"""Independent learning of the parts (thesis Alg. 14/15, Alg. 13 for more than two parts).

Part 1 learns the measured poses ``k(theta_1, theta~_rest)``; part ``i >= 2`` learns
``k(theta~)^-1 k(.., theta_i, ..)`` with the single reference pose ``k(theta~)``. End-effector
poses only: no intermediate marker (see :mod:`kbm_torch.decomposition.exploration`).
"""

from __future__ import annotations

import torch

from .._validation import as_tensor
from ..transforms import features_to_pose, inverse_se3, pose_error, pose_to_features
from ._parts import evaluate, grid
from .exploration import ExplorationSets
from .info import IndependentFitInfo


def part_targets(sets: ExplorationSets, poses: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """Training targets of each part from poses measured at ``sets.theta``.

    Args:
        sets: the exploration.
        poses: ``(sets.n_samples, 4, 4)`` measured end-effector poses, in the order of ``sets.theta``.

    Returns:
        The ``(4, 4)`` reference pose and per part ``(n_i, 4, 4)`` target poses.
    """
    ref_pose, chunks = sets.split(poses)
    inv_ref = inverse_se3(ref_pose)
    return ref_pose, [c if i == 0 else inv_ref @ c for i, c in enumerate(chunks)]


def fit_parts(model, sets: ExplorationSets, poses, fit_kwargs: dict) -> IndependentFitInfo:
    """Fit every part of a :class:`ComposedKBM` on its targets; reset the gauge, set the reference.

    Args:
        model: the ComposedKBM (its parts are refitted in place).
        sets: the exploration, with ``sets.splits == model.splits``.
        poses: ``(sets.n_samples, 4, 4)`` measured at ``sets.theta``.
        fit_kwargs: passed to every part's ``fit`` (e.g. ``method="pls", e_max=...`` for a KBM).

    Returns:
        :class:`IndependentFitInfo`.
    """
    if tuple(sets.splits) != tuple(model.splits):
        raise ValueError(f"the exploration is for splits {sets.splits}, the model has {model.splits}")
    like = model.reference
    poses = as_tensor(poses, name="poses", like=like)
    ref = as_tensor(sets.reference, name="sets.reference", like=like)
    ref_pose, targets = part_targets(sets, poses)
    pos_err, rot_err = [], []
    for i, (part, target) in enumerate(zip(model.parts, targets)):
        angles = as_tensor(sets.part_angles(i), name="sets.parts", like=like)
        part.fit(angles, pose_to_features(target), **fit_kwargs)
        with torch.no_grad():
            dp, dr = pose_error(features_to_pose(evaluate(part, angles)), target)
        pos_err.append(dp.max())
        rot_err.append(dr.max())
    model.reset_gauge()
    model.reference.copy_(ref)
    return IndependentFitInfo(sets.counts, ref.clone(), ref_pose, torch.stack(pos_err), torch.stack(rot_err))


@torch.no_grad()
def fit_nominal(model, fk, reference: torch.Tensor, *, dtype=None, device=None) -> None:
    """Make every part reproduce the sub-kinematics of a nominal forward kinematics exactly (where the
    parts can: a KBM part does for any serial chain), with the reference ``theta~`` of independent learning.

    Part 1 gets ``k(theta_1, theta~_rest)``, part ``i >= 2`` ``k(theta~)^-1 k(.., theta_i, ..)``
    (:mod:`kbm_torch.decomposition.exploration`), each by the part's ``init_from`` (a KBM: its tensor
    grid, an exact interpolation) or, for other learners, ``fit`` on :func:`~._parts.grid`.

    Args:
        model: the ComposedKBM (parts refitted in place; gauge reset, reference set).
        fk: ``(n, dof) -> (n, 4, 4)`` poses, e.g. ``robot.pose``.
        reference: ``(dof,)`` validated reference configuration.
        dtype, device: where ``fk`` is evaluated (a robot's own dtype and device; default the model's):
            the joint angles are cast there and the targets, computed there, cast back to the model's.
    """
    like = model.reference
    at = torch.empty(0, dtype=dtype or like.dtype, device=device or like.device)  # where fk runs

    def measure(theta: torch.Tensor) -> torch.Tensor:
        poses = fk(theta.to(at))
        if not isinstance(poses, torch.Tensor) or poses.shape != (theta.shape[0], 4, 4):
            got = tuple(poses.shape) if isinstance(poses, torch.Tensor) else type(poses).__name__
            raise ValueError(f"the nominal forward kinematics must return poses ({theta.shape[0]}, 4, 4), got {got}")
        return as_tensor(poses.to(at), name="poses", like=at)

    inv_ref = inverse_se3(measure(reference[None])[0])
    for i, (part, sl, d) in enumerate(zip(model.parts, model.slices, model.splits)):

        def target(angles: torch.Tensor, i=i, sl=sl) -> torch.Tensor:
            theta = reference.expand(angles.shape[0], model.dof).clone()
            theta[:, sl] = angles.to(like)
            poses = measure(theta)
            return pose_to_features(poses if i == 0 else inv_ref @ poses).to(like)

        if callable(getattr(part, "init_from", None)):
            part.init_from(target)
        else:
            angles = grid(d, dtype=like.dtype, device=like.device)
            part.fit(angles, target(angles))
    model.reset_gauge()
    model.reference.copy_(reference)
