"""The in-process background committer: formatted episodes go to a store on a thread."""

from __future__ import annotations

import time
from pathlib import Path


# --------------------------------------------------------------------------- committing in the background
class _Committer:
    """Commits formatted episodes in a thread, several at a time, then deletes their journal files.

    pyoxigraph releases the GIL while it loads, so the thread that formats keeps running. The
    queue is bounded (`max_pending` episodes, their N-Triples in memory): when the store commits
    slower than episodes arrive, `submit` waits, which is what lets a recorder fall behind by at
    most that much. An error is raised by the next `submit`, `flush` or `close`; the episodes stay
    in the journal, and the next read-write open of the store commits them.
    """

    def __init__(self, store, run: str, mode: str, stats: dict, max_pending: int = 64, batch_bytes: int = 64 << 20):
        import queue
        import threading

        self.store, self.run, self.bulk = store, run, mode == "bulk"
        self.stats, self.batch_bytes = stats, batch_bytes
        self._q: queue.Queue = queue.Queue(maxsize=max_pending)
        self._error: BaseException | None = None
        self._th = threading.Thread(target=self._loop, name=f"kbs-commit-{run}", daemon=True)
        self._th.start()

    def _loop(self):
        while True:
            items = [self._q.get()]
            size = len(items[0][1]) if items[0] is not None else 0
            while items[-1] is not None and size < self.batch_bytes and not self._q.empty():
                items.append(self._q.get_nowait())  # catch up: one load for the backlog
                size += len(items[-1][1]) if items[-1] is not None else 0
            stop = items[-1] is None
            work = [i for i in items if i is not None]
            try:
                if work and self._error is None:
                    t0 = time.perf_counter()
                    self.store.add_episodes(
                        self.run, [(n, data, replace) for n, data, replace, _ in work], bulk=self.bulk
                    )
                    self.stats["commit_s"] += time.perf_counter() - t0
                    self.stats["commits"] = self.stats.get("commits", 0) + 1
                    from .journal import mark_committed

                    for *_, path in work:
                        mark_committed(path)  # kept in journal/done/: `kbs runs rebuild` replays it
            except BaseException as e:  # noqa: BLE001 - reported by the next submit/flush/close
                self._error = e
            finally:
                for _ in items:
                    self._q.task_done()
            if stop:
                return

    def _raise(self):
        if self._error is not None:
            from .errors import StoreError

            raise StoreError(
                f"recording run {self.run} failed: {self._error} (the episodes not yet committed "
                "are kept in the run's journal/ and are committed when the store is next opened "
                "for writing)"
            ) from self._error

    def submit(self, episode: int, data: bytes, replace: bool, path: Path) -> None:
        self._raise()
        self._q.put((episode, data, replace, path))

    def flush(self) -> None:
        self._q.join()
        self._raise()

    def close(self) -> None:
        self._q.join()
        self._q.put(None)
        self._th.join()
        self._raise()
