"""Machine facts shared by the benchmark scripts."""

import json
import os
import platform
import subprocess
from pathlib import Path


def cpu_name() -> str:
    """The CPU model from /proc/cpuinfo (Linux), else what platform knows."""
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


REPO = Path(__file__).resolve().parents[1]


def git(*args: str) -> str:
    """``git <args>`` in the checkout (its stripped stdout; "" where git or the checkout is missing)."""
    try:
        return subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True, timeout=10).stdout.strip()
    except Exception:  # noqa: BLE001 - informational only
        return ""


def write_record(record: dict, out: Path, markdown: str) -> tuple[Path, Path]:
    """Write ``record`` to ``out + ".json"`` and ``markdown`` to ``out + ".md"``; returns both paths."""
    json_path, md_path = out.with_name(out.name + ".json"), out.with_name(out.name + ".md")
    json_path.write_text(json.dumps(record, indent=1) + "\n")
    md_path.write_text(markdown)
    return json_path, md_path


def log_checks(checks: list[dict], log, ok: str = "OK  ") -> None:
    """One line per target: ``ok`` (default "OK  ") or "MISS", the target and what was measured."""
    for c in checks:
        log(f"{ok if c['ok'] else 'MISS'} {c['target']}: {c['measured']}")


def environment(**extra) -> dict:
    """Python, torch and kbm_torch versions, CPU, cores, torch threads, the checkout's commit and its
    uncommitted package files (the record a result's numbers belong to), plus ``extra``."""
    import torch

    import kbm_torch

    return dict(
        python=platform.python_version(),
        torch=torch.__version__,
        kbm_torch=kbm_torch.__version__,
        cpu=cpu_name(),
        cores=os.cpu_count(),
        torch_num_threads=torch.get_num_threads(),
        git_commit=git("rev-parse", "--short", "HEAD"),
        package_dirty_files=git("status", "--porcelain", "--", "kbm_torch").splitlines(),
        **extra,
    )
