import math

import pytest
import torch

from conftest import BATCH_SHAPES, DTYPES, tol
from kbm_torch import KBM, NotFittedError, UnderdeterminedWarning
from kbm_torch.data import joint_noise, sample_intra
from kbm_torch.robots import thesis_arm


def fitted(dtype, dof=3, out=3, variant="bezier", n=None, seed=0):
    g = torch.Generator().manual_seed(seed)
    arm = thesis_arm(dof, dtype=dtype)
    theta = sample_intra(n or 4 * 3**dof, dof, math.radians(60), generator=g, dtype=dtype)
    x = arm.position(theta) if out == 3 else arm.pose(theta)[..., :3, :].reshape(-1, 12)
    return KBM(dof, out, variant=variant, dtype=dtype).fit(theta, x), arm


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("shape", BATCH_SHAPES)
def test_shapes_and_batched_equals_loop(dtype, shape, gen):
    model, arm = fitted(dtype)
    theta = (torch.rand(shape + (3,), generator=gen, dtype=torch.float64) * 2 - 1).to(dtype)
    y = model(theta)
    j = model.jacobian(theta)
    assert y.shape == shape + (3,) and y.dtype == dtype
    assert j.shape == shape + (3, 3)
    flat = theta.reshape(-1, 3)
    loop_y = torch.stack([model(t) for t in flat]) if flat.shape[0] else flat
    loop_j = torch.stack([model.jacobian(t) for t in flat])
    torch.testing.assert_close(y.reshape(-1, 3), loop_y, atol=tol(dtype, 1e-12, 1e-5), rtol=0)
    torch.testing.assert_close(j.reshape(-1, 3, 3), loop_j, atol=tol(dtype, 1e-12, 1e-5), rtol=0)
    torch.testing.assert_close(y, arm.position(theta), atol=tol(dtype, 1e-9, 1e-4), rtol=0)


@pytest.mark.parametrize("variant", ["bezier", "spline"])
def test_jacobian_equals_jacrev_and_fd(variant, gen):
    model, _ = fitted(torch.float64, dof=4, variant=variant)
    theta = torch.randn(6, 4, generator=gen, dtype=torch.float64)
    j = model.jacobian(theta)
    ref = torch.stack([torch.func.jacrev(model)(t) for t in theta])
    torch.testing.assert_close(j, ref)
    h = 1e-6
    fd = torch.stack(
        [(model(theta + h * e) - model(theta - h * e)) / (2 * h) for e in torch.eye(4, dtype=torch.float64)], dim=-1
    )
    torch.testing.assert_close(j, fd, atol=1e-8, rtol=0)


def test_gradcheck_forward():
    model, _ = fitted(torch.float64, dof=2)
    theta = torch.randn(3, 2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(model, (theta,))


def test_chunked_prediction_equals_unchunked(monkeypatch, gen):
    import kbm_torch.models.kbm as kbm_mod

    model, _ = fitted(torch.float64, dof=3)
    theta = torch.randn(50, 3, generator=gen, dtype=torch.float64)
    full = model.predict(theta)
    jac = model.jacobian(theta)
    monkeypatch.setattr(kbm_mod, "CHUNK_ELEMENTS", 40)  # forces many small chunks in every path
    torch.testing.assert_close(model.predict(theta), full)
    torch.testing.assert_close(model.jacobian(theta), jac)
    x = thesis_arm(3, dtype=torch.float64).position(theta)
    chunked = KBM(3, dtype=torch.float64).fit(theta, x)
    monkeypatch.setattr(kbm_mod, "CHUNK_ELEMENTS", 2**23)
    torch.testing.assert_close(chunked.control_points, KBM(3, dtype=torch.float64).fit(theta, x).control_points)


def test_state_dict_roundtrip_and_to(tmp_path):
    model, _ = fitted(torch.float64)
    path = tmp_path / "kbm.pt"
    torch.save(model.state_dict(), path)
    other = KBM(3, 3, dtype=torch.float64)
    other.load_state_dict(torch.load(path))
    theta = torch.randn(5, 3, dtype=torch.float64)
    torch.testing.assert_close(other.predict(theta), model.predict(theta))
    f32 = other.to(torch.float32)
    assert f32.control_points.dtype == torch.float32
    torch.testing.assert_close(f32.predict(theta.float()), model.predict(theta).float(), atol=1e-5, rtol=0)


def test_corrupt_or_mismatched_checkpoint():
    model, _ = fitted(torch.float64)
    sd = model.state_dict()
    with pytest.raises(ValueError, match="this model has"):
        KBM(3, 3, variant="spline", dtype=torch.float64).load_state_dict(sd)
    bad = dict(sd)
    bad["control_points"] = sd["control_points"].clone()
    bad["control_points"][0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        KBM(3, 3, dtype=torch.float64).load_state_dict(bad)
    bad["control_points"] = torch.zeros(5, 3)
    with pytest.raises(ValueError, match="control_points"):
        KBM(3, 3, dtype=torch.float64).load_state_dict(bad)


def test_unfitted_model_errors():
    model = KBM(3)
    with pytest.raises(NotFittedError, match="not fitted"):
        model.predict(torch.zeros(3))
    with pytest.raises(NotFittedError):
        model.jacobian(torch.zeros(3))


def test_bad_inputs():
    model, _ = fitted(torch.float64)
    with pytest.raises(ValueError, match=r"expected theta of shape \(\.\.\., 3\)"):
        model.predict(torch.zeros(4, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="non-finite"):
        model.predict(torch.tensor([0.0, float("nan"), 0.0], dtype=torch.float64))
    with pytest.raises(ValueError, match="non-finite"):
        model.fit(torch.zeros(30, 3, dtype=torch.float64), torch.full((30, 3), float("inf"), dtype=torch.float64))
    with pytest.raises(TypeError, match="dtype"):
        model.predict(torch.zeros(3, dtype=torch.float32))
    with pytest.raises(ValueError, match="device"):
        model.predict(torch.zeros(3, dtype=torch.float64, device="meta"))
    with pytest.raises(ValueError, match="same leading"):
        model.fit(torch.zeros(30, 3, dtype=torch.float64), torch.zeros(29, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"expected x of shape \(\.\.\., 3\)"):
        model.fit(torch.zeros(30, 3, dtype=torch.float64), torch.zeros(30, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="method"):
        model.fit(torch.zeros(30, 3, dtype=torch.float64), torch.zeros(30, 3, dtype=torch.float64), method="svd")
    with pytest.raises(ValueError, match="ridge"):
        model.fit(torch.zeros(30, 3, dtype=torch.float64), torch.zeros(30, 3, dtype=torch.float64), ridge=-1.0)
    with pytest.raises(ValueError, match="lr"):
        model.partial_fit(torch.zeros(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64), lr=2.5)
    with pytest.raises(ValueError, match="alpha"):
        KBM(3, alpha=math.pi / 2)
    with pytest.raises(ValueError, match="variant"):
        KBM(3, variant="nurbs")
    with pytest.raises(ValueError, match="out_features=12"):
        model.pose(torch.zeros(3, dtype=torch.float64))


def test_underdetermined_fit_warns_and_is_min_norm(gen):
    arm = thesis_arm(3, dtype=torch.float64)
    theta = sample_intra(10, 3, 1.0, generator=gen, dtype=torch.float64)
    with pytest.warns(UnderdeterminedWarning, match="10 samples for 27 parameters"):
        model = KBM(3, dtype=torch.float64).fit(theta, arm.position(theta))
    torch.testing.assert_close(model.predict(theta), arm.position(theta))  # interpolates the samples


@pytest.mark.parametrize("dtype", DTYPES)
def test_partial_fit_lr_one_reproduces_each_sample(dtype, gen):
    arm = thesis_arm(3, dtype=dtype)
    model = KBM(3, dtype=dtype)
    theta = sample_intra(20, 3, 1.0, generator=gen, dtype=dtype)
    x = arm.position(theta)
    for t, target in zip(theta, x):
        model.partial_fit(t, target, lr=1.0)
        torch.testing.assert_close(model.predict(t), target, atol=tol(dtype, 1e-12, 1e-5), rtol=0)


def test_partial_fit_processes_samples_in_order(gen):
    arm = thesis_arm(2, dtype=torch.float64)
    theta = sample_intra(15, 2, 1.0, generator=gen, dtype=torch.float64)
    x = arm.position(theta)
    batch = KBM(2, dtype=torch.float64).partial_fit(theta, x, lr=0.6, passes=2)
    loop = KBM(2, dtype=torch.float64)
    for _ in range(2):
        for t, target in zip(theta, x):
            loop.partial_fit(t, target, lr=0.6)
    torch.testing.assert_close(batch.control_points, loop.control_points)


def test_nlms_converges_towards_lstsq(gen):
    arm = thesis_arm(3, dtype=torch.float64)
    theta = sample_intra(300, 3, math.radians(60), generator=gen, dtype=torch.float64)
    x = arm.position(theta)
    test = sample_intra(200, 3, math.radians(60), generator=gen, dtype=torch.float64)
    exact = KBM(3, dtype=torch.float64).fit(theta, x)
    model = KBM(3, dtype=torch.float64)
    errors = []
    for _ in range(30):
        model.partial_fit(theta, x, lr=0.5)
        errors.append(float((model.predict(test) - exact.predict(test)).norm(dim=-1).mean()))
    assert errors[-1] < 0.05 * errors[0]
    assert errors[-1] < 5e-3  # metres
    assert all(b <= a * 1.05 for a, b in zip(errors, errors[1:]))


def test_pls_emax_zero_equals_lstsq_on_noisy_data(gen):
    arm = thesis_arm(4, dtype=torch.float64)
    theta = sample_intra(3 * 81, 4, math.radians(45), generator=gen, dtype=torch.float64)
    x = arm.position(joint_noise(theta, math.radians(2), generator=gen))
    test = sample_intra(500, 4, math.radians(45), generator=gen, dtype=torch.float64)
    ls = KBM(4, dtype=torch.float64).fit(theta, x)
    pls = KBM(4, dtype=torch.float64).fit(theta, x, method="pls", e_max=0.0)
    torch.testing.assert_close(pls.predict(test), ls.predict(test), atol=1e-8, rtol=0)
    early = KBM(4, dtype=torch.float64).fit(theta, x, method="pls", e_max=0.02)
    assert max(early.fit_info_.n_components) < 81
    assert all(h[-1] <= 0.02 for h in early.fit_info_.rms_history)


def test_ridge_regularises(gen):
    """With joint noise, ridge in trig coordinates beats plain LLMS (KBM_NOTES §2), inside and outside."""
    from kbm_torch.data import sample_extra

    arm = thesis_arm(4, dtype=torch.float64)
    delta = math.radians(45)
    theta = sample_intra(81, 4, delta, generator=gen, dtype=torch.float64)
    x = arm.position(joint_noise(theta, math.radians(3), generator=gen))
    intra = sample_intra(1000, 4, delta, generator=gen, dtype=torch.float64)
    extra = sample_extra(1000, 4, delta, generator=gen, dtype=torch.float64)

    def err(model, t):
        return float((model.predict(t) - arm.position(t)).norm(dim=-1).mean())

    plain = KBM(4, dtype=torch.float64).fit(theta, x)
    ridge = KBM(4, dtype=torch.float64).fit(theta, x, ridge=1e-4)
    bez = KBM(4, dtype=torch.float64).fit(theta, x, ridge=1e-4, ridge_space="bezier")
    assert err(ridge, intra) < 0.5 * err(plain, intra)
    assert err(ridge, extra) < 0.5 * err(plain, extra)
    assert not torch.allclose(bez.control_points, ridge.control_points)
    with pytest.raises(ValueError, match="ridge_space"):
        KBM(4, dtype=torch.float64).fit(theta, x, ridge=1e-4, ridge_space="fourier")


def test_init_linear_gives_linear_model_to_first_order(gen):
    arm = thesis_arm(3, dtype=torch.float64)
    theta = sample_intra(200, 3, math.radians(2), generator=gen, dtype=torch.float64)
    x = arm.position(theta)
    design = torch.cat((theta, torch.ones(200, 1, dtype=torch.float64)), dim=1)
    lin = torch.linalg.lstsq(design, x).solution  # (4, 3)
    for variant in ("bezier", "spline"):
        model = KBM(3, variant=variant, dtype=torch.float64).init_linear(theta, x)
        zero = torch.zeros(3, dtype=torch.float64)
        torch.testing.assert_close(model.predict(zero), lin[3])
        torch.testing.assert_close(model.jacobian(zero), lin[:3].T)  # slope 1 (thesis's +-alpha gives alpha/sin alpha)
        # and close to the robot for small angles
        assert (model.predict(theta) - x).abs().max() < 2e-3
    with pytest.raises(ValueError, match="at least"):
        KBM(3, dtype=torch.float64).init_linear(theta[:2], x[:2])


def test_double_descent_peak_at_3_pow_dof():
    """Thesis Fig. 6.3a on a 3R arm: with joint noise, the LLMS error peaks at m = 3**3 = 27."""
    import warnings

    arm = thesis_arm(3, dtype=torch.float64)
    g = torch.Generator().manual_seed(5)
    test = sample_intra(2000, 3, math.radians(45), generator=g, dtype=torch.float64)
    counts = [9, 15, 21, 27, 36, 54, 108]
    mean_err = []
    for m in counts:
        errs = []
        for _ in range(20):
            theta = sample_intra(m, 3, math.radians(45), generator=g, dtype=torch.float64)
            x = arm.position(joint_noise(theta, math.radians(3), generator=g))
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UnderdeterminedWarning)
                model = KBM(3, dtype=torch.float64).fit(theta, x)
            errs.append(float((model.predict(test) - arm.position(test)).norm(dim=-1).mean()))
        mean_err.append(torch.tensor(errs).median().item())
    peak = counts[max(range(len(counts)), key=lambda i: mean_err[i])]
    assert peak == 27, dict(zip(counts, mean_err))
    assert mean_err[-1] < mean_err[3] / 3


@pytest.mark.parametrize("first,second", [(torch.float32, torch.float64), (torch.float64, torch.float32)])
def test_fit_after_dtype_change(first, second, gen):
    arm = thesis_arm(3, dtype=second)
    theta = sample_intra(100, 3, 1.0, generator=gen, dtype=second)
    model = KBM(3, dtype=first).to(second).fit(theta, arm.position(theta))
    assert model.control_points.dtype == second
    torch.testing.assert_close(model.predict(theta), arm.position(theta), atol=tol(second, 1e-9, 1e-4), rtol=0)


def test_gradient_mode_parameters_train_and_closed_form_still_works(gen):
    arm = thesis_arm(2, dtype=torch.float64)
    theta = sample_intra(200, 2, 1.0, generator=gen, dtype=torch.float64)
    x = arm.position(theta)
    model = KBM(2, dtype=torch.float64).trainable()
    assert [n for n, _ in model.named_parameters()] == ["control_points"]
    opt = torch.optim.Adam(model.parameters(), lr=0.05)
    first = None
    for _ in range(300):
        loss = ((model(theta) - x) ** 2).mean()
        first = first if first is not None else float(loss.detach())
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(loss.detach()) < 1e-3 * first
    model.fit(theta, x)  # closed form writes the parameter in place
    assert isinstance(model.control_points, torch.nn.Parameter)
    torch.testing.assert_close(model.predict(theta), x, atol=1e-9, rtol=0)
    model.trainable(False)
    assert not list(model.parameters()) and "control_points" in dict(model.named_buffers())


def test_feature_map_box_is_deterministic_and_preconditions(gen):
    arm = thesis_arm(4, dtype=torch.float64)
    delta = math.radians(30)
    theta = sample_intra(400, 4, delta, generator=gen, dtype=torch.float64)
    a = KBM(4, dtype=torch.float64).set_feature_map_box(-delta, delta)
    b = KBM(4, dtype=torch.float64).set_feature_map_box(-delta, delta)
    torch.testing.assert_close(a.feature_map, b.feature_map, rtol=0, atol=0)
    stats = a.fit_statistics(theta, arm.position(theta))
    cond = torch.linalg.cond(stats.gram)
    assert cond < 1e3  # whitened: the 81 x 81 Gram is well conditioned
    a.fit_from_statistics(stats)
    far = sample_intra(100, 4, 2.5, generator=gen, dtype=torch.float64)
    assert (a.predict(far) - arm.position(far)).abs().max() < 1e-8
    with pytest.raises(ValueError, match="low < high"):
        a.set_feature_map_box(1.0, 0.5)
