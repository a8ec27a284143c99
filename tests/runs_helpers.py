"""Starting a `kbs train` process in tests and waiting until it has done enough to be killed."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path


def start_train(args: list[str], cwd: Path, **popen) -> subprocess.Popen:
    """`python -m kbs train ARGS` in `cwd`, output discarded unless `popen` says otherwise."""
    popen.setdefault("stdout", subprocess.DEVNULL)
    popen.setdefault("stderr", subprocess.DEVNULL)
    return subprocess.Popen([sys.executable, "-m", "kbs", "train", *args], cwd=cwd, **popen)


def wait_for_lines(proc: subprocess.Popen, path: Path, n: int, timeout: float = 240) -> None:
    """Wait until `path` (metrics.jsonl, episodes.jsonl) holds `n` lines while `proc` still runs."""
    deadline = time.time() + timeout
    while time.time() < deadline and proc.poll() is None:
        if path.exists() and len(path.read_text().splitlines()) >= n:
            break
        time.sleep(0.02)
    assert proc.poll() is None, "the run finished before it could be killed; give it more epochs"
