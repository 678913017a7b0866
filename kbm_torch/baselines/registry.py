"""``make_baseline(name, **options)``: the baselines of the comparison experiments by name."""

from __future__ import annotations

from .calibration import DHCalibration
from .gp import GPRegressor
from .mixture import GMRRegressor
from .mlp import MLPRegressor
from .psom import PSOMPlusRegressor

BASELINES = {
    "mlp": MLPRegressor,
    "gp": GPRegressor,
    "gmr": GMRRegressor,
    "psom+": PSOMPlusRegressor,
    "dh_calibration": DHCalibration,
}


def make_baseline(name: str, **options):
    """A new, unfitted baseline.

    Args:
        name: one of ``"mlp"``, ``"gp"``, ``"gmr"``, ``"psom+"``, ``"dh_calibration"``.
        **options: the constructor arguments of that class (e.g. ``n_restarts_optimizer=0`` for
            ``"gp"``, ``nominal=thesis_arm(6)`` for ``"dh_calibration"``, which requires it).

    Returns:
        An object with ``fit(theta, x) -> self``, ``predict(theta)``, ``name``, ``fit_seconds_``,
        ``params_`` and ``describe()`` (:class:`~kbm_torch.baselines.base.Regressor`).

    Example:
        >>> model = make_baseline("psom+", lam=1e-3)
        >>> model.name
        'psom+'
    """
    if not isinstance(name, str) or name.lower() not in BASELINES:
        raise ValueError(f"unknown baseline {name!r}; expected one of {sorted(BASELINES)}")
    cls = BASELINES[name.lower()]
    try:
        return cls(**options)
    except TypeError as err:
        if "unexpected keyword" not in str(err):
            raise
        raise TypeError(f"{err}; see help({cls.__module__}.{cls.__name__}) for the options of {name!r}") from None
