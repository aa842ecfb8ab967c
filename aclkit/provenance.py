"""Where a result came from: the code's git revision and UTC timestamps, recorded in what we ship."""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

from aclkit.recipe import REPO_ROOT


def utc_now() -> str:
    """The current UTC time, ISO 8601 to the second (``2026-12-21T18:30:00Z``)."""
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def git_revision(repo: Path = REPO_ROOT) -> dict[str, str | bool] | None:
    """``{"commit": <sha>, "dirty": <uncommitted changes to tracked files>}`` of ``repo``; None outside a git
    checkout (an installed add-on, a source archive) or without git."""
    try:
        commit = subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True,
                                timeout=10)
        if commit.returncode != 0:
            return None
        status = subprocess.run(["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no"],
                                capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return {"commit": commit.stdout.strip(), "dirty": bool(status.stdout.strip())}
