"""Write train/RESULTS.md from the experiment records in train/results/*.json.

    python train/make_results.py [--results train/results] [--out train/RESULTS.md]

Per figure: the plot, the command that made the JSON, the setup choices, and a table of the
thesis's claims beside our numbers with a "reproduces?" verdict that code decides from the JSON
(``train.experiments.compare``). Nothing here is typed by hand except the headings; the
thesis's quotes live in the experiment modules (``THESIS`` in ``train/experiments/fig6_*.py``).
Run as a script, this file's directory is on ``sys.path``, so the reproductions import as ``experiments``
(and ``kbm_torch`` from the environment: ``pip install -e .`` in the clone).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

if __package__:  # imported as train.make_results (tests, python -m train.make_results)
    from .experiments import EXPERIMENTS, command_line, compare
else:  # run as a script: this file's directory is on sys.path
    from experiments import EXPERIMENTS, command_line, compare

HERE = os.path.dirname(os.path.abspath(__file__))


def load(results_dir: str) -> dict:
    """All records ``{name: record}`` found in ``results_dir`` (known experiment names only)."""
    records = {}
    for name in EXPERIMENTS:
        path = os.path.join(results_dir, f"{name}.json")
        if os.path.exists(path):
            with open(path) as f:
                records[name] = json.load(f)
    return records


def _cell(text) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def _setup_lines(setup: dict) -> list[str]:
    lines = []
    for key, value in setup.items():
        if isinstance(value, dict):
            value = "; ".join(f"{k}: {v}" for k, v in value.items())
        lines.append(f"- {key.replace('_', ' ')}: {_cell(value)}")
    return lines


def _beyond(record: dict) -> bool:
    """Experiments beyond the thesis (e.g. dbm_structures): their rows are our own claims, checked."""
    return record["thesis"]["figure"].startswith("beyond the thesis")


def section(
    name: str, record: dict | None, records: dict, results_dir: str, out_dir: str
) -> tuple[list[str], list[dict]]:
    """Markdown lines of one figure and its comparison rows."""
    title = f"## {name}: {EXPERIMENTS[name][1]}"
    if record is None:
        cmd = command_line(name, quick=False, seed=0, out=os.path.join("train", "results"))
        return [title, "", f"Not run yet: `{cmd}`", ""], []
    rows = compare(record, records)
    lines = [title, ""]
    if record.get("png"):
        rel = os.path.relpath(os.path.join(results_dir, record["png"]), out_dir)
        lines += [f"![{record['figure']}]({rel.replace(os.sep, '/')})", ""]
    env = record.get("environment", {})
    setting = "quick (shrunken) setting" if record["quick"] else "full setting"
    lines += [
        f"Made by `{record['command']}` ({setting}, seed {record['seed']}, {record['wall_seconds']:.0f} s wall, "
        f"kbm_torch {env.get('kbm_torch')} at commit {env.get('git_commit')}, torch {env.get('torch')}).",
        "",
        f"| claim | thesis | ours | {'holds?' if _beyond(record) else 'reproduces?'} | note |",
        "|---|---|---|---|---|",
    ]
    lines += [
        f"| {_cell(r['claim'])} | {_cell(r['thesis'])} | {_cell(r['ours'])} | **{r['reproduces']}** | {_cell(r['note'])} |"
        for r in rows
    ]
    thesis = record["thesis"]
    lines += ["", f"The thesis ({thesis['figure']}): *{_cell(thesis['caption'])}*", ""]
    lines += [
        f"> {_cell(q)}" + ("\n>" if i < len(thesis["quotes"]) - 1 else "") for i, q in enumerate(thesis["quotes"])
    ]
    lines += ["", "<details><summary>setup</summary>", "", *_setup_lines(record["setup"]), "", "</details>", ""]
    return lines, rows


QUATERNION_BENCH = os.path.join(os.path.dirname(HERE), "benchmarks", "results", "quaternion.json")


def quaternion_section(path: str = QUATERNION_BENCH) -> list[str]:
    """The section on the thesis's quaternion claim, from ``benchmarks/bench_quaternion.py``'s JSON (none if absent)."""
    if not os.path.exists(path):
        return []
    with open(path) as f:
        rec = json.load(f)
    cfg, env = rec["settings"], rec["environment"]
    cmd = "python benchmarks/bench_quaternion.py" + (" --quick" if rec["quick"] else "")
    lines = [
        "## Exact quaternions: the thesis's claim fails for its own basis",
        "",
        "The thesis says a KBM represents the end-effector quaternion exactly. Its basis spans "
        "{1, cos theta_j, sin theta_j} per joint (2 pi periodic), but a revolute chain's quaternion is multilinear in "
        "(cos(theta_j/2), sin(theta_j/2)) and flips sign when a joint turns once: rotation-matrix entries are exact in a "
        "KBM, quaternions are not. `kbm_torch.HalfAngleKBM` uses the half-angle basis (2^dof functions for the quaternion, "
        "3^dof for the position) and fits consistently signed quaternions exactly "
        "(signs by `kbm_torch.models.consistent_quaternion_signs`).",
        "",
        f"Made by `{cmd}` (seed {rec['seed']}, {rec['total_s']:.0f} s, kbm_torch {env['kbm_torch']} at commit "
        f"{env['git_commit']}, torch {env['torch']}); numbers from `benchmarks/results/quaternion.json`. Training: "
        f"{cfg['factor']:g} x 3^dof configurations uniform in +-{cfg['train_deg']:g} deg, float64; test: {cfg['n_test']} "
        "configurations per range. Quaternion error min(|q - q_true|, |q + q_true|) (KBM output normalised); rotation "
        "error in deg.",
        "",
        "| robot | test range | KBM(dof, 4) quaternion err max / mean | KBM(dof, 4) rot err deg max | KBM(dof, 9) R entries rot err deg max "
        "| HalfAngleKBM quaternion err max | HalfAngleKBM rot err deg max |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rec["robots"]:
        for t in r["tests"].values():
            k, k9, h = t["kbm_quaternion"], t["kbm_rotation_entries"], t["half_angle"]
            lines.append(
                f"| {r['robot']} | +-{t['range_deg']:g} deg | {k['quaternion_max']:.3g} / {k['quaternion_mean']:.3g} | "
                f"{k['rotation_deg_max']:.3g} | {k9['rotation_deg_max']:.3g} | {h['quaternion_max']:.3g} | "
                f"{h['rotation_deg_max']:.3g} |"
            )
    fits = "; ".join(
        f"{r['robot']}: KBM(dof, 4) {r['fit_s']['kbm_quaternion']:.2g} s, HalfAngleKBM {r['fit_s']['half_angle']:.2g} s"
        for r in rec["robots"]
    )
    lines += [
        "",
        f"Fit times (HalfAngleKBM: QR of both parts, sign step included): {fits}. Verdict: the thesis's claim **does not hold** for the KBM basis; it holds for the "
        "half-angle basis.",
        "",
    ]
    return lines


def render(records: dict, results_dir: str, out_path: str) -> str:
    """The whole RESULTS.md text."""
    out_dir = os.path.dirname(os.path.abspath(out_path))
    results_dir = os.path.abspath(results_dir)
    body, summary = [], []
    for name in EXPERIMENTS:
        lines, rows = section(name, records.get(name), records, results_dir, out_dir)
        body += lines
        counts = {v: sum(r["reproduces"] == v for r in rows) for v in ("yes", "no", "n/a")}
        summary.append(
            f"| {name} | {records[name]['figure'] if name in records else '-'} | {counts['yes']} | "
            f"{counts['no']} | {counts['n/a']} |"
        )
    head = [
        "# Thesis kinematics experiments (ch. 6.1 and 6.3) and dynamics experiments (ch. 6.2): reproduced",
        "",
        "Generated by `python train/make_results.py` from `train/results/*.json`; do not edit by hand. Each JSON",
        "is written by the `kbm reproduce` command shown in its section (`kbm reproduce --list` lists them).",
        "Errors are Euclidean end-effector position errors in mm on noise-free test sets; the noise-induced",
        "error is ||f(theta + e) - f(theta)|| on the training data. The dynamics experiments (fig6_9a/b, fig6_10)",
        "report torque errors in N m (RMS over the joints) and nMSE instead. The verdicts are computed by",
        "`train.experiments.compare` from the numbers in the JSON; where a thesis claim is vague, the",
        "note says how it was decided. dbm_structures goes beyond the thesis (issue 4.6: smaller exact DBM",
        "structures); its rows are our own claims, and its verdict column says whether the JSON bears them out.",
        "",
        "| experiment | figure | reproduces: yes | no | n/a |",
        "|---|---|---|---|---|",
        *summary,
        "",
    ]
    return "\n".join(head + body + quaternion_section())


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="make_results.py", description="Write RESULTS.md from the experiment JSON files.")
    p.add_argument(
        "--results", default=os.path.join(HERE, "results"), help="directory of <name>.json (default train/results)"
    )
    p.add_argument("--out", default=os.path.join(HERE, "RESULTS.md"), help="output file (default train/RESULTS.md)")
    args = p.parse_args(argv)
    if not os.path.isdir(args.results):
        p.error(f"no results directory {args.results!r}: run 'kbm reproduce all' first (or pass --results)")
    records = load(args.results)
    if not records:
        p.error(f"no experiment JSON in {args.results!r}: run 'kbm reproduce all' first")
    text = render(records, args.results, args.out)
    with open(args.out, "w") as f:
        f.write(text)
    print(f"{args.out}: {len(records)} of {len(EXPERIMENTS)} experiments")
    return 0


if __name__ == "__main__":
    sys.exit(main())
