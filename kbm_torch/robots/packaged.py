"""Robot descriptions that ship inside pip packages (no download at run time)."""
from __future__ import annotations

import importlib.metadata
import pathlib
import site
import sysconfig

from .robot import Robot
from .urdf import from_urdf

_ERD_PREFIX = pathlib.Path("cmeel.prefix/share/example-robot-data/robots")


def example_robot_data_path(relative: str) -> pathlib.Path:
    """Path of a file of the ``example-robot-data`` package, e.g. ``"panda_description/urdf/panda.urdf"``.

    example-robot-data (>= 5, cmeel build) installs its files under
    ``site-packages/cmeel.prefix/share/example-robot-data/robots/`` and no Python module.

    Raises:
        FileNotFoundError: package not installed (``pip install example-robot-data``) or no such file.
    """
    rel = _ERD_PREFIX / relative
    candidates = []
    try:
        candidates.append(pathlib.Path(importlib.metadata.distribution("example-robot-data").locate_file(rel)))
    except importlib.metadata.PackageNotFoundError:
        pass
    bases = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"], *site.getsitepackages()}
    candidates += [pathlib.Path(b) / rel for b in sorted(bases)]
    for c in candidates:
        if c.is_file():
            return c
    raise FileNotFoundError(
        f"{relative!r} of example-robot-data not found (looked in {[str(c) for c in candidates]}); "
        "install it with `pip install example-robot-data` or `pip install 'kbm_torch[robots]'`"
    )


def panda(*, end_link: str = "panda_link8", dtype=None, device=None) -> Robot:
    """Franka Emika Panda (7 revolute joints, ``panda_link0`` -> ``end_link``) from example-robot-data."""
    path = example_robot_data_path("panda_description/urdf/panda.urdf")
    return from_urdf(path, end_link, "panda_link0", dtype=dtype, device=device)
