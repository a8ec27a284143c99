"""One writer a run: the lock a process holds on runs/NAME/ while it trains the run (or rebuilds it).

Two processes writing one run directory interleave what neither can undo: both append epochs to
``metrics.jsonl``, both write ``checkpoint.pt``, and the second one's recorder finds the store taken.
So `kbs train` (new or ``--resume``), ``--seeds`` and `kbs experiment` hold ``runs/NAME/train.lock``
for as long as they write the run, and a second writer is refused at once (`RunBusyError`, exit 9)
before it writes anything, naming the process that holds it.

The lock is ``flock`` on that file: the kernel drops it when its process ends, however it ends
(kill -9 included), so a killed run never leaves a stale lock and resumes at once. The file holds
who took it last (pid, host, when), to name them in the refusal; it is left in place.
"""

from __future__ import annotations

import json
import os
import shlex
import socket
import time
from pathlib import Path

from kbs.errors import BusyError, UsageError

LOCK_FILE = "train.lock"


class RunBusyError(BusyError):
    """Another process is training (or rebuilding) this run: exit 9."""


class RunLock:
    """The held lock on one run directory; `release` (or the process ending) lets it go."""

    def __init__(self, run_dir: Path, fd: int):
        self.run_dir = run_dir
        self._fd: int | None = fd

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor drops the flock
            self._fd = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def __enter__(self) -> RunLock:
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    def __del__(self) -> None:  # a Trainer dropped without finishing (its constructor failed) lets go too
        self.release()


def holder(run_dir: str | os.PathLike) -> dict | None:
    """Who holds the run's lock now ({"pid", "host", "since", "what"}), or None if nobody does."""
    import fcntl

    p = Path(run_dir) / LOCK_FILE
    try:
        fd = os.open(p, os.O_RDONLY | os.O_CLOEXEC)
    except OSError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return _who(p)
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


def _who(p: Path) -> dict:
    try:
        info = json.loads(p.read_text() or "{}")
    except (OSError, ValueError):
        info = {}
    return info if isinstance(info, dict) else {}


def describe(info: dict) -> str:
    """'pid 123 on HOST, training since 14:02:11' (what is known of a lock's holder)."""
    parts = []
    if info.get("pid"):
        parts.append(f"pid {info['pid']}" + (f" on {info['host']}" if info.get("host") else ""))
    if info.get("since"):
        parts.append(
            f"{info.get('what', 'training')} since {time.strftime('%Y-%m-%d %H:%M:%S', time.localtime(info['since']))}"
        )
    return ", ".join(parts) or "another process"


def lock_run(run_dir: str | os.PathLike, what: str = "training", *, kind: str = "run", then: str = "") -> RunLock:
    """Take the run's lock, or raise RunBusyError naming who holds it. The directory must exist.
    ``kind`` and ``then`` word the refusal (an experiment's directory: "experiment", how to continue it)."""
    import fcntl

    d = Path(run_dir)
    if not d.is_dir():
        raise UsageError(f"no run directory {d}")
    p = d / LOCK_FILE
    fd = os.open(p, os.O_CREAT | os.O_RDWR | os.O_CLOEXEC, 0o644)  # CLOEXEC: a spawned child does not keep it
    try:
        for attempt in range(20):  # `holder` (kbs runs list) holds it shared for a moment: not a writer
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if attempt == 19:
                    raise
                time.sleep(0.01)
    except BlockingIOError:
        os.close(fd)
        then = then or (
            f"a stopped run continues: `kbs train --resume {shlex.quote(d.name)} --runs-dir {shlex.quote(str(d.parent))}`"
        )
        raise RunBusyError(
            f"{kind} {d.name!r} ({d}) is being written by another process ({describe(_who(p))}): wait for it to "
            f"end, or stop it ({then})"
        ) from None
    except BaseException:
        os.close(fd)
        raise
    try:  # who holds it, for a refusal to name (a full disk: left as it was, the lock still held)
        info = {"pid": os.getpid(), "host": socket.gethostname(), "since": time.time(), "what": what}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(info).encode(), 0)
    except OSError:
        pass
    return RunLock(d, fd)
