"""The KBM's least-squares routes as pure functions (solvers/tensor_lstsq.py, design.py, whitening.py),
each against an obvious reference: torch.linalg.lstsq / pinv, the unchunked loop, the (P, P) normal
equations. The basis comes in as a callable, as a model passes it (``KBM._joint_basis``)."""

import math
import warnings

import pytest
import torch

from kbm_torch import basis
from kbm_torch.exceptions import FitStatus, UnderdeterminedWarning
from kbm_torch.robots import thesis_arm
from kbm_torch.solvers import (
    NormalEquations,
    StreamingQR,
    TensorDesign,
    min_norm_lstsq,
    refined_lstsq,
    solve_qr,
    solve_statistics,
)
from kbm_torch.solvers.tensor_lstsq import coordinates_to_control_points, linear_init
from kbm_torch.solvers.whitening import circle_maps, whitening_maps

F64 = torch.float64


def joint_basis(theta, maps):  # the revolute basis of a KBM, as KBM._joint_basis computes it
    return torch.einsum("jkl,...jl->...jk", maps, basis.trig_features(theta))


def problem(dof, n, gen, spread=math.pi / 4):
    theta = (torch.rand(n, dof, generator=gen, dtype=F64) * 2 - 1) * spread
    return theta, thesis_arm(dof, dtype=F64).position(theta)


def stats_of(design, maps):
    return design.accumulate(maps, NormalEquations(design.n_features, design.x.shape[1], dtype=F64))


def test_chunked_design_equals_one_chunk(gen):
    theta, x = problem(3, 50, gen)
    maps = circle_maps(3)
    small = TensorDesign(theta, x, joint_basis, 27, elements=27 * 7)  # 7 rows per chunk
    full = TensorDesign(theta, x, joint_basis, 27)
    rows = torch.cat([r for r, _ in small.chunks(maps)])
    torch.testing.assert_close(rows, full.rows(maps), rtol=0, atol=0)
    assert len(list(small.chunks(maps))) == math.ceil(50 / 7)
    once = full.passes(maps)
    assert [r.data_ptr() for r, _ in once()] == [r.data_ptr() for r, _ in once()]  # built once, reused
    a, b = stats_of(small, maps), stats_of(full, maps)
    torch.testing.assert_close(a.gram, b.gram, rtol=1e-13, atol=1e-12)


def test_whitening_maps_whiten_and_chunking_changes_nothing(gen):
    theta, _ = problem(4, 300, gen, spread=0.5)
    w = whitening_maps(basis.trig_features, theta)
    w_small = whitening_maps(basis.trig_features, theta, elements=12 * 5)
    torch.testing.assert_close(w, w_small, rtol=1e-12, atol=1e-12)
    f = torch.einsum("jkl,njl->njk", w, basis.trig_features(theta))
    second = torch.einsum("njk,njl->jkl", f, f) / theta.shape[0]
    torch.testing.assert_close(second, torch.eye(3, dtype=F64).expand(4, 3, 3), rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="at least one sample"):
        whitening_maps(basis.trig_features, theta[:0])


def test_refined_lstsq_matches_svd_lstsq(gen):
    theta, x = problem(4, 3 * 81, gen)
    wmap = whitening_maps(basis.trig_features, theta)
    design = TensorDesign(theta, x, joint_basis, 81)
    v, coords, info = refined_lstsq(design, stats_of(design, wmap), wmap)
    circle = circle_maps(4)
    ref = torch.linalg.lstsq(design.rows(circle), x).solution
    torch.testing.assert_close(coords, circle)
    far = (torch.rand(200, 4, generator=gen, dtype=F64) * 2 - 1) * math.pi
    rows = TensorDesign(far, far, joint_basis, 81).rows(circle)
    torch.testing.assert_close(rows @ v, rows @ ref, rtol=0, atol=1e-10)
    assert info.method == "cholesky" and info.status is FitStatus.SOLVED


def test_refined_lstsq_declines_singular_statistics(gen):
    theta, x = problem(3, 10, gen)  # 10 < 27 samples
    wmap = whitening_maps(basis.trig_features, theta)
    design = TensorDesign(theta, x, joint_basis, 27)
    assert refined_lstsq(design, stats_of(design, wmap), wmap) is None


def test_min_norm_lstsq_equals_the_pseudo_inverse(gen):
    theta, x = problem(3, 12, gen)
    wmap = whitening_maps(basis.trig_features, theta)
    design = TensorDesign(theta, x, joint_basis, 27)
    with pytest.warns(UnderdeterminedWarning, match="12 samples for 27 parameters"):
        v, coords, info = min_norm_lstsq(design, wmap)
    ref = torch.linalg.pinv(design.rows(wmap)) @ x
    torch.testing.assert_close(v, ref, rtol=0, atol=1e-9)
    assert coords is not None and info.method == "eigh" and info.rank == 12
    assert info.status is FitStatus.RANK_DEFICIENT


@pytest.mark.parametrize("ridge,space", [(0.0, "trig"), (1e-3, "trig"), (1e-3, "bezier")])
def test_qr_and_normal_equation_routes_agree(gen, ridge, space):
    theta, x = problem(3, 100, gen)
    wmap = whitening_maps(basis.trig_features, theta)
    mats = basis.bezier_matrix(torch.full((3,), math.pi / 4, dtype=F64))
    design = TensorDesign(theta, x, joint_basis, 27)
    qr = design.accumulate(circle_maps(3), StreamingQR(27, 3, dtype=F64))
    v_qr, c_qr, info_qr = solve_qr(qr, ridge=ridge, ridge_space=space, matrices=mats, feature_map=wmap)
    v_ne, c_ne, info_ne = solve_statistics(
        stats_of(design, wmap),
        method="lstsq",
        ridge=ridge,
        ridge_space=space,
        e_max=None,
        matrices=mats,
        feature_map=wmap,
    )
    cp_qr = coordinates_to_control_points(v_qr, c_qr, mats)
    cp_ne = coordinates_to_control_points(v_ne, c_ne, mats)
    torch.testing.assert_close(cp_qr, cp_ne, rtol=0, atol=1e-6 * float(cp_ne.abs().max()))
    assert info_qr.status is info_ne.status is FitStatus.SOLVED


def test_linear_init_reproduces_a_linear_map(gen):
    dof = 2
    theta = (torch.rand(40, dof, generator=gen, dtype=F64) * 2 - 1) * 1e-3
    lin = torch.tensor([[1.0, 2.0], [-3.0, 0.5], [0.1, 0.2]], dtype=F64)  # x = L (theta, 1)
    x = torch.cat((theta, torch.ones(40, 1, dtype=F64)), 1) @ lin
    mats = basis.bezier_matrix(torch.full((dof,), math.pi / 4, dtype=F64))
    cp = linear_init(theta, x, basis.linear_init_points(mats))
    pred = basis.tensor_product_rows(joint_basis(theta, mats)) @ cp  # = L (sin theta, 1)
    torch.testing.assert_close(pred, x, rtol=0, atol=1e-9)
    with pytest.raises(ValueError, match="dof \\+ 1"):
        linear_init(theta[:2], x[:2], basis.linear_init_points(mats))


def test_solvers_never_import_models():
    import ast
    import pathlib

    import kbm_torch.solvers as solvers

    for path in pathlib.Path(solvers.__file__).parent.glob("*.py"):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module:
                assert "models" not in node.module.split("."), (path.name, node.module)
            if isinstance(node, ast.Import):
                assert not any("models" in a.name.split(".") for a in node.names), path.name


def test_no_warning_for_a_well_posed_route(gen):
    theta, x = problem(3, 100, gen)
    wmap = whitening_maps(basis.trig_features, theta)
    design = TensorDesign(theta, x, joint_basis, 27)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert refined_lstsq(design, stats_of(design, wmap), wmap) is not None
