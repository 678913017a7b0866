"""Shared pieces of the thesis reproductions (ch. 6.1): the setup, error metrics, seeding,
progress lines, JSON and lazily imported matplotlib.

Setup (thesis ch. 6.1.1): the 6R arm of eq. 6.1 (``a_i = 200 mm``, ``d_i = 0``, ``alpha_i = 90 deg``),
training angles uniform in ``Theta_intra(delta)`` (eq. 6.2), Gaussian noise on the training angles
only (eq. 6.4: the learner sees ``theta``, the positions are ``f(theta + e)``), noise-free test sets
from ``Theta_intra(delta)`` (interpolation) and ``Theta_extra(delta)`` (eq. 6.5, extrapolation).
Everything is float64 on the CPU.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
import warnings
import zlib
from dataclasses import dataclass
from functools import lru_cache

import torch

from kbm_torch.data import joint_noise, sample_extra, sample_intra
from kbm_torch.metrics import position_error_mm
from kbm_torch.robots import thesis_arm
from kbm_torch.solvers import RankDeficientWarning, UnderdeterminedWarning

DOF = 6
DTYPE = torch.float64
LINK_M = 0.2
TEST_SETS = ("interpolation", "extrapolation")


# ---------------------------------------------------------------- setup
@lru_cache(maxsize=4)
def arm(tool: float = 0.0):
    """The thesis's simulated arm (eq. 6.1; ``tool`` lengthens the last link, eq. 6.6), float64."""
    return thesis_arm(DOF, link=LINK_M, tool=tool, dtype=DTYPE)


def generator(seed: int, *keys) -> torch.Generator:
    """A ``torch.Generator`` seeded from ``seed`` and any keys (stable across runs and processes).

    Each condition of an experiment (a sample count, a repetition, a test set) gets its own stream,
    so adding or dropping conditions does not change the others' data.
    """
    text = "|".join(str(k) for k in (seed, *keys))
    return torch.Generator().manual_seed(zlib.crc32(text.encode()))


@dataclass
class TrainingSet:
    """Noisy training data of eq. 6.4.

    Attributes:
        theta: ``(m, 6)`` what the encoders report (the learner's input).
        x: ``(m, 3)`` ``f(theta + e)``, metres (the learner's target).
        noise: ``(m, 3)`` ``f(theta + e) - f(theta)``, the noise-induced position error, metres.
    """

    theta: torch.Tensor
    x: torch.Tensor
    noise: torch.Tensor


def training_set(m: int, delta_deg: float, sigma_deg: float, gen: torch.Generator, *, tool: float = 0.0) -> TrainingSet:
    """``m`` samples uniform in ``Theta_intra(delta)`` with joint noise ``sigma`` (eq. 6.2, 6.4)."""
    robot = arm(tool)
    theta = sample_intra(m, DOF, math.radians(delta_deg), generator=gen, dtype=DTYPE)  # (m, 6)
    noisy = joint_noise(theta, math.radians(sigma_deg), generator=gen)
    x = robot.position(noisy)  # (m, 3)
    return TrainingSet(theta, x, x - robot.position(theta))


def test_sets(n: int, delta_deg: float, gen: torch.Generator, *, tool: float = 0.0) -> dict:
    """Noise-free test sets: ``{"interpolation": (theta, x), "extrapolation": (theta, x)}``, ``n`` each."""
    robot = arm(tool)
    delta = math.radians(delta_deg)
    out = {}
    for name, sampler in zip(TEST_SETS, (sample_intra, sample_extra)):
        theta = sampler(n, DOF, delta, generator=gen, dtype=DTYPE)
        out[name] = (theta, robot.position(theta))
    return out


# ---------------------------------------------------------------- metrics (per-sample errors: kbm_torch.metrics)
def summary(err_mm: torch.Tensor) -> dict:
    """Mean, median, std, quartiles, RMS and max of ``(n,)`` errors (mm)."""
    e = err_mm.double().flatten()
    q = torch.quantile(e, torch.tensor([0.25, 0.5, 0.75], dtype=e.dtype))
    return {
        "mean": float(e.mean()),
        "median": float(q[1]),
        "std": float(e.std()) if e.numel() > 1 else 0.0,
        "q25": float(q[0]),
        "q75": float(q[2]),
        "rms": float(e.pow(2).mean().sqrt()),
        "max": float(e.max()),
        "n": int(e.numel()),
    }


def noise_summary(noise: torch.Tensor) -> dict:
    """The noise-induced error ``||f(theta + e) - f(theta)||`` of ``(n, 3)`` offsets (metres), in mm:
    Euclidean mean / RMS / median, and per coordinate the mean absolute and RMS value (pooled over
    x, y, z; the thesis's "error for the individual coordinates")."""
    euclid = noise.norm(dim=-1) * 1000.0
    return {
        "mean": float(euclid.mean()),
        "rms": float(euclid.pow(2).mean().sqrt()),
        "median": float(euclid.median()),
        "per_coordinate_mean_abs": float(noise.abs().mean() * 1000.0),
        "per_coordinate_rms": float(noise.pow(2).mean().sqrt() * 1000.0),
        "n": int(noise.shape[0]),
    }


def evaluate(model, tests: dict) -> dict:
    """Per-sample errors of ``model.predict`` on each test set: ``{name: (n,) tensor in mm}``."""
    return {name: position_error_mm(model.predict(theta), truth) for name, (theta, truth) in tests.items()}


def mean_and_spread(values) -> dict:
    """Mean, std, min and max over repetitions of a list of floats."""
    t = torch.tensor([float(v) for v in values], dtype=torch.float64)
    return {
        "mean": float(t.mean()),
        "std": float(t.std()) if t.numel() > 1 else 0.0,
        "min": float(t.min()),
        "max": float(t.max()),
        "values": [float(v) for v in t],
    }


# ---------------------------------------------------------------- fitting
def quiet_fit(model, theta: torch.Tensor, x: torch.Tensor, **kwargs) -> dict:
    """``model.fit(theta, x, **kwargs)`` with the minimum-norm warnings of ``m <= 3**dof`` caught.

    The experiments fit below and at the interpolation threshold on purpose (Fig. 6.3a); the
    warnings are recorded, not raised. Returns ``{"warnings": [...], "solve": method, "seconds": t}``.
    """
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", UnderdeterminedWarning)
        warnings.simplefilter("always", RankDeficientWarning)
        model.fit(theta, x, **kwargs)
    info = getattr(model, "fit_info_", None)
    kinds = sorted(
        {w.category.__name__ for w in caught if issubclass(w.category, (UnderdeterminedWarning, RankDeficientWarning))}
    )
    for w in caught:  # anything else is not ours to swallow
        if not issubclass(w.category, (UnderdeterminedWarning, RankDeficientWarning)):
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    return {"warnings": kinds, "solve": getattr(info, "method", None), "seconds": time.perf_counter() - t0}


# ---------------------------------------------------------------- progress
class Progress:
    """One line per step on stderr: ``[name] step i/n: message (elapsed s)``."""

    def __init__(self, name: str, total: int, *, stream=None):
        self.name, self.total, self.done = name, max(int(total), 1), 0
        self.stream = stream if stream is not None else sys.stderr
        self.start = time.perf_counter()

    def step(self, message: str) -> None:
        self.done += 1
        elapsed = time.perf_counter() - self.start
        print(f"[{self.name}] {self.done}/{self.total} {message} ({elapsed:.1f} s)", file=self.stream, flush=True)

    def note(self, message: str) -> None:
        print(f"[{self.name}] {message}", file=self.stream, flush=True)


# ---------------------------------------------------------------- output
def write_json(obj: dict, path: str) -> None:
    """Write ``obj`` as indented JSON (non-finite floats as null, so strict parsers read it)."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as f:
        json.dump(_finite(obj), f, indent=1, allow_nan=False)
        f.write("\n")


def _finite(obj):
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def pyplot():
    """matplotlib.pyplot with the non-interactive Agg backend, or None when matplotlib is missing."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    return plt


def save_figure(fig, path: str, *, rect=(0, 0, 1, 1)) -> None:
    """Save a figure compactly (PNG, 90 dpi, optimised) and close it; ``rect`` is the area the axes fill
    (leave room for a figure legend)."""
    fig.tight_layout(rect=rect)
    fig.savefig(path, dpi=90, pil_kwargs={"optimize": True})
    import matplotlib.pyplot as plt

    plt.close(fig)


SAMPLE_TICKS = (100, 200, 500, 729, 1000, 2000, 5000, 10000)


def finish_axes(
    ax,
    *,
    xlabel: str,
    ylabel: str,
    title: str,
    logx: bool = False,
    logy: bool = True,
    sample_ticks: bool = False,
    legend: bool = True,
) -> None:
    """Axis labels, log scales, grid and a compact legend; ``sample_ticks`` labels a log axis of
    sample counts at round numbers and 729 = 3^6."""
    if logx:
        ax.set_xscale("log")
    if sample_ticks:
        from matplotlib.ticker import NullFormatter

        lo, hi = ax.get_xlim()
        ticks = [t for t in SAMPLE_TICKS if lo <= t <= hi]
        ax.set_xticks(ticks)
        ax.set_xticklabels([str(t) for t in ticks])
        ax.xaxis.set_minor_formatter(NullFormatter())
    if logy:
        ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3, which="both")
    if legend:
        ax.legend(fontsize=7, ncol=2)


# ---------------------------------------------------------------- comparison with the thesis
def row(claim: str, thesis: str, ours: str, ok: bool | None, note: str = "") -> dict:
    """One line of the RESULTS.md table: a thesis claim, its value in the thesis and ours, and
    whether ours reproduces it (``ok``: True / False / None for "not decidable here")."""
    verdict = "n/a" if ok is None else ("yes" if ok else "no")
    return {"claim": claim, "thesis": thesis, "ours": ours, "reproduces": verdict, "note": note}
