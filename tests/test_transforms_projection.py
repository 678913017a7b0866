"""The SO(3) projection with its closed-form derivative, inverses, pose checks and errors."""

import pytest
import torch
from torch.func import jacfwd, jacrev

import kbm_torch
from kbm_torch.transforms import (
    check_poses,
    features_to_pose,
    inverse_se3,
    pose_error,
    pose_to_features,
    project_to_so3,
    project_to_so3_jvp,
)
from kbm_torch.transforms import project_to_so3_naive as project_reference

F64 = torch.float64


def random_rotations(n, gen, dtype=F64):
    return project_reference(torch.randn(n, 3, 3, generator=gen, dtype=dtype))


def random_poses(n, gen, dtype=F64):
    pose = torch.eye(4, dtype=dtype).repeat(n, 1, 1)
    pose[:, :3, :3] = random_rotations(n, gen, dtype)
    pose[:, :3, 3] = torch.randn(n, 3, generator=gen, dtype=dtype)
    return pose


@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_projection_matches_the_library_projection(gen, dtype):
    m = torch.randn(50, 3, 3, generator=gen, dtype=dtype)
    m[:10] *= -1  # negative determinants: the det correction
    assert torch.allclose(project_to_so3(m), project_reference(m), atol=1e-6 if dtype == torch.float32 else 1e-13)
    r = project_to_so3(m)
    assert torch.allclose(torch.linalg.det(r), torch.ones(50, dtype=dtype), atol=1e-5)


def test_gradcheck_generic_matrices(gen):
    m = torch.randn(4, 3, 3, generator=gen, dtype=F64).requires_grad_()
    assert torch.autograd.gradcheck(project_to_so3, (m,), check_forward_ad=True)


def test_gradcheck_at_exact_rotations_where_svd_autograd_fails(gen):
    # all singular values equal 1: the SVD's own backward divides by s_i^2 - s_j^2 = 0
    r = random_rotations(4, gen).requires_grad_()
    assert torch.autograd.gradcheck(project_to_so3, (r,), check_forward_ad=True)
    project_reference(r).sum().backward()
    assert not bool(torch.isfinite(r.grad).all())  # the reason for the closed form


def test_matches_svd_autograd_where_that_is_defined(gen):
    m = torch.randn(3, 3, generator=gen, dtype=F64)
    assert torch.allclose(jacrev(project_to_so3)(m), jacrev(project_reference)(m), atol=1e-12)
    assert torch.allclose(jacfwd(project_to_so3)(m), jacrev(project_reference)(m), atol=1e-12)


def test_jvp_matches_finite_differences(gen):
    m = random_rotations(6, gen) + 0.05 * torch.randn(6, 3, 3, generator=gen, dtype=F64)
    dm = torch.randn(6, 2, 3, 3, generator=gen, dtype=F64)
    rot, drot = project_to_so3_jvp(m, dm)
    h = 1e-6
    fd = (project_reference(m[:, None] + h * dm) - project_reference(m[:, None] - h * dm)) / (2 * h)
    assert torch.allclose(rot, project_reference(m), atol=1e-14)
    assert (drot - fd).abs().max() < 1e-8


def test_features_to_pose_is_a_proper_pose(gen):
    f = torch.randn(7, 12, generator=gen, dtype=F64)
    pose = features_to_pose(f)
    assert pose.shape == (7, 4, 4)
    assert torch.equal(pose[:, 3], torch.tensor([0.0, 0, 0, 1], dtype=F64).expand(7, 4))
    assert torch.allclose(pose[:, :3, 3], f.reshape(7, 3, 4)[..., 3])
    check_poses(pose)


def test_inverse(gen):
    p = random_poses(10, gen)
    assert torch.allclose(inverse_se3(p) @ p, torch.eye(4, dtype=F64).expand(10, 4, 4), atol=1e-13)
    assert torch.allclose(inverse_se3(p), torch.linalg.inv(p), atol=1e-12)


def test_pose_error_known_values(gen):
    p = random_poses(5, gen)
    q = p.clone()
    angle = torch.tensor([0.0, 1e-7, 0.3, 2.0, 3.1], dtype=F64)
    c, s = angle.cos(), angle.sin()
    rz = torch.eye(4, dtype=F64).repeat(5, 1, 1)
    rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1] = c, -s, s, c
    rz[:, :3, 3] = torch.tensor([0.0, 0.0, 0.5], dtype=F64)
    dp, dr = pose_error(q @ rz, p)
    assert torch.allclose(dr, angle, atol=1e-12, rtol=1e-9)
    assert torch.allclose(dp, torch.full((5,), 0.5, dtype=F64), atol=1e-12)


def test_check_poses_rejects_bad_input(gen):
    p = random_poses(3, gen)
    with pytest.raises(ValueError, match="orthonormal"):
        bad = p.clone()
        bad[0, :3, :3] *= 1.01
        check_poses(bad)
    with pytest.raises(ValueError, match="det"):
        bad = p.clone()
        bad[1, :3, :3] *= -1  # a reflection
        check_poses(bad)
    with pytest.raises(ValueError, match="bottom row"):
        bad = p.clone()
        bad[2, 3, 0] = 0.5
        check_poses(bad)
    with pytest.raises(ValueError, match="non-finite"):
        bad = p.clone()
        bad[0, 0, 3] = float("nan")
        check_poses(bad)
    with pytest.raises(ValueError, match=r"\(\.\.\., 4, 4\)"):
        check_poses(torch.zeros(3, 12, dtype=F64))
    assert check_poses(p[:, :3]).shape == (3, 4, 4)  # (..., 3, 4) is completed


def test_public_projection_has_finite_gradient_at_exact_rotations(gen):
    # regression: kbm_torch.project_to_so3 was the plain-SVD projection (NaN gradient at a rotation)
    assert kbm_torch.project_to_so3 is project_to_so3
    r = random_rotations(3, gen).requires_grad_()
    kbm_torch.project_to_so3(r).sum().backward()
    assert bool(torch.isfinite(r.grad).all())
    # the features -> pose map of an exactly learned pose model differentiates there too
    f = pose_to_features(random_poses(3, gen)).requires_grad_()
    kbm_torch.features_to_pose(f).sum().backward()
    assert bool(torch.isfinite(f.grad).all())


def test_pose_features_round_trip_and_shape_errors(gen):
    pose = random_poses(5, gen)
    torch.testing.assert_close(features_to_pose(pose_to_features(pose)), pose, rtol=0, atol=1e-14)
    assert pose_to_features(pose[:, :3]).shape == (5, 12)
    with pytest.raises(ValueError, match=r"\(\.\.\., 4, 4\) or \(\.\.\., 3, 4\)"):
        pose_to_features(torch.zeros(5, 3, 3))
    with pytest.raises(ValueError, match=r"\(\.\.\., 12\)"):
        features_to_pose(torch.zeros(5, 9))


def test_old_names_warn_and_resolve_to_the_one_implementation():
    import kbm_torch.poses
    import kbm_torch.transforms as tf

    with pytest.warns(DeprecationWarning, match="kbm_torch.transforms.project_to_so3"):
        assert kbm_torch.poses.project_to_so3 is project_to_so3
    with pytest.warns(DeprecationWarning, match="use features_to_pose"):
        assert tf.features_to_se3 is features_to_pose
    with pytest.warns(DeprecationWarning, match="use pose_to_features"):
        assert tf.se3_to_features is pose_to_features
    with pytest.raises(AttributeError):
        tf.no_such_function  # noqa: B018
