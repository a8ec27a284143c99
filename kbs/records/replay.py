"""Replaying a run's journal into a store: what opening a store does with episodes not yet committed."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

from .journal import ended_at
from .quads import RunRecorder


def replay_journal(store, name: str, run_dir: str | os.PathLike, files: Sequence[Path] | None = None) -> int:
    """Commit journal episode files (default: the run's pending ones, oldest first) to `store`
    (embedded or an endpoint), each replacing what an earlier recording of its episode number
    left, and move each to ``journal/done/`` once committed. Unreadable files stay where they
    are; once the others are committed they raise a `kbs.records.DamagedStoreError` naming them
    (`kbs runs check NAME` moves them to ``journal/bad/``). Returns how many were committed."""
    from .errors import DamagedStoreError, what_to_do
    from .journal import load_vocabulary, mark_committed, pending, read

    run_dir = Path(run_dir)
    files = pending(run_dir) if files is None else list(files)
    if not files:
        return 0
    vocab = load_vocabulary(run_dir)
    if vocab is None:
        raise DamagedStoreError(
            f"the journal {run_dir / 'journal'} has {len(files)} episode(s) but no readable recorder.json "
            f"to format them with\n  {what_to_do(run_dir)}"
        )
    rec = RunRecorder(store, name, vocab, {}, [], "", background=False)
    bad, done = [], 0
    for p in files:
        try:
            ep = read(p)
            ep["ended_at"] = ended_at(ep, p)
            data = rec.format_episode(ep)
        except (ValueError, OSError) as e:
            bad.append((p, e))
            continue
        store.add_episode_quads(name, int(ep["episode"]), data, replace=True)
        mark_committed(p)
        done += 1
    if bad:
        more = f" (and {len(bad) - 1} more unreadable file(s))" if len(bad) > 1 else ""
        raise DamagedStoreError(
            f"{bad[0][1]}{more}; the {done} other pending episode(s) were committed\n"
            f"  {what_to_do(run_dir)} (check moves the file to journal/bad/)"
        )
    return done
