"""Where a measured result came from: the one helper every study records its commit with."""
from __future__ import annotations

import subprocess
from pathlib import Path


def git_commit() -> str | None:
    """The full hash of this code's commit, with "-dirty" where tracked files differ from
    it; None outside a git checkout."""
    here = Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10,
                              cwd=here).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                               text=True, timeout=10, cwd=here).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return (head + ("-dirty" if dirty else "")) or None
