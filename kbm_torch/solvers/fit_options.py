"""The options of the KBM's fits, checked from one table, and the choice of the solver route.

:data:`FIT_OPTIONS` lists every keyword of :meth:`KBM.fit` beyond ``(theta, x, method)``: the
routes it applies to and its default there. :func:`check_fit_options` validates the values, refuses
a keyword given (not at its default) for a route it does not apply to, and returns the options
with the route's defaults filled in; :func:`fit_route` then picks the solver. Partial fits have
their own small table (:data:`INCREMENTAL_OPTIONS`, :func:`check_incremental_options`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from .._validation import check_option
from .robust import DEFAULT_MAX_ITER as ROBUST_MAX_ITER
from .robust import DEFAULT_TOL as ROBUST_TOL
from .robust import check_robust_options

BAYES_MAX_ITER = 40  # L-BFGS iterations of the evidence optimisation (solvers.bayes / kernel_bayes)
BAYES_TOL = 1e-2  # nats: stop when the negative log evidence changes by less

if TYPE_CHECKING:
    from .bayes import BayesHyper

METHODS = ("lstsq", "pls", "bayes")  # from statistics (fit_from_statistics)
FIT_METHODS = METHODS + ("symmetry",)  # symmetry needs the samples (normalisation), not only statistics
INCREMENTAL_METHODS = ("nlms", "rls")
RIDGE_SPACES = ("trig", "bezier")
SYMMETRY_INITS = ("lstsq", "linear", "current")
ROUTES = ("auto", "weight", "kernel")  # of lstsq / bayes: the P x P weights or the n x n kernel
SOLVERS = ("normal", "qr")  # statistics of fit_statistics: normal equations or a streamed QR factor

# keyword: {route: default}. Routes: the methods, and "robust" = method="lstsq" with a robust loss
# (it takes max_iter / tol but no ridge). A keyword absent for a route must stay at None / its
# neutral value there.
FIT_OPTIONS: dict[str, dict[str, object]] = {
    "ridge": {"lstsq": 0.0, "pls": 0.0, "bayes": 0.0, "symmetry": 0.0, "robust": 0.0},  # > 0: lstsq only
    "ridge_space": {"lstsq": "trig", "pls": "trig", "bayes": "trig", "symmetry": "trig", "robust": "trig"},
    "e_max": {"pls": None},
    "hyper": {"bayes": None},
    "prior_mean": {"bayes": None, "lstsq": None},
    "route": {"lstsq": "auto", "bayes": "auto"},
    "symmetry_weight": {"symmetry": 1.0},
    "init": {"symmetry": "lstsq"},
    # symmetry: the thesis's 150 LM steps; bayes: L-BFGS iterations and nats of the evidence optimisation
    "max_iter": {"symmetry": 150, "robust": ROBUST_MAX_ITER, "bayes": BAYES_MAX_ITER},
    "tol": {"symmetry": 1e-10, "robust": ROBUST_TOL, "bayes": BAYES_TOL},
    "loss": {"lstsq": "squared", "robust": None},
    "loss_scale": {"robust": None},
}
SYMMETRY_OPTIONS = ("symmetry_weight", "init", "max_iter", "tol")

# partial_fit: keyword -> the methods it applies to (given for another method it is ignored, as documented).
INCREMENTAL_OPTIONS: dict[str, tuple[str, ...]] = {
    "lr": ("nlms",),
    "passes": ("nlms",),
    "forgetting": ("rls",),
    "loss": ("nlms",),
    "loss_scale": ("nlms",),
}


def not_applicable(keys: list[str]) -> str:
    """The message for options given to a fit they do not apply to, naming where each applies."""
    names = {"robust": "a robust loss (loss='huber' / 'tukey')"}

    def where(key: str) -> str:
        routes = [names.get(r, f"method={r!r}") for r in FIT_OPTIONS[key]]
        return routes[0] if len(routes) == 1 else ", ".join(routes[:-1]) + " and " + routes[-1]

    return "; ".join(f"{k} applies to {where(k)} only" for k in keys)


def route_of(method: str, loss: str = "squared") -> str:
    """The key of :data:`FIT_OPTIONS` a fit takes: the method, or ``"robust"`` for a robust LLMS."""
    return "robust" if method == "lstsq" and loss != "squared" else method


def check_fit_options(method: str, **options: Any) -> dict[str, Any]:
    """Validate the options of :meth:`KBM.fit` (all keywords of :data:`FIT_OPTIONS`); returns them
    with the defaults of the route filled in (``None`` entries replaced).

    Raises:
        ValueError / TypeError: an unknown method or value, or an option the method does not take.
    """
    unknown = set(options) - set(FIT_OPTIONS)
    if unknown:
        raise TypeError(f"unknown fit option(s) {sorted(unknown)}; the options are {sorted(FIT_OPTIONS)}")
    opts = {k: options.get(k, FIT_OPTIONS[k].get("lstsq")) for k in FIT_OPTIONS}
    if method not in FIT_METHODS:
        raise ValueError(f"method must be one of {FIT_METHODS}, got {method!r}")
    loss, ridge = opts["loss"], opts["ridge"]
    robust = loss != "squared"
    check_robust_options(
        loss, opts["loss_scale"], opts["max_iter"] if robust else None, opts["tol"] if robust else None
    )
    if robust and (method != "lstsq" or ridge != 0):
        raise ValueError(f"loss={loss!r} applies to method='lstsq' without ridge, got method={method!r}, ridge={ridge}")
    route = route_of(method, loss)
    if opts["route"] is not None:
        if opts["route"] not in ROUTES:
            raise ValueError(f"route must be one of {ROUTES}, got {opts['route']!r}")
        if route not in FIT_OPTIONS["route"] and opts["route"] != "auto":
            raise ValueError(
                f"route={opts['route']!r} applies to method='lstsq' (squared loss) and method='bayes', got method={method!r}"
                + (f", loss={loss!r}" if robust else "")
            )
    if opts["prior_mean"] is not None and route not in FIT_OPTIONS["prior_mean"]:
        raise ValueError(
            f"prior_mean applies to method='lstsq' (squared loss) and method='bayes', got method={method!r}"
            + (f", loss={loss!r}" if robust else "")
        )
    if method == "symmetry":
        if ridge != 0 or any(opts[k] is not None for k in ("e_max", "hyper", "prior_mean")):
            raise ValueError(
                "method='symmetry' takes no ridge / e_max / hyper / prior_mean: the symmetry term regularises"
            )
    else:
        given = [k for k in SYMMETRY_OPTIONS if opts[k] is not None and route not in FIT_OPTIONS[k]]
        if given:
            raise ValueError(not_applicable(given))
        check_statistics_options(
            method,
            ridge,
            opts["ridge_space"],
            opts["e_max"],
            opts["hyper"],
            opts["prior_mean"] if method != "lstsq" else None,
        )
    for key, defaults in FIT_OPTIONS.items():
        if opts[key] is None and route in defaults:
            opts[key] = defaults[route]
    if method == "bayes":
        check_option(
            opts["max_iter"], "max_iter", low=1, integer=True, what="L-BFGS iterations of the evidence optimisation"
        )
        check_option(opts["tol"], "tol", low=0.0, low_open=True, what="nats of the evidence optimisation")
    return opts


def check_statistics_options(
    method: str, ridge: float, ridge_space: str, e_max: float | None, hyper: BayesHyper | None, prior_mean: object
) -> None:
    """Validate the options of a solve of the statistics (:meth:`KBM.fit_from_statistics`)."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if ridge_space not in RIDGE_SPACES:
        raise ValueError(f"ridge_space must be one of {RIDGE_SPACES}, got {ridge_space!r}")
    check_option(ridge, "ridge", low=0.0)
    if e_max is not None:
        check_option(e_max, "e_max", low=0.0, what="RMS training residual at which PLS-1 stops")
    if method == "lstsq" and e_max is not None:
        raise ValueError("e_max applies to method='pls' only")
    if method == "pls" and ridge > 0:
        raise ValueError("ridge applies to method='lstsq' only; PLS-1 regularises by stopping early (e_max)")
    if method != "bayes" and (hyper is not None or prior_mean is not None):
        raise ValueError("hyper and prior_mean apply to method='bayes' only")
    if method == "bayes" and (ridge > 0 or e_max is not None):
        raise ValueError("method='bayes' takes no ridge / e_max: the prior (hyper) regularises")


def check_symmetry_model(
    variant: str, out_features: int, dof: int, *, prismatic: bool = False, max_dof: int = 7
) -> None:
    """Whether a KBM of this structure can be fitted with ``method="symmetry"``."""
    if variant != "bezier":
        raise ValueError(
            "method='symmetry' needs variant='bezier': the spline variant's control net has another "
            "geometry (three congruent segments), without the isosceles triangles of eq. 3.19"
        )
    if prismatic:
        raise ValueError("method='symmetry' constrains the net of revolute joints: this model has prismatic joints")
    if out_features != 3:
        raise ValueError(
            f"method='symmetry' constrains a net of positions: it needs out_features=3, this model has {out_features}"
        )
    if dof > max_dof:
        raise ValueError(
            f"method='symmetry' supports dof <= {max_dof} (a dense system of 3 * 3**dof unknowns), "
            f"this model has dof = {dof}; use lstsq / ridge or a decomposition"
        )


def check_symmetry_init(init: str, n: int, dof: int) -> None:
    """``init`` of a symmetry fit and the samples it needs (``"linear"``: ``dof + 1``)."""
    if init not in SYMMETRY_INITS:
        raise ValueError(f"init must be one of {SYMMETRY_INITS}, got {init!r}")
    if init == "linear" and n < dof + 1:
        raise ValueError(f"init='linear' needs at least dof + 1 = {dof + 1} samples, got {n}")


def check_incremental_options(
    method: str, *, loss: str, loss_scale: float | None, lr: float, passes: int
) -> tuple[float, int]:
    """Validate the options of :meth:`KBM.partial_fit`; returns ``(lr, passes)`` (NLMS's).

    ``forgetting`` is checked by the RLS update, which needs the posterior first.
    """
    if method not in INCREMENTAL_METHODS:
        raise ValueError(f"method must be one of {INCREMENTAL_METHODS}, got {method!r}")
    check_robust_options(loss, loss_scale)
    if loss != "squared" and method not in INCREMENTAL_OPTIONS["loss"]:
        raise ValueError(f"loss={loss!r} applies to method='nlms' only (RLS has no robust step yet)")
    if method != "nlms":
        return lr, passes
    lr = check_option(
        lr,
        "lr",
        low=0.0,
        high=2.0,
        low_open=True,
        high_open=True,
        what="NLMS step size nu; (0, 2) gives a stable update",
    )
    check_option(passes, "passes", low=1, integer=True, what="sweeps over the batch")
    return lr, passes


def fit_route(method: str, *, loss: str, ridge: float, n: int, n_parameters: int, route: str = "auto") -> str:
    """The solver of a validated fit: ``"symmetry"``, ``"robust"`` (IRLS), ``"kernel"`` (LLMS, ridge
    or Bayes through the ``n x n`` Gram matrix: ``route="kernel"``, or ``"auto"`` with ``n < P``),
    ``"min_norm"`` (kernel solve of ``n < P`` samples under ``route="weight"``), ``"refined"``
    (exact LLMS) or ``"statistics"`` (ridge, PLS-1, Bayes: a solve of the normal equations)."""
    if method == "symmetry":
        return "symmetry"
    if loss != "squared":
        return "robust"
    if method in ("lstsq", "bayes") and (route == "kernel" or (route == "auto" and 0 < n < n_parameters)):
        return "kernel"
    if method == "lstsq" and ridge == 0:
        return "min_norm" if 0 < n < n_parameters else "refined"
    return "statistics"
