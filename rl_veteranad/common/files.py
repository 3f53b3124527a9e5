"""Files every stage writes: atomic text writes, and the git revision and machine a run records."""

from __future__ import annotations

import os
import platform
import re
import subprocess
from pathlib import Path

import torch

REPO_ROOT = Path(__file__).resolve().parents[2]


def write_atomic(path: Path, text: str) -> None:
    """Write to a temporary file, then rename: an interrupted run leaves the old file or the new one, never half."""
    temporary = path.with_name(path.name + ".tmp")
    temporary.write_text(text)
    os.replace(temporary, path)


def git_revision() -> str:
    """The repository's HEAD commit, or "unknown" outside a git checkout."""
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True,
                              cwd=REPO_ROOT).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def machine_description() -> dict[str, str | int | None]:
    """What a run's timings depend on: the platform, the CPUs this process may use, torch, the CUDA device."""
    return {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpus": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
            "python": platform.python_version(), "torch": torch.__version__,
            "cuda_device": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None}


def run_name(labels: list[str]) -> str:
    """A run directory name from labels: joined by '-vs-', safe as one directory name."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", "-vs-".join(labels)).strip("._") or "run"
