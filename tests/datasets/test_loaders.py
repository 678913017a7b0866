"""Dynamics data loaders, dt estimate, accelerations by differencing, the split protocol and nMSE."""

import math
import pathlib
import subprocess
import sys

import pytest
import torch

from kbm_torch.datasets import (
    LOADERS,
    DataIntegrityWarning,
    DynamicsData,
    block_split,
    central_difference,
    contiguous_split,
    estimate_dt,
    load_baxter,
    load_kuka,
    load_sarcos,
    load_ur10,
    nmse,
    trajectory_split,
)

EXTERNAL = pathlib.Path(__file__).resolve().parents[2].parent / "shared" / "data" / "external"
needs_data = pytest.mark.skipif(not EXTERNAL.is_dir(), reason=f"real data not present at {EXTERNAL}")

SHAPES = {"sarcos": (4449, 7), "ur10": (12349, 6), "kuka": (20068 - 10, 7), "baxter": (19295 - 10, 7)}


# ------------------------------------------------------------------ loaders on the real files
@needs_data
@pytest.mark.parametrize("name", sorted(SHAPES))
def test_loader_shapes_dtypes_and_finite(name):
    d = LOADERS[name](EXTERNAL)
    n, dof = SHAPES[name]
    assert isinstance(d, DynamicsData) and d.name == name
    for t in (d.q, d.qd, d.qdd, d.tau):
        assert t.shape == (n, dof) and t.dtype == torch.float64 and bool(torch.isfinite(t).all())
    assert d.trajectory.shape == (n,) and d.trajectory.dtype == torch.int64
    assert d.info["sha256_verified"] is True


@needs_data
def test_sarcos_test_variance_matches_provenance():
    d = load_sarcos(EXTERNAL)
    recorded = torch.tensor([414.18, 222.00, 98.95, 189.32, 0.9461, 2.9372, 6.7278], dtype=torch.float64)
    assert torch.allclose(d.tau.var(0, unbiased=False), recorded, rtol=2e-4)
    assert d.dt is None


@needs_data
@pytest.mark.parametrize("loader", [load_kuka, load_baxter])
def test_forward_dynamics_sets_dt_and_differences(loader):
    d = loader(EXTERNAL)
    assert d.n_trajectories == 10 and d.info["rows_dropped"] == 10  # each trajectory's first row
    assert abs(d.dt - 0.01) < 1e-4
    # the reported dt reproduces the trapezoidal identity better than a 10 % different one
    one = d.subset(d.trajectory == 3)
    dq, vm = one.q[1:] - one.q[:-1], 0.5 * (one.qd[1:] + one.qd[:-1])
    err = lambda dt: float(((dq - dt * vm) ** 2).mean())
    assert err(d.dt) < err(0.9 * d.dt) and err(d.dt) < err(1.1 * d.dt)
    # qdd is the central difference of consecutive rows inside a trajectory
    assert torch.allclose(one.qdd[1:-1], (one.qd[2:] - one.qd[:-2]) / (2 * d.dt))


@needs_data
def test_ur10_dt_is_the_controller_period():
    d = load_ur10(EXTERNAL)
    assert abs(d.dt - 0.008) < 2e-4 and d.joint_names[0] == "shoulder_pan_joint"


def test_missing_file_says_what_and_where(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"URpickNplace\.mat.*Get it from"):
        load_ur10(tmp_path)
    with pytest.raises(FileNotFoundError, match="not a directory"):
        load_sarcos(tmp_path / "nope")


@needs_data
def test_checksum_mismatch_warns(tmp_path):
    (tmp_path / "sarcos").mkdir()
    import scipy.io

    a = scipy.io.loadmat(str(EXTERNAL / "sarcos" / "sarcos_inv_test.mat"))["sarcos_inv_test"][:100]
    scipy.io.savemat(
        str(tmp_path / "sarcos" / "sarcos_inv_test.mat"), {"sarcos_inv_test": a}
    )  # same layout, other bytes
    with pytest.warns(DataIntegrityWarning, match="sha256"):
        d = load_sarcos(tmp_path)
    assert d.info["sha256_verified"] is False


def test_package_import_does_not_load_scipy():
    code = (
        "import sys, kbm_torch, kbm_torch.datasets; assert 'scipy.io' not in sys.modules and 'scipy' not in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


# ------------------------------------------------------------------ dt and accelerations (synthetic)
def _trajectories(dt, gen, lengths=(300, 200, 250)):
    """Sinusoidal joint trajectories: exact q, qd, qdd and trajectory ids."""
    qs, qds, qdds, ids = [], [], [], []
    for k, m in enumerate(lengths):
        t = torch.arange(m, dtype=torch.float64)[:, None] * dt
        w = 0.5 + 2 * torch.rand(1, 3, generator=gen, dtype=torch.float64)
        ph = torch.rand(1, 3, generator=gen, dtype=torch.float64) * 6
        qs.append(torch.sin(w * t + ph))
        qds.append(w * torch.cos(w * t + ph))
        qdds.append(-(w**2) * torch.sin(w * t + ph))
        ids.append(torch.full((m,), k))
    return torch.cat(qs), torch.cat(qds), torch.cat(qdds), torch.cat(ids)


def test_estimate_dt_recovers_the_period(gen):
    q, qd, _, traj = _trajectories(0.004, gen)
    dt, res, pairs = estimate_dt(q, qd, traj)
    assert abs(dt - 0.004) < 1e-5 * 0.004 and res < 1e-4  # trapezoid error ~ (w dt)^2 / 12 and pairs == q.shape[0] - 3
    # pairs across the trajectory boundaries would be wrong: estimating with one id everywhere is worse
    _, res_mixed, _ = estimate_dt(q, qd, torch.zeros_like(traj))
    assert res_mixed > 10 * res


def test_central_difference_accuracy_and_boundaries(gen):
    dt = 0.01
    q, qd, qdd, traj = _trajectories(dt, gen)
    est, keep = central_difference(qd, dt, traj, ends="drop")
    starts = torch.tensor([0, 300, 500])
    ends = torch.tensor([299, 499, 749])
    assert not bool(keep[starts].any()) and not bool(keep[ends].any()) and int(keep.sum()) == 750 - 6
    assert bool(torch.isnan(est[~keep]).all())
    # central difference error is w^3 dt^2 / 6 * |qd| <= 2.5^3 * 1e-4 / 6 * 2.5
    assert float((est[keep] - qdd[keep]).abs().max()) < 2.5**4 * dt**2 / 6 * 1.01
    one, keep1 = central_difference(qd, dt, traj, ends="one_sided")
    assert bool(keep1.all())
    assert torch.allclose(one[0], (qd[1] - qd[0]) / dt) and torch.allclose(one[299], (qd[299] - qd[298]) / dt)


def test_central_difference_with_next_state_column(gen):
    dt = 0.01
    t = torch.arange(101, dtype=torch.float64)[:, None] * dt
    v = torch.cos(2 * t)
    est, keep = central_difference(v[:-1], dt, torch.zeros(100, dtype=torch.int64), qd_next=v[1:])
    assert not bool(keep[0]) and bool(keep[1:].all())
    assert torch.allclose(est[99], (v[100] - v[98]) / (2 * dt))


def test_difference_input_errors():
    qd = torch.zeros(10, 2, dtype=torch.float64)
    with pytest.raises(ValueError, match="ends"):
        central_difference(qd, 0.01, torch.zeros(10, dtype=torch.int64), ends="both")
    with pytest.raises(ValueError, match="dt > 0"):
        central_difference(qd, -1.0, torch.zeros(10, dtype=torch.int64))
    with pytest.raises(ValueError, match="trajectory of shape"):
        estimate_dt(qd, qd, torch.zeros(9, dtype=torch.int64))
    with pytest.raises(ValueError, match="velocities are zero"):
        estimate_dt(qd, qd, torch.zeros(10, dtype=torch.int64))
    bad = qd.clone()
    bad[3, 1] = math.nan
    with pytest.raises(ValueError, match="NaN"):
        estimate_dt(bad, qd, torch.zeros(10, dtype=torch.int64))


# ------------------------------------------------------------------ protocol
@pytest.mark.parametrize("gap", [0, 7])
@pytest.mark.parametrize("seed", [0, 3])
def test_block_split_contiguous_disjoint(gap, seed):
    n = 1000
    tr, te = block_split(n, test_fraction=0.2, n_blocks=4, gap=gap, seed=seed)
    assert len(set(tr.tolist()) & set(te.tolist())) == 0
    assert te.numel() == 200 and tr.numel() == n - 200 - 2 * 4 * gap  # gaps never overlap or leave the range
    # exactly 4 runs of consecutive test rows
    breaks = int(((te[1:] - te[:-1]) != 1).sum())
    assert breaks == 3
    # no training row within `gap` rows of a test row
    d = (tr[:, None] - te[None, :]).abs().min(1).values
    assert int(d.min()) > gap


def test_block_split_rejects_what_does_not_fit():
    with pytest.raises(ValueError, match="do not fit"):
        block_split(100, test_fraction=0.5, n_blocks=10, gap=5)
    with pytest.raises(ValueError, match="test_fraction"):
        block_split(100, test_fraction=1.5)


def test_trajectory_split_holds_out_whole_trajectories():
    traj = torch.repeat_interleave(torch.arange(1, 11), 50)
    tr, te = trajectory_split(traj, test_fraction=0.2, seed=1)
    assert set(traj[tr].tolist()).isdisjoint(set(traj[te].tolist()))
    assert len(set(traj[te].tolist())) == 2 and tr.numel() + te.numel() == 500
    with pytest.raises(ValueError, match="two trajectories"):
        trajectory_split(torch.zeros(10, dtype=torch.int64))


def test_contiguous_split_on_data_and_on_a_subset():
    n = 600
    z = torch.zeros(n, 2, dtype=torch.float64)
    one = DynamicsData(z, z, z, z, torch.zeros(n, dtype=torch.int64), 0.01, "x", None, "synthetic")
    tr, te = contiguous_split(one, test_fraction=0.25, n_blocks=3, seed=0)
    assert int(((te[1:] - te[:-1]) != 1).sum()) == 2
    vtr, vte = contiguous_split(one, test_fraction=0.2, n_blocks=1, rows=tr)
    assert set(vtr.tolist()) | set(vte.tolist()) == set(tr.tolist()) and set(vte.tolist()).isdisjoint(te.tolist())
    multi = DynamicsData(z, z, z, z, torch.arange(n) // 100, 0.01, "x", None, "synthetic")
    tr, te = contiguous_split(multi, test_fraction=0.34, seed=0)
    assert set((torch.arange(n) // 100)[tr].tolist()).isdisjoint((torch.arange(n) // 100)[te].tolist())
    with pytest.raises(TypeError, match="DynamicsData"):
        contiguous_split([1, 2, 3])


@needs_data
def test_real_sets_no_trajectory_straddles():
    for loader in (load_kuka, load_baxter):
        d = loader(EXTERNAL)
        tr, te = contiguous_split(d, test_fraction=0.2, seed=0)
        assert set(d.trajectory[tr].tolist()).isdisjoint(d.trajectory[te].tolist())
        assert tr.numel() + te.numel() == d.n


# ------------------------------------------------------------------ nMSE
def test_nmse_against_a_hand_computation():
    target = torch.tensor([[1.0, 0.0], [3.0, 2.0], [5.0, 4.0]], dtype=torch.float64)
    pred = torch.tensor([[2.0, 0.0], [3.0, 1.0], [4.0, 4.0]], dtype=torch.float64)
    # column 0: MSE = (1 + 0 + 1) / 3, var = 8 / 3; column 1: MSE = 1 / 3, var = 8 / 3
    assert torch.allclose(nmse(pred, target), torch.tensor([0.25, 0.125], dtype=torch.float64))
    assert torch.allclose(
        nmse(pred, target, var=torch.tensor([2.0 / 3, 1.0])), torch.tensor([1.0, 1.0 / 3], dtype=torch.float64)
    )
    assert torch.allclose(nmse(target.mean(0).expand(3, 2), target), torch.ones(2, dtype=torch.float64))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_nmse_dtypes_and_errors(dtype):
    t = torch.randn(20, 3, generator=torch.Generator().manual_seed(0), dtype=dtype)
    assert nmse(t, t).dtype == dtype and float(nmse(t, t).max()) == 0.0
    with pytest.raises(ValueError, match="same shape"):
        nmse(t[:, :2], t)
    with pytest.raises(ValueError, match="zero variance"):
        nmse(t, torch.ones_like(t))
    bad = t.clone()
    bad[0, 0] = math.inf
    with pytest.raises(ValueError, match="NaN or inf"):
        nmse(bad, t)


@needs_data
@pytest.mark.parametrize("name", sorted(SHAPES))
def test_neighbouring_rows_are_near_duplicates(name):
    """Why the protocol splits by blocks: consecutive rows are far closer in q than random pairs."""
    d = LOADERS[name](EXTERNAL)
    near = (d.q[1:] - d.q[:-1]).norm(dim=1).median()
    perm = torch.randperm(d.n, generator=torch.Generator().manual_seed(0))
    far = (d.q - d.q[perm]).norm(dim=1).median()
    assert float(near) < float(far) / 3
