"""The laser-tracker loader: units, layout, sweeps, consistency checks and the sweep-axis identification."""

import math
import pathlib
import warnings

import numpy as np
import pytest
import torch

from kbm_torch.datasets import DataIntegrityWarning, LaserTrackerData, load_laser_tracker, sweep_axes
from kbm_torch.datasets.laser_tracker import FILENAME, FOLDER
from kbm_torch.transforms import so3_exp

EXTERNAL = pathlib.Path(__file__).resolve().parents[2].parent / "shared" / "data" / "external"
FILE = EXTERNAL / FOLDER / FILENAME
needs_data = pytest.mark.skipif(not FILE.is_file(), reason=f"real data not present at {FILE}")


def naive_rows(path):
    """The file's rows parsed with str.split and float, no numpy (the reference for the reader)."""
    return [[float(v) for v in line.split()] for line in pathlib.Path(path).read_text().splitlines() if line.strip()]


# ------------------------------------------------------------------ the real file
@needs_data
def test_real_file_units_layout_and_provenance():
    d = load_laser_tracker(EXTERNAL)
    assert isinstance(d, LaserTrackerData) and (d.n, d.dof, d.n_sweeps) == (36, 6, 6)
    assert d.theta.dtype == torch.float64 and d.targets.shape == (36, 3, 3)
    assert d.info["sha256_verified"] is True
    rows = naive_rows(FILE)
    for i in (0, 7, 20, 35):  # joints: degrees in columns 15-20 -> radians; targets: mm in 0-8 -> m
        assert d.theta[i].tolist() == pytest.approx([math.radians(v) for v in rows[i][15:21]], abs=1e-15)
        assert d.targets[i].reshape(-1).tolist() == pytest.approx([v / 1000 for v in rows[i][0:9]], abs=1e-15)
    assert torch.equal(d.positions, d.targets.reshape(36, 9))
    # PROVENANCE.txt: "SMR pair distances are constant (244.1, 349.0 mm)"
    pairs = d.info["pair_distances_mm"]
    assert pairs[0] == pytest.approx(244.1, abs=0.1) and pairs[2] == pytest.approx(349.0, abs=0.1)
    assert d.info["pair_distance_max_deviation_mm"] < 0.2
    # the J4 / J6 sweeps reach +-360 deg: radians, not degrees
    assert float(d.theta.abs().max()) == pytest.approx(2 * math.pi)


@needs_data
def test_real_file_sweeps_are_single_joint_lines():
    d = load_laser_tracker(EXTERNAL)
    assert d.sweep.tolist() == [s for s in range(6) for _ in range(6)]
    assert [d.swept_joint(s) for s in range(6)] == [0, 1, 2, 3, 4, 5]
    h = 1 / math.sqrt(2)
    assert d.sweep_direction[1].tolist() == pytest.approx([0, h, -h, 0, 0, 0], abs=1e-12)  # J2 with J3 = -J2
    for s in (0, 2, 3, 4, 5):
        assert d.sweep_direction[s].tolist() == pytest.approx(torch.eye(6, dtype=torch.float64)[s].tolist())


@needs_data
def test_real_axes_are_those_of_a_fanuc_r2000ic():
    """J1 vertical, J2 || J3 || J5 horizontal, J4 and J6 collinear at J5 = 0; the J2 sweep with J3 = -J2
    is a rigid turn about J2 (FANUC's elbow coupling); 1075 mm between J2 and J3 (the catalogue's upper arm)."""
    d = load_laser_tracker(EXTERNAL)
    ax = sweep_axes(d)
    w, c = ax["direction"], ax["point"]
    assert abs(float(w[0, 2])) > 0.999
    for i, j in ((1, 2), (1, 4), (3, 5)):
        assert abs(float(w[i] @ w[j])) > 0.9999
    assert abs(float(w[0] @ w[1])) < 1e-3 and abs(float(w[1] @ w[3])) < 1e-3
    between = c[2] - c[1]
    assert float((between - w[1] * (w[1] @ between)).norm()) == pytest.approx(1.075, abs=2e-3)
    assert float(ax["rigid_residual"].max()) < 1e-4  # the targets move rigidly to 0.1 mm


@needs_data
def test_float32_subset_and_to():
    d = load_laser_tracker(EXTERNAL, dtype=torch.float32)
    assert d.theta.dtype == d.targets.dtype == d.sweep_direction.dtype == torch.float32
    s = d.subset(d.sweep == 4)
    assert s.n == 6 and bool((s.sweep == 4).all()) and s.n_sweeps == 6
    assert torch.equal(d.subset(torch.tensor([3, 1])).theta, d.theta[[3, 1]])
    assert d.to(dtype=torch.float64).targets.dtype == torch.float64
    with pytest.raises(ValueError, match="boolean mask of shape"):
        d.subset(torch.ones(5, dtype=torch.bool))


# ------------------------------------------------------------------ files made here
def write_file(root, table: np.ndarray) -> pathlib.Path:
    folder = pathlib.Path(root) / FOLDER
    folder.mkdir(parents=True, exist_ok=True)
    np.savetxt(folder / FILENAME, table)
    return folder / FILENAME


def rigid_table(seed: int = 0, n: int = 8) -> np.ndarray:
    """A valid file: three targets on one rigid body turned by joint 2, zeros in columns 9-14."""
    rng = np.random.default_rng(seed)
    body = rng.normal(size=(3, 3)) * 200.0  # mm
    table = np.zeros((n, 21))
    for i in range(n):
        q = np.array([0.0, -30.0 + 10.0 * i, 0.0, 5.0, 0.0, 0.0])
        rot = so3_exp(torch.tensor([0.0, math.radians(q[1]), 0.0], dtype=torch.float64)).numpy()
        table[i, :9] = (body @ rot.T + np.array([1000.0, -2000.0, 500.0])).reshape(-1)
        table[i, 15:] = q
    return table


def test_made_file_loads_with_one_sweep_and_warns_on_checksum(tmp_path):
    write_file(tmp_path, rigid_table())
    with pytest.warns(DataIntegrityWarning, match="not the file recorded"):
        d = load_laser_tracker(tmp_path)
    assert d.n == 8 and d.n_sweeps == 1 and d.swept_joint(0) == 1 and d.info["sha256_verified"] is False
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_laser_tracker(tmp_path, verify_checksum=False)


def test_sweep_axes_recover_a_known_axis(tmp_path):
    table = rigid_table(n=6)
    write_file(tmp_path, table)
    d = load_laser_tracker(tmp_path, verify_checksum=False)
    ax = sweep_axes(d)
    # joint 2 turns the body about the y axis through (1, -2, 0.5) m: the point nearest the origin on it
    assert ax["direction"][0].tolist() == pytest.approx([0.0, 1.0, 0.0], abs=1e-12)
    assert ax["point"][0].tolist() == pytest.approx([1.0, 0.0, 0.5], abs=1e-9)
    assert float(ax["rigid_residual"].max()) < 1e-9


def test_sweeps_split_where_the_joint_space_line_changes(tmp_path):
    table = rigid_table(n=8)
    table[4:, 15:] = 0.0
    table[4:, 19] = [10.0, 20.0, 30.0, 40.0]  # a J5 sweep after the J2 sweep
    write_file(tmp_path, table)
    # the targets of rows 4-7 keep the rigid body (pair distances), only the joints changed
    d = load_laser_tracker(tmp_path, verify_checksum=False)
    assert d.sweep.tolist() == [0, 0, 0, 0, 1, 1, 1, 1] and [d.swept_joint(s) for s in range(2)] == [1, 4]


def test_corrupt_target_raises_with_the_row(tmp_path):
    table = rigid_table()
    table[5, 3] += 2.0  # target 1's x of row 5 mistyped by 2 mm
    write_file(tmp_path, table)
    with pytest.raises(ValueError, match=r"rows \[5\].*corrupt"):
        load_laser_tracker(tmp_path, verify_checksum=False)
    # within a looser tolerance it loads
    assert load_laser_tracker(tmp_path, verify_checksum=False, pair_tolerance=3e-3).n == 8


def test_swapped_targets_raise(tmp_path):
    table = rigid_table()
    table[2, 0:3], table[2, 3:6] = table[2, 3:6].copy(), table[2, 0:3].copy()  # targets 0 and 1 swapped
    write_file(tmp_path, table)
    with pytest.raises(ValueError, match=r"rows \[2\]"):
        load_laser_tracker(tmp_path, verify_checksum=False)


@pytest.mark.parametrize(
    "damage, message",
    [
        (lambda t: t[:, :20], "rows of 21 columns"),
        (lambda t: np.where(np.arange(21) == 11, 1.0, t), "zeros in columns 9-14"),
        (lambda t: np.where((np.arange(8)[:, None] == 3) & (np.arange(21) == 16), np.nan, t), "NaN or inf in rows"),
    ],
)
def test_wrong_layout_raises(tmp_path, damage, message):
    write_file(tmp_path, damage(rigid_table()))
    with pytest.raises(ValueError, match=message):
        load_laser_tracker(tmp_path, verify_checksum=False)


def test_unreadable_and_missing_files(tmp_path):
    path = write_file(tmp_path, rigid_table())
    path.write_text(" ".join(["1.0"] * 20 + ["abc"]) + "\n")
    with pytest.raises(ValueError, match="numeric table"):
        load_laser_tracker(tmp_path, verify_checksum=False)
    with pytest.raises(FileNotFoundError, match="not a directory"):
        load_laser_tracker(tmp_path / "nothing_here")
    (tmp_path / "other").mkdir()
    with pytest.raises(FileNotFoundError, match=r"N1N2N3Jval\.csv.*Get it from"):
        load_laser_tracker(tmp_path / "other")
    with pytest.raises(ValueError, match="pair_tolerance"):
        load_laser_tracker(tmp_path, pair_tolerance=0)
    with pytest.raises(TypeError, match="floating torch.dtype"):
        load_laser_tracker(tmp_path, dtype=torch.int64)


def test_find_sweeps_reference_loop_and_edge_cases():
    from kbm_torch.datasets import find_sweeps

    gen = torch.Generator().manual_seed(3)
    # three straight runs of random directions and lengths, and the ids a by-hand walk gives them
    runs, rows = [], [torch.zeros(4, dtype=torch.float64)]
    for length in (4, 2, 5):
        direction = torch.randn(4, generator=gen, dtype=torch.float64)
        for _ in range(length):
            rows.append(rows[-1] + 0.1 * direction)
        runs.append(length)
    theta = torch.stack(rows)  # (12, 4)
    expected = [0] * (runs[0] + 1) + [1] * runs[1] + [2] * runs[2]
    ids, direction = find_sweeps(theta)
    assert ids.tolist() == expected and direction.shape == (3, 4)
    assert torch.allclose(direction.norm(dim=1), torch.ones(3, dtype=torch.float64))
    assert find_sweeps(theta.float(), tol=1e-4)[0].tolist() == expected
    one_id, one_dir = find_sweeps(theta[:1])
    assert one_id.tolist() == [0] and one_dir.tolist() == [[0.0] * 4]
    repeated = torch.cat([theta[:3], theta[2:3], theta[3:5]])  # a pose measured twice ends its sweep
    assert find_sweeps(repeated)[0].tolist() == [0, 0, 0, 1, 1, 1]
    with pytest.raises(ValueError, match=r"shape \(n, dof\)"):
        find_sweeps(torch.zeros(5, dtype=torch.float64))


def test_a_whole_file_in_other_units_is_refused(tmp_path):
    """Metres for the targets or radians for the joints pass the relative checks: refused by magnitude."""
    if not (EXTERNAL / FOLDER / FILENAME).is_file():
        pytest.skip("the laser-tracker data is not beside the checkout")
    src = np.loadtxt(EXTERNAL / FOLDER / FILENAME)
    for name, table in (("metres", _scaled(src, targets=1e-3)), ("radians", _scaled(src, joints=np.pi / 180))):
        folder = tmp_path / name / FOLDER
        folder.mkdir(parents=True)
        np.savetxt(folder / FILENAME, table)
        with pytest.raises(ValueError, match="not in mm" if name == "metres" else "look like radians"):
            load_laser_tracker(tmp_path / name, verify_checksum=False)


def _scaled(table, *, targets=1.0, joints=1.0):
    out = table.copy()
    out[:, :9] *= targets
    out[:, 15:21] *= joints
    return out
