import importlib.util
import math
import pathlib

import pytest
import torch

DTYPES = [torch.float32, torch.float64]
BATCH_SHAPES = [(), (10,), (4, 5)]


def quiet_trainer(**kw):
    """A one-process CPU Lightning trainer for the tests: no logger, checkpoints, progress bar or model
    summary, one epoch; ``kw`` overrides or adds trainer options."""
    import lightning as L

    opts = dict(
        accelerator="cpu",
        devices=1,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        max_epochs=1,
    )
    return L.Trainer(**{**opts, **kw})


def tol(dtype, f64=1e-10, f32=1e-4):
    return f64 if dtype == torch.float64 else f32


@pytest.fixture
def gen():
    return torch.Generator().manual_seed(1234)


def uniform(shape, low, high, gen, dtype=torch.float64):
    return low + (high - low) * torch.rand(shape, generator=gen, dtype=dtype)


def deg(x):
    return math.radians(x)


def load_benchmark(name: str):
    """The script ``benchmarks/<name>.py`` imported as a module (the benchmarks are no package)."""
    path = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# ---- quick runs of the experiments (tests/experiments): one module named conftest for the whole
# test tree, since the test files import helpers with `from conftest import ...`.
@pytest.fixture(scope="session")
def quick_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("quick_results")


@pytest.fixture(scope="session")
def quick(quick_dir):
    """``quick(name)``: the record of ``kbm reproduce <name> --quick`` (run on first use)."""
    pytest.importorskip("matplotlib")
    from train.experiments import run

    cache = {}

    def get(name):
        if name not in cache:
            cache[name] = run(name, quick=True, out=str(quick_dir), seed=0)
        return cache[name]

    return get
