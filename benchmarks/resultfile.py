"""Where benchmarks write their figures: ``benchmarks/results/NAME.md``, each with the
date, the commit and the machine it was measured on, so that the README and docs/ can link to
figures that say how old they are instead of copying numbers that go stale."""

from __future__ import annotations

import datetime
import os
import platform
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS_DIR = ROOT / "benchmarks" / "results"


def _git(*args: str) -> str:
    try:
        return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True,
                              timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def machine() -> str:
    """The CPU model, core count and Python of this machine, on one line."""
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{model}, {os.cpu_count()} cores, Python {platform.python_version()}"


def commit_label() -> str:
    """The short commit, with `` + uncommitted changes`` when the tree differs from it."""
    commit = _git("rev-parse", "--short", "HEAD") or "unknown"
    # The benchmarks' own outputs do not make the code dirty: one benchmark's results
    # file, written before the next benchmark runs, is not a change to what is measured.
    if _git("status", "--porcelain", "--untracked-files=no", "--", ".",
            ":(exclude)benchmarks/results", ":(exclude)docs/*.png"):
        commit += " + uncommitted changes"
    return commit


def provenance() -> str:
    """``date, commit (dirty), machine`` lines (Markdown) for the top of a results file."""
    commit = commit_label()
    now = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    return f"- date: {now}\n- commit: {commit}\n- machine: {machine()}\n"


def write(name: str, title: str, body: str, command: str) -> Path:
    """Write ``benchmarks/results/NAME.md``: the title, the provenance, the command that
    made it and ``body`` (Markdown). Returns the path."""
    RESULTS_DIR.mkdir(parents=True, exist_ok=True)
    path = RESULTS_DIR / f"{name}.md"
    path.write_text(f"# {title}\n\n{provenance()}- command: `{command}`\n\n{body.rstrip()}\n",
                    encoding="utf-8")
    return path
