"""Property tests of checkpoints: state_dict round trips (KBM, DBM, ComposedKBM) and corruption of a
fitted KBM's state_dict, which must be detected (load raises) or harmless (identical predictions).

Issue 13 case 4: a corrupted ``matrices`` or ``alpha`` buffer (and non-finite posterior buffers) used
to load silently; the loader now checks the derived buffers against the hyperparameters.
"""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import Phase, assume, given, settings
from hypothesis import strategies as st
from prop_strategies import alphas, dh_arms, prop, seeds, uniform

from kbm_torch import DBM, KBM, NotFittedError
from kbm_torch.decomposition import ComposedKBM
from kbm_torch.solvers import BayesHyper
from kbm_torch.transforms import pose_to_features

F64 = torch.float64


def _fitted_kbm(arm, seed, *, out, variant, alpha, method="lstsq") -> KBM:
    robot = arm.robot(F64)
    theta = uniform((3 * 3**arm.dof, arm.dof), -1.0, 1.0, seed)
    x = robot.position(theta) if out == 3 else pose_to_features(robot.pose(theta))
    kw = {"variant": "spline"} if variant == "spline" else {"alpha": alpha}
    model = KBM(arm.dof, out, dtype=F64, **kw)
    if method == "bayes":  # fixed hyperparameters: no evidence optimisation (slow)
        hyper = BayesHyper(
            torch.ones(arm.dof, dtype=F64), torch.ones(out, dtype=F64), torch.full((out,), 1e-3, dtype=F64)
        )
        return model.fit(theta, x, method="bayes", hyper=hyper)
    return model.fit(theta, x)


def _blank(model: KBM) -> KBM:
    """A new, unfitted KBM of the same configuration (another alpha, like a user who forgot it)."""
    if model.variant == "spline":
        return KBM(model.dof, model.out_features, variant="spline", dtype=F64)
    return KBM(model.dof, model.out_features, alpha=1.0, dtype=F64)


def _copy(sd: dict) -> dict:
    return {k: (v.clone() if isinstance(v, torch.Tensor) else v) for k, v in sd.items()}


def kbm_configs(max_dof=3):
    return st.fixed_dictionaries(
        {
            "arm": dh_arms(max_dof=max_dof),
            "seed": seeds,
            "out": st.sampled_from((3, 12)),
            "variant": st.sampled_from(("bezier", "spline")),
            "alpha": alphas,
        }
    )


# ------------------------------------------------------------------ round trips
@prop(12)
@given(cfg=kbm_configs(), bayes=st.booleans())
def test_kbm_state_dict_round_trip(cfg, bayes):
    model = _fitted_kbm(**cfg, method="bayes" if bayes else "lstsq")
    fresh = _blank(model)
    fresh.load_state_dict(model.state_dict())
    theta = uniform((20, model.dof), -math.pi, math.pi, cfg["seed"] + 1)
    assert torch.equal(fresh.predict(theta), model.predict(theta))
    assert torch.equal(fresh.jacobian(theta), model.jacobian(theta))
    assert torch.equal(fresh.alpha, model.alpha) and torch.equal(fresh.matrices, model.matrices)
    if bayes:
        assert torch.equal(fresh.predict(theta, return_std=True)[1], model.predict(theta, return_std=True)[1])


@prop(10)
@given(
    dof=st.integers(1, 2),
    alpha=alphas,
    structure=st.sampled_from(("full", "serial")),
    friction=st.booleans(),
    seed=seeds,
)
def test_dbm_state_dict_round_trip(dof, alpha, structure, friction, seed):
    g = torch.Generator().manual_seed(seed)
    q, qd, qdd = torch.randn(3, 150, dof, generator=g, dtype=F64)
    tau = torch.randn(150, dof, generator=g, dtype=F64)
    model = DBM(dof, alpha=alpha, structure=structure, friction=friction, dtype=F64).fit(q, qd, qdd, tau)
    fresh = DBM(dof, alpha=alpha, structure=structure, friction=friction, dtype=F64)
    fresh.load_state_dict(model.state_dict())
    q2, qd2, qdd2 = torch.randn(3, 20, dof, generator=g, dtype=F64)
    assert torch.equal(fresh.predict(q2, qd2, qdd2), model.predict(q2, qd2, qdd2))


@prop(8)
@given(arm=dh_arms(min_dof=2, max_dof=4), seed=seeds)
def test_composed_kbm_state_dict_round_trip(arm, seed):
    robot = arm.robot(F64)
    model = ComposedKBM(arm.dof, dtype=F64)
    model.fit_independent(robot, 3 ** max(model.splits) + 3, delta=1.0, generator=torch.Generator().manual_seed(seed))
    fresh = ComposedKBM(arm.dof, dtype=F64)
    fresh.load_state_dict(model.state_dict())
    theta = uniform((20, arm.dof), -math.pi, math.pi, seed + 1)
    with torch.no_grad():
        assert torch.equal(fresh.pose(theta), model.pose(theta))
        assert torch.equal(fresh.pose_jacobian(theta), model.pose_jacobian(theta))
        # and the decomposition is exact (thesis ch. 5)
        assert float((model.pose(theta) - robot.pose(theta)).abs().max()) < 1e-7


# ------------------------------------------------------------------ corruption
CORRUPTIONS = ("scale", "nan", "inf", "shape", "drop", "flip")


def _corrupt(sd: dict, key: str, kind: str, data) -> dict | None:
    """``sd`` with buffer ``key`` corrupted by ``kind``; None where the corruption does not apply."""
    out = _copy(sd)
    v = out[key]
    is_bool = v.dtype == torch.bool
    if kind == "drop":
        del out[key]
    elif kind == "flip":
        if not is_bool:
            return None
        out[key] = ~v
    elif is_bool:
        if kind != "shape":
            return None
        out[key] = v.reshape(-1).repeat(2)
    elif kind == "scale":
        factor = data.draw(st.sampled_from((0.5, 1.5, 2.0, -1.0, 1e3)), label="factor")
        out[key] = v * factor
    elif kind in ("nan", "inf"):
        flat = v.reshape(-1).clone()
        i = data.draw(st.integers(0, flat.numel() - 1), label="index")
        flat[i] = float(kind) * data.draw(st.sampled_from((1.0, -1.0)), label="sign")
        out[key] = flat.reshape(v.shape)
    elif kind == "shape":
        how = data.draw(st.sampled_from(("extra row", "flatten", "drop row")), label="how")
        if how == "extra row" or v.ndim == 0:
            out[key] = torch.cat((v.reshape(-1), v.reshape(-1)[:1]))
        elif how == "flatten":
            if v.ndim == 1:
                return None
            out[key] = v.reshape(-1)
        else:
            out[key] = v[:-1]
    return out


def _predictions(model: KBM, theta):
    if model.has_posterior:
        return model.predict(theta, return_std=True)
    return (model.predict(theta),)


def _load_outcome(model: KBM, sd: dict, theta) -> str:
    """ "raised", "harmless" (identical predictions; for a Bayesian model also the predictive std)
    or "silent" (loaded, predictions differ)."""
    fresh = _blank(model)
    try:
        fresh.load_state_dict(sd)
    except (ValueError, RuntimeError, TypeError, KeyError):
        return "raised"
    try:
        got = _predictions(fresh, theta)
    except NotFittedError:  # e.g. a flipped `fitted` flag: the model refuses to predict, not silent
        return "raised"
    ref = _predictions(model, theta)
    ok = len(got) == len(ref) and all(a.shape == b.shape and torch.equal(a, b) for a, b in zip(got, ref))
    return "harmless" if ok else "silent"


# Scaling these gives another valid model (undetectable without a checksum): not corruption.
_NOT_CORRUPTION = {("control_points", "scale"), ("posterior_cov", "scale"), ("noise_std", "scale")}
# issue 13 case 4 (matrices, alpha) and the non-finite posterior: tested separately below
_KNOWN_BUG_KEYS = ("matrices", "alpha")
_POSTERIOR = ("posterior_mean", "posterior_cov", "noise_std")
KEYS = ("control_points", "feature_map", "fitted", "joint_limits") + _POSTERIOR


def _cases():
    for key in KEYS:
        for kind in CORRUPTIONS:
            if (key, kind) in _NOT_CORRUPTION:
                continue
            if key == "fitted" and kind in ("scale", "nan", "inf") or key != "fitted" and kind == "flip":
                continue  # flip is for the bool flag, scale/nan/inf for the float buffers
            if key in ("posterior_cov", "noise_std") and kind in ("nan", "inf"):
                continue  # a known failure, see test_nonfinite_posterior_is_detected
            yield key, kind


@pytest.mark.parametrize("key, kind", list(_cases()))
@prop(8)
@given(cfg=kbm_configs(max_dof=2), data=st.data())
def test_corrupted_kbm_checkpoint_is_detected_or_harmless(key, kind, cfg, data):
    model = _fitted_kbm(**cfg, method="bayes" if key in _POSTERIOR else "lstsq")
    bad = _corrupt(model.state_dict(), key, kind, data)
    assume(bad is not None)
    theta = uniform((10, model.dof), -math.pi, math.pi, cfg["seed"] + 1)
    outcome = _load_outcome(model, bad, theta)
    assert outcome in ("raised", "harmless"), f"corrupted {key!r} ({kind}) loaded silently: predictions changed"


def test_corrupted_extra_state_and_keys_are_detected():
    from prop_strategies import DHArm

    arm = DHArm((0.3, 0.2), (0.5, -1.0), (0.1, 0.0), (0.0, 1.0))
    model = _fitted_kbm(arm, 0, out=3, variant="bezier", alpha=0.7)
    theta = uniform((10, 2), -math.pi, math.pi, 1)
    sd = model.state_dict()
    for extra in (
        {"dof": 2, "out_features": 3, "variant": "spline"},
        {"dof": 3, "out_features": 3, "variant": "bezier"},
        "garbage",
        None,
    ):
        bad = _copy(sd)
        bad["_extra_state"] = extra
        assert _load_outcome(model, bad, theta) in ("raised", "harmless"), extra
    bad = _copy(sd)
    del bad["_extra_state"]
    assert _load_outcome(model, bad, theta) == "raised"
    bad = _copy(sd)
    bad["unexpected"] = torch.zeros(1)
    assert _load_outcome(model, bad, theta) == "raised"


def _known_bug_case(cfg, data, key):
    model = _fitted_kbm(**cfg)
    sd = model.state_dict()
    kind = data.draw(st.sampled_from(("scale", "nan", "inf")), label="kind")
    bad = _corrupt(sd, key, kind, data)
    theta = uniform((10, model.dof), -math.pi, math.pi, cfg["seed"] + 1)
    fresh = _blank(model)
    try:
        fresh.load_state_dict(bad)
    except (ValueError, RuntimeError):
        return  # detected
    # harmless only if the loaded model is the original one (same predictions, alpha and matrices)
    same = torch.equal(fresh.predict(theta), model.predict(theta))
    same = same and torch.equal(fresh.alpha, model.alpha) and torch.equal(fresh.matrices, model.matrices)
    assert same, f"corrupted {key!r} ({kind}) loaded silently"


# no shrinking: these fail on their first example today, and shrinking only costs time
_CORRUPTION_PROP = settings(prop(10), phases=[Phase.explicit, Phase.reuse, Phase.generate])


# minimal example (shrunk): a 1-dof bezier KBM (alpha=1.0) whose `matrices` are scaled by 0.5 loads and
# predicts something else
@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # libcst, imported by Hypothesis on a failure
@_CORRUPTION_PROP
@given(cfg=kbm_configs(max_dof=2), data=st.data())
def test_corrupted_matrices_are_detected(cfg, data):
    _known_bug_case(cfg, data, "matrices")


# minimal example (shrunk): a 1-dof bezier KBM (alpha=1.0) whose `alpha` is scaled by 0.5 loads; alpha is
# then 0.5 while the matrices are those of 1.0 (NaN / inf alpha load too)
@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # libcst, imported by Hypothesis on a failure
@_CORRUPTION_PROP
@given(cfg=kbm_configs(max_dof=2), data=st.data())
def test_corrupted_alpha_is_detected(cfg, data):
    _known_bug_case(cfg, data, "alpha")


# minimal example: a 1-dof Bayesian KBM (fit(method="bayes") with fixed hyperparameters) whose
# posterior_cov[0, 0, 0] is NaN loads; predict(..., return_std=True) then gives a NaN std for output 0
# (noise_std[0] = inf: an inf std). Only the shape of these buffers is checked on load.
@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # libcst, imported by Hypothesis on a failure
@_CORRUPTION_PROP
@given(
    cfg=kbm_configs(max_dof=2),
    key=st.sampled_from(("posterior_cov", "noise_std")),
    kind=st.sampled_from(("nan", "inf")),
    data=st.data(),
)
def test_nonfinite_posterior_is_detected(cfg, key, kind, data):
    model = _fitted_kbm(**cfg, method="bayes")
    bad = _corrupt(model.state_dict(), key, kind, data)
    theta = uniform((10, model.dof), -math.pi, math.pi, cfg["seed"] + 1)
    assert _load_outcome(model, bad, theta) in ("raised", "harmless"), f"corrupted {key!r} ({kind}) loaded silently"
