"""Where a trained model came from: the commit, and whether the library had uncommitted changes (for cards)."""
from __future__ import annotations

import subprocess
from pathlib import Path

PACKAGE = Path(__file__).parent


def git_state(where: Path = PACKAGE) -> tuple[str | None, bool | None]:
    """(HEAD, whether tracked files under `where` have uncommitted changes); (None, None) outside a git checkout.
    The pathspec is `where` itself ("." from inside it): a name relative to it would look one level down."""
    def git(*args: str) -> str:
        return subprocess.run(["git", *args], capture_output=True, text=True, cwd=where, check=True).stdout.strip()
    try:
        return git("rev-parse", "HEAD"), bool(git("status", "--porcelain", "--untracked-files=no", "--", "."))
    except (OSError, subprocess.CalledProcessError):
        return None, None
