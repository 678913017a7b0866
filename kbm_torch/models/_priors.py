"""Prior mean functions from anything a user has: a robot, a kinematics model, a callable or a KBM.

:func:`prior_function` turns a prior into a checked callable ``theta (n, dof) -> (n, out)``:

- a :class:`~kbm_torch.robots.Robot` or any :class:`~kbm_torch.kinematics.KinematicsModel`: its
  ``position`` for 3 outputs, its pose as the 12 features ``[R | p]`` (row-major) for 12;
- a KBM (or any ``nn.Module``): its ``forward``;
- any other callable: itself (e.g. a calibrated model's ``predict``, a registered nominal model).

Every call's result is checked: a tensor of shape ``(n, out)``, finite.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any, cast

import torch

from ..exceptions import PriorOutsideSpaceWarning
from ..transforms import pose_to_features

PriorFunction = Callable[[torch.Tensor], torch.Tensor]


def _describe(prior: Any) -> str:
    return getattr(prior, "__qualname__", None) or type(prior).__name__


def prior_function(prior: Any, dof: int, out_features: int) -> PriorFunction:
    """A checked callable ``theta (n, dof) -> (n, out_features)`` of ``prior`` (see the module docstring).

    Raises:
        TypeError: ``prior`` is not callable and no kinematics model.
        ValueError: a kinematics model of another dof, or a pose prior for a width other than 3 / 12.
    """
    model_dof = getattr(prior, "dof", None)
    if isinstance(model_dof, int) and model_dof != dof:
        raise ValueError(f"the prior has dof = {model_dof}, the model {dof}: pass a prior of the same joints")
    fn: PriorFunction
    if isinstance(prior, torch.nn.Module) and getattr(prior, "out_features", None) == out_features:
        fn = prior  # a KBM (or any module) of the same outputs: its forward, raw features included
    elif hasattr(prior, "position") and hasattr(prior, "pose"):  # a Robot, ComposedKBM, any kinematics model
        if out_features == 3:
            fn = prior.position
        elif out_features == 12:
            pose = prior.pose

            def fn(theta: torch.Tensor) -> torch.Tensor:
                return pose_to_features(pose(theta))

        else:
            raise ValueError(
                f"a kinematics prior gives positions (3 outputs) or poses (12), this model has {out_features} "
                "outputs: pass a callable theta -> (n, out_features) instead"
            )
    elif callable(prior):
        fn = prior
    else:
        raise TypeError(
            f"prior must be a Robot, a kinematics model, a KBM or a callable theta -> (n, {out_features}), "
            f"got {type(prior).__name__}"
        )
    name = _describe(prior)
    # a Robot computes in its own dtype and on its own device: evaluate there, return in theta's
    own = getattr(prior, "dtype", None)
    own = own if isinstance(own, torch.dtype) and not isinstance(prior, torch.nn.Module) else None
    where = getattr(prior, "device", None)
    where = (
        torch.device(where)
        if isinstance(where, (str, torch.device)) and not isinstance(prior, torch.nn.Module)
        else None
    )

    def checked(theta: torch.Tensor) -> torch.Tensor:
        x = fn(theta.to(dtype=own or theta.dtype, device=where or theta.device))
        if isinstance(x, torch.Tensor):
            x = x.to(dtype=theta.dtype, device=theta.device)
        if not isinstance(x, torch.Tensor):
            raise TypeError(f"the prior {name} must return a tensor, got {type(x).__name__}")
        want = (theta.shape[0], out_features)
        if tuple(x.shape) != want:
            raise ValueError(
                f"the prior {name} returned shape {tuple(x.shape)} for {theta.shape[0]} samples, expected {want}"
            )
        if not bool(torch.isfinite(x).all()):
            raise ValueError(f"the prior {name} returned NaN or inf: check it at the given joint angles")
        return x

    return checked


def projection_check(model: torch.nn.Module, fn: PriorFunction, *, points: int = 64, stacklevel: int = 2) -> float:
    """Largest difference of a projected prior ``model`` from ``fn`` at ``points`` random angles
    (seeded, in the model's joint limits), relative to ``fn``'s largest magnitude there; a
    :class:`~kbm_torch.exceptions.PriorOutsideSpaceWarning` above ``1e-6``."""
    limits = cast(torch.Tensor, model.joint_limits).double()
    gen = torch.Generator(device="cpu").manual_seed(0)
    u = torch.rand(points, limits.shape[0], generator=gen, dtype=torch.float64).to(limits.device)
    theta = limits[:, 0] + u * (limits[:, 1] - limits[:, 0])
    want = fn(theta).double()
    got = model(theta).double()
    rel = float((got - want).abs().amax() / want.abs().amax().clamp_min(1e-300))
    if rel > 1e-6:
        warnings.warn(
            f"prior_mean is not in this KBM's function space: its interpolation on the tensor grid differs from it "
            f"by {rel:.2g} of its magnitude at random angles, so the fit starts from that projection. Use "
            "KernelKBM(prior=..., order=...) to keep the prior as given (e.g. order=2 for gravity compliance).",
            PriorOutsideSpaceWarning,
            stacklevel=stacklevel + 1,
        )
    return rel
