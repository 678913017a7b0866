"""Concurrent learning of a decomposed model (thesis Alg. 16, corrected), one pose per call.

:meth:`ComposedKBM.partial_fit` with ``chunk=1`` (each sample sees the previous updates) spends
~3 ms per sample on per-call work: validation, one ``KBM.forward`` and one ``KBM.partial_fit`` per
part, batched pose algebra on batches of one. :class:`OnlineComposed` runs the same update
(:func:`~kbm_torch.decomposition.concurrent.concurrent_fit`: targets ``T_i`` from the parts
evaluated before any update, the error split by ``ratio``, one NLMS step per learning part) on
NumPy views of the parts' control points and gauges, evaluating each part once per sample and
reusing that prediction in its step; it equals ``partial_fit(theta, poses, chunk=1)`` sample by
sample to round-off (tested).

Parts must be KBMs on the CPU (float32 / float64); for other parts or devices use
``ComposedKBM.partial_fit``. The target pose is taken as given (its rotation is not checked for
orthonormality per sample, as ``partial_fit`` does); a NaN / inf sample raises and changes nothing.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from ..decomposition.concurrent import prepare_learners, resolve_parts, resolve_shares
from ..decomposition.info import ConcurrentFitInfo
from ..solvers.nlms import IncrementalInfo
from ._lean import LeanKBM, backend_for


def _polar(m: np.ndarray) -> np.ndarray:
    """The rotation nearest to ``m`` (3, 3): the polar factor, as :func:`kbm_torch.transforms.project_to_so3`."""
    u, _, vh = np.linalg.svd(m)
    rot = u @ vh
    if np.linalg.det(rot) < 0:
        u = u.copy()
        u[:, 2] = -u[:, 2]
        rot = u @ vh
    return rot


def _pose(f: np.ndarray) -> np.ndarray:
    """12 raw features (rows of [R | p]) -> a 4 x 4 pose with the rotation projected."""
    m = f.reshape(3, 4)
    out = np.eye(4, dtype=f.dtype)
    out[:3, :3] = _polar(m[:, :3])
    out[:3, 3] = m[:, 3]
    return out


def _inverse(pose: np.ndarray) -> np.ndarray:
    out = np.eye(4, dtype=pose.dtype)
    rt = pose[:3, :3].T
    out[:3, :3] = rt
    out[:3, 3] = -(rt @ pose[:3, 3])
    return out


def _gauged(left: Any, pose: np.ndarray, right: Any) -> np.ndarray:
    """``left @ pose @ right`` with None for an identity factor."""
    if left is not None:
        pose = left @ pose
    return pose if right is None else pose @ right


def _pose_error(pose: np.ndarray, target: np.ndarray) -> tuple[float, float]:
    dp = float(np.linalg.norm(pose[:3, 3] - target[:3, 3]))
    rel = pose[:3, :3].T @ target[:3, :3]
    cos = min(1.0, max(-1.0, (float(np.trace(rel)) - 1) / 2))
    skew = rel - rel.T
    sin = float(np.linalg.norm((skew[2, 1], skew[0, 2], skew[1, 0]))) / 2
    return dp, float(np.arctan2(sin, cos))


class OnlineComposed:
    """Per-sample concurrent learning of a :class:`~kbm_torch.ComposedKBM` whose parts are CPU KBMs.

    Args:
        model: the ComposedKBM (unfitted learning parts start as the identity pose, as ``partial_fit``).
        lr: NLMS step size of every learning part.
        ratio: how the error is split: ``"auto"``, None, a learn ratio nu, or one share per learning
            part (see :meth:`ComposedKBM.partial_fit`).
        parts: the learning parts (None: all).
    """

    method = "concurrent"

    def __init__(self, model: Any, *, lr: float = 1.0, ratio: Any = "auto", parts: Any = None) -> None:
        if not all(hasattr(p, "control_points") and hasattr(p, "matrices") for p in getattr(model, "parts", [None])):
            raise TypeError(
                "OnlineComposed needs a ComposedKBM whose parts are KBMs; for other parts use ComposedKBM.partial_fit"
            )
        if not (isinstance(lr, (int, float)) and not isinstance(lr, bool) and 0 < lr < 2):
            raise ValueError(f"expected lr in (0, 2) (the parts' NLMS step size), got {lr!r}")
        for p in model.parts:
            backend_for(p.control_points, "numpy")  # CPU float parts only (clear error otherwise)
        self.model, self.lr = model, float(lr)
        self.learning = resolve_parts(parts, model.n_parts)
        self.shares = resolve_shares(ratio, len(self.learning))
        prepare_learners(model, self.learning, model.reference)  # identity start for unfitted learners
        self._lean = [LeanKBM(p, "numpy") for p in model.parts]
        for i in self.learning:
            model.parts[i]._clear_posterior()
            model.parts[i].fitted.fill_(True)
        self._slices = [(s.start, s.stop) for s in model.slices]
        self._left = model.gauge_left.detach().numpy()  # changed in place by normalise(): views stay current
        self._right = model.gauge_right.detach().numpy()
        self._gauge_version = (-1, -1)
        self._gauges: list[tuple[Any, Any, Any, Any]] = []
        self.dof = int(model.dof)
        self._np_dtype = np.float64 if model.reference.dtype == torch.float64 else np.float32
        self._pos_err: list[float] = []
        self._rot_err: list[float] = []
        self._unsynced = 0
        self.n_samples = 0

    def step(self, theta: Any, pose: Any) -> tuple[float, float]:
        """One concurrent update from one measured pose; returns the composite's position and rotation
        error (units of the poses, radians) before it.

        Args:
            theta: ``(dof,)`` joint angles; pose: ``(4, 4)`` the measured end-effector pose.
        """
        if any(lean.stale() for lean in self._lean):
            raise RuntimeError(
                "a part's control points were replaced (fit, load_state_dict or .to()) since this learner was "
                "built: build a new OnlineComposed"
            )
        t = _array(theta, self._np_dtype)
        x = _array(pose, self._np_dtype)
        if t.shape != (self.dof,) or x.shape != (4, 4):
            raise ValueError(
                f"expected one sample: theta ({self.dof},) and a pose (4, 4), got {t.shape} and {x.shape}; "
                "for batches, or measured positions, use ComposedKBM.partial_fit(..., measured='positions')"
            )
        gauges = self._current_gauges()
        preds = [lean.predict(t[a:b]) for lean, (a, b) in zip(self._lean, self._slices)]
        eff = [_gauged(gauges[i][0], _pose(p[0]), gauges[i][1]) for i, p in enumerate(preds)]
        m = len(eff)
        prefix, acc = [], np.eye(4, dtype=x.dtype)
        for e in eff:
            prefix.append(acc)
            acc = acc @ e
        suffix: list[np.ndarray] = [acc] * m
        acc = np.eye(4, dtype=x.dtype)
        for i in range(m - 1, -1, -1):
            suffix[i] = acc
            acc = eff[i] @ acc
        dp, dr = _pose_error(prefix[-1] @ eff[-1], x)
        if self.shares == "auto":
            w = np.array([float((preds[i][2] @ preds[i][2]) * (preds[i][1] @ preds[i][1])) for i in self.learning])
            shares = w / w.sum()
        else:
            shares = np.asarray(self.shares)
        steps = []
        for k, i in enumerate(self.learning):
            tgt = x if i == 0 else _inverse(prefix[i]) @ x
            tgt = tgt if i == m - 1 else tgt @ _inverse(suffix[i])
            tgt = _gauged(gauges[i][2], tgt, gauges[i][3])
            r = shares[k] * (tgt[:3, :].reshape(12) - preds[i][0])
            steps.append(r)
        if not (np.isfinite(dp) and all(np.isfinite(r).all() for r in steps)):
            raise ValueError(
                "OnlineComposed.step needs finite joint angles and a finite pose; the model was not changed "
                "(filter the sample out of the stream)"
            )
        for k, i in enumerate(self.learning):
            _, low, high = preds[i]
            if not self._lean[i].nlms(low, high, steps[k], self.lr):  # pragma: no cover - finite r above
                raise ValueError("OnlineComposed.step: the NLMS step is not finite")
        self._pos_err.append(dp)
        self._rot_err.append(dr)
        self.n_samples += 1
        self._unsynced += 1
        return dp, dr

    def _current_gauges(self) -> list[tuple[Any, Any, Any, Any]]:
        """``(L_i, R_i, L_i^-1, R_i^-1)`` per part, None for an identity; recomputed when the gauge
        buffers change (their torch version counters)."""
        version = (self.model.gauge_left._version, self.model.gauge_right._version)
        if version != self._gauge_version:
            eye = np.eye(4)
            self._gauges = []
            for left, right in zip(self._left, self._right):
                li = None if np.array_equal(left, eye) else left.copy()
                ri = None if np.array_equal(right, eye) else right.copy()
                self._gauges.append(
                    (li, ri, None if li is None else _inverse(li), None if ri is None else _inverse(ri))
                )
            self._gauge_version = version
        return self._gauges

    def sync(self) -> None:
        """Record the updates so far: the model's ``fit_info_`` (a :class:`ConcurrentFitInfo` of the errors
        since the last sync) and the learning parts' ``fit_info_``."""
        if not self._unsynced:
            return
        dt = self.model.reference.dtype
        self.model.fit_info_ = ConcurrentFitInfo(
            tuple(self.learning),
            self.shares if self.shares == "auto" else tuple(self.shares),
            self.lr,
            torch.tensor(self._pos_err, dtype=dt),
            torch.tensor(self._rot_err, dtype=dt),
        )
        for i in self.learning:
            part = self.model.parts[i]
            part.fit_info_ = IncrementalInfo.after(getattr(part, "fit_info_", None), "nlms", self._unsynced)
        self._pos_err, self._rot_err = [], []
        self._unsynced = 0


def _array(value: Any, dtype: Any) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        try:
            return value.numpy()
        except (RuntimeError, TypeError):
            return value.detach().cpu().to(torch.float64).numpy()
    return np.asarray(value, dtype)
