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

import math
from typing import Any

import numpy as np
import torch

from ..decomposition.concurrent import prepare_learners, resolve_parts, resolve_shares
from ..decomposition.info import ConcurrentFitInfo
from ..solvers.nlms import IncrementalInfo
from ._lean import LeanKBM, backend_for, to_numpy

_EYE4 = np.eye(4)


def _det3(m: list[float]) -> float:
    a, b, c, d, e, f, g, h, i = m
    return a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)


def _bjorck(m: list[float]) -> list[float] | None:
    """Björck's iteration ``X <- X (3 I - X^T X) / 2`` on a 3 x 3 row-major list, in Python floats (a
    few dozen multiplications: cheaper than any array call on a 3 x 3); None where it does not settle."""
    x = m
    for _ in range(12):
        a, b, c, d, e, f, g, h, i = x
        # s = x^T x (symmetric)
        s00, s01, s02 = a * a + d * d + g * g, a * b + d * e + g * h, a * c + d * f + g * i
        s11, s12, s22 = b * b + e * e + h * h, b * c + e * f + h * i, c * c + f * f + i * i
        d0, d1, d2, o01, o02, o12 = abs(s00 - 1), abs(s11 - 1), abs(s22 - 1), abs(s01), abs(s02), abs(s12)
        if max(d0, d1, d2, o01, o02, o12) < 1e-15:
            return x
        # Gershgorin: the eigenvalues of x^T x - I lie within the largest row sum; below 0.9 the
        # singular values lie in (0.3, 1.4), inside the iteration's region of convergence (0, sqrt 3)
        if max(d0 + o01 + o02, d1 + o01 + o12, d2 + o02 + o12) > 0.9:
            return None
        # k = (3 I - s) / 2, x <- x k
        k00, k11, k22 = (3 - s00) / 2, (3 - s11) / 2, (3 - s22) / 2
        k01, k02, k12 = -s01 / 2, -s02 / 2, -s12 / 2
        x = [
            a * k00 + b * k01 + c * k02, a * k01 + b * k11 + c * k12, a * k02 + b * k12 + c * k22,
            d * k00 + e * k01 + f * k02, d * k01 + e * k11 + f * k12, d * k02 + e * k12 + f * k22,
            g * k00 + h * k01 + i * k02, g * k01 + h * k11 + i * k12, g * k02 + h * k12 + i * k22,
        ]  # fmt: skip
    return None


def _polar(m: np.ndarray) -> np.ndarray:
    """The rotation nearest to ``m`` (3, 3): the polar factor, as :func:`kbm_torch.transforms.project_to_so3`.

    A learned rotation is close to orthonormal: Björck's iteration (quadratic convergence to the
    orthogonal polar factor, :func:`_bjorck`) takes it where ``det(m) > 0``. Elsewhere (far from
    orthonormal, not settled in 12 steps, or a reflection) the SVD does, with the sign of the last
    singular vector flipped onto SO(3)."""
    flat = m.ravel().tolist()
    if not math.isfinite(sum(flat)):
        return np.full((3, 3), math.nan, dtype=m.dtype)  # refused by the caller's finiteness check
    if _det3(flat) > 0:
        x = _bjorck(flat)
        if x is not None:
            return np.array(x, dtype=m.dtype).reshape(3, 3)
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
    out = _EYE4.astype(f.dtype)
    out[:3, :3] = _polar(m[:, :3])
    out[:3, 3] = m[:, 3]
    return out


def _inverse(pose: np.ndarray) -> np.ndarray:
    out = _EYE4.astype(pose.dtype)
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
    """Position error and rotation angle, as :func:`kbm_torch.transforms.pose_error` (in Python floats)."""
    d = (pose[:3, 3] - target[:3, 3]).tolist()
    rel = (pose[:3, :3].T @ target[:3, :3]).tolist()
    cos = min(1.0, max(-1.0, (rel[0][0] + rel[1][1] + rel[2][2] - 1) / 2))
    sin = math.sqrt((rel[2][1] - rel[1][2]) ** 2 + (rel[0][2] - rel[2][0]) ** 2 + (rel[1][0] - rel[0][1]) ** 2) / 2
    return math.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2), math.atan2(sin, cos)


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
        t = to_numpy(theta, self._np_dtype)
        x = to_numpy(pose, self._np_dtype)
        if t.shape != (self.dof,) or x.shape != (4, 4):
            raise ValueError(
                f"expected one sample: theta ({self.dof},) and a pose (4, 4), got {t.shape} and {x.shape}; "
                "for batches, or measured positions, use ComposedKBM.partial_fit(..., measured='positions')"
            )
        gauges = self._current_gauges()
        preds = [lean.predict(t[a:b]) for lean, (a, b) in zip(self._lean, self._slices)]
        eff = [_gauged(gauges[i][0], _pose(p[0]), gauges[i][1]) for i, p in enumerate(preds)]
        m = len(eff)
        prefix: list[Any] = [None]  # n_1 .. n_{i-1}; None: the identity
        acc = eff[0]
        for e in eff[1:]:
            prefix.append(acc)
            acc = acc @ e
        composite = acc
        suffix: list[Any] = [None] * m  # n_{i+1} .. n_m
        acc = eff[-1]
        for i in range(m - 2, -1, -1):
            suffix[i] = acc
            acc = eff[i] @ acc
        dp, dr = _pose_error(composite, x)
        if self.shares == "auto":
            w = [float((preds[i][2] @ preds[i][2]) * (preds[i][1] @ preds[i][1])) for i in self.learning]
            total = sum(w)
            shares = [v / total for v in w]
        else:
            shares = list(self.shares)
        steps = []
        for k, i in enumerate(self.learning):
            tgt = x if prefix[i] is None else _inverse(prefix[i]) @ x
            tgt = tgt if suffix[i] is None else tgt @ _inverse(suffix[i])
            tgt = _gauged(gauges[i][2], tgt, gauges[i][3])
            steps.append(shares[k] * (tgt[:3, :].reshape(12) - preds[i][0]))
        if not math.isfinite(dp + dr + sum(float(r.sum()) for r in steps)):
            raise ValueError(
                "OnlineComposed.step needs finite joint angles and a finite pose; the model was not changed "
                "(filter the sample out of the stream)"
            )
        for k, i in enumerate(self.learning):
            _, low, high = preds[i]
            if not self._lean[i].nlms(low, high, steps[k], self.lr):  # pragma: no cover - finite r above
                raise ValueError("OnlineComposed.step: the NLMS step is not finite")
            self._lean[i].touch()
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
