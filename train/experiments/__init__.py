"""Experiments on top of the training core: the ablation table, the main job's schedule check,
data-parallel scaling and the training-step benchmark. Nothing in the core imports from here."""

import subprocess
from pathlib import Path
from typing import Optional


def tree_commit() -> Optional[str]:
    """The checkout's commit (with -dirty for uncommitted changes), or None outside a git checkout."""
    root = Path(__file__).resolve().parents[2]
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True)
        dirty = subprocess.run(["git", "status", "--porcelain", "-uno"], cwd=root, capture_output=True, text=True)
    except (OSError, subprocess.CalledProcessError):
        return None
    return sha.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")
