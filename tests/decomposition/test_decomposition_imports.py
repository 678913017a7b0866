"""kbm_torch.decomposition is core: it loads none of the optional extras."""

import subprocess
import sys

OPTIONAL = ("lightning", "pytorch_lightning", "matplotlib", "pinocchio", "sklearn", "gmr", "scipy")


def test_decomposition_imports_none_of_the_extras():
    code = (
        f"import sys, kbm_torch.decomposition;bad = [m for m in {OPTIONAL!r} if m in sys.modules]; assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
