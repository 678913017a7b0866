"""``KBM.init_from`` on tensor grids (issue 16, item 2): the joint-by-joint Kronecker solve
(:mod:`kbm_torch.solvers.grid_interpolation`) against a dense solve, the old ``fit`` route, robots at
dof 10, user grids in any row order, and the errors for theta that cannot determine the KBM."""

import math

import pytest
import torch

from kbm_torch import KBM
from kbm_torch.basis.tensor import tensor_product_rows
from kbm_torch.robots import from_dh, from_urdf
from kbm_torch.solvers import interpolate_on_grid
from kbm_torch.solvers.grid_interpolation import tensor_grid_index

F64, F32 = torch.float64, torch.float32
NODES = (-2 * math.pi / 3, 0.0, 2 * math.pi / 3)


def _digits(dof):
    """Base-3 digits ``(3**dof, dof)`` of the grid index, joint 0 least significant (written out here)."""
    idx = torch.arange(3**dof)
    return torch.stack([(idx // 3**j) % 3 for j in range(dof)], dim=1)


def _grid(nodes):
    """The tensor grid ``(3**dof, dof)`` of per-joint nodes ``(dof, 3)``, in grid-index order."""
    nodes = torch.as_tensor(nodes)
    return torch.gather(nodes.T, 0, _digits(nodes.shape[0]))


def _default_grid(kinds, stroke, dtype):
    """The documented default of ``init_from``: {-2pi/3, 0, 2pi/3}, low / centre / high of a stroke."""
    rows = [(lo, (lo + hi) / 2, hi) if k == "prismatic" else NODES for k, (lo, hi) in zip(kinds, stroke)]
    return _grid(torch.tensor(rows, dtype=dtype))


def _separable(kinds, out, gen, terms=3):
    """A function in every KBM's space, written without the library: sums of products of per-joint
    ``a + b cos t + c sin t`` (revolute) or ``a + b d + c d**2`` (prismatic, metres)."""
    coef = torch.rand(terms, out, len(kinds), 3, generator=gen, dtype=F64) - 0.5
    coef[..., 0] += 1.0  # factors near 1: values O(1) at any dof
    prismatic = torch.tensor([k == "prismatic" for k in kinds])

    def f(t):
        t = t.double()
        feats = torch.where(
            prismatic[:, None],
            torch.stack((torch.ones_like(t), t, t**2), -1),
            torch.stack((torch.ones_like(t), t.cos(), t.sin()), -1),
        )  # (n, dof, 3)
        return torch.einsum("tojk,njk->ntoj", coef, feats).prod(-1).sum(1)  # (n, out)

    return f


def _memo(f):
    """``f`` evaluated once per distinct input (the dof-10 tests share the grid values)."""
    seen = []

    def g(t):
        for key, value in seen:
            if key.dtype == t.dtype and key.shape == t.shape and torch.equal(key, t):
                return value
        seen.append((t.clone(), f(t)))
        return seen[-1][1]

    return g


def _angles(kinds, stroke, n, gen, dtype=F64):
    """Revolute joints over the whole circle, prismatic over twice their stroke (centred)."""
    u = 2 * torch.rand(n, len(kinds), generator=gen, dtype=F64) - 1
    s = torch.tensor(stroke, dtype=F64)
    c, h = s.mean(1), (s[:, 1] - s[:, 0]) / 2
    prismatic = torch.tensor([k == "prismatic" for k in kinds])
    return torch.where(prismatic, c + 2 * h * u, math.pi * u).to(dtype)


def _kinds(dof, mixed):
    return ["prismatic" if mixed and j % 3 == 1 else "revolute" for j in range(dof)]


def _strokes(dof):
    return [(-0.2 + 0.05 * j, 0.3 + 0.1 * j) for j in range(dof)]


# ------------------------------------------------------------------ the pure solver
@pytest.mark.parametrize("dof", [1, 2, 4])
@pytest.mark.parametrize("dtype", [F32, F64])
def test_interpolate_on_grid_matches_a_dense_solve(dof, dtype):
    gen = torch.Generator().manual_seed(dof)
    phi = torch.eye(3, dtype=F64) + 0.4 * torch.rand(dof, 3, 3, generator=gen, dtype=F64)  # (dof, 3, 3)
    values = torch.randn(3**dof, 2, generator=gen, dtype=F64)
    # dense reference: design rows at the grid points, row iota(a) = prod_j Phi_j[a_j, :]
    rows = tensor_product_rows(phi[torch.arange(dof), _digits(dof)])  # (P, P)
    expected = torch.linalg.solve(rows, values)
    got = interpolate_on_grid(values.to(dtype), phi.to(dtype))
    assert got.dtype == dtype and got.shape == values.shape
    assert float((got.double() - expected).abs().max()) < (1e-12 if dtype == F64 else 1e-4)


def test_interpolate_on_grid_refuses_a_singular_joint_and_bad_shapes():
    phi = torch.eye(3, dtype=F64).repeat(2, 1, 1)
    phi[1, 2] = phi[1, 0]  # joint 1: two nodes with the same basis values
    with pytest.raises(ValueError, match="nodes of joint 1"):
        interpolate_on_grid(torch.zeros(9, 1, dtype=F64), phi)
    with pytest.raises(ValueError, match=r"values of shape \(3\*\*2 = 9, out\)"):
        interpolate_on_grid(torch.zeros(8, 1, dtype=F64), torch.eye(3, dtype=F64).repeat(2, 1, 1))
    with pytest.raises(ValueError, match=r"node_basis of shape \(dof, 3, 3\)"):
        interpolate_on_grid(torch.zeros(9, 1, dtype=F64), torch.eye(3, dtype=F64))


def test_tensor_grid_index_recognises_shuffled_grids_only():
    gen = torch.Generator().manual_seed(0)
    nodes = torch.sort(torch.randn(3, 3, generator=gen, dtype=F64), dim=1).values  # (dof, 3)
    grid = _grid(nodes)
    perm = torch.randperm(27, generator=gen)
    found = tensor_grid_index(grid[perm])
    assert found is not None
    got_nodes, index = found
    assert torch.equal(got_nodes, nodes) and torch.equal(index, perm)
    assert torch.equal(grid[index], grid[perm])  # the index says where each row sits on the grid
    repeated = grid.clone()
    repeated[5] = repeated[4]  # 27 rows, 3 values per column, one grid point missing
    assert tensor_grid_index(repeated) is None
    assert tensor_grid_index(grid[:-1]) is None
    assert tensor_grid_index(torch.rand(27, 3, generator=gen, dtype=F64)) is None


# ------------------------------------------------------------------ against the old fit route
@pytest.mark.parametrize("dof", [1, 3, 5])
@pytest.mark.parametrize("variant", ["bezier", "spline"])
@pytest.mark.parametrize("mixed", [False, True])
@pytest.mark.parametrize("dtype", [F32, F64])
def test_init_from_equals_the_fit_route(dof, variant, mixed, dtype):
    kinds, stroke = _kinds(dof, mixed), _strokes(dof)
    f = _separable(kinds, 3, torch.Generator().manual_seed(dof))
    kw = dict(variant=variant, joint_types=kinds, stroke=stroke, dtype=dtype)
    model = KBM(dof, 3, **kw).init_from(f)
    grid = _default_grid(kinds, stroke, dtype)
    reference = KBM(dof, 3, **kw).fit(grid, f(grid).to(dtype))  # the old route: least squares on the grid
    assert model.fit_info_.method == "grid" and model.fit_info_.status.ok
    assert float(model.fit_info_.rms_residual.max()) < (1e-12 if dtype == F64 else 1e-5)
    scale = float(reference.control_points.abs().max())
    err = float((model.control_points - reference.control_points).abs().max()) / scale
    assert err < (1e-9 if dtype == F64 else 1e-5)
    torch.testing.assert_close(model.feature_map, reference.feature_map)  # same state as fit()
    test = _angles(kinds, stroke, 200, torch.Generator().manual_seed(1), dtype)
    assert float((model.predict(test).double() - f(test)).abs().max()) < (1e-9 if dtype == F64 else 1e-4)


def test_init_from_keeps_batch_shapes_gradient_mode_and_casts_fn_output():
    f = _separable(_kinds(3, False), 2, torch.Generator().manual_seed(3))
    grid = _grid(torch.tensor([NODES] * 3, dtype=F32))
    model = KBM(3, 2, dtype=F32).trainable().init_from(f, theta=grid.reshape(3, 9, 3))  # fn returns float64
    assert isinstance(model.control_points, torch.nn.Parameter) and model.fit_info_.method == "grid"
    test = _angles(_kinds(3, False), _strokes(3), 50, torch.Generator().manual_seed(0), F32)
    assert float((model.predict(test).double() - f(test)).abs().max()) < 1e-4


# ------------------------------------------------------------------ user grids
@pytest.mark.parametrize("mixed", [False, True])
def test_a_shuffled_user_grid_uses_the_kronecker_solve(mixed):
    dof = 4
    kinds, stroke = _kinds(dof, mixed), _strokes(dof)
    gen = torch.Generator().manual_seed(5)
    nodes = torch.tensor([(-1.0, 0.4, 2.5), (-2.9, -0.3, 1.1), (0.2, 1.3, 2.4), (-0.7, 0.5, 3.0)], dtype=F64)
    theta = _grid(nodes)[torch.randperm(3**dof, generator=gen)]
    f = _separable(kinds, 3, gen)
    kw = dict(variant="bezier", joint_types=kinds, stroke=stroke, dtype=F64)
    model = KBM(dof, 3, **kw).init_from(f, theta=theta)
    reference = KBM(dof, 3, **kw).fit(theta, f(theta))
    assert model.fit_info_.method == "grid" and reference.fit_info_.method != "grid"
    assert float((model.control_points - reference.control_points).abs().max()) < 1e-9
    test = _angles(kinds, stroke, 200, gen)
    assert float((model.predict(test) - f(test)).abs().max()) < 1e-9


def test_a_dof10_shuffled_user_grid_is_exact_without_normal_equations():
    dof = 10
    kinds, stroke = _kinds(dof, True), _strokes(dof)
    gen = torch.Generator().manual_seed(10)
    jitter = 0.3 * torch.rand(dof, 3, generator=gen, dtype=F64)  # well spread, not the default nodes
    nodes = torch.tensor(NODES, dtype=F64) + jitter + torch.rand(dof, 1, generator=gen, dtype=F64)
    prismatic = torch.tensor([k == "prismatic" for k in kinds])[:, None]
    nodes = torch.where(prismatic, torch.tensor([-0.2, 0.1, 0.4], dtype=F64) + jitter / 10, nodes)
    theta = _grid(nodes)[torch.randperm(3**dof, generator=gen)]
    f = _separable(kinds, 3, gen)
    model = KBM(dof, 3, variant="spline", joint_types=kinds, stroke=stroke, dtype=F64).init_from(f, theta=theta)
    assert model.fit_info_.method == "grid"
    test = _angles(kinds, stroke, 300, gen)
    assert float((model.predict(test) - f(test)).abs().max()) < 1e-9


# ------------------------------------------------------------------ robots at dof 10
@pytest.fixture(scope="module")
def dh10():
    gen = torch.Generator().manual_seed(2)
    a = (0.05 + 0.1 * torch.rand(10, generator=gen, dtype=F64)).tolist()
    alpha = (math.pi * (torch.rand(10, generator=gen, dtype=F64) - 0.5)).tolist()
    d = (0.1 * torch.rand(10, generator=gen, dtype=F64)).tolist()
    robot = from_dh(a, alpha, d, dtype=F64)
    return robot, _memo(lambda t: robot.position(t.double()))


@pytest.mark.parametrize("variant", ["bezier", "spline"])
@pytest.mark.parametrize("dtype", [F32, F64])
def test_dof10_dh_chain_is_exact_at_random_angles(dh10, variant, dtype):
    robot, fn = dh10
    model = KBM(10, 3, variant=variant, dtype=dtype).init_from(fn)
    assert model.fit_info_.method == "grid" and model.fit_info_.n_samples == 3**10
    gen = torch.Generator().manual_seed(4)
    if dtype == F64:  # the whole circle
        test = 2 * math.pi * torch.rand(300, 10, generator=gen, dtype=F64) - math.pi
        assert float((model.predict(test) - robot.position(test)).abs().max()) < 1e-9
        return
    # float32: the control points are the float64 ones to rounding; predictions far out are not, since
    # there the Bezier basis has sum |B_i| ~ 1e6 (it cancels), which no float32 control net escapes
    exact = KBM(10, 3, variant=variant, dtype=F64).init_from(fn).control_points
    err = (model.control_points.double() - exact).abs().max() / exact.abs().max()
    assert float(err) < 2e-6
    test = (math.pi / 2) * (2 * torch.rand(300, 10, generator=gen) - 1)  # +-90 deg
    assert float((model.predict(test).double() - robot.position(test.double())).abs().max()) < 1e-4


def _chain_urdf(kinds):
    """A 10-joint chain: revolute / prismatic joints about tilted axes, offsets between them."""
    links = "".join(f'<link name="l{j}"/>' for j in range(len(kinds) + 1))
    joints = ""
    for j, kind in enumerate(kinds):
        axis = ["0 0 1", "0 1 0", "1 0 0", "0 0.6 0.8"][j % 4]
        lim = "-0.3 0.5" if kind == "prismatic" else "-3.14159 3.14159"
        lo, hi = lim.split()
        joints += (
            f'<joint name="j{j}" type="{kind}"><parent link="l{j}"/><child link="l{j + 1}"/>'
            f'<origin xyz="0.0625 0.03125 {0.125 if j % 2 else -0.0625}" rpy="0.25 0 0.5"/><axis xyz="{axis}"/>'
            f'<limit lower="{lo}" upper="{hi}" effort="1" velocity="1"/></joint>'
        )
    return f'<?xml version="1.0"?><robot name="chain10">{links}{joints}</robot>'


def test_dof10_revolute_prismatic_robot_is_exact_for_both_variants():
    kinds = _kinds(10, True)
    robot = from_urdf(_chain_urdf(kinds), "l10", dtype=F64)
    fn = _memo(robot.position)
    test = _angles(kinds, [(-0.3, 0.5)] * 10, 300, torch.Generator().manual_seed(6))
    for variant in ("bezier", "spline"):
        model = KBM.for_robot(robot, 3, variant=variant).init_from(fn)
        assert model.joint_types == tuple(kinds) and model.fit_info_.method == "grid"
        assert float((model.predict(test) - robot.position(test)).abs().max()) < 1e-9


def test_icub_torso_and_arm_is_exact():
    pytest.importorskip("example_robot_data")
    from kbm_torch.robots import icub_arm

    robot = icub_arm(dtype=F64)
    model = KBM.for_robot(robot, 3).init_from(robot.position)
    test = 2 * math.pi * torch.rand(300, robot.dof, generator=torch.Generator().manual_seed(8), dtype=F64) - math.pi
    assert float((model.predict(test) - robot.position(test)).abs().max()) < 1e-9


# ------------------------------------------------------------------ errors
def _never(t):
    raise AssertionError("fn must not be evaluated when theta cannot determine the KBM")


def test_too_few_points_say_how_many_and_what_to_do():
    theta = torch.rand(10, 3, dtype=F64)
    with pytest.raises(ValueError, match=r"10 points.*27 = 3\*\*3.*theta=None.*>= 27 points.*method='bayes'"):
        KBM(3, 3, dtype=F64).init_from(_never, theta=theta)


def test_large_non_grid_refuses_before_allocating():
    theta = torch.rand(3**9 + 5, 9, dtype=F64)  # enough points, but no grid: 3**9 x 3**9 normal equations
    with pytest.raises(
        ValueError, match=r"no tensor grid.*19683 x 19683 float64 normal equations \(3\.1 GB\).*theta=None"
    ):
        KBM(9, 3, dtype=F64).init_from(_never, theta=theta)


def test_small_non_grid_still_fits_by_least_squares():
    kinds = _kinds(2, False)
    f = _separable(kinds, 3, torch.Generator().manual_seed(1))
    theta = _angles(kinds, _strokes(2), 20, torch.Generator().manual_seed(2))
    model = KBM(2, 3, dtype=F64).init_from(f, theta=theta)
    assert model.fit_info_.method != "grid"
    test = _angles(kinds, _strokes(2), 100, torch.Generator().manual_seed(3))
    assert float((model.predict(test) - f(test)).abs().max()) < 1e-9


def test_a_grid_with_nodes_equal_modulo_2pi_is_refused():
    theta = _grid(torch.tensor([NODES, (-math.pi, 0.0, math.pi)], dtype=F64))
    with pytest.raises(ValueError, match="nodes of joint 1 do not determine its basis"):
        KBM(2, 3, dtype=F64).init_from(lambda t: t.new_zeros(t.shape[0], 3), theta=theta)


@pytest.mark.parametrize(
    ("fn", "error", "match"),
    [
        (lambda t: t.new_zeros(t.shape[0], 2), ValueError, r"targets of shape \(9, 3\).*got \(9, 2\)"),
        (lambda t: t.new_zeros(t.shape[0] - 1, 3), ValueError, r"targets of shape \(9, 3\).*got \(8, 3\)"),
        (lambda t: t.new_zeros(t.shape[0], 3).fill_(math.nan), ValueError, "fn\\(theta\\) contains 27 non-finite"),
        (lambda t: t.new_zeros(t.shape[0], 3).tolist(), TypeError, "fn must return a real tensor, got list"),
        (lambda t: t.new_zeros(t.shape[0], 3, dtype=torch.complex128), TypeError, "real tensor"),
    ],
)
def test_fn_output_is_checked(fn, error, match):
    model = KBM(2, 3, dtype=F64)
    with pytest.raises(error, match=match):
        model.init_from(fn)
    assert not bool(model.fitted)
