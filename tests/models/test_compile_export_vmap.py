"""The models themselves under torch.compile (fullgraph), torch.export and torch.func.vmap(jacrev).

``forward`` of KBM, ComposedKBM, DBM and LagrangianDBM has no host sync and no data-dependent Python
branch once the eager checks (finite input, fitted flag) skip themselves while a graph is traced or a
transform applied (:func:`kbm_torch._validation.host_readable`); in eager mode they still raise.

Compiled with ``backend="aot_eager"``: dynamo's full-graph capture and AOT autograd's functionalised
trace, which is where host syncs and data-dependent branches fail, without Inductor's C++ build
(~50 s cold on a 2-core machine); ``test_inductor_compile_equals_eager`` (slow) runs the default backend.
"""

import math

import pytest
import torch

import kbm_torch.models.kbm as kbm_module
from kbm_torch import DBM, KBM, LagrangianDBM, NotFittedError
from kbm_torch._validation import host_readable
from kbm_torch.decomposition import ComposedKBM
from kbm_torch.robots import thesis_arm

F64 = torch.float64
KINEMATICS = ("kbm", "composed")
DYNAMICS = ("dbm", "dbm_kernel", "lagrangian")
MODELS = KINEMATICS + DYNAMICS


def two_link(q, qd, qdd):
    """Inverse dynamics of a planar two-link arm (unit masses and lengths, point masses at the tips):
    inside the function space of both DBMs, and no Robot / Pinocchio needed."""
    c1, s1 = torch.cos(q[..., 1]), torch.sin(q[..., 1])
    m00, m01, m11 = 3 + 2 * c1, 1 + c1, torch.ones_like(c1)
    h = s1 * (2 * qd[..., 0] * qd[..., 1] + qd[..., 1] ** 2)
    g0 = 9.81 * (2 * torch.cos(q[..., 0]) + torch.cos(q[..., 0] + q[..., 1]))
    g1 = 9.81 * torch.cos(q[..., 0] + q[..., 1])
    t0 = m00 * qdd[..., 0] + m01 * qdd[..., 1] - h + g0
    t1 = m01 * qdd[..., 0] + m11 * qdd[..., 1] + s1 * qd[..., 0] ** 2 + g1
    return torch.stack([t0, t1], dim=-1)


def states(n, seed):
    g = torch.Generator().manual_seed(seed)
    return tuple(torch.rand(n, 2, generator=g, dtype=F64) * 4 - 2 for _ in range(3))


def build(name):
    """A fitted model of each kind, small and exact (fits in well under a second)."""
    if name == "kbm":
        return KBM(3, 3, dtype=F64).init_from(thesis_arm(3, dtype=F64).position)
    if name == "composed":
        arm = thesis_arm(6, dtype=F64)
        model = ComposedKBM(6, (2, 2, 2), dtype=F64)
        return model.fit_independent(arm, 3**2 + 6, delta=math.radians(45), generator=torch.Generator().manual_seed(0))
    q, qd, qdd = states(300, seed=0)
    tau = two_link(q, qd, qdd)
    if name == "dbm":
        return DBM(2, dtype=F64).fit(q, qd, qdd, tau, method="lstsq")
    if name == "dbm_kernel":  # the terms held by the kernel against the samples
        return DBM(2, dtype=F64).fit(q[:60], qd[:60], qdd[:60], tau[:60], method="kernel")
    return LagrangianDBM(2, friction=True, dtype=F64).fit(q, qd, qdd, tau)


def unfitted(name):
    return {
        "kbm": lambda: KBM(3, 3, dtype=F64),
        "composed": lambda: ComposedKBM(6, (2, 2, 2), dtype=F64),
        "dbm": lambda: DBM(2, dtype=F64),
        "dbm_kernel": lambda: DBM(2, dtype=F64),
        "lagrangian": lambda: LagrangianDBM(2, friction=True, dtype=F64),
    }[name]()


def inputs(name, n, seed=1):
    """Example inputs of ``forward``: ``(theta,)`` or ``(q, qd, qdd)``, batch ``n``."""
    if name in KINEMATICS:
        dof = 3 if name == "kbm" else 6
        g = torch.Generator().manual_seed(seed)
        return (torch.rand(n, dof, generator=g, dtype=F64) * 4 - 2,)
    return states(n, seed)


@pytest.fixture(scope="module")
def fitted():
    return {name: build(name) for name in MODELS}


@pytest.fixture(autouse=True)
def fresh_dynamo():
    torch._dynamo.reset()
    yield
    torch._dynamo.reset()


def max_error(a, b):
    return float((a - b).abs().max())


# ------------------------------------------------------------------ torch.compile
@pytest.mark.parametrize("name", MODELS)
def test_compile_fullgraph_equals_eager(fitted, name):
    model = fitted[name]
    x = inputs(name, 6)
    compiled = torch.compile(model, fullgraph=True, backend="aot_eager")
    assert max_error(compiled(*x), model(*x)) <= 1e-12


def test_compile_with_a_dynamic_batch_is_one_graph_for_every_size(fitted, monkeypatch):
    """Chunking is eager-only: sizes above the chunk size neither recompile nor break the graph."""
    from torch._dynamo.utils import counters

    model = fitted["kbm"]
    monkeypatch.setattr(kbm_module, "CHUNK_ELEMENTS", 64)  # 3 rows per chunk in eager mode
    torch._dynamo.reset()
    counters.clear()
    compiled = torch.compile(model, fullgraph=True, dynamic=True, backend="aot_eager")
    for n in (5, 11, 40, 41):  # all above the eager chunk size
        (theta,) = inputs("kbm", n, seed=n)
        assert max_error(compiled(theta), model(theta)) <= 1e-12
    assert counters["stats"]["unique_graphs"] == 1


def test_compile_of_a_static_batch_above_the_chunk_size_equals_eager(fitted, monkeypatch):
    model = fitted["kbm"]
    monkeypatch.setattr(kbm_module, "CHUNK_ELEMENTS", 64)  # eager mode takes 4 chunks for 10 rows
    (theta,) = inputs("kbm", 10)
    compiled = torch.compile(model, fullgraph=True, backend="aot_eager")
    assert max_error(compiled(theta), model(theta)) <= 1e-12


def test_strict_export_with_a_dynamic_batch_above_the_chunk_size(fitted, monkeypatch):
    model = fitted["kbm"]
    monkeypatch.setattr(kbm_module, "CHUNK_ELEMENTS", 64)
    (theta,) = inputs("kbm", 5)
    batch = torch.export.Dim("batch")
    program = torch.export.export(model, (theta,), dynamic_shapes=({0: batch},), strict=True)
    (big,) = inputs("kbm", 100, seed=3)
    assert max_error(program.module()(big), model(big)) <= 1e-12


def test_compile_keeps_gradients(fitted):
    model = fitted["kbm"]
    (theta,) = inputs("kbm", 4)
    compiled = torch.compile(model, fullgraph=True, backend="aot_eager")
    grads = []
    for fn in (model, compiled):
        t = theta.clone().requires_grad_()
        grads.append(torch.autograd.grad(fn(t).sum(), t)[0])
    assert max_error(*grads) <= 1e-12


@pytest.mark.slow
@pytest.mark.parametrize("name", MODELS)
def test_inductor_compile_equals_eager(fitted, name):
    model = fitted[name]
    x = inputs(name, 6)
    assert max_error(torch.compile(model, fullgraph=True)(*x), model(*x)) <= 1e-12


# ------------------------------------------------------------------ torch.export
@pytest.mark.parametrize("name", MODELS)
def test_export_equals_eager(fitted, name):
    model = fitted[name]
    x = inputs(name, 5)
    program = torch.export.export(model, x)
    assert max_error(program.module()(*x), model(*x)) <= 1e-12


@pytest.mark.parametrize("name", MODELS)
def test_export_with_a_dynamic_batch_equals_eager(fitted, name):
    model = fitted[name]
    batch = torch.export.Dim("batch")
    x = inputs(name, 5)
    program = torch.export.export(model, x, dynamic_shapes=tuple({0: batch} for _ in x))
    for n in (2, 9):  # batch sizes other than the example's
        other = inputs(name, n, seed=n)
        assert max_error(program.module()(*other), model(*other)) <= 1e-12
    empty = inputs(name, 0)
    assert program.module()(*empty).shape == model(*empty).shape  # (0, out), as in eager mode


# ------------------------------------------------------------------ torch.func
@pytest.mark.parametrize("name", KINEMATICS)
def test_vmap_of_jacrev_equals_the_analytic_jacobian(fitted, name):
    model = fitted[name]
    (theta,) = inputs(name, 7)
    jac = torch.func.vmap(torch.func.jacrev(model))(theta)
    assert jac.shape == (7, 3, theta.shape[-1])
    assert max_error(jac, model.jacobian(theta)) <= 1e-11


@pytest.mark.parametrize("name", DYNAMICS)
def test_vmap_of_jacrev_equals_autograd(fitted, name):
    model = fitted[name]
    q, qd, qdd = inputs(name, 4)
    jacs = torch.func.vmap(torch.func.jacrev(model, argnums=(0, 1, 2)))(q, qd, qdd)  # 3 x (4, dof, dof)
    for i in range(4):
        expected = torch.autograd.functional.jacobian(model, (q[i], qd[i], qdd[i]))
        for got, want in zip(jacs, expected):
            assert max_error(got[i], want) <= 1e-12
    # d tau / d qdd is the learned mass matrix
    assert max_error(jacs[2], model.mass_matrix(q)) <= 1e-10


# ------------------------------------------------------------------ eager checks
@pytest.mark.parametrize("name", MODELS)
@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_eager_forward_and_predict_still_refuse_non_finite_input(fitted, name, bad):
    model = fitted[name]
    x = [t.clone() for t in inputs(name, 3)]
    x[0][1, 0] = bad
    with pytest.raises(ValueError, match="non-finite"):
        model(*x)
    with pytest.raises(ValueError, match="non-finite"):
        model.predict(*x)


@pytest.mark.parametrize("name", MODELS)
def test_eager_forward_of_an_unfitted_model_still_raises(name):
    model = unfitted(name)
    with pytest.raises(NotFittedError):
        model(*inputs(name, 3))
    with pytest.raises(NotFittedError):  # the flag is a plain buffer inside the transform: still read
        torch.func.vmap(model)(*inputs(name, 3))


@pytest.mark.parametrize("name", ["kbm", "dbm", "lagrangian"])
def test_under_vmap_the_finite_check_is_skipped(fitted, name):
    model = fitted[name]
    x = [t.clone() for t in inputs(name, 3)]
    x[0][1, 0] = math.nan
    out = torch.func.vmap(model)(*x)  # no error: the values are not readable under vmap
    assert out[1].isnan().any() and out[[0, 2]].isfinite().all()


@pytest.mark.parametrize("transform", ["grad", "jacrev", "jacfwd"])
def test_gradient_transforms_without_vmap_still_refuse_non_finite_input(fitted, transform):
    model = fitted["kbm"]
    (theta,) = inputs("kbm", 1)
    theta = theta[0].clone()
    theta[1] = math.nan
    fn = (lambda t: model(t[None]).sum()) if transform == "grad" else (lambda t: model(t[None])[0])
    with pytest.raises(ValueError, match="non-finite"):
        getattr(torch.func, transform)(fn)(theta)


def test_values_are_host_readable_in_eager_mode_and_under_gradient_transforms_only():
    x = torch.zeros(3)
    assert host_readable(x)
    assert not torch.func.vmap(lambda t: t + host_readable(t))(x).any()
    assert torch.func.jacrev(lambda t: t * host_readable(t))(x).diagonal().all()  # readable: the values are there
    assert torch.func.jacfwd(lambda t: t * host_readable(t))(x).diagonal().all()
    assert not torch.func.vmap(torch.func.jacrev(lambda t: t * host_readable(t)))(x[:, None]).any()
    compiled = torch.compile(lambda t: t + host_readable(t), fullgraph=True, backend="aot_eager")
    assert bool((compiled(x) == 0).all())
    assert not host_readable(torch.zeros(3, device="meta"))
