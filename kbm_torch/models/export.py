"""Export a fitted KBM: a lean inference module for TorchScript, torch.export, torch.compile and ONNX.

:class:`KBMInference` evaluates the same map as :meth:`KBM.forward` (``basis.joint_basis`` followed
by the meet-in-the-middle ``basis.contract``) with only elementwise ops, ``flatten``, ``reshape`` and
``matmul``: no input validation, no chunk loop, no data-dependent control flow. The number of joints
and the split point are Python ints fixed at construction, so the per-joint tensor-product loops
unroll under tracing (torch.export, ONNX) and compile as static loops under ``torch.jit.script``.
"""

from __future__ import annotations

import os
import warnings
from typing import TYPE_CHECKING, Any

import torch
from torch import nn

from .. import basis
from .kbm import KBM, NotFittedError


class KBMInference(nn.Module):
    """Prediction-only KBM ``(..., dof) -> (..., out_features)``, friendly to every exporter.

    Build it with :func:`to_inference` (or :meth:`from_kbm`). It holds a snapshot of the model's
    ``control_points (3**dof, out_features)`` and ``matrices (dof, 3, 3)``: refitting the KBM later
    does not change it. Inputs are not checked: ``theta`` must be finite radians with the buffers'
    dtype and device and a last dimension of ``dof``.

    An exported graph (:func:`export_program`, :func:`save_onnx`) is traced for the rank of its example
    input, by default ``(B, dof)`` with a dynamic ``B``; feed other batch shapes through a reshape:
    ``program.module()(theta.reshape(-1, dof)).reshape(*theta.shape[:-1], out_features)``.

    Prismatic joints (``KBM(joint_types=...)``) take the features ``(1, s, s**2)`` of
    ``s = (d - centre) / half_width`` of their stroke (:func:`kbm_torch.basis.joint_features`),
    selected by ``torch.where`` on a fixed mask: the graph has no branch either way.

    Args:
        control_points: ``(3**dof, out_features)`` fitted control points.
        matrices: ``(dof, 3, 3)`` per-joint maps from the joint features to the normalised basis.
        prismatic: ``(dof,)`` bool mask of prismatic joints (None: all revolute).
        stroke: ``(dof, 2)`` strokes ``[low, high]`` (needed with ``prismatic``).

    Example:
        >>> import torch
        >>> from kbm_torch import KBM
        >>> from kbm_torch.models.export import to_inference
        >>> from kbm_torch.robots import thesis_arm
        >>> arm = thesis_arm(3, dtype=torch.float64)
        >>> model = KBM(3, 3, dtype=torch.float64).init_from(arm.position)
        >>> lean = to_inference(model)
        >>> theta = torch.rand(5, 3, dtype=torch.float64)
        >>> bool((lean(theta) - model.predict(theta)).abs().max() < 1e-12)
        True
    """

    if TYPE_CHECKING:  # buffers (registered in __init__); not at runtime, where TorchScript reads annotations
        control_points: torch.Tensor
        matrices: torch.Tensor
        prismatic: torch.Tensor
        stroke_centre: torch.Tensor
        stroke_half: torch.Tensor

    def __init__(
        self,
        control_points: torch.Tensor,
        matrices: torch.Tensor,
        prismatic: torch.Tensor | None = None,
        stroke: torch.Tensor | None = None,
    ) -> None:
        super().__init__()
        dof = matrices.shape[0]
        if matrices.shape != (dof, 3, 3) or dof < 1:
            raise ValueError(f"expected matrices of shape (dof, 3, 3), got {tuple(matrices.shape)}")
        if control_points.dim() != 2 or control_points.shape[0] != 3**dof:
            raise ValueError(
                f"expected control_points of shape ({3**dof}, out_features) for dof={dof}, "
                f"got {tuple(control_points.shape)}"
            )
        self.dof = int(dof)
        self.out_features = int(control_points.shape[1])
        self.split = int(basis.split_point(dof))  # joints 0..split-1: low half of the contraction
        # TorchScript's int ** int is a float: keep the sizes as ints
        self.n_low = 3**self.split
        self.n_high = 3 ** (dof - self.split)
        self.register_buffer("control_points", control_points.detach().clone())
        self.register_buffer("matrices", matrices.detach().clone())
        self.has_prismatic = bool(prismatic is not None and bool(torch.as_tensor(prismatic).any()))
        if self.has_prismatic:
            if stroke is None or tuple(stroke.shape) != (dof, 2) or tuple(torch.as_tensor(prismatic).shape) != (dof,):
                raise ValueError(f"expected prismatic of shape ({dof},) and stroke of shape ({dof}, 2)")
            lo, hi = stroke[:, 0].detach(), stroke[:, 1].detach()
            mask = torch.as_tensor(prismatic, dtype=torch.bool, device=matrices.device)
            # revolute rows: centre 0, half-width 1 (unused), so the division never sees a bad stroke
            centre = torch.where(mask, (lo + hi) / 2, torch.zeros_like(lo)).to(matrices)
            half = torch.where(mask, (hi - lo) / 2, torch.ones_like(lo)).to(matrices)
        else:
            mask = torch.zeros(dof, dtype=torch.bool, device=matrices.device)
            centre = torch.zeros(dof, dtype=matrices.dtype, device=matrices.device)
            half = torch.ones(dof, dtype=matrices.dtype, device=matrices.device)
        self.register_buffer("prismatic", mask)
        self.register_buffer("stroke_centre", centre)
        self.register_buffer("stroke_half", half)

    @classmethod
    def from_kbm(cls, model: KBM) -> KBMInference:
        """Snapshot a fitted :class:`KBM`; raises :class:`NotFittedError` for an unfitted one."""
        if not isinstance(model, KBM):
            raise TypeError(f"expected a fitted KBM, got {type(model).__name__}")
        if not bool(model.fitted):
            raise NotFittedError(
                "cannot export an unfitted KBM: call fit(), partial_fit(), init_linear() or init_from() first"
            )
        if getattr(model, "has_prismatic", False):
            return cls(model.control_points, model.matrices, model.prismatic, model.stroke)
        return cls(model.control_points, model.matrices)

    def extra_repr(self) -> str:
        return f"dof={self.dof}, out_features={self.out_features}"

    def _load_from_state_dict(self, state_dict: dict[str, Any], prefix: str, *args: Any, **kwargs: Any) -> None:
        # state dicts from before joint types: all-revolute defaults; the prismatic branch follows the
        # loaded mask (a plain flag, so that TorchScript / export see no data-dependent branch)
        mask = state_dict.get(prefix + "prismatic")
        if mask is None:
            state_dict[prefix + "prismatic"] = torch.zeros_like(self.prismatic)
            state_dict.setdefault(prefix + "stroke_centre", torch.zeros_like(self.stroke_centre))
            state_dict.setdefault(prefix + "stroke_half", torch.ones_like(self.stroke_half))
        elif isinstance(mask, torch.Tensor) and mask.shape == self.prismatic.shape:
            self.has_prismatic = bool(mask.any())
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def forward(self, theta: torch.Tensor) -> torch.Tensor:
        """Predict the KBM output.

        Args:
            theta: ``(..., dof)`` joint angles in radians.

        Returns:
            ``(..., out_features)``.
        """
        flat = theta.reshape(-1, self.dof)  # (B, dof)
        trig = torch.stack((torch.ones_like(flat), torch.cos(flat), torch.sin(flat)), dim=-1)  # (B, dof, 3)
        if self.has_prismatic:  # basis.joint_features: (1, s, s^2) of the normalised stroke coordinate
            s = (flat - self.stroke_centre) / self.stroke_half  # (B, dof)
            poly = torch.stack((torch.ones_like(s), s, s * s), dim=-1)
            trig = torch.where(self.prismatic.unsqueeze(-1), poly, trig)
        phi = (self.matrices * trig.unsqueeze(-2)).sum(-1)  # (B, dof, 3), basis.joint_basis
        # basis.contract: tensor products of both halves, one GEMM in the middle. Products start
        # from ones so that dof = 1 (empty low half) needs no branch.
        ones = torch.ones_like(flat[:, :1])  # (B, 1)
        high = ones
        for j in range(self.split, self.dof):
            high = (phi[:, j].unsqueeze(-1) * high.unsqueeze(-2)).flatten(1)  # (B, 3**(j-split+1))
        low = ones
        for j in range(0, self.split):
            low = (phi[:, j].unsqueeze(-1) * low.unsqueeze(-2)).flatten(1)  # (B, 3**(j+1))
        coeffs = self.control_points.reshape(self.n_high, self.n_low * self.out_features)
        t = (high @ coeffs).reshape(-1, self.n_low, self.out_features)  # (B, 3**split, out)
        out = (low.unsqueeze(1) @ t).squeeze(1)  # (B, out)
        return out.reshape(list(theta.shape[:-1]) + [self.out_features])


def to_inference(model: KBM | KBMInference) -> KBMInference:
    """The lean inference module of a fitted KBM (a :class:`KBMInference` passes through).

    Args:
        model: a fitted :class:`KBM`.

    Returns:
        :class:`KBMInference` on the model's device and dtype, in eval mode.

    Raises:
        NotFittedError: the model has no control points yet.
    """
    if isinstance(model, KBMInference):
        return model
    return KBMInference.from_kbm(model).eval()


def _example(lean: KBMInference, example_batch: torch.Tensor | None) -> torch.Tensor:
    cp = lean.control_points
    if example_batch is None:
        return torch.zeros(4, lean.dof, dtype=cp.dtype, device=cp.device)
    x = torch.as_tensor(example_batch)
    if x.dim() != 2 or x.shape[1] != lean.dof:
        raise ValueError(f"expected example_batch of shape (B, {lean.dof}), got {tuple(x.shape)}")
    if x.shape[0] < 2:
        # torch.export specialises sizes 0 and 1, so such an example would fix the batch size
        raise ValueError(f"example_batch needs at least 2 rows for a dynamic batch size, got {x.shape[0]}")
    return x.to(dtype=cp.dtype, device=cp.device)


def export_program(
    model: KBM | KBMInference, example_batch: torch.Tensor | None = None, *, dynamic_batch: bool = True
) -> torch.export.ExportedProgram:
    """``torch.export`` the inference graph of a fitted KBM.

    Save and reload it with ``torch.export.save`` / ``torch.export.load``; run it with
    ``program.module()(theta)``.

    Args:
        model: a fitted :class:`KBM` (or its :class:`KBMInference`).
        example_batch: ``(B, dof)`` example angles, ``B >= 2``; default zeros of batch 4.
        dynamic_batch: export ``B`` as a dynamic dimension (``torch.export.Dim``); otherwise the
            program accepts only the example's batch size.

    Returns:
        ``ExportedProgram`` mapping ``(B, dof) -> (B, out_features)``.
    """
    lean = to_inference(model)
    x = _example(lean, example_batch)
    shapes = {"theta": {0: torch.export.Dim("batch")}} if dynamic_batch else None
    return torch.export.export(lean, (x,), dynamic_shapes=shapes)


def save_onnx(
    model: KBM | KBMInference,
    path: str | os.PathLike[str],
    *,
    example_batch: torch.Tensor | None = None,
    opset_version: int = 17,
    dynamic_batch: bool = True,
) -> None:
    """Write the inference graph of a fitted KBM to an ONNX file.

    The graph has one input ``theta (B, dof)`` and one output ``x (B, out_features)`` in the model's
    dtype (float64 models stay float64; onnxruntime runs them on CPU). It uses the TorchScript-based
    exporter (``dynamo=False``), which needs no ``onnxscript``.

    Args:
        model: a fitted :class:`KBM` (or its :class:`KBMInference`).
        path: the ``.onnx`` file to write.
        example_batch: ``(B, dof)`` example angles, ``B >= 2``; default zeros of batch 4.
        opset_version: ONNX opset.
        dynamic_batch: make ``B`` a dynamic axis named ``"batch"``.
    """
    lean = to_inference(model)
    x = _example(lean, example_batch)
    axes = {"theta": {0: "batch"}, "x": {0: "batch"}} if dynamic_batch else None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(
            lean,
            (x,),
            os.fspath(path),
            input_names=["theta"],
            output_names=["x"],
            opset_version=opset_version,
            dynamic_axes=axes,
            dynamo=False,
        )


def script(model: KBM | KBMInference) -> torch.jit.ScriptModule:
    """``torch.jit.script`` the inference module of a fitted KBM.

    ``torch.jit`` is deprecated in torch 2.13 and warns on use; this function silences that
    ``DeprecationWarning``. The scripted module accepts any ``(..., dof)``; save it with
    ``torch.jit.save`` and reload with ``torch.jit.load``.

    Args:
        model: a fitted :class:`KBM` (or its :class:`KBMInference`).

    Returns:
        ``ScriptModule`` mapping ``(..., dof) -> (..., out_features)``.
    """
    lean = to_inference(model)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        return torch.jit.script(lean)
