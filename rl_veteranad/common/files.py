"""Files every stage writes: atomic text writes and the git revision a run records."""

from __future__ import annotations

import os
import re
import subprocess
from pathlib import Path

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


def run_name(labels: list[str]) -> str:
    """A run directory name from labels: joined by '-vs-', safe as one directory name."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", "-vs-".join(labels)).strip("._") or "run"
