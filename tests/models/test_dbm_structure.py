"""The DBM's block layout: Table 3.1 counts, and the serial orders against Pinocchio's rigid-body model."""

import math

import pytest
import torch

from kbm_torch import DBM
from kbm_torch.models.dbm_structure import christoffel_orders, mass_matrix_orders, n_parameters, velocity_pairs

TABLE_3_1 = [5, 34, 252, 1831, 12743, 85104, 549062]


def test_full_counts_match_thesis_table_3_1():
    for dof, want in enumerate(TABLE_3_1, start=1):
        assert n_parameters(dof, "full") == [want] * dof
        assert n_parameters(dof, "full")[0] == dof * (dof + 3) // 2 * 5 ** (dof - 1) + 3**dof


def test_model_reports_counts():
    assert DBM(4).n_parameters == 1831
    model = DBM(4, structure="serial")
    assert model.n_parameters_per_torque == n_parameters(4, "serial")
    assert model.n_parameters < 1831
    assert model.n_parameters_total == sum(model.n_parameters_per_torque)


def test_serial_is_never_larger_and_shrinks_with_dof():
    for dof in range(2, 8):
        full, serial = n_parameters(dof, "full"), n_parameters(dof, "serial")
        assert all(s < f for s, f in zip(serial, full))
        assert serial == sorted(serial, reverse=True)  # distal torques need fewer functions


def _fourier_orders(values: torch.Tensor) -> torch.Tensor:
    """Highest harmonic present along dim 0 (values sampled on a uniform grid over the circle)."""
    spec = torch.fft.rfft(values, dim=0).abs()
    scale = values.abs().amax(dim=0)
    present = spec > 1e-9 * scale.clamp_min(1e-300)
    present &= scale > 1e-10 * float(values.abs().max())  # entries at round-off level are identically zero
    harmonics = torch.arange(spec.shape[0]).reshape(-1, *([1] * (values.ndim - 1)))
    return (present * harmonics).amax(dim=0)


def _probe(robot, fn, dof, gen, samples=9):
    """Per joint l, the highest harmonic of ``fn(q)`` in q_l at two random configurations."""
    orders = None
    for _ in range(2):
        q0 = (torch.rand(dof, generator=gen, dtype=torch.float64) * 2 - 1) * math.pi
        per_joint = []
        for l in range(dof):
            q = q0.repeat(samples, 1)
            q[:, l] = torch.arange(samples, dtype=torch.float64) * 2 * math.pi / samples
            per_joint.append(_fourier_orders(fn(q)))
        o = torch.stack(per_joint, dim=-1)
        orders = o if orders is None else torch.maximum(orders, o)
    return orders


@pytest.fixture(scope="module", params=["puma4", "panda"])
def robot(request):
    pytest.importorskip("pinocchio")
    if request.param == "puma4":
        pytest.importorskip("roboticstoolbox")
        from kbm_torch.robots import puma560

        return puma560(4, dtype=torch.float64)
    from kbm_torch.robots import panda

    try:
        return panda(dtype=torch.float64)
    except (FileNotFoundError, ImportError) as exc:  # example-robot-data missing
        pytest.skip(str(exc))


def test_mass_matrix_orders_bound_the_rigid_body_model(robot, gen):
    dof = robot.dof
    measured = _probe(robot, robot.mass_matrix, dof, gen)  # (dof, dof, dof): entry (i, j), joint l
    tight = 0
    for i in range(dof):
        for j in range(dof):
            bound = torch.tensor(mass_matrix_orders(dof, i, j))
            assert bool((measured[i, j] <= bound).all()), (i, j, measured[i, j].tolist(), bound.tolist())
            tight += int(torch.equal(measured[i, j], bound))
    assert tight >= dof  # the bound is attained, not just loose


def test_christoffel_orders_bound_the_rigid_body_model(robot, gen):
    dof = robot.dof
    eye = torch.eye(dof, dtype=torch.float64)
    pairs = velocity_pairs(dof)

    def coefficients(q):  # (n, dof torques, pairs): coefficient of qd_j qd_k
        cols = []
        for j, k in pairs:
            vj, vk = eye[j].expand_as(q), eye[k].expand_as(q)
            if j == k:
                cols.append(robot.coriolis(q, vj))
            else:
                cols.append(robot.coriolis(q, vj + vk) - robot.coriolis(q, vj) - robot.coriolis(q, vk))
        return torch.stack(cols, dim=-1)

    measured = _probe(robot, coefficients, dof, gen)  # (dof, pairs, dof)
    for i in range(dof):
        for p, (j, k) in enumerate(pairs):
            bound = christoffel_orders(dof, i, j, k)
            if bound is None:
                assert int(measured[i, p].max()) == 0
                continue
            assert bool((measured[i, p] <= torch.tensor(bound)).all()), (i, j, k)
