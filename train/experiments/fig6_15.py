"""Thesis Fig. 6.15-6.17: online adaptation (NLMS, delta rule) of a decomposition vs a single model
to a tool and to a joint-angle shift (thesis ch. 6.3.2), with KBM models as in Fig. 6.17.

The arm is ``thesis_arm(8)`` (eq. 6.1 with eight joints), noise-free, angles uniform in
``Theta_intra(45 deg)``. Both models start exact for the nominal arm: the decomposition
``ComposedKBM(8, (4, 4))`` from the 3-node exploration lattice (``fit_independent(grid=3)``, 163
poses), the single model ``KBM(8, 3).init_from(arm.position)``. Then they see samples of a deformed
arm, one update per sample with learn rate 1 and no mini-batches (the thesis's Fig. 6.17 setting):

- **tool**: the last link doubled to 400 mm (``thesis_arm(8, tool=0.2)``, eq. 6.6);
- **shift**: a constant offset of +10 deg on every joint, ``f(theta + 10 deg)``.

The decomposition adapts both parts (``partial_fit(parts=None)``, error split ``ratio="auto"``), only
n2 (the distal part, ``parts=[-1]``) or only n1 (``parts=[0]``) from poses; the single KBM from
positions (``KBM.partial_fit``). Errors: mean (and std) Euclidean position error on a noise-free test
set of the deformed arm in ``Theta_intra(45 deg)`` after given numbers of samples seen.
"""

from __future__ import annotations

import math

from kbm_torch.data import sample_intra
from kbm_torch.decomposition import ComposedKBM
from kbm_torch.metrics import position_error_mm
from kbm_torch.models import KBM
from kbm_torch.robots import thesis_arm

from ._common import DTYPE, Progress, finish_axes, generator, mean_and_spread, pyplot, row, save_figure, summary

THESIS = {
    "fig6_15": {
        "figure": "Fig. 6.15-6.17",
        "caption": "Experiments with simulated tool use (6.15), simulated shift in the joint angles absorbed with both "
        "networks learning simultaneously (6.16), and incremental learning applied to a decomposition with two KBM "
        "models on a simulated robot with eight degrees of freedom (6.17).",
        "quotes": [
            "To simulate that the robot holds a tool, the length of the last arm element is elongated to its double of "
            "400 mm.",
            "a constant offset of alpha = (10 deg, ..., 10 deg)^T has been chosen.",
            "The prediction error of the decomposition drops much quicker",
            "when adapting the network that depends on the proximal joints, it is expected that the deformation cannot "
            "be compensated at all. On the other hand, the adaptation should be much faster when adapting the "
            "remaining network only. These hypothesis could be confirmed in an experiment.",
            "the decomposition absorbs the error much more quickly than a single network.",
            "The learn rate used for the individual KBM models is set to one and no mini-batch learning is applied",
        ],
        "numbers": {"dof": 8, "splits": [4, 4], "delta_deg": 45.0, "tool_m": 0.2, "shift_deg": 10.0, "lr": 1.0},
    },
}
SETTINGS = {
    "full": {"checkpoints": [0, 10, 20, 50, 100, 200, 500, 1000, 2000], "reps": 3, "n_test": 1000},
    "quick": {"checkpoints": [0, 10, 50, 150], "reps": 1, "n_test": 300},
}
SCENARIOS = ("tool", "shift")
VARIANTS = {"decomposition, both": None, "decomposition, only n2": [-1], "decomposition, only n1": [0]}
SINGLE = "single KBM"


def _deformed(scenario: str, num: dict):
    """fk ``(n, 8) -> (n, 4, 4)`` of the deformed arm."""
    if scenario == "tool":
        return thesis_arm(8, tool=num["tool_m"], dtype=DTYPE).fk
    nominal, shift = thesis_arm(8, dtype=DTYPE), math.radians(num["shift_deg"])
    return lambda theta: nominal.pose(theta + shift)


def _curve(model, update, theta, target, tests, checkpoints) -> list[dict]:
    test_theta, test_x = tests
    out, seen = [], 0
    for c in checkpoints:
        if c > seen:
            update(model, theta[seen:c], target[seen:c])
            seen = c
        pred = model.position(test_theta) if isinstance(model, ComposedKBM) else model.predict(test_theta)
        out.append(summary(position_error_mm(pred, test_x)))
    return out


def run(name: str, *, quick: bool, seed: int) -> dict:
    """Run ``fig6_15``; returns ``{"setup": ..., "results": ...}``."""
    cfg = SETTINGS["quick" if quick else "full"]
    num = THESIS[name]["numbers"]
    nominal, delta = thesis_arm(8, dtype=DTYPE), math.radians(num["delta_deg"])
    dec0 = ComposedKBM(8, num["splits"], dtype=DTYPE).fit_independent(nominal, grid=3, delta=delta)
    single0 = KBM(8, 3, dtype=DTYPE).init_from(nominal.position)
    n_max, lr = cfg["checkpoints"][-1], num["lr"]
    progress = Progress(name, len(SCENARIOS) * cfg["reps"])
    results = {}
    for scenario in SCENARIOS:
        fk = _deformed(scenario, num)
        runs = {v: [] for v in (*VARIANTS, SINGLE)}
        for r in range(cfg["reps"]):
            theta = sample_intra(n_max, 8, delta, generator=generator(seed, scenario, r), dtype=DTYPE)
            poses = fk(theta)
            test_theta = sample_intra(
                cfg["n_test"], 8, delta, generator=generator(seed, scenario, "test", r), dtype=DTYPE
            )
            tests = (test_theta, fk(test_theta)[..., :3, 3])
            for v, parts in VARIANTS.items():
                model = ComposedKBM(8, num["splits"], dtype=DTYPE)
                model.load_state_dict(dec0.state_dict())
                runs[v].append(
                    _curve(
                        model,
                        lambda m, t, p, parts=parts: m.partial_fit(t, p, lr=lr, parts=parts),
                        theta,
                        poses,
                        tests,
                        cfg["checkpoints"],
                    )
                )
            model = KBM(8, 3, dtype=DTYPE)
            model.load_state_dict(single0.state_dict())
            runs[SINGLE].append(
                _curve(
                    model,
                    lambda m, t, p: m.partial_fit(t, p[..., :3, 3], lr=lr),
                    theta,
                    poses,
                    tests,
                    cfg["checkpoints"],
                )
            )
            progress.step(
                f"{scenario}, rep {r + 1}/{cfg['reps']}: mean error after {n_max} samples "
                + ", ".join(f"{v} {c[-1][-1]['mean']:.3g} mm" for v, c in runs.items())
            )
        results[scenario] = {
            v: [
                {
                    "mean": mean_and_spread([c[k]["mean"] for c in curves]),
                    "std": mean_and_spread([c[k]["std"] for c in curves]),
                }
                for k in range(len(cfg["checkpoints"]))
            ]
            for v, curves in runs.items()
        }
    setup = {
        "robot": "thesis_arm(8): a_i = 200 mm, alpha_i = 90 deg (eq. 6.1, 8 joints), noise-free; Theta_intra(45 deg)",
        "deformations": {
            "tool": "thesis_arm(8, tool=0.2): a_8 = 400 mm (eq. 6.6)",
            "shift": "f(theta + 10 deg) on every joint",
        },
        "initial_models": "ComposedKBM(8, (4, 4)).fit_independent(arm, grid=3, delta=45 deg) (163 poses, exact) and "
        "KBM(8, 3).init_from(arm.position) (exact), both of the nominal arm",
        "learners": f"ComposedKBM.partial_fit(theta, poses, lr={lr:g}, ratio='auto', parts=None | [-1] | [0]) and "
        f"KBM.partial_fit(theta, positions, lr={lr:g}), one update per sample, no mini-batches",
        "checkpoints_samples_seen": cfg["checkpoints"],
        "repetitions": cfg["reps"],
        "n_test": cfg["n_test"],
        "error_bars": "std of the position error over the test set (the thesis's error bars), averaged over repetitions",
    }
    return {"setup": setup, "results": {"checkpoints": cfg["checkpoints"], "scenarios": results}}


def plot(record: dict, path: str) -> bool:
    """Write the figure; returns False without matplotlib."""
    plt = pyplot()
    if plt is None:
        return False
    res = record["results"]
    x = [max(c, 1) for c in res["checkpoints"]]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.6), sharey=True)
    for ax, scenario in zip(axes, SCENARIOS):
        for j, (v, pts) in enumerate(res["scenarios"][scenario].items()):
            ys = [max(p["mean"]["mean"], 1e-6) for p in pts]
            err = [min(p["std"]["mean"], 0.9 * y) for p, y in zip(pts, ys)]
            ax.errorbar(x, ys, yerr=err, color=f"C{j}", marker="o", ms=3, capsize=2, lw=1.3, label=v)
        title = "tool: last link 400 mm" if scenario == "tool" else "shift: +10 deg on every joint"
        finish_axes(
            ax,
            xlabel="samples seen (0 drawn at 1)",
            ylabel="mean position error [mm]",
            logx=True,
            title=f"8-dof arm, {title}",
        )
    fig.suptitle(
        "Fig. 6.15-6.17 (ours): NLMS (learn rate 1) of a (4, 4) KBM decomposition vs a single KBM(8, 3)", fontsize=11
    )
    save_figure(fig, path)
    return True


def compare(record: dict, others: dict | None = None) -> list[dict]:
    """Rows for RESULTS.md (``others`` unused)."""
    res = record["results"]
    cps = res["checkpoints"]
    k = next(i for i, c in enumerate(cps) if c >= 50) if cps[-1] >= 50 else len(cps) - 1
    at = lambda s, v, i=k: res["scenarios"][s][v][i]["mean"]["mean"]  # noqa: E731
    start = lambda s: res["scenarios"][s][SINGLE][0]["mean"]["mean"]  # noqa: E731
    tool, shift = "tool", "shift"
    b, n2, n1 = "decomposition, both", "decomposition, only n2", "decomposition, only n1"
    rows = [
        _quicker(
            res, tool, "tool: the decomposition's error drops much quicker than a single network's", "much quicker"
        ),
        row(
            "tool: adapting only n2 is faster than both",
            "much faster",
            f"after {cps[k]} samples: only n2 {at(tool, n2):.3g} mm, both {at(tool, b):.3g} mm",
            at(tool, n2) < at(tool, b),
            "decided as: lower mean error at that checkpoint",
        ),
        row(
            "tool: adapting only n1 cannot compensate the tool",
            "not at all",
            f"after {cps[-1]} samples: only n1 {at(tool, n1, -1):.3g} mm vs start {start(tool):.0f} mm; only n2 "
            f"{at(tool, n2, -1):.3g} mm",
            at(tool, n1, -1) > 10 * at(tool, n2, -1) and at(tool, n1, -1) > 0.1 * start(tool),
            "decided as: stays above 10 % of the start and 10x above only-n2",
        ),
        _quicker(
            res,
            shift,
            "shift: the decomposition absorbs the error much more quickly than a single network",
            "much more quickly",
        ),
    ]
    return rows


def _quicker(res: dict, scenario: str, claim: str, thesis: str) -> dict:
    """Samples seen until the mean error first falls below 10 % of its start, both parts vs a single KBM."""
    cps, curves = res["checkpoints"], res["scenarios"][scenario]
    start = curves[SINGLE][0]["mean"]["mean"]
    reach = {
        v: next((c for c, p in zip(cps, curves[v]) if p["mean"]["mean"] < 0.1 * start), None)
        for v in ("decomposition, both", SINGLE)
    }
    dec, single = reach["decomposition, both"], reach[SINGLE]
    k = next((i for i, c in enumerate(cps) if c >= 50), len(cps) - 1)
    early = (
        f"; after {cps[k]} samples {curves['decomposition, both'][k]['mean']['mean']:.3g} vs "
        f"{curves[SINGLE][k]['mean']['mean']:.3g} mm, after {cps[-1]} {curves['decomposition, both'][-1]['mean']['mean']:.3g} "
        f"vs {curves[SINGLE][-1]['mean']['mean']:.3g} mm"
    )
    ok = None if dec is None else (single is None or 2 * dec <= single)
    fmt = lambda n: str(n) if n is not None else f"> {cps[-1]}"  # noqa: E731
    return row(
        claim,
        thesis,
        f"samples to 10 % of the start ({start:.0f} mm): decomposition (both) {fmt(dec)}, "
        f"single KBM {fmt(single)}" + early,
        ok,
        "decided as: the decomposition reaches 10 % of the start error with at most half the samples "
        "(n/a if it does not within the run)",
    )
