"""NLMS on a KBM, one sample per call, at control-loop rates.

:meth:`KBM.partial_fit` validates and converts every call, materialises the basis rows in chunks
and records the fit (~100-500 us per sample at ``dof = 7``). :class:`OnlineNLMS` does that work
once, when it is built, and then runs the same update (thesis eq. 4.9,
:func:`~kbm_torch.solvers.nlms_sequence`) on the model's own control points in place, through the
row halves of :mod:`kbm_torch.online._lean`: the result equals ``partial_fit`` sample by sample to
round-off (tested).

What each call still checks: the shapes of ``theta`` and ``x``, that the model's control points are
still the tensor the learner writes to (a refit, ``load_state_dict``, ``.to()`` or ``trainable()``
replaces it: then build a new learner), and that the update is finite (a NaN / inf angle or target
raises a ``ValueError`` and leaves the model as it was). Values are converted to the model's dtype
(and, for the ``torch`` back end, device).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from ..solvers.fit_options import check_incremental_options
from ..solvers.nlms import IncrementalInfo
from ._lean import LeanKBM, backend_for, numpy_nlms_step, to_numpy


def _require_kbm(model: Any, what: str) -> None:
    needed = ("control_points", "matrices", "dof", "out_features", "fitted")
    if not all(hasattr(model, name) for name in needed):
        raise TypeError(f"{what} learns a KBM (kbm_torch.KBM), got {type(model).__name__}")


class OnlineNLMS:
    """Per-sample NLMS on a :class:`~kbm_torch.KBM`, updating its control points in place.

    Args:
        model: the KBM to learn (fitted or not; an unfitted one starts from zeros, as ``partial_fit``).
        lr: step size nu in (0, 2); 1 reproduces each sample right after its update.
        backend: ``"auto"`` (NumPy views for a float CPU model, torch otherwise), ``"numpy"`` or
            ``"torch"``.

    Example:
        >>> import torch
        >>> from kbm_torch import KBM
        >>> from kbm_torch.online import OnlineNLMS
        >>> model = KBM(2, 3, dtype=torch.float64)
        >>> learner = OnlineNLMS(model, lr=1.0)
        >>> theta, x = torch.tensor([0.3, -0.2], dtype=torch.float64), torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
        >>> error = learner.step(theta, x)  # the error before the update
        >>> [round(v, 12) for v in model.predict(theta).tolist()]
        [1.0, 2.0, 3.0]
    """

    method = "nlms"

    def __init__(self, model: Any, *, lr: float = 1.0, backend: str = "auto") -> None:
        _require_kbm(model, "OnlineNLMS")
        lr, _ = check_incremental_options("nlms", loss="squared", loss_scale=None, lr=lr, passes=1)
        self.model, self.lr = model, float(lr)
        self.backend = backend_for(model.control_points, backend)
        self._lean = LeanKBM(model, self.backend)
        self._cp = model.control_points
        self._theta_shape, self._x_shape = (int(model.dof),), (int(model.out_features),)
        revolute = self._lean.rows.prismatic is None
        self._fast = numpy_nlms_step(self._lean, self.lr) if self.backend == "numpy" and revolute else None
        self.dof, self.out = int(model.dof), int(model.out_features)
        self.dtype, self.device = model.control_points.dtype, model.control_points.device
        self._np_dtype = np.float64 if self.dtype == torch.float64 else np.float32
        if self._fast is not None:
            self.step = self._fast_step()  # type: ignore[method-assign]  # the same contract, fewer lookups
        self.n_samples = 0  # steps taken
        self._unsynced = 0
        model._clear_posterior()  # the control points leave any posterior behind (as partial_fit)
        model.fit_info_ = IncrementalInfo.after(getattr(model, "fit_info_", None), "nlms", 0)

    # ----------------------------------------------------------------- per sample
    def _inputs(self, theta: Any, x: Any) -> tuple[Any, Any]:
        t: Any
        v: Any
        if self.backend == "numpy":
            t, v = to_numpy(theta, self._np_dtype), to_numpy(x, self._np_dtype)
        else:
            t = torch.as_tensor(theta).to(device=self.device, dtype=self.dtype)
            v = torch.as_tensor(x).to(device=self.device, dtype=self.dtype)
        if t.shape != (self.dof,) or v.shape != (self.out,):
            raise ValueError(
                f"expected one sample: theta of shape ({self.dof},) and x of shape ({self.out},), got "
                f"{tuple(t.shape)} and {tuple(v.shape)}; for batches use KBM.partial_fit or run_stream"
            )
        return t, v

    def step(self, theta: Any, x: Any) -> torch.Tensor:
        """One NLMS update from one sample; returns the prediction error ``x - f(theta)`` before it, ``(out,)``.

        Args:
            theta: ``(dof,)`` joint angles (radians; metres for prismatic joints).
            x: ``(out,)`` the measured outputs.
        """
        return self._step(theta, x)

    def _fast_step(self):
        """:meth:`step` of an all-revolute CPU model as a closure (every lookup done once)."""
        fast, lean = self._fast, self._lean
        assert fast is not None
        tshape, xshape, from_numpy, learner = self._theta_shape, self._x_shape, torch.from_numpy, self
        stale, touch, dtype = lean.stale, lean.touch, self._np_dtype
        buffers, fitted = lean.buffers, lean.fitted

        def step(theta: Any, x: Any) -> torch.Tensor:
            if stale():
                return learner._step(theta, x)  # raises: the model was replaced
            try:  # CPU tensors without grad: their memory as arrays, no copy
                t, v = theta.numpy(), x.numpy()
            except (AttributeError, RuntimeError, TypeError):
                t, v = learner._inputs(theta, x)
            if t.shape != tshape or v.shape != xshape:
                t, v = learner._inputs(theta, x)  # raises with the shapes
            if t.dtype != dtype or v.dtype != dtype:
                t, v = t.astype(dtype), v.astype(dtype)
            r = fast(t, v)
            if r is None:
                learner._refuse(t, v)
            if (
                fitted._version != lean.fitted_version
                or buffers.get("posterior_cov") is not None
                or buffers.get("kernel_chol") is not None
            ):
                touch()  # (inlined test: the common case costs two lookups)
            learner.n_samples += 1
            learner._unsynced += 1
            return from_numpy(r)

        step.__doc__ = OnlineNLMS.step.__doc__
        return step

    def _step(self, theta: Any, x: Any) -> torch.Tensor:
        """:meth:`step` on the general route (prismatic joints, the torch back end, a replaced model)."""
        lean = self._lean
        if lean.stale():
            raise RuntimeError(
                "the model's control points were replaced (fit, load_state_dict, .to() or trainable()) since "
                "this learner was built: build a new OnlineNLMS for the model"
            )
        t, v = self._inputs(theta, x)
        if self.backend == "numpy":
            pred, low, high = lean.predict(t)
            r = v - pred
            ok = lean.nlms(low, high, r, self.lr)
        else:
            with torch.no_grad():
                pred, low, high = lean.predict(t)
                r = v - pred
                ok = lean.nlms(low, high, r, self.lr)
        if not ok:
            self._refuse(t, v)
        lean.touch()
        self.n_samples += 1
        self._unsynced += 1
        return torch.from_numpy(r) if self.backend == "numpy" else r

    def _refuse(self, t: Any, v: Any) -> None:
        tt, vv = torch.as_tensor(t), torch.as_tensor(v)
        what = []
        if not bool(torch.isfinite(tt).all()):
            what.append(f"theta {tt.tolist()}")
        if not bool(torch.isfinite(vv).all()):
            what.append(f"x {vv.tolist()}")
        got = " and ".join(what) if what else "finite inputs whose update overflows (targets far too large?)"
        raise ValueError(
            f"OnlineNLMS.step needs finite joint angles and targets, got {got}; the model was not changed "
            "(filter the sample out of the stream)"
        )

    # ----------------------------------------------------------------- bookkeeping
    def sync(self) -> None:
        """Record the updates so far in the model's ``fit_info_`` (an ``IncrementalInfo``)."""
        self.model.fit_info_ = IncrementalInfo.after(self.model.fit_info_, "nlms", self._unsynced)
        self._unsynced = 0
