"""Free disk space: checked before the big writes, so a full disk stops a run with a clear error.

A full disk used to show up as whatever failed first: torch's ``unexpected pos 2124800 vs 2124729``
from a half-written checkpoint, an OSError deep in the journal, or a recorder that never answered
(each trainer of an experiment then waited a minute for it). Now the writers ask first: a
checkpoint (`rl.train`), a bulk load into a run's store (`kbs.records.local`) and a new run
(`rl.train.preflight`) check that the filesystem they write to has room for what they are about
to write, plus a margin, and raise `DiskFullError` (exit 7) naming the path, what is free, what is
needed and what is intact. A write that fails with ENOSPC or EDQUOT anyway (another process
filled the disk meanwhile) is reported the same way (`is_disk_full`).
"""

from __future__ import annotations

import errno
import os
from pathlib import Path

from .errors import ResourceLimitError

MARGIN = 32 * 2**20
"""Bytes left free beyond what a write needs: the metrics, episode and journal files written between
two checks, and room for the filesystem itself (a full filesystem slows everything on it)."""


class DiskFullError(ResourceLimitError):
    """The disk holding a run has no room for what is about to be written (exit 7)."""


def free_bytes(path: str | os.PathLike) -> int:
    """Bytes an unprivileged process may still write on the filesystem holding `path` (or the nearest
    existing directory above it)."""
    p = Path(path).absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    st = os.statvfs(p)
    return st.f_bavail * st.f_frsize


def mib(n: float) -> str:
    return f"{n / 2**20:,.1f} MiB" if n < 2**30 else f"{n / 2**30:,.2f} GiB"


def check_free_space(path: str | os.PathLike, need: int, what: str, intact: str = "") -> int:
    """Raise DiskFullError unless the filesystem holding `path` has `need` bytes free beyond MARGIN;
    the free bytes. ``what``: what needs the room ("the checkpoint of epoch 12"); ``intact``: what the
    user still has and how to go on ("epoch 11's checkpoint is intact: ...")."""
    free = free_bytes(path)
    if free < need + MARGIN:
        raise DiskFullError(disk_full_message(path, what, intact, free=free, need=need))
    return free


def disk_full_message(
    path: str | os.PathLike, what: str, intact: str = "", *, free: int | None = None, need: int | None = None
) -> str:
    free = free_bytes(path) if free is None else free
    room = (
        f"not enough for {what} (about {mib(need)}, and {mib(MARGIN)} kept free)"
        if need is not None
        else f"{what} could not be written"
    )
    return (
        f"the disk holding {path} is full: {mib(free)} free, {room}"
        + (f"; {intact}" if intact else "")
        + "; free some space (`du -sh` of the runs directory shows what each run takes) or use another --runs-dir"
    )


def is_enospc(e: BaseException) -> bool:
    """An OSError that says the disk (or the user's quota) is full."""
    return isinstance(e, OSError) and e.errno in (errno.ENOSPC, errno.EDQUOT)


def is_disk_full(e: BaseException, path: str | os.PathLike) -> bool:
    """Whether a failed write failed for want of space: ENOSPC/EDQUOT; or, for an error that carries no
    errno (torch's zip writer's RuntimeError, RocksDB's), the filesystem holding `path` has less than
    MARGIN free. An OSError with another errno (EACCES, ENOENT, ...) is never a full disk."""
    if isinstance(e, OSError) and e.errno is not None:
        return is_enospc(e)
    try:
        return free_bytes(path) < MARGIN
    except OSError:
        return False
