"""Quick runs of the experiments, made once per test session and shared by the tests."""
import pytest

from kbm_torch.experiments import run
from kbm_torch.models import kbm as kbm_module


def symmetry_available() -> bool:
    return "symmetry" in getattr(kbm_module, "FIT_METHODS", ())


@pytest.fixture(scope="session")
def quick_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("quick_results")


@pytest.fixture(scope="session")
def quick(quick_dir):
    """``quick(name)``: the record of ``kbm reproduce <name> --quick`` (run on first use)."""
    pytest.importorskip("matplotlib")
    cache = {}

    def get(name):
        if name.startswith("fig6_6") and not symmetry_available():
            pytest.skip("KBM.fit(method='symmetry') is not available yet")
        if name not in cache:
            cache[name] = run(name, quick=True, out=str(quick_dir), seed=0)
        return cache[name]

    return get
