"""The core imports without the optional extras (Lightning, matplotlib, Pinocchio, scikit-learn)."""

import subprocess
import sys

import pytest

OPTIONAL = ("lightning", "pytorch_lightning", "matplotlib", "pinocchio", "sklearn", "gmr", "scipy")


def run(code):
    subprocess.run([sys.executable, "-c", code], check=True)


def test_core_imports_none_of_the_extras():
    run(
        "import sys, kbm_torch, kbm_torch.data, kbm_torch.active, kbm_torch.solvers, kbm_torch.basis, kbm_torch.baselines,"
        " kbm_torch.online;"
        f"bad = [m for m in {OPTIONAL!r} if m in sys.modules]; assert not bad, bad"
    )


def test_core_works_with_extras_blocked():
    # matplotlib and scipy are dependencies of pytorch-kinematics (robots/), so only the others are blocked there
    run(
        "import sys\n"
        "for m in ('lightning', 'pytorch_lightning', 'pinocchio', 'sklearn', 'gmr'): sys.modules[m] = None\n"
        "import torch\n"
        "from kbm_torch import KBM\n"
        "from kbm_torch.robots import thesis_arm\n"
        "from kbm_torch.decomposition import ComposedKBM\n"
        "arm = thesis_arm(2, dtype=torch.float64)\n"
        "m = KBM(2, dtype=torch.float64).init_from(arm.position)\n"
        "assert float((m.predict(torch.ones(2, dtype=torch.float64)) - arm.position(torch.ones(2, dtype=torch.float64))).abs().max()) < 1e-12\n"
    )


@pytest.mark.parametrize(
    "package, name, home",
    [
        ("kbm_torch.solvers", "default_rtol", "kbm_torch.solvers.normal_equations"),
        ("kbm_torch.solvers", "net_triangles", "kbm_torch.solvers.symmetry"),
        ("kbm_torch.ik", "position_net", "kbm_torch.ik.nets"),
        ("kbm_torch.baselines", "lagrange_basis", "kbm_torch.baselines.psom"),
        ("kbm_torch.decomposition", "pose_error", "kbm_torch.transforms"),
    ],
)
def test_names_that_left_the_public_api_still_import_with_a_warning(package, name, home):
    import importlib

    pkg, mod = importlib.import_module(package), importlib.import_module(home)
    with pytest.warns(DeprecationWarning, match=f"import it from {home}"):
        assert getattr(pkg, name) is getattr(mod, name)
    with pytest.raises(AttributeError):
        pkg.no_such_name  # noqa: B018


def test_poses_is_still_an_attribute_of_the_package():
    import kbm_torch

    with pytest.warns(DeprecationWarning):
        assert kbm_torch.poses.project_to_so3 is kbm_torch.project_to_so3
