"""The in-process background committer: formatted episodes go to a store on a thread."""

from __future__ import annotations

import time
from pathlib import Path

# A bulk load has a fixed cost (new SST files for every index, and the compactions that merging
# them costs RocksDB later): on a paper run, one load an episode took ~2.4x the CPU of loads of 50
# episodes (1.9M quads, before run:Choice), and of its 1.2M quads now loads of 170 episodes take
# ~15% less than loads of 40. So episodes are loaded in batches of at least BATCH_BYTES of N-Triples
# (~300k quads), or once the oldest has waited MAX_DELAY_S (what a query of a live run may lag
# behind); flush/close load what is pending at once. Nothing waits in memory only: every pending
# episode is in the run's journal until its load returns.
BATCH_BYTES = 48 << 20
MAX_DELAY_S = 60.0


# --------------------------------------------------------------------------- committing in the background
class _Committer:
    """Commits formatted episodes in a thread, in batches, then moves their journal files to done/.

    pyoxigraph releases the GIL while it loads, so the thread that formats keeps running. Episodes
    are loaded together once `batch_bytes` of them are pending or the oldest has waited `max_delay`
    seconds (see BATCH_BYTES), and at `flush` and `close`. At most `max_bytes` of N-Triples wait in
    memory: when the store commits slower than episodes arrive, `submit` waits, which is what lets
    a recorder fall behind by at most that much. An error is raised by the next `submit`, `flush`
    or `close`; the episodes stay in the journal, and the next read-write open of the store
    commits them.
    """

    def __init__(
        self,
        store,
        run: str,
        mode: str,
        stats: dict,
        batch_bytes: int = BATCH_BYTES,
        max_delay: float = MAX_DELAY_S,
        max_bytes: int = 2 * BATCH_BYTES,
    ):
        import threading

        self.store, self.run, self.bulk = store, run, mode == "bulk"
        self.stats, self.batch_bytes, self.max_delay = stats, batch_bytes, max_delay
        self.max_bytes = max(max_bytes, batch_bytes)
        self._cv = threading.Condition()
        self._pending: list[tuple[int, bytes, bool, Path]] = []
        self._size = 0  # bytes of N-Triples in _pending
        self._since = 0.0  # when the oldest pending episode arrived
        self._loading = 0  # bytes being loaded now (still counted against max_bytes)
        self._flushes = 0  # flush requests: each one loads what was pending when it was made
        self._flushed = 0
        self._closing = False
        self._error: BaseException | None = None
        self._th = threading.Thread(target=self._loop, name=f"kbs-commit-{run}", daemon=True)
        self._th.start()

    def _due(self) -> bool:
        if not self._pending:
            return False
        full = self._size >= self.batch_bytes
        return (
            full or self._flushes > self._flushed or self._closing or time.monotonic() - self._since >= self.max_delay
        )

    def _loop(self):
        while True:
            with self._cv:
                while not self._due() and not (self._closing and not self._pending):
                    if self._flushes > self._flushed:  # nothing pending: the flush is done
                        self._flushed = self._flushes
                        self._cv.notify_all()
                    wait = None if not self._pending else max(0.0, self._since + self.max_delay - time.monotonic())
                    self._cv.wait(wait)
                if self._closing and not self._pending:
                    self._flushed = self._flushes
                    self._cv.notify_all()
                    return
                work, self._pending = self._pending, []
                self._loading, self._size = self._size, 0
                asked = self._flushes
            try:
                if self._error is None:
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
                with self._cv:
                    self._loading = 0
                    if not self._pending:
                        self._flushed = max(self._flushed, asked)
                    self._cv.notify_all()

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
        with self._cv:
            while self._pending and self._size + self._loading + len(data) > self.max_bytes and self._error is None:
                self._cv.wait()  # the store is behind: wait for a load to finish
            if not self._pending:
                self._since = time.monotonic()
            self._pending.append((episode, data, replace, path))
            self._size += len(data)
            self._cv.notify_all()
        self._raise()

    def flush(self) -> None:
        """Load what is pending now and wait for it."""
        with self._cv:
            self._flushes += 1
            ticket = self._flushes
            self._cv.notify_all()
            while self._flushed < ticket and self._th.is_alive():
                self._cv.wait(1.0)
        self._raise()

    def close(self) -> None:
        with self._cv:
            self._closing = True
            self._cv.notify_all()
        self._th.join()
        self._raise()
