"""Learners of thesis ch. 6.1 as ``learner(ts) -> (model, info)`` callables for the sweeps.

``info`` holds JSON-able scalars only: the solver used, the warnings it raised (minimum-norm fits
below the interpolation threshold), components or iterations, and the fit time in seconds.
"""

from __future__ import annotations

from collections.abc import Callable

from kbm_torch.models import KBM

from ._common import DOF, DTYPE, TrainingSet, quiet_fit


def new_model() -> KBM:
    """A fresh 6-joint position KBM (Bézier variant, alpha = pi/4), float64."""
    return KBM(DOF, 3, dtype=DTYPE)


def llms(ts: TrainingSet):
    """Linear least mean squares (thesis ch. 4.1): ``KBM.fit(method="lstsq")``."""
    model = new_model()
    return model, quiet_fit(model, ts.theta, ts.x)


def pls(e_max_m: float | Callable[[TrainingSet], float]):
    """PLS-1 (thesis ch. 4.2) with a fixed ``e_max`` in metres, or one computed from the training set.

    Our ``e_max`` is the RMS training residual per output (kbm_torch/solvers/pls.py).
    """

    def learner(ts: TrainingSet):
        e_max = float(e_max_m(ts) if callable(e_max_m) else e_max_m)
        model = new_model()
        info = quiet_fit(model, ts.theta, ts.x, method="pls", e_max=e_max)
        comps = model.fit_info_.n_components
        info.update(e_max_mm=e_max * 1000.0, components=list(comps), mean_components=sum(comps) / len(comps))
        return model, info

    return learner


def per_coordinate_rms_noise(ts: TrainingSet) -> float:
    """The observed noise-induced error per coordinate of this training set, as an RMS (metres):
    the data-derived ``e_max`` of Fig. 6.7b in the metric our PLS-1 stops on."""
    return float(ts.noise.pow(2).mean().sqrt())


def symmetry(*, weight: float, init: str, max_iter: int = 150):
    """LLMS or linear initialisation followed by the symmetry-constrained fit (thesis ch. 4.4):
    ``KBM.fit(method="symmetry", symmetry_weight=weight, init=init, max_iter=max_iter)``."""

    def learner(ts: TrainingSet):
        model = new_model()
        info = quiet_fit(model, ts.theta, ts.x, method="symmetry", symmetry_weight=weight, init=init, max_iter=max_iter)
        fi = model.fit_info_
        info.update(
            iterations=int(getattr(fi, "iterations", -1)),
            converged=bool(getattr(fi, "converged", False)),
            reason=str(getattr(fi, "reason", "")),
            data_term=_scalar(getattr(fi, "data_term", None)),
            symmetry_term=_scalar(getattr(fi, "symmetry_term", None)),
        )
        history = list(getattr(fi, "history", []) or [])
        if history:
            info.update(objective_start=_scalar(history[0]), objective_end=_scalar(history[-1]))
        return model, info

    return learner


def _scalar(v) -> float | None:
    try:
        return float(v)
    except (TypeError, ValueError):
        return None
