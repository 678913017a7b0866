"""DBM surface: shapes, dtypes, errors, NLMS, PLS, state."""

import math
import warnings

import pytest
import torch

from conftest import BATCH_SHAPES, DTYPES
from kbm_torch import DBM, NotFittedError, UnderdeterminedWarning
from kbm_torch.exceptions import FitStatus
from kbm_torch.models import _dbm_regressors as reg


def toy_dynamics(q, qd, qdd):
    """A 2-joint arm-like system inside the DBM's function space."""
    c1, s1 = torch.cos(q[..., 1]), torch.sin(q[..., 1])
    m00, m01, m11 = 3 + 2 * c1, 1 + c1, torch.ones_like(c1)
    h = s1 * (2 * qd[..., 0] * qd[..., 1] + qd[..., 1] ** 2)
    g0 = 9.81 * (2 * torch.cos(q[..., 0]) + torch.cos(q[..., 0] + q[..., 1]))
    g1 = 9.81 * torch.cos(q[..., 0] + q[..., 1])
    t0 = m00 * qdd[..., 0] + m01 * qdd[..., 1] - h + g0
    t1 = m01 * qdd[..., 0] + m11 * qdd[..., 1] + s1 * qd[..., 0] ** 2 + g1
    return torch.stack([t0, t1], dim=-1)


def data(n, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    q, qd, qdd = (torch.rand(3, n, 2, generator=g, dtype=torch.float64) * 2 - 1) * torch.tensor(
        [2.0, 1.0, 2.0], dtype=torch.float64
    )[:, None, None]
    return [x.to(dtype) for x in (q, qd, qdd, toy_dynamics(q, qd, qdd))]


@pytest.fixture(scope="module")
def model():
    return DBM(2, dtype=torch.float64).fit(*data(300))


@pytest.mark.parametrize("batch", BATCH_SHAPES)
def test_batched_shapes(model, batch):
    q = torch.zeros(*batch, 2, dtype=torch.float64)
    assert model.predict(q, q, q).shape == (*batch, 2)
    assert model.gravity(q).shape == (*batch, 2)
    assert model.coriolis(q, q).shape == (*batch, 2)
    assert model.mass_matrix(q).shape == (*batch, 2, 2)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("structure", ["full", "serial"])
def test_fits_the_toy_system_in_both_dtypes(dtype, structure):
    q, qd, qdd, tau = data(300, dtype=dtype)
    m = DBM(2, structure=structure, dtype=dtype).fit(q, qd, qdd, tau)
    assert m.weights_0.dtype == dtype
    qt, qdt, qddt, taut = data(100, seed=1, dtype=dtype)
    err = (m.predict(qt, qdt, qddt) - taut).abs().max()
    assert float(err) < (1e-9 if dtype == torch.float64 else 1e-3)


def test_components_of_the_toy_system(model):
    q, qd, _, _ = data(50, seed=2)
    zero = torch.zeros_like(q)
    assert torch.allclose(model.gravity(q), toy_dynamics(q, zero, zero), atol=1e-9)
    assert torch.allclose(model.coriolis(q, qd), toy_dynamics(q, qd, zero) - toy_dynamics(q, zero, zero), atol=1e-9)
    m = model.mass_matrix(q)
    assert torch.allclose(m[:, 0, 1], 1 + torch.cos(q[:, 1]), atol=1e-9)
    assert torch.allclose(m, m.transpose(-1, -2), atol=1e-9)


def test_forward_is_differentiable_in_the_inputs(model):
    q, qd, qdd, _ = data(5, seed=3)
    qdd = qdd.clone().requires_grad_(True)
    model(q, qd, qdd).sum().backward()
    # d tau / d qdd summed over torques = column sums of M
    assert torch.allclose(qdd.grad, model.mass_matrix(q).sum(-2), atol=1e-9)


def test_trainable_weights_get_gradients():
    q, qd, qdd, tau = data(64)
    m = DBM(2, dtype=torch.float64).trainable()
    loss = (m(q, qd, qdd) - tau).pow(2).mean()
    loss.backward()
    assert m.weights_0.grad is not None and float(m.weights_0.grad.abs().max()) > 0


def test_nlms_with_lr_one_reproduces_the_sample():
    q, qd, qdd, tau = data(3)
    m = DBM(2, dtype=torch.float64)
    m.partial_fit(q[:1], qd[:1], qdd[:1], tau[:1], lr=1.0)
    assert torch.allclose(m.predict(q[:1], qd[:1], qdd[:1]), tau[:1], atol=1e-12)


def test_nlms_converges():
    q, qd, qdd, tau = data(200)
    m = DBM(2, dtype=torch.float64)
    errors = []
    for _ in range(10):  # slow but steady: the regressors are far from orthogonal
        m.partial_fit(q, qd, qdd, tau, lr=0.5)
        errors.append(float((m.predict(q, qd, qdd) - tau).abs().mean()))
    assert errors[-1] < 0.3 * errors[0]
    assert errors == sorted(errors, reverse=True)


def test_nlms_depends_on_alpha():
    q, qd, qdd, tau = data(20)
    a = DBM(2, alpha=math.pi / 4, dtype=torch.float64).partial_fit(q, qd, qdd, tau, lr=0.5)
    b = DBM(2, alpha=1.2, dtype=torch.float64).partial_fit(q, qd, qdd, tau, lr=0.5)
    assert not torch.allclose(a.weights_0, b.weights_0)


def test_pls_with_zero_threshold_equals_lstsq_and_stops_early_otherwise():
    q, qd, qdd, tau = data(300)
    lstsq = DBM(2, dtype=torch.float64).fit(q, qd, qdd, tau, method="lstsq")
    pls = DBM(2, dtype=torch.float64).fit(q, qd, qdd, tau, method="pls", e_max=0.0)
    qt, qdt, qddt, _ = data(50, seed=4)
    assert torch.allclose(pls.predict(qt, qdt, qddt), lstsq.predict(qt, qdt, qddt), atol=1e-6)
    early = DBM(2, dtype=torch.float64).fit(q, qd, qdd, tau, method="pls", e_max=0.5)
    assert max(early.fit_info_.parts[0].solve.n_components) < 34
    assert early.fit_info_.method == "pls" and early.fit_info_.status is FitStatus.SOLVED


def test_ridge_shrinks_the_weights():
    q, qd, qdd, tau = data(300)
    plain = DBM(2, dtype=torch.float64).fit(q, qd, qdd, tau)
    ridged = DBM(2, dtype=torch.float64).fit(q, qd, qdd, tau, ridge=1.0)
    assert float(ridged.weights_0.norm()) < float(plain.weights_0.norm())


def test_underdetermined_fit_warns():
    q, qd, qdd, tau = data(20)
    with pytest.warns(UnderdeterminedWarning):
        DBM(2, dtype=torch.float64).fit(q, qd, qdd, tau, method="lstsq")
    with pytest.warns(UnderdeterminedWarning):
        DBM(2, dtype=torch.float64).fit(q, qd, qdd, tau, method="kernel")


def test_auto_picks_the_smaller_matrix():
    q, qd, qdd, tau = data(20)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = DBM(2, dtype=torch.float64).fit(q, qd, qdd, tau)
    assert m.fit_info_.method == "kernel"  # 20 samples < 34 parameters: the kernel route
    assert m.fit_info_.status is FitStatus.RANK_DEFICIENT  # the minimum-norm interpolant
    assert all(p.status is p.solve.status is FitStatus.RANK_DEFICIENT for p in m.fit_info_.parts)
    m = DBM(2, dtype=torch.float64).fit(*data(300))
    assert m.fit_info_.method == "lstsq" and m.fit_info_.parts[0].solve.method == "qr"
    assert m.fit_info_.status is FitStatus.SOLVED and m.fit_info_.n_samples == 300


def test_memory_limit_is_explained():
    q, qd, qdd, tau = data(300)
    with pytest.raises(MemoryError, match="method='kernel'"):
        DBM(2, dtype=torch.float64).fit(q, qd, qdd, tau, method="lstsq", max_memory=1000)
    with pytest.raises(MemoryError, match="fewer samples"):
        DBM(2, dtype=torch.float64).fit(q, qd, qdd, tau, method="kernel", max_memory=1000)


def test_state_dict_round_trip(model):
    clone = DBM(2, dtype=torch.float64)
    clone.load_state_dict(model.state_dict())
    q, qd, qdd, _ = data(10, seed=5)
    assert torch.equal(clone.predict(q, qd, qdd), model.predict(q, qd, qdd))


def test_bad_input_is_refused(model):
    q = torch.zeros(4, 2, dtype=torch.float64)
    with pytest.raises(ValueError, match=r"\(\.\.\., 2\)"):
        model.predict(torch.zeros(4, 3, dtype=torch.float64), q, q)
    with pytest.raises(ValueError, match="same shape"):
        model.predict(q, torch.zeros(5, 2, dtype=torch.float64), q)
    bad = q.clone()
    bad[0, 0] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        model.predict(bad, q, q)
    with pytest.raises(TypeError, match="dtype"):
        model.predict(q.float(), q, q)
    with pytest.raises(NotFittedError):
        DBM(2).predict(q.float(), q.float(), q.float())
    with pytest.raises(ValueError, match="method"):
        DBM(2, dtype=torch.float64).fit(q, q, q, q, method="svd")
    with pytest.raises(ValueError, match="ridge"):
        DBM(2, dtype=torch.float64).fit(q, q, q, q, ridge=-1.0)
    with pytest.raises(ValueError, match="e_max"):
        DBM(2, dtype=torch.float64).fit(q, q, q, q, e_max=0.1)
    with pytest.raises(ValueError, match="lr"):
        DBM(2, dtype=torch.float64).partial_fit(q, q, q, q, lr=1.5)
    with pytest.raises(ValueError, match="dof"):
        DBM(0)
    with pytest.raises(ValueError, match="structure"):
        DBM(2, structure="tiny")
    with pytest.raises(ValueError, match="pi/2"):
        DBM(2, alpha=math.pi / 2)


@pytest.mark.parametrize("structure", ["full", "serial"])
def test_friction_columns(structure):
    q, qd, qdd, tau = data(400)
    fv, fc = torch.tensor([0.5, 0.2], dtype=torch.float64), torch.tensor([0.3, 0.1], dtype=torch.float64)
    friction = fv * qd + fc * torch.tanh(qd / 1e-2)
    m = DBM(2, structure=structure, friction=True, dtype=torch.float64).fit(q, qd, qdd, tau + friction)
    assert m.n_parameters == DBM(2, structure=structure).n_parameters + 4
    assert torch.allclose(m.friction_torque(qd), friction, atol=1e-9)
    assert torch.allclose(m.gravity(q), DBM(2, dtype=torch.float64).fit(q, qd, qdd, tau).gravity(q), atol=1e-8)
    plain = DBM(2, structure=structure, dtype=torch.float64).fit(q, qd, qdd, tau + friction)
    assert float((plain.predict(q, qd, qdd) - tau - friction).abs().max()) > 1e-2  # negative control


def test_kernel_fit_keeps_samples_and_materializes_to_the_same_model():
    q, qd, qdd, tau = data(300)
    m = DBM(2, dtype=torch.float64).fit(q, qd, qdd, tau, method="kernel", ridge=1e-8)
    assert m.fit_info_.method == "kernel" and m.fit_info_.status is FitStatus.SOLVED
    assert float(m.weights_0.abs().max()) == 0  # held by the kernel fit, not as weights
    qt, qdt, qddt, taut = data(50, seed=6)
    dual = m.predict(qt, qdt, qddt)
    assert float((dual - taut).abs().max()) < 1e-4
    grav, inertia = m.gravity(qt), m.mass_matrix(qt)
    m.materialize()
    assert float(m.weights_0.abs().max()) > 0
    assert torch.allclose(m.predict(qt, qdt, qddt), dual, atol=1e-9)
    assert torch.allclose(m.gravity(qt), grav, atol=1e-9) and torch.allclose(m.mass_matrix(qt), inertia, atol=1e-9)


def test_kernel_fit_survives_state_dict_and_dtype_moves():
    q, qd, qdd, tau = data(200)
    m = DBM(2, dtype=torch.float64).fit(q, qd, qdd, tau, method="kernel", ridge=1e-6)
    clone = DBM(2, dtype=torch.float64)
    clone.load_state_dict(m.state_dict())
    qt, qdt, qddt, _ = data(20, seed=7)
    assert torch.equal(clone.predict(qt, qdt, qddt), m.predict(qt, qdt, qddt))
    low = clone.to(torch.float32)
    assert torch.allclose(
        low.predict(qt.float(), qdt.float(), qddt.float()).double(), m.predict(qt, qdt, qddt), atol=1e-3
    )


def test_staged_fit_mixes_kernel_and_lstsq_and_refits_replace_terms():
    q, qd, qdd, tau = data(300)
    zero = torch.zeros_like(q)
    m = DBM(2, dtype=torch.float64)
    m.fit_staged(static=(q, toy_dynamics(q, zero, zero)), method="kernel", ridge=1e-9)
    m.fit_staged(no_acceleration=(q, qd, toy_dynamics(q, qd, zero)), dynamic=(q, qd, qdd, tau), method="lstsq")
    qt, qdt, qddt, taut = data(50, seed=8)
    assert float((m.predict(qt, qdt, qddt) - taut).abs().max()) < 1e-3
    m.fit(q, qd, qdd, tau, method="lstsq")  # a full refit drops the kernel term
    assert m.kernel_terms == [[]] and m.get_extra_state()["kernel_terms"] == [[]]
    assert float((m.predict(qt, qdt, qddt) - taut).abs().max()) < 1e-9


@pytest.mark.parametrize("structure", ["full", "serial"])
def test_control_points_reproduce_the_model_in_the_bezier_basis(structure):
    from kbm_torch.basis.harmonic import kron_rows

    q, qd, qdd, tau = data(300)
    m = DBM(2, structure=structure, alpha=1.1, dtype=torch.float64).fit(q, qd, qdd, tau)
    cps = m.control_points()
    qt, qdt, qddt, _ = data(40, seed=9)
    metric = reg.bezier_factors(qt, m.alpha)  # per order: (Bézier values, A^T b)
    for g, group in enumerate(m._groups):
        cols = []
        for block in group.blocks:
            parts = [metric[o][0][:, l] for l, o in enumerate(block.orders) if o > 0]
            basis = kron_rows(parts) if parts else torch.ones(qt.shape[0], 1, dtype=qt.dtype)
            cols.append(basis * reg.block_scalars(block, qdt, qddt, m.coulomb_width)[:, None])
        pred = torch.cat(cols, 1) @ cps[g]
        assert torch.allclose(pred, m.predict(qt, qdt, qddt)[:, group.outputs], atol=1e-9)
    # the Bézier basis is a partition of unity: a constant gravity torque has constant control points
    const = DBM(1, dtype=torch.float64).fit(
        q[:, :1], qd[:, :1], qdd[:, :1], torch.full((300, 1), 2.0, dtype=torch.float64)
    )
    assert torch.allclose(const.control_points()[0][:3], torch.full((3, 1), 2.0, dtype=torch.float64), atol=1e-9)


def test_unfitted_model_raises_like_an_unfitted_kbm_and_trainable_counts_as_fitted():
    q = torch.zeros(3, 2, dtype=torch.float64)
    m = DBM(2, dtype=torch.float64)
    for call in (
        lambda: m(q, q, q),
        lambda: m.predict(q, q, q),
        lambda: m.gravity(q),
        lambda: m.coriolis(q, q),
        lambda: m.friction_torque(q),
        lambda: m.mass_matrix(q),
    ):
        with pytest.raises(NotFittedError, match="DBM is not fitted yet: call fit"):
            call()
    assert m.trainable()(q, q, q).shape == (3, 2)  # a gradient-trained layer starts from zeros


def test_inertia_is_a_deprecated_alias_of_mass_matrix(model):
    q, _, _, _ = data(5, seed=10)
    with pytest.warns(DeprecationWarning, match="mass_matrix"):
        m = model.inertia(q)
    assert torch.equal(m, model.mass_matrix(q))


def test_partial_fit_and_staged_fit_records():
    q, qd, qdd, tau = data(30)
    m = DBM(2, dtype=torch.float64).partial_fit(q, qd, qdd, tau)
    assert m.fit_info_.status is FitStatus.INCREMENTAL and m.fit_info_.method == "nlms" and m.fit_info_.n_samples == 30
    zero = torch.zeros_like(q)
    s = DBM(2, structure="serial", dtype=torch.float64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        s.fit_staged(static=(q, toy_dynamics(q, zero, zero)), dynamic=(q, qd, qdd, tau), method="lstsq")
    kinds = [p.kinds for p in s.fit_info_.parts]
    assert kinds == [("gravity",)] * 2 + [("inertia",)] * 2  # per stage, one part per group of torques
    assert sorted(o for p in s.fit_info_.parts[:2] for o in p.outputs) == [0, 1] and s.fit_info_.n_samples == 60


def test_kernel_terms_of_an_older_checkpoint_load():
    q, qd, qdd, tau = data(100)
    m = DBM(2, dtype=torch.float64).fit(q, qd, qdd, tau, method="kernel", ridge=1e-6)
    sd = m.state_dict()
    t = m.kernel_terms[0][0]
    sd["_extra_state"] = {
        "primal": [[]],
        "dual": [[{"blocks": list(t.blocks), "q": t.q, "qd": t.qd, "qdd": t.qdd, "alpha": t.coef}]],
    }
    old = DBM(2, dtype=torch.float64)
    old.load_state_dict(sd)
    assert torch.equal(old.predict(q, qd, qdd), m.predict(q, qd, qdd))
    sd["_extra_state"] = {"kernel_terms": [[], []]}
    with pytest.raises(ValueError, match="groups of torques"):
        DBM(2, dtype=torch.float64).load_state_dict(sd)


def test_max_memory_and_lr_take_numpy_numbers():
    # review: the options table refused numpy integers the old checks accepted
    import numpy as np

    from kbm_torch.models._dynamics_checks import check_lr, check_max_memory

    assert check_max_memory(np.int64(2**33)) == 2**33
    assert check_lr(np.float64(0.5)) == 0.5
    with pytest.raises(ValueError, match="max_memory"):
        check_max_memory(True)
