"""KBM fit options from one table (solvers/fit_options.py), against the hand-written sequence of checks
that KBM.fit ran before (kept here as the slow, obvious reference): every combination of options
gives the same error (type and message) or the same resolved options."""

import itertools
import math

import pytest

from kbm_torch._validation import check_option
from kbm_torch.solvers.fit_options import FIT_OPTIONS, check_fit_options, fit_route, not_applicable
from kbm_torch.solvers.robust import check_robust_options


def reference_checks(
    method, ridge, ridge_space, e_max, hyper, prior_mean, symmetry_weight, init, max_iter, tol, loss, loss_scale
):
    """KBM.fit's checks as they were written out by hand (the model's checks left out)."""
    if method not in ("lstsq", "pls", "bayes", "symmetry"):
        raise ValueError(f"method must be one of {('lstsq', 'pls', 'bayes', 'symmetry')}, got {method!r}")
    robust = loss != "squared"
    check_robust_options(loss, loss_scale, max_iter if robust else None, tol if robust else None)
    if robust and (method != "lstsq" or ridge != 0):
        raise ValueError(f"loss={loss!r} applies to method='lstsq' without ridge, got method={method!r}, ridge={ridge}")
    if method == "symmetry":
        if ridge != 0 or e_max is not None or hyper is not None or prior_mean is not None:
            raise ValueError(
                "method='symmetry' takes no ridge / e_max / hyper / prior_mean: the symmetry term regularises"
            )
        return dict(
            symmetry_weight=1.0 if symmetry_weight is None else symmetry_weight,
            init="lstsq" if init is None else init,
            max_iter=150 if max_iter is None else max_iter,
            tol=1e-10 if tol is None else tol,
        )
    options = dict(symmetry_weight=symmetry_weight, init=init, max_iter=max_iter, tol=tol)
    if robust or method == "bayes":  # bayes: max_iter / tol of the evidence optimisation (issue 16)
        options = dict(symmetry_weight=symmetry_weight, init=init)
    given = [k for k, v in options.items() if v is not None]
    if given:
        raise ValueError(not_applicable(given))
    if method not in ("lstsq", "pls", "bayes"):
        raise ValueError("unreachable")
    if ridge_space not in ("trig", "bezier"):
        raise ValueError(f"ridge_space must be one of {('trig', 'bezier')}, got {ridge_space!r}")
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
    if robust:
        return dict(max_iter=50 if max_iter is None else max_iter, tol=1e-6 if tol is None else tol)
    if method == "bayes":
        max_iter, tol = 40 if max_iter is None else max_iter, 1e-2 if tol is None else tol
        check_option(max_iter, "max_iter", low=1, integer=True, what="L-BFGS iterations of the evidence optimisation")
        check_option(tol, "tol", low=0.0, low_open=True, what="nats of the evidence optimisation")
        return dict(max_iter=max_iter, tol=tol)
    return {}


def outcome(fn, *args):
    try:
        return "ok", fn(*args)
    except (ValueError, TypeError) as e:
        return type(e).__name__, str(e)


GRID = dict(
    method=["lstsq", "pls", "bayes", "symmetry", "svd"],
    ridge=[0.0, 1e-3, float("nan")],
    ridge_space=["trig", "nope"],
    e_max=[None, 0.1],
    hyper=[None, "h"],
    prior_mean=[None],
    symmetry_weight=[None, 0.5],
    init=[None],
    max_iter=[None, 5, 0],
    tol=[None, 1e-8],
    loss=["squared", "huber", "bad"],
    loss_scale=[None, 2.0],
)


def test_table_checks_equal_the_hand_written_sequence():
    keys = list(GRID)
    n = 0
    for values in itertools.product(*GRID.values()):
        kw = dict(zip(keys, values))
        ref = outcome(reference_checks, *values)
        got = outcome(lambda: check_fit_options(kw["method"], **{k: v for k, v in kw.items() if k != "method"}))
        if ref[0] == "ok":
            assert got[0] == "ok", (kw, got)
            for key, value in ref[1].items():
                assert got[1][key] == value, (kw, key)
        else:
            assert got == ref, kw
        n += 1
    assert n == math.prod(len(v) for v in GRID.values())


def test_every_option_is_in_the_table_and_the_signature():
    import inspect

    from kbm_torch import KBM

    params = set(inspect.signature(KBM.fit).parameters) - {"self", "theta", "x", "method"}
    assert params == set(FIT_OPTIONS)
    doc = inspect.getdoc(KBM.fit)
    for name in params:
        assert name in doc.split("Args:")[1], f"{name} is not listed under Args"


@pytest.mark.parametrize(
    "kw,route",
    [
        (dict(method="lstsq", loss="squared", ridge=0.0, n=10, n_parameters=27), "kernel"),  # n < P: auto
        (dict(method="lstsq", loss="squared", ridge=0.0, n=10, n_parameters=27, route="weight"), "min_norm"),
        (dict(method="lstsq", loss="squared", ridge=0.0, n=27, n_parameters=27), "refined"),
        (dict(method="lstsq", loss="squared", ridge=0.0, n=27, n_parameters=27, route="kernel"), "kernel"),
        (dict(method="lstsq", loss="squared", ridge=1.0, n=10, n_parameters=27), "kernel"),
        (dict(method="lstsq", loss="squared", ridge=1.0, n=10, n_parameters=27, route="weight"), "statistics"),
        (dict(method="lstsq", loss="squared", ridge=1.0, n=30, n_parameters=27), "statistics"),
        (dict(method="lstsq", loss="huber", ridge=0.0, n=10, n_parameters=27), "robust"),
        (dict(method="pls", loss="squared", ridge=0.0, n=100, n_parameters=27), "statistics"),
        (dict(method="pls", loss="squared", ridge=0.0, n=5, n_parameters=27), "statistics"),
        (dict(method="bayes", loss="squared", ridge=0.0, n=5, n_parameters=27), "kernel"),
        (dict(method="bayes", loss="squared", ridge=0.0, n=5, n_parameters=27, route="weight"), "statistics"),
        (dict(method="bayes", loss="squared", ridge=0.0, n=50, n_parameters=27), "statistics"),
        (dict(method="symmetry", loss="squared", ridge=0.0, n=5, n_parameters=27), "symmetry"),
    ],
)
def test_fit_route(kw, route):
    method = kw.pop("method")
    assert fit_route(method, **kw) == route


def test_defaults_are_filled_per_route():
    sym = check_fit_options("symmetry", max_iter=None, tol=None, symmetry_weight=None, init=None)
    assert (sym["max_iter"], sym["tol"], sym["symmetry_weight"], sym["init"]) == (150, 1e-10, 1.0, "lstsq")
    rob = check_fit_options("lstsq", loss="tukey", max_iter=None, tol=None)
    assert (rob["max_iter"], rob["tol"]) == (50, 1e-6)
    assert math.isclose(check_fit_options("lstsq", ridge=0.5)["ridge"], 0.5)
    with pytest.raises(TypeError, match="unknown fit option"):
        check_fit_options("lstsq", ridges=1.0)


def test_not_applicable_names_every_route_of_an_option():
    with pytest.raises(
        ValueError, match="max_iter applies to method='symmetry', a robust loss .* and method='bayes' only"
    ):
        check_fit_options("pls", max_iter=5)
    with pytest.raises(ValueError, match="^symmetry_weight applies to method='symmetry' only$"):
        check_fit_options("lstsq", symmetry_weight=0.5)
