"""Issue 13, "no silent garbage": regression tests for the data, robot-coupling, DBM-size, input-dtype
and command-line cases. Each test is named after its case and failed before its fix."""

import pathlib
import re
import time
import warnings

import numpy as np
import pytest
import tomllib
import torch

from kbm_torch import KBM
from kbm_torch._validation import as_tensor
from kbm_torch.robots import from_urdf, thesis_arm
from kbm_torch.robots.coupling import check_kbm_representable

F64 = torch.float64
ROOT = pathlib.Path(__file__).resolve().parents[1]


def _link(name):
    return f'<link name="{name}"/>'


def _joint(name, kind, parent, child, xyz, axis="0 0 1", mimic=""):
    return (
        f'<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
        f'<origin xyz="{xyz}" rpy="0 0 0"/><axis xyz="{axis}"/>'
        f'<limit lower="-2" upper="2" effort="1" velocity="1"/>{mimic}</joint>'
    )


def two_link_urdf(length: float) -> str:
    """A planar 2R arm whose second link is ``length`` metres long."""
    return (
        '<robot name="r2">'
        + "".join(_link(n) for n in ("base", "l1", "l2", "tip"))
        + _joint("j1", "revolute", "base", "l1", "0 0 0.1")
        + _joint("j2", "revolute", "l1", "l2", "0.3 0 0")
        + f'<joint name="jt" type="fixed"><parent link="l2"/><child link="tip"/><origin xyz="{length} 0 0"/></joint>'
        + "</robot>"
    )


# A revolute joint, then a prismatic one (the case-10 arm).
PRISMATIC_URDF = (
    '<robot name="rp">'
    + "".join(_link(n) for n in ("base", "l1", "l2", "tip"))
    + _joint("shoulder", "revolute", "base", "l1", "0 0 0.1")
    + _joint("slide", "prismatic", "l1", "l2", "0.3 0 0", axis="1 0 0")
    + '<joint name="jt" type="fixed"><parent link="l2"/><child link="tip"/><origin xyz="0.1 0 0"/></joint>'
    + "</robot>"
)

# A revolute joint "j2" whose mimic "jp" on the path is prismatic: j2 drives a prismatic path joint.
MIMIC_PRISMATIC_URDF = (
    '<robot name="rm">'
    + "".join(_link(n) for n in ("base", "l1", "l2", "l3"))
    + _joint("j1", "revolute", "base", "l1", "0 0 0.1")
    + _joint("j2", "revolute", "l1", "l2", "0.3 0 0")
    + _joint("jp", "prismatic", "l2", "l3", "0.2 0 0", axis="1 0 0", mimic='<mimic joint="j2" multiplier="0.1"/>')
    + "</robot>"
)


# ------------------------------------------------------------------ case 7: the cache follows the URDF
def test_case07_simulated_cache_is_keyed_by_urdf_content(tmp_path):
    from kbm_torch.lightning import SimulatedRobotDataModule

    urdf, cache = tmp_path / "arm.urdf", tmp_path / "cache"
    kw = dict(
        robot="urdf",
        urdf=str(urdf),
        end_link="tip",
        dof=2,
        train_size=20,
        val_size=5,
        test_size=5,
        cache_dir=str(cache),
    )
    urdf.write_text(two_link_urdf(0.1))
    first = SimulatedRobotDataModule(**kw)
    first.setup()
    urdf.write_text(two_link_urdf(1.6))  # the same path, 1.5 m longer
    second = SimulatedRobotDataModule(**kw)
    second.setup()
    fresh = SimulatedRobotDataModule(**{**kw, "cache_dir": None})
    fresh.setup()
    assert second.cache_key() != first.cache_key()
    torch.testing.assert_close(second._sets["train"][1], fresh._sets["train"][1], atol=0, rtol=0)
    assert float((second._sets["train"][1] - first._sets["train"][1]).norm(dim=-1).max()) > 1.0
    # unchanged content and options: the cache is reused, and keyed without the loader-only options
    again = SimulatedRobotDataModule(**{**kw, "batch_size": 7, "shuffle": True})
    assert again.cache_key() == second.cache_key()
    assert len(list(cache.glob("sim_*.pt"))) == 2


def test_case07_unreadable_cache_is_regenerated_with_a_warning(tmp_path):
    from kbm_torch.lightning import SimulatedRobotDataModule

    kw = dict(dof=2, train_size=20, val_size=5, test_size=5, cache_dir=str(tmp_path))
    SimulatedRobotDataModule(**kw).setup()
    (path,) = tmp_path.glob("sim_*.pt")
    path.write_bytes(path.read_bytes()[:50])  # truncated
    dm = SimulatedRobotDataModule(**kw)
    with pytest.warns(UserWarning, match="unreadable data cache"):
        dm.setup()
    assert dm._sets["train"][0].shape == (20, 2)


# ---------------------------------------------------------------- case 14: safe loading, version floors
def test_case14_cache_is_loaded_with_weights_only(tmp_path, monkeypatch):
    from kbm_torch.lightning import SimulatedRobotDataModule

    kw = dict(dof=2, train_size=20, val_size=5, test_size=5, cache_dir=str(tmp_path))
    SimulatedRobotDataModule(**kw).setup()
    calls = []
    real_load = torch.load

    def spy(*args, **kwargs):
        calls.append(kwargs)
        return real_load(*args, **kwargs)

    monkeypatch.setattr(torch, "load", spy)
    SimulatedRobotDataModule(**kw).setup()
    assert calls and all(c.get("weights_only") is True for c in calls)


def test_case14_every_torch_load_in_the_package_passes_weights_only():
    for file in (ROOT / "kbm_torch").rglob("*.py"):
        for call in re.findall(r"torch\.load\([^)]*\)", file.read_text()):
            assert "weights_only=True" in call, f"{file}: {call}"


def _floor(requirements, name):
    (req,) = [r for r in requirements if re.match(rf"{name}\b", r)]
    m = re.search(r">=\s*([0-9.]+)", req)
    assert m, f"{name} has no version floor: {req!r}"
    return tuple(int(x) for x in m.group(1).split("."))


def test_case14_pyproject_floors_torch_and_lxml():
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    assert _floor(deps, "torch") >= (2, 4)
    assert _floor(deps, "lxml") >= (5,)


# ------------------------------------------------------------- case 10: prismatic joints are refused
def test_case10_check_kbm_representable_refuses_a_prismatic_joint():
    robot = from_urdf(PRISMATIC_URDF, "tip", dtype=F64)
    with pytest.raises(ValueError, match=r"joint 'slide' is prismatic.*revolute-only"):
        check_kbm_representable(robot)
    check_kbm_representable(from_urdf(two_link_urdf(0.1), "tip", dtype=F64))  # revolute: passes


def test_case10_refuses_a_joint_that_drives_a_prismatic_mimic():
    robot = from_urdf(MIMIC_PRISMATIC_URDF, "l3", dtype=F64)
    assert robot.dof == 2 and robot.path_joint_types[-1] == "prismatic"
    with pytest.raises(ValueError, match=r"joint 'j2' drives the prismatic path joint\(s\) 'jp'"):
        check_kbm_representable(robot)


def test_case10_simulated_datamodule_refuses_a_prismatic_arm(tmp_path):
    from kbm_torch.lightning import SimulatedRobotDataModule

    path = tmp_path / "rp.urdf"
    path.write_text(PRISMATIC_URDF)
    with pytest.raises(ValueError, match="'slide' is prismatic"):
        SimulatedRobotDataModule(robot="urdf", urdf=str(path), end_link="tip", dof=2)


def test_case10_composed_kbm_fit_independent_refuses_a_prismatic_arm():
    from kbm_torch.decomposition import ComposedKBM

    robot = from_urdf(PRISMATIC_URDF, "tip", dtype=F64)
    with pytest.raises(ValueError, match="'slide' is prismatic"):
        ComposedKBM(2, (1, 1), dtype=F64).fit_independent(robot, 9, delta=0.5)


# -------------------------------------------------- case 13: DBM size checked before allocating
@pytest.mark.parametrize(
    "make",
    [
        lambda: __import__("kbm_torch").DBM(12),
        lambda: __import__("kbm_torch").DBM(30),
        lambda: __import__("kbm_torch").DBM(10, dtype=torch.float64),
        lambda: __import__("kbm_torch").LagrangianDBM(20),
    ],
    ids=["DBM12", "DBM30", "DBM10_f64", "LagrangianDBM20"],
)
def test_case13_oversized_dbm_raises_memory_error_before_allocating(make):
    t0 = time.perf_counter()
    with pytest.raises(MemoryError, match=r"GiB for its weights alone.*max_memory = 8 GiB.*max_memory="):
        make()
    assert time.perf_counter() - t0 < 2.0


def test_case13_memory_error_names_the_alternatives():
    from kbm_torch import DBM

    with pytest.raises(MemoryError, match="LagrangianDBM.*structure='serial'"):
        DBM(12)


def test_case13_small_dbms_still_construct_and_max_memory_is_honoured():
    from kbm_torch import DBM, LagrangianDBM

    assert DBM(4).n_parameters == 1831
    assert DBM(5, structure="serial").n_parameters > 0
    assert LagrangianDBM(6).n_parameters == 9947
    with pytest.raises(MemoryError, match="DBM\\(4, structure='full'\\)"):
        DBM(4, max_memory=1000)
    with pytest.raises(MemoryError, match="LagrangianDBM\\(4\\)"):
        LagrangianDBM(4, max_memory=1000)
    with pytest.raises(ValueError, match="max_memory must be a positive"):
        DBM(2, max_memory=0)


# ------------------------------------------------------------ case 9: complex inputs, model dtypes
@pytest.fixture(scope="module")
def fitted_kbm():
    arm = thesis_arm(2, dtype=F64)
    theta = torch.rand(60, 2, generator=torch.Generator().manual_seed(0), dtype=F64) * 2 - 1
    return KBM(2, 3, dtype=F64).fit(theta, arm.position(theta)), arm


def test_case09_kbm_predict_refuses_complex_angles(fitted_kbm):
    model, _ = fitted_kbm
    th = torch.zeros(4, 2, dtype=F64)
    with pytest.raises(TypeError, match=r"expected real joint angles.*complex128.*real part explicitly"):
        model.predict(th + 5j)
    with pytest.raises(TypeError, match="expected real joint angles"):
        model.predict(np.zeros((4, 2)) + 1j)


def test_case09_robot_and_composed_refuse_complex_angles():
    from kbm_torch.decomposition import ComposedKBM

    arm = thesis_arm(2, dtype=F64)
    with pytest.raises(TypeError, match="expected real joint angles"):
        arm.position(torch.zeros(3, 2, dtype=torch.complex128))
    with pytest.raises(TypeError, match="expected real joint angles"):
        ComposedKBM(2, (1, 1), dtype=F64).position(torch.zeros(3, 2, dtype=torch.complex128))


def test_case09_dbm_refuses_complex_inputs_and_dtypes():
    from kbm_torch import DBM, LagrangianDBM

    model = DBM(2, dtype=F64)
    q = torch.zeros(5, 2, dtype=F64)
    with pytest.raises(TypeError, match="expected real joint angles"):
        model.fit(q + 1j, q, q, q)
    for dtype in (torch.complex64, torch.int64, torch.bool):
        with pytest.raises(TypeError, match="real floating model dtype"):
            DBM(2, dtype=dtype)
        with pytest.raises(TypeError, match="real floating model dtype"):
            LagrangianDBM(2, dtype=dtype)


def test_case09_as_tensor_and_check_model_dtype():
    from kbm_torch._validation import check_model_dtype

    for bad in (1 + 2j, [1 + 2j, 0.0], np.complex128(1j), torch.tensor([1j])):
        with pytest.raises(TypeError, match="expected real joint angles"):
            as_tensor(bad, name="theta")
    assert as_tensor([1, 2], name="theta").dtype == torch.get_default_dtype()  # ints are still cast
    assert check_model_dtype(None) == torch.get_default_dtype()
    assert check_model_dtype(torch.float64) == torch.float64
    for bad in (torch.complex128, torch.int32, "float64"):
        with pytest.raises(TypeError, match="real floating model dtype"):
            check_model_dtype(bad)


# ------------------------------------------------------------------------------ unclear errors
def test_case_empty_csv_says_the_table_is_empty(tmp_path):
    from kbm_torch.lightning import FileDataModule, load_table

    path = tmp_path / "empty.csv"
    path.write_text("")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # and no numpy "input contained no data" warning on the way
        with pytest.raises(ValueError, match=r"empty\.csv.*empty table"):
            load_table(str(path))
    with pytest.raises(ValueError, match="empty table"):
        FileDataModule(str(path), inputs=[0], targets=[1]).setup()


def test_case_truncated_mat_names_the_file(tmp_path):
    scipy_io = pytest.importorskip("scipy.io")
    from kbm_torch.lightning import load_table

    path = tmp_path / "data.mat"
    scipy_io.savemat(str(path), {"a": np.ones((50, 4))})
    data = path.read_bytes()
    for cut in (10, 100, len(data) // 2):
        path.write_bytes(data[:cut])
        with pytest.raises(ValueError, match=r"could not read the data file .*data\.mat.*truncated"):
            load_table(str(path))


def test_case_quickstart_validates_arguments_before_any_work(capsys):
    from kbm_torch.quickstart import main

    t0 = time.perf_counter()
    with pytest.raises(SystemExit) as exit_info:
        main(["--mlp-seconds", "-1", "--no-plot"])
    assert exit_info.value.code == 2
    assert time.perf_counter() - t0 < 2.0
    out = capsys.readouterr()
    assert "--mlp-seconds must be a positive" in out.err
    assert "fitting" not in out.out  # nothing ran
    for bad in (["--samples", "0"], ["--noise-deg", "nan"]):
        with pytest.raises(SystemExit):
            main(bad + ["--no-plot"])


def test_case_composed_kbm_on_an_arm_of_another_dof_names_both_counts():
    from kbm_torch.decomposition import ComposedKBM

    arm = thesis_arm(6, dtype=F64)
    with pytest.raises(ValueError, match=r"ComposedKBM has 5 joints.*robot has 6.*ComposedKBM\(6"):
        ComposedKBM(5, (2, 3), dtype=F64).fit_independent(arm, 9, delta=0.5)


def test_case10_kbm_init_from_a_prismatic_robot_refuses():
    robot = from_urdf(PRISMATIC_URDF, "tip", dtype=torch.float64)
    with pytest.raises(ValueError, match="prismatic"):
        KBM(robot.dof, 3, dtype=torch.float64).init_from(robot.position)


@pytest.mark.parametrize("dtype", [torch.complex64, torch.int64, torch.bool])
def test_case09_kbm_half_angle_and_composed_refuse_non_real_model_dtypes(dtype):
    from kbm_torch import HalfAngleKBM
    from kbm_torch.decomposition import ComposedKBM

    for make in (
        lambda: KBM(2, 3, dtype=dtype),
        lambda: HalfAngleKBM(2, dtype=dtype),
        lambda: ComposedKBM(4, dtype=dtype),
    ):
        with pytest.raises(TypeError, match="real floating model dtype"):
            make()


def test_case_truncated_mat_of_a_dataset_loader_names_the_file(tmp_path):
    from scipy.io import savemat

    from kbm_torch.datasets._files import load_mat

    path = tmp_path / "sarcos_inv.mat"
    savemat(path, {"sarcos_inv": np.ones((50, 28))})
    path.write_bytes(path.read_bytes()[:200])
    with pytest.raises(ValueError, match="sarcos_inv.mat"):
        load_mat(path)
