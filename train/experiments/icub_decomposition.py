"""The kinematics decomposition (thesis ch. 5) on a real humanoid chain: iCub's torso + left arm.

The 10 revolute joints of :func:`~kbm_torch.robots.icub_arm` (base_link -> l_hand, example-robot-data's
URDF) are learned from END-EFFECTOR POSES ONLY by a :class:`~kbm_torch.decomposition.ComposedKBM`
with independent learning (Alg. 14/15): per part, its joints uniform in the exploration box, the
other joints at the reference posture (the box centre). The box is ``reference +- 30 deg`` cut to the
joint limits, the reference the centre of the limits. Splits:

- ``(3, 3, 4)``: torso | shoulder (pitch, roll, yaw) | elbow + forearm + wrist, the anatomical
  split; the smallest parts (3^3, 3^3, 3^4 control points), so the fewest poses;
- ``(5, 5)``: two halves (torso + shoulder pitch, roll | the rest), 2 * 3^5 control points.

Each part gets ``margin * 3^d`` poses (``3^d`` determine a KBM part exactly; the margin guards the
conditioning), plus the reference pose. A single KBM of all 10 joints has 3^10 = 59049 control
points per output; its normal equations (one Gram matrix shared by the 12 pose outputs) need
59049^2 * 8 B = 27.9 GB in float64, more than this machine's memory, so it is not fitted: the single
model is compared on the 7-dof arm sub-chain (chest -> l_hand, 3^7 = 2187 control points) against
the ``(3, 4)`` decomposition of the same sub-chain. Errors are measured on poses uniform in the box
("inside") and uniform in the joint limits but outside the box ("outside"), noise-free; with joint
noise the exploration poses are measured at ``theta + N(0, sigma)`` while the model sees the
commanded ``theta``.
"""

from __future__ import annotations

import math
import os
import warnings

import torch

from kbm_torch.decomposition import ComposedKBM, exploration_sets
from kbm_torch.models import KBM
from kbm_torch.robots import check_kbm_representable, icub_arm
from kbm_torch.transforms import features_to_pose, pose_error, pose_to_features, project_to_so3

from ._common import Progress, finish_axes, generator, mean_and_spread, pyplot, row, save_figure
from ._plots import COLORS

THESIS = {
    "icub_decomposition": {
        "figure": "ch. 5 / 6.3 on iCub (beyond the thesis)",
        "caption": "Kinematics decomposition of a real humanoid chain (iCub torso + left arm, 10 revolute joints, "
        "URDF from example-robot-data), learned from end-effector poses only; the thesis shows the decomposition "
        "on simulated DH arms (Fig. 6.11-6.13).",
        "quotes": [
            "This reduces the dimension of input spaces of both partial kinematics and reduces of the number of "
            "required training samples to its square root rendering learning more applicable.",
            "In the first step, training data has to be generated such that the medial joints in the first training "
            "set xi_i vary ... (e.g., are generated from random movements) and the lateral joint positions mu_i remain "
            "at a reference configuration mu~. (ch. 5.4.1)",
        ],
        "numbers": {"log_ratio": 2.0, "single_kbm_control_points_10dof": 3**10},
    },
}

DTYPE = torch.float64
BOX_DEG = 30.0
REFERENCE_VISITS = 30  # with joint noise: measurements of the reference pose, averaged
NOISY_RIDGE = 1e-6  # with joint noise: KBM.fit(ridge=) of every model (trig space), for the extrapolation
SETTINGS = {
    "full": {
        "splits": [(3, 3, 4), (5, 5)],
        "margin": 2,
        "noise_deg": [0.0, 0.5],
        "noise_margin": 10,
        "reps": 3,
        "n_test": 2000,
        "single_margin": 2,
    },
    "quick": {
        "splits": [(3, 3, 4)],
        "margin": 2,
        "noise_deg": [0.0, 0.5],
        "noise_margin": 4,
        "reps": 1,
        "n_test": 200,
        "single_margin": 1.2,
    },
}
TESTS = ("inside", "outside")
FLOOR = 1e-13  # plotted in place of smaller errors (log axis)


def exploration_box(robot) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Reference (the centre of the joint limits) and the box ``reference +- 30 deg`` cut to the limits.

    Returns:
        ``(dof,)`` reference, ``(dof,)`` low, ``(dof,)`` high, radians.
    """
    lim = robot.joint_limits
    ref = lim.mean(dim=1)
    half = math.radians(BOX_DEG)
    return ref, torch.maximum(lim[:, 0], ref - half), torch.minimum(lim[:, 1], ref + half)


def evaluation_configurations(robot, n: int, gen: torch.Generator) -> dict:
    """``{"inside": (n, dof), "outside": (n, dof)}``: uniform in the box / in the joint limits outside the box."""
    _, lo, hi = exploration_box(robot)
    lim = robot.joint_limits
    inside = lo + (hi - lo) * torch.rand(n, robot.dof, generator=gen, dtype=DTYPE)
    out = []
    while sum(o.shape[0] for o in out) < n:
        cand = lim[:, 0] + (lim[:, 1] - lim[:, 0]) * torch.rand(4 * n, robot.dof, generator=gen, dtype=DTYPE)
        out.append(cand[((cand < lo) | (cand > hi)).any(dim=1)])
    return {"inside": inside, "outside": torch.cat(out)[:n]}


def pose_errors(pred: torch.Tensor, truth: torch.Tensor) -> dict:
    """Max / mean position (mm) and orientation (deg) errors of ``(n, 4, 4)`` poses."""
    dp, dr = pose_error(pred, truth)
    dp, dr = dp * 1000, torch.rad2deg(dr)
    return {
        "pos_max_mm": float(dp.max()),
        "pos_mean_mm": float(dp.mean()),
        "rot_max_deg": float(dr.max()),
        "rot_mean_deg": float(dr.mean()),
    }


def _noisy(robot, theta: torch.Tensor, sigma_deg: float, gen: torch.Generator) -> torch.Tensor:
    """Poses measured at the actual angles ``theta + N(0, sigma)`` (the model sees ``theta``)."""
    if sigma_deg == 0:
        return robot.pose(theta)
    return robot.pose(theta + math.radians(sigma_deg) * torch.randn(theta.shape, generator=gen, dtype=DTYPE))


def fit_decomposition(robot, splits, margin: float, sigma_deg: float, gen: torch.Generator) -> tuple[ComposedKBM, int]:
    """Independent learning of a ComposedKBM from ``margin * 3^d`` poses per part (+ the reference pose).

    Returns:
        the fitted model and the number of poses it used.
    """
    check_kbm_representable(robot)  # KBM parts: revolute, uncoupled joints only
    ref, lo, hi = exploration_box(robot)
    counts = [max(int(math.ceil(margin * 3**d)), 3**d) for d in splits]
    sets = exploration_sets(robot, splits, counts, reference=ref, low=lo, high=hi, generator=gen, dtype=DTYPE)
    poses = _noisy(robot, sets.theta, sigma_deg, gen)
    used = sets.n_samples
    if sigma_deg > 0:
        # the reference pose enters every part's targets (k(theta~)^-1 k(..)): one noisy measurement is a
        # bias no number of part samples removes, so it is measured REFERENCE_VISITS times and averaged
        visits = _noisy(robot, sets.reference.expand(REFERENCE_VISITS, robot.dof), sigma_deg, gen).mean(dim=0)
        visits[:3, :3] = project_to_so3(visits[:3, :3])
        poses[0] = visits
        used += REFERENCE_VISITS - 1
    model = ComposedKBM(robot.dof, splits, dtype=DTYPE).fit_independent(sets, poses, ridge=_ridge(sigma_deg))
    return model, used


def _ridge(sigma_deg: float) -> float:
    return NOISY_RIDGE if sigma_deg > 0 else 0.0


def fit_single(robot, n: int, sigma_deg: float, gen: torch.Generator) -> KBM:
    """One KBM of all joints of ``robot`` (12 pose features) from ``n`` poses uniform in the box."""
    check_kbm_representable(robot)  # revolute, uncoupled joints only
    _, lo, hi = exploration_box(robot)
    theta = lo + (hi - lo) * torch.rand(n, robot.dof, generator=gen, dtype=DTYPE)
    poses = _noisy(robot, theta, sigma_deg, gen)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # fewer samples than 3^dof: minimum-norm solution (reported by its error)
        return KBM(robot.dof, 12, dtype=DTYPE).fit(theta, pose_to_features(poses), ridge=_ridge(sigma_deg))


def _noise_effect(robot, sigma_deg: float, n: int, gen: torch.Generator) -> dict:
    """Error of the true kinematics itself when the joints are off by N(0, sigma): the measured pose
    vs the pose at the commanded angles, inside and outside the box (the floor a model from noisy
    poses can approach only by averaging)."""
    tests = evaluation_configurations(robot, n, gen)
    return {
        "chain": "10dof",
        "splits": None,
        "poses": 0,
        "control_points_per_output": 0,
        **{
            t: {
                k: mean_and_spread([v])
                for k, v in pose_errors(_noisy(robot, th, sigma_deg, gen), robot.pose(th)).items()
            }
            for t, th in tests.items()
        },
    }


def _evaluate(pose_fn, robot, tests: dict) -> dict:
    with torch.no_grad():
        return {t: pose_errors(pose_fn(th), robot.pose(th)) for t, th in tests.items()}


def gram_bytes(dof: int) -> int:
    """Bytes of the float64 Gram matrix of a single KBM with ``dof`` joints (``(3^dof)^2 * 8``)."""
    return (3**dof) ** 2 * 8


def _memory_bytes() -> int | None:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def _summarise(runs: list[dict]) -> dict:
    """Per test set and statistic, mean and spread over repetitions."""
    return {t: {k: mean_and_spread([r[t][k] for r in runs]) for k in runs[0][t]} for t in TESTS}


def run(name: str, *, quick: bool, seed: int) -> dict:
    """Run ``icub_decomposition``; returns ``{"setup": ..., "results": ...}``."""
    cfg = SETTINGS["quick" if quick else "full"]
    robot = icub_arm("left", dtype=DTYPE)
    arm7 = icub_arm("left", torso=False, dtype=DTYPE)
    ref, lo, hi = exploration_box(robot)
    conditions = [(f"decomposition {s}", "10dof", s) for s in cfg["splits"]]
    conditions += [("decomposition (3, 4)", "7dof", (3, 4)), ("single KBM", "7dof", None)]
    progress = Progress(name, len(cfg["noise_deg"]) * cfg["reps"] * len(conditions))
    results = {}
    for sigma in cfg["noise_deg"]:
        margin = cfg["margin"] if sigma == 0 else cfg["noise_margin"]
        per = {}
        if sigma > 0:
            per["noise effect [10dof]"] = _noise_effect(robot, sigma, cfg["n_test"], generator(seed, "noise", sigma))
        for label, chain, splits in conditions:
            rob = robot if chain == "10dof" else arm7
            runs, used = [], None
            for r in range(cfg["reps"]):
                tests = evaluation_configurations(rob, cfg["n_test"], generator(seed, "test", chain, r))
                gen = generator(seed, "fit", label, sigma, r)
                if splits is None:
                    used = int(math.ceil(cfg["single_margin"] * 3**rob.dof)) if sigma == 0 else margin * 3**rob.dof
                    model = fit_single(rob, used, sigma, gen)
                    err = _evaluate(lambda th, m=model: features_to_pose(m.predict(th)), rob, tests)
                else:
                    model, used = fit_decomposition(rob, splits, margin, sigma, gen)
                    err = _evaluate(model.pose, rob, tests)
                runs.append(err)
                progress.step(
                    f"sigma={sigma:g} deg, {label} ({chain}), rep {r + 1}: {used} poses, inside max "
                    f"{err['inside']['pos_max_mm']:.3g} mm, outside max {err['outside']['pos_max_mm']:.3g} mm"
                )
            per[f"{label} [{chain}]"] = {
                "chain": chain,
                "splits": list(splits) if splits else None,
                "poses": used,
                "control_points_per_output": sum(3**d for d in splits) if splits else 3**rob.dof,
                **_summarise(runs),
            }
        results[str(sigma)] = per
    mem = _memory_bytes()
    setup = {
        "robot": "icub_arm('left'): base_link -> l_hand, 10 revolute joints " + ", ".join(robot.joint_names),
        "sub_chain_7dof": "icub_arm('left', torso=False): chest -> l_hand, " + ", ".join(arm7.joint_names),
        "joint_limits_deg": torch.rad2deg(robot.joint_limits).tolist(),
        "reference_deg": torch.rad2deg(ref).tolist(),
        "box_deg": [torch.rad2deg(lo).tolist(), torch.rad2deg(hi).tolist()],
        "box_rule": f"reference (centre of the limits) +- {BOX_DEG:g} deg, cut to the joint limits",
        "learning": "ComposedKBM.fit_independent (Alg. 14/15) from end-effector poses only, KBM parts (LLMS)",
        "poses_per_part": f"margin * 3^d (+ the reference pose); margin {cfg['margin']} noise-free, "
        f"{cfg['noise_margin']} with joint noise, where the reference pose is measured {REFERENCE_VISITS} times and "
        "averaged (counted in the poses)",
        "single_kbm": f"KBM(7, 12) on the 7-dof sub-chain from {cfg['single_margin']} * 3^7 poses (noise-free), "
        f"{cfg['noise_margin']} * 3^7 with noise, uniform in the box",
        "ridge_with_noise": f"KBM.fit(ridge={NOISY_RIDGE:g}) for every model with joint noise (0 noise-free)",
        "noise_deg": cfg["noise_deg"],
        "noise_model": "poses measured at theta + N(0, sigma) per joint, the model sees theta; tests noise-free",
        "tests": f"{cfg['n_test']} configurations uniform in the box (inside) and uniform in the joint limits with "
        "at least one joint outside the box (outside), per repetition",
        "repetitions": cfg["reps"],
    }
    infeasible = {
        "control_points_per_output": 3**10,
        "gram_bytes": gram_bytes(10),
        "machine_memory_bytes": mem,
        "fits_in_memory": None if mem is None else gram_bytes(10) < mem,
    }
    return {"setup": setup, "results": {"by_noise": results, "single_kbm_10dof": infeasible}}


def plot(record: dict, path: str) -> bool:
    """Write the figure; returns False when matplotlib is missing."""
    plt = pyplot()
    if plt is None:
        return False
    res = record["results"]["by_noise"]
    sigmas = list(res)
    labels = list(res[sigmas[0]])
    fig, axes = plt.subplots(1, 3, figsize=(15, 5.2))
    width = 0.8 / len(labels)
    for ax, key, unit in zip(axes[:2], ("pos", "rot"), ("mm", "deg")):
        for j, label in enumerate(labels):
            xs, ys = [], []
            for i, s in enumerate(sigmas):
                for k, t in enumerate(TESTS):
                    xs.append(2 * i + k + (j - len(labels) / 2 + 0.5) * width)
                    stat = res[s][label][t][f"{key}_max_{unit}"]
                    ys.append(max(stat["mean"], FLOOR))
            ax.bar(
                xs,
                ys,
                width=width,
                color=COLORS[j % len(COLORS)],
                label=f"{label}: {res[sigmas[0]][label]['poses']} poses (noise-free)",
            )
            for i, s in enumerate(sigmas):
                for k, t in enumerate(TESTS):
                    mean = res[s][label][t][f"{key}_mean_{unit}"]["mean"]
                    ax.plot(2 * i + k + (j - len(labels) / 2 + 0.5) * width, max(mean, FLOOR), "k_", ms=8)
        for i, s in enumerate(sigmas):
            floor = res[s].get("noise effect [10dof]")
            for k, t in enumerate(TESTS):
                if floor is not None:  # what the joint noise itself does to the hand (mean)
                    ax.hlines(
                        floor[t][f"{key}_mean_{unit}"]["mean"],
                        2 * i + k - 0.45,
                        2 * i + k + 0.45,
                        colors="k",
                        linestyles="--",
                        lw=1,
                        label="noise effect (mean)" if (i, k) == (1, 0) else None,
                    )
        ax.set_xticks(range(2 * len(sigmas)))
        ax.set_xticklabels([f"{t}\nsigma={s} deg" for s in sigmas for t in TESTS], fontsize=8)
        finish_axes(
            ax,
            xlabel="",
            ylabel=f"{'position' if key == 'pos' else 'orientation'} error [{unit}]",
            title=f"max (bars) and mean (ticks) {'position' if key == 'pos' else 'orientation'} error",
            legend=False,
        )
    ax = axes[2]
    s0 = res[sigmas[0]]
    counts = [s0[label]["poses"] for label in labels]
    ax.bar(range(len(labels)), counts, color=[COLORS[j % len(COLORS)] for j in range(len(labels))])
    ax.axhline(3**10, color="k", ls="--", lw=0.8, label="3^10 = 59049 (single KBM, 10 dof: not fitted)")
    ax.axhline(3**7, color="0.5", ls=":", lw=0.8, label="3^7 = 2187 (single KBM, 7 dof)")
    ax.set_xticks(range(len(labels)))
    ax.set_xticklabels(
        [label.replace(" [", "\n[").replace("decomposition ", "decomposition\n") for label in labels], fontsize=7
    )
    ax.set_ylim(50, 3e5)
    finish_axes(ax, xlabel="", ylabel="poses used (noise-free)", title="samples", legend=False)
    ax.legend(fontsize=7, loc="upper right")
    handles, lab = axes[0].get_legend_handles_labels()
    fig.legend(handles, lab, loc="lower center", ncol=2, fontsize=8)
    fig.suptitle(
        "iCub torso + left arm (10 dof) from end-effector poses only: decomposition vs single KBM", fontsize=11
    )
    save_figure(fig, path, rect=(0, 0.12, 1, 1))
    return True


def compare(record: dict, others: dict | None = None) -> list[dict]:
    """Rows for RESULTS.md (``others`` unused)."""
    res = record["results"]["by_noise"]
    clean = res["0.0"]
    deco = {k: v for k, v in clean.items() if k.startswith("decomposition") and v["chain"] == "10dof"}
    best = min(deco, key=lambda k: deco[k]["poses"])
    d = deco[best]
    inside = d["inside"]["pos_max_mm"]["mean"]
    rows = [
        row(
            "10-dof chain learned from end-effector poses by independent learning",
            "exact from a few poses",
            f"{best}: {d['poses']} poses, max error inside the box {inside:.2g} mm / "
            f"{d['inside']['rot_max_deg']['mean']:.2g} deg, outside {d['outside']['pos_max_mm']['mean']:.2g} mm",
            inside < 1e-3 and d["outside"]["pos_max_mm"]["mean"] < 1e-3,
            "noise-free; decided as: max position error below 1 um inside and outside the box (the KBM parts are "
            "exact, so the decomposition extrapolates)",
        )
    ]
    single = record["results"]["single_kbm_10dof"]
    rows.append(
        row(
            "single KBM of the 10-dof chain",
            f"{3**10} control points per output",
            f"Gram matrix {single['gram_bytes'] / 1e9:.1f} GB vs {((single['machine_memory_bytes'] or 0) / 2**30):.0f} "
            "GiB memory: not fitted",
            None,
            "computed, not run; the single model is compared on the 7-dof arm",
        )
    )
    s7, d7 = clean["single KBM [7dof]"], clean["decomposition (3, 4) [7dof]"]
    ratio = math.log(s7["poses"]) / math.log(d7["poses"])
    rows.append(
        row(
            "samples with vs without decomposition (7-dof arm sub-chain)",
            "ln ratio ~ 2",
            f"single KBM {s7['poses']} poses (max inside {s7['inside']['pos_max_mm']['mean']:.2g} mm), "
            f"(3, 4) decomposition {d7['poses']} poses (max inside {d7['inside']['pos_max_mm']['mean']:.2g} mm): "
            f"ln ratio {ratio:.2f}; minimum poses 3^7 = 2187 vs 1 + 3^3 + 3^4 = 109: ln ratio "
            f"{math.log(3**7) / math.log(109):.2f}",
            1.3 < ratio < 2.7,
            f"margins over the minimum: single {s7['poses'] / 3**7:.2f}x, decomposition {d7['poses'] / 109:.2f}x; "
            "decided as: ln ratio in (1.3, 2.7)",
        )
    )
    noisy = [s for s in res if s != "0.0"]
    for s in noisy:
        dn, floor = res[s][best], res[s]["noise effect [10dof]"]
        f_in = floor["inside"]["pos_mean_mm"]["mean"]
        rows.append(
            row(
                f"{best} with {s} deg joint noise",
                "degrades gracefully",
                f"{dn['poses']} poses: mean {dn['inside']['pos_mean_mm']['mean']:.2g} mm / "
                f"{dn['inside']['rot_mean_deg']['mean']:.2g} deg inside, {dn['outside']['pos_mean_mm']['mean']:.2g} mm / "
                f"{dn['outside']['rot_mean_deg']['mean']:.2g} deg outside; the noise itself moves the hand by "
                f"{f_in:.2g} mm / {floor['inside']['rot_mean_deg']['mean']:.2g} deg (mean)",
                dn["inside"]["pos_mean_mm"]["mean"] < 2 * f_in,
                "decided as: mean position error inside the box below twice the noise's own effect",
            )
        )
    return rows
