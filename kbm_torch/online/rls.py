"""Recursive least squares (Kalman) on a KBM's posterior, one sample per call, below the cost of one rank-one update.

Per sample and output the Kalman update reads the ``P x P`` covariance once for ``u = S t`` and
reads and writes it once more for ``S <- S - v v^T`` (``v = u / sqrt(noise^2 + t^T u)``,
:mod:`kbm_torch.solvers.rls`). At ``dof = 7`` one covariance is 38 MB, far beyond the caches, so the
step costs what moving ``S`` through memory costs. :class:`OnlineRLS` keeps the covariance as
``S = S_0 - V V^T`` with the last ``k < K`` downdates ``v`` as the columns of ``V`` (a ``(P, K)``
buffer per output): a step reads ``S_0`` once (``u = S_0 t - V (V^T t)``) and writes nothing of
it; every ``K`` samples the pending downdates are applied at once (``S_0 -= V V^T``, one pass that
is a GEMM with inner dimension ``K``). The floor it is measured against (``benchmarks/bench_online.py``)
is one rank-one update of the covariances, a read *and* write pass: a step costs less.

The posterior mean and the control points are exact after every step. The covariance in the
model's buffer lags by the pending downdates until :meth:`OnlineRLS.flush` (``predict_std`` reads
it): :func:`~kbm_torch.online.run_stream` and :meth:`~OnlineRLS.sync` flush. After a flush the
posterior equals ``partial_fit(method="rls")`` sample by sample to round-off (tested). Forgetting
(``forgetting < 1``) is not a per-sample operation here (it rescales the whole information matrix):
use ``partial_fit(method="rls", forgetting=...)`` on blocks for it.
"""

from __future__ import annotations

import math
import weakref
from typing import Any

import torch

from .. import basis
from .._pending import register_pending
from ..solvers.nlms import IncrementalInfo
from ._lean import RowHalves, control_points_of


class _Downdates:
    """The pending downdates ``V`` of one posterior and the version counters of the tensors this
    learner writes (a write it did not make, e.g. ``load_state_dict`` or ``partial_fit`` in place,
    changes them). Held apart from the learner so that a finaliser can flush them when the learner
    is dropped, and the model's readers through :mod:`kbm_torch._pending`."""

    def __init__(self, model: Any, cov: torch.Tensor, pending: int, out: int, p: int) -> None:
        self.model_buffers = model._buffers
        self.cov, self.mean, self.cp, self.noise = cov, model.posterior_mean, model.control_points, model.noise_std
        self.v = torch.zeros(out, p, pending, dtype=cov.dtype, device=cov.device)
        self.k = 0  # pending downdates: columns 0..k-1 of v
        self.snapshot()

    def versions(self) -> tuple[int, ...]:
        return tuple(t._version for t in (self.cov, self.mean, self.cp, self.noise))

    def snapshot(self) -> None:
        self.seen = self.versions()

    @torch.no_grad()
    def flush(self) -> None:
        if self.k:
            v = self.v[:, :, : self.k]
            self.cov.baddbmm_(v, v.mT, alpha=-1.0)
            self.k = 0
            self.snapshot()


class OnlineRLS:
    """Per-sample Kalman / RLS update of a KBM's weight-space posterior, in place.

    Args:
        model: a KBM with a weight-space posterior (``fit(method="bayes", route="weight")`` or
            ``set_prior``).
        pending: ``K``, the downdates kept before they are applied to the covariance together.
    """

    method = "rls"

    def __init__(self, model: Any, *, pending: int = 32) -> None:
        cov = getattr(model, "posterior_cov", None)
        if cov is None:
            kernel = getattr(model, "_buffers", {}).get("kernel_chol") is not None
            raise RuntimeError(
                "OnlineRLS updates a P x P weight-space posterior: "
                + (
                    "this one is held in function space (the kernel route); refit with "
                    "fit(..., method='bayes', route='weight')"
                    if kernel
                    else "fit(method='bayes') or set_prior(hyper) first"
                )
            )
        if isinstance(pending, bool) or not (isinstance(pending, int) and pending > 0):
            raise ValueError(f"expected pending as a positive int (downdates kept before a flush), got {pending!r}")
        self.model = model
        self.mean, self.cov = model.posterior_mean, cov
        self._cp = model.control_points
        self.dof, self.out = int(model.dof), int(model.out_features)
        self.p = int(cov.shape[-1])
        self.noise_var = (model.noise_std**2).to(cov)
        eye = torch.eye(3, dtype=cov.dtype, device=cov.device).expand(self.dof, 3, 3)
        self._rows = RowHalves(eye, getattr(model, "prismatic", None), model.stroke, "torch")
        self._to_cp = model._trig_to_cp().to(cov)
        self.pending = pending
        self._state = _Downdates(model, cov, pending, self.out, self.p)
        register_pending(model, self._state.flush)  # predict_std / partial_fit / state_dict flush first
        weakref.finalize(self, self._state.flush)  # a dropped learner loses no downdate
        self._u = torch.empty(self.out, self.p, dtype=cov.dtype, device=cov.device)
        self.n_samples = 0
        self._unsynced = 0
        model.fit_info_ = IncrementalInfo.after(getattr(model, "fit_info_", None), "rls", 0)

    def _check_model(self) -> None:
        b, st = self.model._buffers, self._state
        if b.get("posterior_cov") is not self.cov or control_points_of(self.model) is not self._cp:
            raise RuntimeError(
                "the model's posterior or control points were replaced (a fit or .to()) since this learner was "
                "built: build a new OnlineRLS for the model"
            )
        if st.versions() != st.seen:
            raise RuntimeError(
                "the model's posterior or control points were changed in place outside this learner (e.g. "
                "load_state_dict or partial_fit) since its last step: its pending downdates belong to the old "
                "posterior; build a new OnlineRLS for the model"
            )

    @torch.no_grad()
    def step(self, theta: Any, x: Any) -> torch.Tensor:
        """One Kalman update from one sample; returns the prediction error before it, ``(out,)``."""
        self._check_model()
        cov = self.cov
        t_in = torch.as_tensor(theta).to(device=cov.device, dtype=cov.dtype)
        x_in = torch.as_tensor(x).to(device=cov.device, dtype=cov.dtype)
        if t_in.shape != (self.dof,) or x_in.shape != (self.out,):
            raise ValueError(
                f"expected one sample: theta of shape ({self.dof},) and x of shape ({self.out},), got "
                f"{tuple(t_in.shape)} and {tuple(x_in.shape)}; for batches use KBM.partial_fit(method='rls')"
            )
        low, high = self._rows.halves(t_in)
        row = torch.outer(high, low).flatten()  # (P,) trig row
        st = self._state
        u, k = self._u, st.k
        torch.matmul(cov, row, out=u)  # S_0 t: the one pass over the covariance
        if k:
            v = st.v[:, :, :k]
            u.sub_(torch.bmm(v, (row @ v)[:, :, None])[:, :, 0])  # - V (V^T t)
        r = x_in - row @ self.mean
        denom = self.noise_var + u @ row
        gain = r / denom
        if not (math.isfinite(float(gain.sum())) and bool((denom > 0).all())):
            self._refuse(t_in, x_in)
        step = u.T * gain  # (P, out)
        self.mean.add_(step)
        self._cp.add_(basis.kron_apply(self._to_cp, step).to(self._cp))
        torch.div(u, denom.sqrt()[:, None], out=st.v[:, :, k])
        st.k = k + 1
        st.snapshot()
        if st.k == self.pending:
            st.flush()
        self.n_samples += 1
        self._unsynced += 1
        return r

    def _refuse(self, t: torch.Tensor, v: torch.Tensor) -> None:
        what = [f"{n} {a.tolist()}" for n, a in (("theta", t), ("x", v)) if not bool(torch.isfinite(a).all())]
        got = " and ".join(what) if what else "finite inputs whose update is not finite (targets far too large?)"
        raise ValueError(
            f"OnlineRLS.step needs finite joint angles and targets, got {got}; the posterior was not changed "
            "(filter the sample out of the stream)"
        )

    def flush(self) -> None:
        """Apply the pending downdates ``S_0 -= V V^T``: the covariance is then exact. ``predict_std``,
        ``partial_fit(method="rls")`` and ``state_dict`` of the model call it first, and so does
        dropping the learner."""
        self._state.flush()

    @property
    def n_pending(self) -> int:
        """Downdates not yet applied to the model's covariance."""
        return self._state.k

    def sync(self) -> None:
        """:meth:`flush` and record the updates in the model's ``fit_info_``."""
        self.flush()
        self.model.fit_info_ = IncrementalInfo.after(self.model.fit_info_, "rls", self._unsynced)
        self._unsynced = 0
