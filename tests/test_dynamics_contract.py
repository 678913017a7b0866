"""One contract suite for every dynamics model (gpytorch's BaseKernelTestCase pattern).

Each implementer (Robot via Pinocchio, DBM by least squares and by its kernel route, LagrangianDBM)
subclasses :class:`DynamicsContract` with a ``make(dtype)`` and inherits every check: shapes over
batch shapes and dtypes, ``predict == M qdd + C qd + g + friction``, batched == per-sample,
``M`` against finite differences (and ``torch.func.jacrev``) of the torques in ``qdd``, the
Coriolis torques against the Christoffel symbols of ``M``, and the errors.

The learned models are fitted to a 2-joint rigid-body system with friction that lies inside all
their function spaces (``M``, ``V`` of the serial-chain orders), so they are exact on it.
"""

import math
import warnings

import pytest
import torch

from conftest import BATCH_SHAPES, DTYPES
from kbm_torch import DBM, LagrangianDBM, NotFittedError
from kbm_torch.dynamics import DynamicsModel, torques_from_terms

F64 = torch.float64
DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
FV, FC = (0.5, 0.2), (0.3, 0.1)  # viscous and Coulomb friction of the toy system


def _states(shape, dof, dtype, seed=0, device="cpu"):
    gen = torch.Generator().manual_seed(seed)
    scale = torch.tensor([2.0, 1.0, 2.0], dtype=F64)[:, None]
    q, qd, qdd = (torch.rand(3, *shape, dof, generator=gen, dtype=F64) * 2 - 1) * scale.reshape(
        3, *([1] * len(shape)), 1
    )
    return [x.to(dtype=dtype, device=device) for x in (q, qd, qdd)]


def toy_dynamics(q, qd, qdd, *, friction=True):
    """A 2-joint arm: M = [[3 + 2 c1, 1 + c1], [1 + c1, 1]], V = 9.81 (2 sin q0 + sin(q0 + q1)), friction."""
    c1, s1 = torch.cos(q[..., 1]), torch.sin(q[..., 1])
    m00, m01 = 3 + 2 * c1, 1 + c1
    t0 = m00 * qdd[..., 0] + m01 * qdd[..., 1] - s1 * (2 * qd[..., 0] * qd[..., 1] + qd[..., 1] ** 2)
    t1 = m01 * qdd[..., 0] + qdd[..., 1] + s1 * qd[..., 0] ** 2
    g0 = 9.81 * (2 * torch.cos(q[..., 0]) + torch.cos(q[..., 0] + q[..., 1]))
    g1 = 9.81 * torch.cos(q[..., 0] + q[..., 1])
    tau = torch.stack([t0 + g0, t1 + g1], dim=-1)
    if friction:
        fv, fc = torch.tensor(FV, dtype=q.dtype), torch.tensor(FC, dtype=q.dtype)
        tau = tau + fv * qd + fc * torch.tanh(qd / 1e-2)
    return tau


class DynamicsContract:
    """Checks every DynamicsModel must pass. Subclasses set ``dof`` and implement ``make``."""

    dof: int
    learned = True  # a fitted estimator: NotFittedError before a fit, forward differentiable
    fit_tol = 1e-8  # how exact the model is (symmetry of M, Christoffel symbols), relative, float64

    def make(self, dtype):  # pragma: no cover - abstract
        raise NotImplementedError

    def make_unfitted(self):  # pragma: no cover - abstract
        raise NotImplementedError

    # ----------------------------------------------------------------- structure
    def test_is_a_dynamics_model(self):
        model = self.make(F64)
        assert isinstance(model, DynamicsModel)
        assert model.dof == self.dof

    # ----------------------------------------------------------------- shapes, dtype
    @pytest.mark.parametrize("dtype", DTYPES)
    @pytest.mark.parametrize("shape", BATCH_SHAPES)
    def test_shapes_and_dtype(self, dtype, shape):
        model = self.make(dtype)
        q, qd, qdd = _states(shape, self.dof, dtype)
        d = self.dof
        for value, tail in (
            (model.predict(q, qd, qdd), (d,)),
            (model.mass_matrix(q), (d, d)),
            (model.gravity(q), (d,)),
            (model.coriolis(q, qd), (d,)),
            (model.friction_torque(qd), (d,)),
        ):
            assert value.shape == (*shape, *tail) and value.dtype == dtype

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_predict_is_the_sum_of_the_terms(self, dtype):
        model = self.make(dtype)
        q, qd, qdd = _states((20,), self.dof, dtype, seed=1)
        tau = model.predict(q, qd, qdd)
        tol = (1e-10 if dtype == F64 else 1e-4) * float(tau.abs().max())
        torch.testing.assert_close(torques_from_terms(model, q, qd, qdd), tau, atol=tol, rtol=0)

    def test_batched_equals_loop(self):
        model = self.make(F64)
        q, qd, qdd = _states((5,), self.dof, F64, seed=2)
        tau, mass = model.predict(q, qd, qdd), model.mass_matrix(q)
        for i in range(5):
            torch.testing.assert_close(model.predict(q[i], qd[i], qdd[i]), tau[i], atol=1e-10, rtol=0)
            torch.testing.assert_close(model.mass_matrix(q[i]), mass[i], atol=1e-10, rtol=0)

    @pytest.mark.parametrize("device", DEVICES)
    def test_device(self, device):
        model = self.make(F64)
        model = model.to(device=device) if hasattr(model, "to") else model
        q, qd, qdd = _states((3,), self.dof, F64, device=device)
        assert model.predict(q, qd, qdd).device.type == device
        assert model.mass_matrix(q).device.type == device

    # ----------------------------------------------------------------- meanings of the terms
    def test_terms_at_rest_and_without_velocity(self):
        model = self.make(F64)
        q, qd, qdd = _states((10,), self.dof, F64, seed=3)
        zero = torch.zeros_like(q)
        scale = float(model.predict(q, qd, qdd).abs().max())
        torch.testing.assert_close(model.predict(q, zero, zero), model.gravity(q), atol=1e-10 * scale, rtol=0)
        torch.testing.assert_close(model.coriolis(q, zero), zero, atol=1e-10 * scale, rtol=0)
        torch.testing.assert_close(model.friction_torque(zero), zero, atol=1e-10 * scale, rtol=0)
        # C(q, qd) qd is quadratic in qd
        torch.testing.assert_close(model.coriolis(q, 2 * qd), 4 * model.coriolis(q, qd), atol=1e-9 * scale, rtol=0)

    def test_mass_matrix_against_finite_differences_in_qdd(self):
        model = self.make(F64)
        q, qd, qdd = _states((), self.dof, F64, seed=4)
        h = 1e-3  # the torques are affine in qdd: central differences are exact up to round-off
        cols = []
        for j in range(self.dof):
            e = torch.zeros(self.dof, dtype=F64)
            e[j] = h
            cols.append((model.predict(q, qd, qdd + e) - model.predict(q, qd, qdd - e)) / (2 * h))
        mass = model.mass_matrix(q)
        torch.testing.assert_close(torch.stack(cols, -1), mass, atol=1e-8 * float(mass.abs().max()), rtol=0)

    def test_mass_matrix_is_symmetric(self):
        model = self.make(F64)
        q, _, _ = _states((10,), self.dof, F64, seed=5)
        mass = model.mass_matrix(q)
        torch.testing.assert_close(mass, mass.transpose(-1, -2), atol=self.fit_tol * float(mass.abs().max()), rtol=0)

    def test_coriolis_from_the_christoffel_symbols_of_the_mass_matrix(self):
        # c_i = sum_jk (d_k M_ij - 1/2 d_i M_jk) qd_j qd_k, dM by central differences
        model = self.make(F64)
        q, qd, _ = _states((), self.dof, F64, seed=6)
        h = 1e-5
        dm = []
        for k in range(self.dof):
            e = torch.zeros(self.dof, dtype=F64)
            e[k] = h
            dm.append((model.mass_matrix(q + e) - model.mass_matrix(q - e)) / (2 * h))
        dm = torch.stack(dm)  # (k, i, j): d_k M_ij
        c = torch.einsum("kij,j,k->i", dm, qd, qd) - 0.5 * torch.einsum("ijk,j,k->i", dm, qd, qd)
        got = model.coriolis(q, qd)
        torch.testing.assert_close(got, c, atol=max(self.fit_tol, 1e-7) * float(got.abs().max() + 1), rtol=0)

    def test_forward_is_differentiable_and_its_qdd_jacobian_is_the_mass_matrix(self):
        if not self.learned:
            pytest.skip("not an autograd model (Pinocchio)")
        model = self.make(F64)
        q, qd, qdd = _states((), self.dof, F64, seed=7)
        auto = torch.func.jacrev(model.forward, argnums=2)(q, qd, qdd)
        torch.testing.assert_close(auto, model.mass_matrix(q), atol=1e-10, rtol=0)
        q = q.clone().requires_grad_(True)
        assert torch.autograd.gradcheck(lambda x: model(x, qd, qdd), (q,))

    # ----------------------------------------------------------------- errors
    def test_bad_inputs(self):
        model = self.make(F64)
        q = torch.zeros(4, self.dof, dtype=F64)
        with pytest.raises(ValueError, match=rf"\(\.\.\., {self.dof}\)"):
            model.predict(torch.zeros(4, self.dof + 1, dtype=F64), q, q)
        with pytest.raises(ValueError, match="same"):
            model.predict(q, torch.zeros(5, self.dof, dtype=F64), q)
        bad = q.clone()
        bad[0, 0] = float("nan")
        for call in (
            lambda: model.predict(bad, q, q),
            lambda: model.mass_matrix(bad),
            lambda: model.gravity(bad),
            lambda: model.coriolis(q, bad),
            lambda: model.friction_torque(bad),
        ):
            with pytest.raises(ValueError, match="NaN|finite"):
                call()

    def test_unfitted_model_raises(self):
        if not self.learned:
            pytest.skip("the rigid-body model needs no fit")
        model = self.make_unfitted()
        q = torch.zeros(3, self.dof, dtype=F64)
        for call in (
            lambda: model.predict(q, q, q),
            lambda: model(q, q, q),
            lambda: model.mass_matrix(q),
            lambda: model.gravity(q),
            lambda: model.coriolis(q, q),
            lambda: model.friction_torque(q),
        ):
            with pytest.raises(NotFittedError, match="not fitted yet"):
                call()


# ---------------------------------------------------------------------------- implementers
ELBOW_URDF = """<robot name="elbow3">
  <link name="base"/>
  <link name="l1"><inertial><origin xyz="0 0 0.1"/><mass value="3.0"/>
    <inertia ixx="0.02" ixy="0" ixz="0" iyy="0.03" iyz="0" izz="0.01"/></inertial></link>
  <link name="l2"><inertial><origin xyz="0.2 0 0.02"/><mass value="2.0"/>
    <inertia ixx="0.01" ixy="0.001" ixz="0" iyy="0.04" iyz="0" izz="0.03"/></inertial></link>
  <link name="l3"><inertial><origin xyz="0.15 0.01 0"/><mass value="1.0"/>
    <inertia ixx="0.005" ixy="0" ixz="0.0005" iyy="0.02" iyz="0" izz="0.02"/></inertial></link>
  <link name="tool"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/>
    <origin xyz="0 0 0.3"/><axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
  <joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/>
    <origin xyz="0 0.05 0.2" rpy="0.1 0 0"/><axis xyz="0 1 0"/><limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
  <joint name="j3" type="revolute"><parent link="l2"/><child link="l3"/>
    <origin xyz="0.4 0 0"/><axis xyz="0 1 0"/><limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
  <joint name="tool_joint" type="fixed"><parent link="l3"/><child link="tool"/><origin xyz="0.3 0 0"/></joint>
</robot>"""


class TestRobot(DynamicsContract):
    """The rigid-body model of a 3-joint spatial arm (Pinocchio)."""

    dof = 3
    learned = False
    fit_tol = 1e-12

    def make(self, dtype):
        pytest.importorskip("pinocchio")
        from kbm_torch.robots import from_urdf

        return from_urdf(ELBOW_URDF, "tool", dtype=dtype)


def _train(n=300, seed=100):
    q, qd, qdd = _states((n,), 2, F64, seed=seed)
    return q, qd, qdd, toy_dynamics(q, qd, qdd)


def _fitted(factory, **fit):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the kernel route's minimum-norm fallback, if any
        return factory().fit(*_train(), **fit)


def _copy(model, factory, dtype):
    clone = factory()
    clone.load_state_dict(model.state_dict())
    return clone.to(dtype)


def _dbm():
    return DBM(2, friction=True, dtype=F64)


def _serial_dbm():
    return DBM(2, structure="serial", friction=True, dtype=F64)


def _lagrangian():
    return LagrangianDBM(2, friction=True, dtype=F64)


_FITTED = {
    "dbm": _fitted(_dbm, method="lstsq"),
    "kernel": _fitted(_serial_dbm, method="kernel", ridge=1e-12),
    "lagrangian": _fitted(_lagrangian),
}


class TestDBM(DynamicsContract):
    dof = 2

    def make(self, dtype):
        return _copy(_FITTED["dbm"], _dbm, dtype)

    def make_unfitted(self):
        return _dbm()


class TestSerialDBMKernelFit(DynamicsContract):
    """The kernel route: the terms are held by the fit's samples and dual coefficients."""

    dof = 2
    fit_tol = 1e-6

    def make(self, dtype):
        model = _copy(_FITTED["kernel"], _serial_dbm, dtype)
        assert model.kernel_terms[0]  # still held by the kernel term after the copy
        return model

    def make_unfitted(self):
        return _serial_dbm()


class TestLagrangianDBM(DynamicsContract):
    dof = 2
    fit_tol = 1e-12  # M symmetric by construction

    def make(self, dtype):
        return _copy(_FITTED["lagrangian"], _lagrangian, dtype)

    def make_unfitted(self):
        return _lagrangian()


# ---------------------------------------------------------------------------- the rest of the contract
@pytest.mark.parametrize("name", sorted(_FITTED))
def test_learned_models_recover_the_toy_system(name):
    model = _FITTED[name]
    q, qd, qdd = _states((50,), 2, F64, seed=8)
    zero = torch.zeros_like(q)
    tol = 1e-5 if name == "kernel" else 1e-8
    torch.testing.assert_close(model.predict(q, qd, qdd), toy_dynamics(q, qd, qdd), atol=tol * 30, rtol=0)
    torch.testing.assert_close(model.gravity(q), toy_dynamics(q, zero, zero, friction=False), atol=tol * 30, rtol=0)
    fv, fc = torch.tensor(FV, dtype=F64), torch.tensor(FC, dtype=F64)
    torch.testing.assert_close(model.friction_torque(qd), fv * qd + fc * torch.tanh(qd / 1e-2), atol=tol * 30, rtol=0)
    assert model.fit_info_.status.ok


def test_fit_info_has_one_shape_on_both_models():
    for model in _FITTED.values():
        info = model.fit_info_
        assert info.n_samples == 300 and info.parts and all(p.status is not None for p in info.parts)
        assert sorted(o for p in info.parts for o in p.outputs) == [0, 1]


def test_inertia_is_deprecated_on_every_learned_model():
    q = torch.zeros(2, dtype=F64)
    for model in _FITTED.values():
        with pytest.warns(DeprecationWarning, match="mass_matrix"):
            torch.testing.assert_close(model.inertia(q), model.mass_matrix(q), atol=0, rtol=0)


def test_robot_friction_is_zero_and_coupled_robots_refuse_dynamics():
    pytest.importorskip("pinocchio")
    from kbm_torch.robots import from_urdf

    robot = from_urdf(ELBOW_URDF, "tool", dtype=F64)
    q, qd, qdd = _states((4,), 3, F64)
    assert torch.equal(robot.friction_torque(qd), torch.zeros_like(qd))
    torch.testing.assert_close(robot.predict(q, qd, qdd), robot.inverse_dynamics(q, qd, qdd), atol=0, rtol=0)
    mimic = ELBOW_URDF.replace(
        '<axis xyz="0 1 0"/><limit lower="-3" upper="3" effort="1" velocity="1"/></joint>\n  <joint name="tool_joint"',
        '<axis xyz="0 1 0"/><limit lower="-3" upper="3" effort="1" velocity="1"/>'
        '<mimic joint="j2" multiplier="-1"/></joint>\n  <joint name="tool_joint"',
    )
    coupled = from_urdf(mimic, "tool", dtype=F64)
    assert coupled.is_coupled and coupled.dof == 2
    for call in (lambda: coupled.predict(q[:, :2], qd[:, :2], qdd[:, :2]), lambda: coupled.friction_torque(qd[:, :2])):
        with pytest.raises(NotImplementedError, match="mimic"):
            call()


def test_the_core_package_needs_no_pinocchio():
    import subprocess
    import sys

    code = (
        "import sys; sys.modules['pinocchio'] = None\n"
        "import kbm_torch, kbm_torch.dynamics, kbm_torch.robots.dynamics\n"
        "from kbm_torch.robots import thesis_arm\n"
        "r = thesis_arm(2)\n"
        "try:\n    r.mass_matrix([0.0, 0.0])\nexcept ImportError as e:\n    assert 'Pinocchio' in str(e)\n"
        "else:\n    raise SystemExit('expected ImportError')\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_gravity_scale_sanity():
    # the toy system's gravity torques at q = 0: 9.81 * (2 + 1), 9.81 (guards the contract's test data)
    zero = torch.zeros(2, dtype=F64)
    torch.testing.assert_close(toy_dynamics(zero, zero, zero), torch.tensor([3 * 9.81, 9.81], dtype=F64))
    assert math.isclose(float(_FITTED["lagrangian"].gravity(zero)[0]), 3 * 9.81, rel_tol=1e-9)
