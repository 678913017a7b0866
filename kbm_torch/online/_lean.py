"""The basis row of one sample, in few operations: the per-sample core of the online learners.

A control loop calls the learner once per sample, so the cost is the number of operations, not
their arithmetic (at ``dof = 7`` a sample is ``~2 * 3**7 * out`` multiply-adds: microseconds).
The row is kept as its two halves (joints ``0..h-1`` and ``h..dof-1``, :func:`~kbm_torch.basis.split_point`):
the basis row is their Kronecker product ``high (x) low``, the prediction is
``low^T (high^T C)`` (``C`` viewed as ``(3**(dof-h), 3**h * out)``) and the NLMS / Kalman steps are
rank-one updates of that view, so the ``3**dof`` row itself is never formed.

Two back ends with the same arithmetic:

- ``numpy`` (CPU tensors): NumPy views that share the model's memory. At ~20 small operations
  per sample the per-operation dispatch decides the cost, and NumPy's is several times lower than
  torch's (``benchmarks/bench_online.py`` section 5a times the same NLMS step on both back ends).
- ``torch`` (any device, e.g. CUDA): the same operations on tensors.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from .. import basis

_NUMPY_DTYPES = (torch.float32, torch.float64)


def backend_for(tensor: torch.Tensor, backend: str) -> str:
    """``"numpy"`` or ``"torch"`` for a model buffer, resolving ``backend="auto"``."""
    if backend not in ("auto", "numpy", "torch"):
        raise ValueError(f"expected backend as 'auto', 'numpy' or 'torch', got {backend!r}")
    numpy_ok = tensor.device.type == "cpu" and tensor.dtype in _NUMPY_DTYPES
    if backend == "numpy" and not numpy_ok:
        raise ValueError(
            f"backend='numpy' needs a float32/float64 model on the CPU, this one is {tensor.dtype} on "
            f"{tensor.device}: use backend='torch' (or 'auto')"
        )
    if backend == "auto":
        return "numpy" if numpy_ok else "torch"
    return backend


class RowHalves:
    """Per-joint basis and the two halves of the basis row of one configuration.

    Args:
        matrices: ``(dof, 3, 3)`` per-joint maps from the joint features to the basis (the model's
            ``matrices`` for Bernstein rows; identities for the plain ``(1, cos, sin)`` rows).
        prismatic: ``(dof,)`` bool mask or None; stroke: ``(dof, 2)`` (with ``prismatic``).
        backend: ``"numpy"`` or ``"torch"``.
    """

    def __init__(
        self,
        matrices: torch.Tensor,
        prismatic: torch.Tensor | None,
        stroke: torch.Tensor | None,
        backend: str,
    ) -> None:
        self.dof = int(matrices.shape[0])
        self.h = basis.split_point(self.dof)
        self.n_low, self.n_high = 3**self.h, 3 ** (self.dof - self.h)
        self.backend = backend
        dt, dev = matrices.dtype, matrices.device
        self.prismatic = None if prismatic is None or not bool(prismatic.any()) else prismatic.to(dev)
        self.stroke = None if self.prismatic is None else stroke.to(dtype=dt, device=dev)  # type: ignore[union-attr]
        # (1, cos t, sin t) = cos(t * (0, 1, 1) - (0, 0, pi/2)): two operations for all joints
        mask = torch.tensor([0.0, 1.0, 1.0], dtype=dt, device=dev)
        shift = torch.tensor([0.0, 0.0, math.pi / 2], dtype=dt, device=dev)
        index = basis.half_index(self.dof)
        ext = torch.ones(3 * self.dof + 1, dtype=dt, device=dev)  # the per-joint values, then a 1
        # arrays of the back end (NumPy or torch)
        self._m: Any
        self._mask: Any
        self._shift: Any
        self._ext: Any
        self._index: Any
        if backend == "numpy":
            self._m = matrices.detach().numpy().copy()
            self._mask, self._shift = mask.numpy(), shift.numpy()
            self._ext, self._index = ext.numpy(), index.numpy()
        else:
            self._m = matrices.detach().clone()
            self._mask, self._shift = mask, shift
            self._ext, self._index = ext, index.to(dev)

    def features(self, theta):
        """``(dof,) -> (dof, 3)`` joint features (an array or a tensor, as the back end)."""
        if self.prismatic is None:
            if self.backend == "numpy":
                return np.cos(theta[:, None] * self._mask - self._shift)
            return torch.cos(torch.addcmul(-self._shift, theta[:, None], self._mask))
        t = torch.as_tensor(theta)
        f = basis.joint_features(t, self.prismatic, self.stroke.to(t))  # type: ignore[union-attr]
        return f.numpy() if self.backend == "numpy" else f

    def joint_basis(self, theta):
        """``(dof,) -> (dof, 3)``: per-joint basis values."""
        f = self.features(theta)
        if self.backend == "numpy":
            return np.matmul(self._m, f[:, :, None])[:, :, 0]
        return torch.bmm(self._m, f[:, :, None])[:, :, 0]

    def halves(self, theta):
        """``(low (3**h,), high (3**(dof-h),))`` of one configuration ``(dof,)``: one gather of the
        per-joint values (and a trailing 1 that pads the shorter half) and one product."""
        pj = self.joint_basis(theta)
        ext = self._ext
        ext[:-1] = pj.reshape(-1)
        both = ext[self._index].prod(0)
        return both[: self.n_low], both[self.n_low :]


def to_numpy(value: Any, dtype: Any) -> np.ndarray:
    """An input as an array of ``dtype``: a CPU tensor's own memory where it already has that dtype
    (no copy), anything else converted."""
    if isinstance(value, torch.Tensor):
        try:
            arr = value.numpy()
        except (RuntimeError, TypeError):  # requires grad, another device, or a dtype NumPy lacks
            arr = value.detach().cpu().to(torch.float64).numpy()
        return arr.astype(dtype, copy=False)
    return np.asarray(value, dtype)


def control_points_of(model: Any) -> Any:
    """The model's control-point tensor: a buffer, or a parameter after ``trainable()``."""
    cp = model._buffers.get("control_points")
    return cp if cp is not None else model._parameters.get("control_points")


def as_array(t: torch.Tensor, backend: str):
    """The back end's view of a model buffer (shares memory)."""
    return t.detach().numpy() if backend == "numpy" else t.detach()


def numpy_nlms_step(lean: LeanKBM, lr: float):
    """The whole NLMS step of an all-revolute KBM on the NumPy back end, as one closure over
    preallocated arrays (every attribute lookup and call that can be done once is done here):
    ``step(theta, x) -> r`` (the error before the update) or None, with nothing changed, when the
    step is not finite. The same arithmetic as :meth:`LeanKBM.predict` + :meth:`LeanKBM.nlms`.
    """
    rows = lean.rows
    dof, n_low, out = rows.dof, rows.n_low, lean.out
    m = rows._m  # (dof, 3, 3): b_j = m[j, :, 0] + m[j, :, 1] cos + m[j, :, 2] sin
    dt = m.dtype
    # per-joint basis of all joints at once: ext[:3 dof] = w @ (cos t, sin t) + b0
    w = np.zeros((3 * dof, 2 * dof), dtype=dt)
    for j in range(dof):
        w[3 * j : 3 * j + 3, j] = m[j, :, 1]
        w[3 * j : 3 * j + 3, dof + j] = m[j, :, 2]
    b0 = m[:, :, 0].reshape(-1).copy()
    shift = np.concatenate((np.zeros(dof), np.full(dof, math.pi / 2))).astype(dt).reshape(2, dof)
    ext, index, view = rows._ext, rows._index, lean.view
    body = ext[:-1]
    ger = _ger(view.dtype)
    isfinite = math.isfinite

    view_t = view.T  # Fortran-ordered: BLAS updates it in place

    dot, cos, add = np.dot, np.cos, np.add  # (np.dot is ~0.3 us cheaper per call than @ here)

    def step(theta: np.ndarray, x: np.ndarray):
        add(dot(w, cos(theta - shift).ravel()), b0, out=body)
        both = ext[index].prod(0)
        low, high = both[:n_low], both[n_low:]
        r = x - dot(low, dot(high, view).reshape(n_low, out))
        gain = lr / float(dot(high, high) * dot(low, low))
        if not isfinite(gain * float(r.sum())):
            return None
        u = (low[:, None] * r).ravel()
        if ger is None or u.dtype != view.dtype or high.dtype != view.dtype:
            np.add(view, gain * np.multiply.outer(high, u), out=view)
        else:
            ger(gain, u, high, a=view_t, overwrite_a=1)
        return r

    return step


class LeanKBM:
    """A KBM's control points as the back end's ``(3**(dof-h), 3**h * out)`` view (sharing the
    model's memory) with its :class:`RowHalves`: prediction and the NLMS step of one sample."""

    def __init__(self, model: Any, backend: str) -> None:
        self.model = model
        self.cp = model.control_points
        self.rows = RowHalves(model.matrices, getattr(model, "prismatic", None), model.stroke, backend)
        self.backend = backend
        self.out = int(model.out_features)
        if not self.cp.is_contiguous():  # pragma: no cover - the models keep them contiguous
            raise ValueError("OnlineNLMS needs contiguous control points (a reshape would copy them)")
        shape = (self.rows.n_high, self.rows.n_low * self.out)
        arr = as_array(self.cp, backend)
        self.view = arr.reshape(shape) if backend == "numpy" else arr.view(shape)  # contiguous: no copy
        self.buffers = model._buffers
        self.fitted, self.fitted_version = model._buffers["fitted"], -1  # (replaced only with the control points)
        if backend == "numpy":
            _ger(self.view.dtype)  # import SciPy's BLAS now, not inside the first timed step

    def stale(self) -> bool:
        """Whether the model's control points are no longer the tensor this view shares (a buffer,
        or a parameter after ``trainable()``)."""
        return control_points_of(self.model) is not self.cp

    def touch(self) -> None:
        """After an update, as ``partial_fit`` does: no posterior behind the changed control points, and
        the model fitted (checked by version counters and dict lookups: cheap per sample)."""
        b = self.buffers
        if b.get("posterior_cov") is not None or b.get("kernel_chol") is not None:
            self.model._clear_posterior()
        fitted = self.fitted
        if fitted._version != self.fitted_version:  # e.g. a load_state_dict of an unfitted checkpoint
            fitted.fill_(True)
            self.fitted_version = fitted._version

    def predict(self, theta):
        """``(prediction (out,), low, high)`` of one configuration (the back end's arrays)."""
        low, high = self.rows.halves(theta)
        if self.backend == "numpy":
            return low @ (high @ self.view).reshape(low.shape[0], self.out), low, high
        return low @ (high @ self.view).view(low.shape[0], self.out), low, high

    def nlms(self, low, high, r, lr: float) -> bool:
        """``C += lr * phi r^T / |phi|^2`` with ``phi = high (x) low``; False (and no change) when the
        step is not finite."""
        s = r * (lr / ((high @ high) * (low @ low)))
        if self.backend == "numpy":
            if not math.isfinite(s.sum()):
                return False
            rank_one_update(self.view, high, (low[:, None] * s).ravel())
            return True
        if not math.isfinite(float(s.sum())):
            return False
        self.view.addr_(high, torch.outer(low, s).flatten())
        return True


_GER: dict = {}


def _ger(dtype):
    """BLAS ``?ger`` (SciPy, imported on first use: SciPy is optional), or None."""
    if not _GER:
        try:
            from scipy.linalg.blas import dger, sger
        except ImportError:  # pragma: no cover - SciPy is installed with the test extras
            dger = sger = None
        _GER.update({np.dtype(np.float64): dger, np.dtype(np.float32): sger})
    return _GER.get(dtype)


def rank_one_update(c: np.ndarray, a: np.ndarray, b: np.ndarray) -> None:
    """``c += outer(a, b)`` in place for a C-contiguous 2-D array ``c`` (BLAS ``?ger`` where SciPy is there)."""
    ger = _ger(c.dtype)
    if ger is None or a.dtype != c.dtype or b.dtype != c.dtype:
        c += np.multiply.outer(a, b)
        return
    ger(1.0, b, a, a=c.T, overwrite_a=1)  # c^T is Fortran-ordered: c^T += b a^T
