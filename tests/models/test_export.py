"""A fitted KBM round-trips through TorchScript, torch.export, torch.compile and ONNX."""

import math

import pytest
import torch

from kbm_torch import KBM, NotFittedError, pose_to_features
from kbm_torch.models.export import KBMInference, export_program, save_onnx, script, to_inference
from kbm_torch.robots import thesis_arm

DTYPES = [torch.float32, torch.float64]
# (dof, out_features, variant): positions for several dof, a 3x4 pose model, the spline variant
CASES = [(1, 3, "bezier"), (2, 3, "bezier"), (3, 3, "bezier"), (4, 3, "bezier"), (3, 12, "bezier"), (3, 3, "spline")]
CASE_IDS = [f"dof{d}-out{o}-{v}" for d, o, v in CASES]


def atol(dtype):
    # float32: the exported graphs reorder no sums, but the ops may round differently per backend
    return 1e-10 if dtype == torch.float64 else 1e-5


def fitted(dof, out, variant, dtype):
    arm = thesis_arm(dof, dtype=dtype)
    target = arm.position if out == 3 else (lambda t: pose_to_features(arm.pose(t)))
    return KBM(dof, out, variant=variant, dtype=dtype).init_from(target), target


def angles(shape, dof, dtype, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (2 * torch.rand(*shape, dof, generator=g, dtype=torch.float64) - 1).mul(math.pi).to(dtype)


@pytest.fixture(
    params=[c + (d,) for c in CASES for d in DTYPES], ids=[f"{i}-{str(d)[6:]}" for i in CASE_IDS for d in DTYPES]
)
def case(request):
    dof, out, variant, dtype = request.param
    model, target = fitted(dof, out, variant, dtype)
    return model, target, dof, dtype


def test_fit_is_exact_float64():
    model, target = fitted(4, 3, "bezier", torch.float64)
    theta = angles((50,), 4, torch.float64)
    torch.testing.assert_close(model.predict(theta), target(theta), atol=1e-10, rtol=0)


@pytest.mark.parametrize("shape", [(), (10,), (4, 5)])
def test_inference_module_matches_predict(case, shape):
    model, _, dof, dtype = case
    lean = to_inference(model)
    assert isinstance(lean, KBMInference) and not lean.training
    theta = angles(shape, dof, dtype)
    out = lean(theta)
    assert out.shape == (*shape, model.out_features) and out.dtype == dtype
    torch.testing.assert_close(out, model.predict(theta), atol=atol(dtype), rtol=0)


def test_inference_module_is_a_snapshot():
    model, _ = fitted(2, 3, "bezier", torch.float64)
    lean = to_inference(model)
    theta = angles((6,), 2, torch.float64)
    before = model.predict(theta)
    model.control_points.mul_(2)
    torch.testing.assert_close(lean(theta), before, atol=1e-12, rtol=0)
    assert to_inference(lean) is lean


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # torch.jit.save / load
def test_torchscript_roundtrip(case, tmp_path):
    model, _, dof, dtype = case
    path = tmp_path / "kbm.pt"
    torch.jit.save(script(model), str(path))
    loaded = torch.jit.load(str(path))
    for shape in [(13,), (4, 5), ()]:
        theta = angles(shape, dof, dtype, seed=1)
        torch.testing.assert_close(loaded(theta), model.predict(theta), atol=atol(dtype), rtol=0)


def test_script_silences_deprecation(recwarn):
    model, _ = fitted(2, 3, "bezier", torch.float64)
    script(model)
    assert not [w for w in recwarn if issubclass(w.category, DeprecationWarning)]


def test_torch_export_roundtrip_dynamic_batch(case, tmp_path):
    model, _, dof, dtype = case
    program = export_program(model, example_batch=angles((8,), dof, dtype))
    assert isinstance(program, torch.export.ExportedProgram)
    path = tmp_path / "kbm.pt2"
    torch.export.save(program, path)
    loaded = torch.export.load(path).module()
    for batch in (13, 2, 1):
        theta = angles((batch,), dof, dtype, seed=batch)
        torch.testing.assert_close(loaded(theta), model.predict(theta), atol=atol(dtype), rtol=0)


def test_torch_export_static_batch_rejects_other_sizes():
    model, _ = fitted(2, 3, "bezier", torch.float64)
    program = export_program(model, example_batch=angles((8,), 2, torch.float64), dynamic_batch=False)
    with pytest.raises(AssertionError, match="Guard failed"):
        program.module()(angles((5,), 2, torch.float64))


@pytest.mark.parametrize("dtype", DTYPES)
def test_torch_compile(dtype):
    # aot_eager traces through AOTAutograd like inductor but needs no C++ compiler (inductor works
    # too, at ~13 s per graph on 2 CPU cores: too slow for the suite)
    torch._dynamo.reset()
    for dof, out, variant in CASES:
        model, _ = fitted(dof, out, variant, dtype)
        compiled = torch.compile(to_inference(model), backend="aot_eager", dynamic=True, fullgraph=True)
        for batch in (7, 12):
            theta = angles((batch,), dof, dtype, seed=batch)
            torch.testing.assert_close(compiled(theta), model.predict(theta), atol=atol(dtype), rtol=0)


def test_onnx_roundtrip_through_onnxruntime(case, tmp_path):
    ort = pytest.importorskip("onnxruntime")
    model, _, dof, dtype = case
    path = tmp_path / "kbm.onnx"
    save_onnx(model, path, example_batch=angles((8,), dof, dtype))
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == ["theta"]
    for batch in (13, 1):
        theta = angles((batch,), dof, dtype, seed=batch)
        (out,) = session.run(None, {"theta": theta.numpy()})
        out = torch.from_numpy(out)
        assert out.dtype == dtype  # float64 models run in float64
        torch.testing.assert_close(out, model.predict(theta), atol=atol(dtype), rtol=0)


def test_unfitted_model_raises(tmp_path):
    model = KBM(2, 3, dtype=torch.float64)
    for fn in (to_inference, KBMInference.from_kbm, script, export_program):
        with pytest.raises(NotFittedError, match="not fitted|unfitted"):
            fn(model)
    with pytest.raises(NotFittedError, match="unfitted"):
        save_onnx(model, tmp_path / "kbm.onnx")
    assert not (tmp_path / "kbm.onnx").exists()


def test_bad_arguments():
    model, _ = fitted(2, 3, "bezier", torch.float64)
    with pytest.raises(TypeError, match="expected a fitted KBM"):
        to_inference(torch.nn.Linear(2, 3))
    with pytest.raises(ValueError, match=r"example_batch of shape \(B, 2\)"):
        export_program(model, example_batch=torch.zeros(4, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="at least 2 rows"):
        export_program(model, example_batch=torch.zeros(1, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"control_points of shape \(9, out_features\)"):
        KBMInference(torch.zeros(8, 3), torch.zeros(2, 3, 3))


def test_inference_state_dict_carries_the_joint_kinds():
    # review: a revolute-built KBMInference took a prismatic state dict and ignored its mask
    from kbm_torch.models.export import KBMInference, to_inference

    g = torch.Generator().manual_seed(0)
    m = KBM(2, 3, joint_types=["prismatic", "revolute"], stroke=(0.2, 0.6), dtype=torch.float64)
    th = torch.rand(40, 2, generator=g, dtype=torch.float64)
    th[:, 0] = 0.2 + 0.4 * th[:, 0]
    m.fit(th, torch.randn(40, 3, generator=g, dtype=torch.float64))
    fresh = KBMInference(torch.zeros_like(m.control_points), m.matrices.clone())
    fresh.load_state_dict(to_inference(m).state_dict())
    torch.testing.assert_close(fresh(th), m.predict(th), rtol=1e-12, atol=1e-12)
    # and a state dict from before joint types (no mask, no stroke) still loads strictly
    old = {"control_points": m.control_points.clone(), "matrices": m.matrices.clone()}
    revolute = KBMInference(torch.zeros_like(m.control_points), m.matrices.clone())
    revolute.load_state_dict(old)
    assert not revolute.has_prismatic and not bool(revolute.prismatic.any())
