"""Checks of a KBM checkpoint before anything is copied (a refused load leaves the model as it was)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import torch

from .. import basis
from ._kbm_kernel import KERNEL_BUFFERS

if TYPE_CHECKING:
    from .kbm import KBM


def _check_buffers(model: KBM, state_dict: Mapping[str, Any], prefix: str) -> None:
    """Refuse a state dict this model cannot take whole (checked before anything is copied, so a
    refused load leaves the model as it was): no extra state (dof / outputs / variant), another
    structure, non-finite tensors, or derived buffers (``matrices``) that do not follow from the
    hyperparameters (``alpha``, ``variant``)."""
    mine = {k: v for k, v in state_dict.items() if k.startswith(prefix) and "." not in k[len(prefix) :]}
    if not mine:
        return
    extra = state_dict.get(prefix + "_extra_state")
    if extra is None:
        raise ValueError(
            "corrupt or foreign checkpoint: it has no '_extra_state' (dof, out_features, variant), so it "
            "cannot be checked against this KBM; save it with KBM.state_dict() and load it whole"
        )
    model.set_extra_state(extra)  # raises on another structure, changes nothing
    for key, value in mine.items():
        name = key[len(prefix) :]
        if isinstance(value, torch.Tensor) and value.is_floating_point() and not bool(torch.isfinite(value).all()):
            raise ValueError(f"corrupt checkpoint: {name} contains NaN or inf")
        current = model._buffers.get(name, model._parameters.get(name))
        if name in KERNEL_BUFFERS:  # sized by the checkpoint's own samples: checked by _prepare_kernel_load
            continue
        if isinstance(current, torch.Tensor) and isinstance(value, torch.Tensor) and value.shape != current.shape:
            # torch would copy the other tensors and report this one afterwards: refuse it first
            raise ValueError(
                f"corrupt or mismatched checkpoint: {name} has shape {tuple(value.shape)}, expected "
                f"{tuple(current.shape)} for this KBM"
            )
    stroke = state_dict.get(prefix + "stroke")
    if (
        stroke is not None
        and model.has_prismatic
        and not bool(
            (stroke[model.prismatic.to(stroke.device), 1] > stroke[model.prismatic.to(stroke.device), 0]).all()
        )
    ):
        raise ValueError("corrupt checkpoint: a prismatic joint's stroke has low >= high")
    alpha, mats = state_dict.get(prefix + "alpha"), state_dict.get(prefix + "matrices")
    if alpha is None or mats is None:
        return  # strict loading reports the missing key
    if alpha.shape != model.alpha.shape or mats.shape != model.matrices.shape:
        raise ValueError(
            f"corrupt checkpoint: alpha {tuple(alpha.shape)} / matrices {tuple(mats.shape)}, expected "
            f"{tuple(model.alpha.shape)} / {tuple(model.matrices.shape)}"
        )
    a = alpha.detach().to("cpu", torch.float64)
    if model.variant == "bezier":
        basis.check_alpha(a)
        expected = basis.bezier_matrix(a)
    else:
        expected = basis.spline_matrix(dtype=torch.float64).expand(model.dof, 3, 3)
    expected = basis.joint_type_matrices(expected, model.prismatic.cpu())  # Bernstein rows of prismatic joints
    # rounding of the stored alpha and matrices: ~eps of their dtype (float16: 1e-3), amplified a little
    tol = max(1e-10, 64 * torch.finfo(mats.dtype).eps)
    if model.variant == "spline" and not torch.allclose(
        a, model.alpha.detach().to("cpu", torch.float64), rtol=tol, atol=tol
    ):
        raise ValueError("corrupt checkpoint: a spline KBM's 'alpha' is fixed at pi/3, the file holds another value")
    if not torch.allclose(mats.detach().to("cpu", torch.float64), expected, rtol=tol, atol=tol):
        raise ValueError(
            "corrupt checkpoint: 'matrices' do not follow from 'alpha' and the variant (they are derived "
            "from them); the file was altered or damaged, refit or use an intact checkpoint"
        )


def check_kbm_checkpoint(model: KBM, state_dict: Mapping[str, Any], prefix: str) -> None:
    """Refuse a state dict ``model`` cannot take whole: another structure (extra state), non-finite
    tensors, wrong shapes, derived buffers that do not follow from the hyperparameters, or control
    points of another size. Raises ``ValueError``; changes nothing."""
    _check_buffers(model, state_dict, prefix)
    key = prefix + "control_points"
    if key in state_dict:
        cp = state_dict[key]
        if not isinstance(cp, torch.Tensor) or cp.shape != model.control_points.shape:
            got = tuple(cp.shape) if isinstance(cp, torch.Tensor) else type(cp).__name__
            raise ValueError(
                f"corrupt or mismatched checkpoint: control_points {got}, expected "
                f"{tuple(model.control_points.shape)} for dof={model.dof}, out_features={model.out_features}"
            )
        if not bool(torch.isfinite(cp).all()):
            raise ValueError("corrupt checkpoint: control_points contain NaN or inf")
