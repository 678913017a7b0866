"""Reproductions of the thesis's experiments: kinematics (ch. 6.1, Fig. 6.3-6.8), dynamics (ch. 6.2, Fig. 6.9a/b, 6.10), the decomposition (ch. 6.3: Table 6.1, Fig. 6.11-6.17) and the decomposition on the iCub.

Each experiment writes ``<out>/<name>.json`` (setup, seeds, every plotted number, wall time and the
thesis's own statements about the figure) and ``<out>/<name>.png``::

    kbm reproduce --list
    kbm reproduce fig6_3a [--quick] [--out train/results] [--seed 0]

``train/make_results.py`` turns the JSON files into ``train/RESULTS.md`` with :func:`compare`.
matplotlib is imported only to draw the figures.
"""

from __future__ import annotations

import importlib
import json
import os
import subprocess
import time

import torch

from ._common import write_json

# name: (module, what it shows)
EXPERIMENTS = {
    "fig6_3a": ("fig6_3", "LLMS error vs samples, sigma = 3 deg: the peak at m = 3^6 = 729 (double descent)"),
    "fig6_3b": ("fig6_3", "LLMS error statistics vs samples (m >= 729), sigma = 2 deg, against the noise error"),
    "fig6_4a": ("fig6_4", "LLMS error vs joint noise for several m, delta = 90 deg"),
    "fig6_4b": ("fig6_4", "LLMS error vs joint noise for several m, delta = 45 deg"),
    "fig6_6a": ("fig6_6", "symmetry-constrained fit vs noise, delta = 90 deg, LLMS init, nu = 1.0"),
    "fig6_6b": ("fig6_6", "symmetry-constrained fit vs noise, delta = 45 deg, LLMS init, nu = 0.5"),
    "fig6_6c": ("fig6_6", "symmetry-constrained fit vs noise, delta = 45 deg, linear init, nu = 0.1"),
    "fig6_7a": ("fig6_7", "LLMS vs PLS-1 (e_max = 0 and 38 mm) vs samples, sigma = 3 deg"),
    "fig6_7b": ("fig6_7", "PLS-1 with e_max from the data vs joint noise, delta = 45 deg"),
    "fig6_8": ("fig6_8", "NLMS adapting the tool-less model to a 200 mm tool, several delta, and mini-batches"),
    "fig6_9a": (
        "fig6_9",
        "DBM(4) LLMS on the PUMA-560: torque error vs samples, 5 % torque noise, interpolation and extrapolation",
    ),
    "fig6_9b": ("fig6_9", "DBM(4) LLMS on the PUMA-560: torque error vs torque noise (0-5 %) for fixed sample counts"),
    "fig6_10": (
        "fig6_10",
        "NLMS adapting the tool-less DBM(4) to a 2.5 kg tool along the figure-eight trajectory, four learn rates",
    ),
    "fig6_11": (
        "fig6_11",
        "Table 6.1: samples for given precisions with and without the (4, 4) decomposition, 8-dof arm, KBM and PSOM",
    ),
    "fig6_13": (
        "fig6_13",
        "12-dof arm with a triple decomposition (4, 4, 4): KBM and PSOM parts, a single KBM not fittable",
    ),
    "fig6_15": (
        "fig6_15",
        "NLMS adaptation of a (4, 4) decomposition vs a single KBM to a 400 mm last link and a +10 deg joint shift; only n1 / only n2",
    ),
    "dbm_structures": (
        "dbm_structures",
        "Beyond the thesis: full (Table 3.1), serial and Lagrangian DBM structures on the Fig. 6.9a setup, error vs samples at 0 and 5 % noise, parameter counts dof 1-7",
    ),
    "icub_decomposition": (
        "icub_decomposition",
        "iCub torso + arm (10 dof, URDF) learned from end-effector poses by a (3, 3, 4) decomposition",
    ),
    "reaching": (
        "reaching",
        "Beyond the thesis: Panda reaching targets by IK on its learned model, updated after every reach, with an unknown 150 mm tool (+3 deg joint offsets)",
    ),
}
DEFAULT_OUT = os.path.join("train", "results")


def names() -> list[str]:
    """The experiment names, in figure order."""
    return list(EXPERIMENTS)


def _module(name: str):
    if name not in EXPERIMENTS:
        raise ValueError(
            f"unknown experiment {name!r}; expected one of {', '.join(EXPERIMENTS)} (kbm reproduce --list)"
        )
    return importlib.import_module(f".{EXPERIMENTS[name][0]}", __name__)


def command_line(name: str, *, quick: bool, seed: int, out: str) -> str:
    """The ``kbm reproduce`` command that makes this result."""
    cmd = f"kbm reproduce {name}"
    if quick:
        cmd += " --quick"
    if seed != 0:
        cmd += f" --seed {seed}"
    if os.path.normpath(out) != os.path.normpath(DEFAULT_OUT):
        cmd += f" --out {out}"
    return cmd


def run(name: str, *, quick: bool = False, out: str = DEFAULT_OUT, seed: int = 0) -> dict:
    """Run one experiment and write ``<out>/<name>.json`` and ``<out>/<name>.png``.

    Args:
        name: one of :func:`names`.
        quick: a shrunken setting (fewer sample counts, repetitions, test samples, noise levels)
            that runs in seconds; the default is the thesis's setting (minutes).
        out: output directory (created).
        seed: base seed; every condition derives its own generator from it.

    Returns:
        The record written to the JSON file (a dict).
    """
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed must be an int >= 0, got {seed!r}")
    module = _module(name)
    # One intra-op thread: the experiments are loops of small ops (NLMS steps, PLS-1 components,
    # 729 x 729 solves), which run ~10x faster single-threaded on a busy machine than with
    # threads spinning for cores. The previous setting is restored.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        t0 = time.perf_counter()
        part = module.run(name, quick=quick, seed=seed)
        wall = time.perf_counter() - t0
    finally:
        torch.set_num_threads(threads)
    record = {
        "name": name,
        "figure": module.THESIS[name]["figure"],
        "description": EXPERIMENTS[name][1],
        "command": command_line(name, quick=quick, seed=seed, out=out),
        "quick": bool(quick),
        "seed": seed,
        "wall_seconds": wall,
        "environment": _environment(),
        "thesis": module.THESIS[name],
        **part,
    }
    os.makedirs(out, exist_ok=True)
    png = os.path.join(out, f"{name}.png")
    record["png"] = f"{name}.png" if module.plot(record, png) else None
    write_json(record, os.path.join(out, f"{name}.json"))
    return record


def replot(name: str, *, out: str = DEFAULT_OUT) -> str:
    """Redraw ``<out>/<name>.png`` from ``<out>/<name>.json`` without rerunning the experiment.

    Returns:
        the path of the PNG.
    """
    module = _module(name)
    path = os.path.join(out, f"{name}.json")
    if not os.path.exists(path):
        raise FileNotFoundError(f"no {path} to replot: run 'kbm reproduce {name}' first")
    with open(path) as f:
        record = json.load(f)
    png = os.path.join(out, f"{name}.png")
    if not module.plot(record, png):
        raise RuntimeError("replot needs matplotlib: pip install 'kbm_torch[plot]'")
    return png


def compare(record: dict, others: dict | None = None) -> list[dict]:
    """The thesis's claims for this record's figure beside our numbers, decided by code.

    Args:
        record: a JSON record written by :func:`run`.
        others: the other records by name, for claims that compare figures (e.g. Fig. 6.4b vs 6.4a).

    Returns:
        rows ``{"claim", "thesis", "ours", "reproduces" ("yes" / "no" / "n/a"), "note"}``.
    """
    return _module(record["name"]).compare(record, others)


def _environment() -> dict:
    import kbm_torch

    here = os.path.dirname(os.path.abspath(__file__))
    library = os.path.dirname(os.path.abspath(kbm_torch.__file__))

    def git(*args):
        try:
            return subprocess.run(["git", *args], cwd=here, capture_output=True, text=True, timeout=10).stdout.rstrip()
        except (OSError, subprocess.SubprocessError):
            return ""

    commit = git("rev-parse", "--short", "HEAD").strip() or None
    # library and experiment files that differ from that commit (the numbers then come from the
    # working tree); a kbm_torch installed outside this checkout is not asked about
    top = git("rev-parse", "--show-toplevel").strip()
    paths = [p for p in (library, here) if top and os.path.commonpath([top, os.path.realpath(p)]) == top]
    dirty = (
        [line[3:] for line in git("status", "--porcelain", "--", *paths).splitlines() if line[3:].endswith(".py")]
        if commit and paths
        else []
    )
    return {
        "kbm_torch": kbm_torch.__version__,
        "git_commit": commit,
        "uncommitted_changes": dirty,
        "torch": torch.__version__,
        "torch_threads": 1,
        "dtype": "float64",
        "device": "cpu",
    }


__all__ = ["EXPERIMENTS", "DEFAULT_OUT", "names", "run", "replot", "compare", "command_line"]
