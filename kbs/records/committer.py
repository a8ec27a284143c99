"""The in-process background committer: formatted episodes go to a store on a thread."""

from __future__ import annotations

import time
from pathlib import Path

_FLUSH = object()  # a queue item: commit what is pending now


# --------------------------------------------------------------------------- committing in the background
class _Committer:
    """Commits formatted episodes in a thread, many at a time, then deletes their journal files.

    Episodes are gathered into one bulk load of up to `batch_bytes` of N-Triples (the paper preset:
    ~0.5 MB an episode, so ~60 episodes), or of whatever has waited `max_delay` seconds, or at
    `flush`/`close`: Oxigraph's bulk loader costs per call, and its store merges each load's
    files into what it holds (a run loaded one episode at a time takes ~2.5x the CPU of the same
    run in 32 MB loads, benchmarks/bench_train.py). Nothing is at risk meanwhile: every episode is
    in the run's journal until its load returns, and a store opened for writing commits the journal.

    pyoxigraph releases the GIL while it loads, so the thread that formats keeps running. The
    queue is bounded (`max_pending` episodes, their N-Triples in memory): when the store commits
    slower than episodes arrive, `submit` waits, which is what lets a recorder fall behind by at
    most that much (and one batch). An error is raised by the next `submit`, `flush` or `close`;
    the episodes stay in the journal, and the next read-write open of the store commits them.
    """

    def __init__(
        self,
        store,
        run: str,
        mode: str,
        stats: dict,
        max_pending: int = 64,
        batch_bytes: int = 32 << 20,
        max_delay: float = 30.0,
    ):
        import queue
        import threading

        self.store, self.run, self.bulk = store, run, mode == "bulk"
        self.stats, self.batch_bytes, self.max_delay = stats, batch_bytes, max_delay
        self._q: queue.Queue = queue.Queue(maxsize=max_pending)
        self._error: BaseException | None = None
        self._th = threading.Thread(target=self._loop, name=f"kbs-commit-{run}", daemon=True)
        self._th.start()

    def _commit(self, work: list) -> None:
        if not work or self._error is not None:
            return
        try:
            t0 = time.perf_counter()
            self.store.add_episodes(self.run, [(n, data, replace) for n, data, replace, _ in work], bulk=self.bulk)
            self.stats["commit_s"] += time.perf_counter() - t0
            self.stats["commits"] = self.stats.get("commits", 0) + 1
            from .journal import mark_committed

            for *_, path in work:
                mark_committed(path)  # kept in journal/done/: `kbs runs rebuild` replays it
        except BaseException as e:  # noqa: BLE001 - reported by the next submit/flush/close
            self._error = e

    def _loop(self):
        import queue

        work: list = []  # taken off the queue, not yet loaded (each still counted by the queue)
        size, since, taken = 0, 0.0, 0
        while True:
            timeout = None if not work else max(0.0, since + self.max_delay - time.monotonic())
            try:
                item = self._q.get(timeout=timeout)
            except queue.Empty:
                item = _FLUSH  # the oldest pending episode has waited max_delay
            else:
                taken += 1
            if item is not None and item is not _FLUSH:
                if not work:
                    since = time.monotonic()
                work.append(item)
                size += len(item[1])
                if size < self.batch_bytes:
                    continue
            try:
                self._commit(work)
            finally:
                work, size = [], 0
                for _ in range(taken):
                    self._q.task_done()
                taken = 0
            if item is None:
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
        """Commit everything submitted, and wait for it."""
        self._q.put(_FLUSH)
        self._q.join()
        self._raise()

    def close(self) -> None:
        self._q.put(None)
        self._th.join()
        self._raise()
