"""The recorder process: a low-priority child that turns journal files into quads and bulk-loads them."""

from __future__ import annotations

import os
import time
from typing import Any

from kbs.errors import KbsError

from .iris import _now
from .journal import ended_at
from .quads import RunRecorder, vocabulary


# --------------------------------------------------------------------------- a recorder in its own process
def _recorder_main(
    conn, target, name, rules, config, ontology_files, ontology_hash, run_dir, create=None, started=None
):
    """The child: owns the store and a RunRecorder; formats and commits what the parent journals.

    A thread drains the pipe into a queue at once (the parent never waits on a full pipe, even
    when this process is descheduled); the main thread reads each journal file and formats it;
    the recorder's committer thread bulk-loads the backlog. If the parent dies, what it had
    journaled is still committed here (or, if this process dies too, on the next open)."""
    import queue
    import signal
    import threading

    from .journal import read
    from .stores import open_store

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # as `_start_deaf_to_ctrl_c` (started from another thread)

    try:  # recording must never slow the training: this process (and the store's threads, which
        os.nice(10)  # inherit it) gets the CPU the trainer leaves idle
    except OSError:
        pass
    try:
        # the parent sends the journal's leftovers first; `create`: the parent's decision (a new run)
        store = open_store(target, recover=False, create=create)
        rec = RunRecorder(
            store,
            name,
            rules,
            config,
            ontology_files,
            ontology_hash,
            background=True,
            commit="bulk",
            run_dir=run_dir,
            started=started,
        )
    except BaseException as e:  # noqa: BLE001 - told to the parent, which goes on training
        _tell_failed(conn, e)
        raise SystemExit(3) from None
    _quiet_collector()
    inbox: queue.Queue = queue.Queue()
    parent = os.getppid()

    def receive():
        while True:
            try:
                if not conn.poll(1.0):
                    if os.getppid() != parent:  # the trainer was killed: keep what arrived, then stop
                        inbox.put(("gone",))
                        return
                    continue
                msg = conn.recv()
            except (EOFError, OSError):  # the trainer died: what it journaled is recorded
                inbox.put(("gone",))
                return
            inbox.put(msg)
            if msg[0] == "close":
                return

    threading.Thread(target=receive, name="kbs-recorder-pipe", daemon=True).start()
    failed = None
    try:
        while True:
            msg = inbox.get()
            kind = msg[0]
            if kind == "start":
                rec.start()
            elif kind == "episode":
                try:
                    ep = read(msg[1])
                    ep["ended_at"] = ended_at(ep, msg[1])
                except (ValueError, OSError):
                    continue  # an unreadable journal file stays where it is: `kbs runs check` sets it aside
                rec.record_episode(ep, journal_file=msg[1])
            elif kind == "gone":
                break
            elif kind == "close":
                rec.close(ended=msg[1] if len(msg) > 1 else None)
                import resource

                use = resource.getrusage(resource.RUSAGE_SELF)  # every thread of this process
                conn.send(("closed", rec.episodes_recorded, {**rec.stats, "cpu_s": use.ru_utime + use.ru_stime}))
                return
    except BaseException as e:  # noqa: BLE001 - the endpoint is down, the store failed: the journal keeps the rest
        failed = e
    finally:
        if not rec._closed and rec._writer is not None:
            try:
                rec._writer.close()
            except BaseException as e:  # noqa: BLE001
                failed = failed or e
        try:
            if hasattr(store, "flush"):
                store.flush()
        except BaseException:  # noqa: BLE001, S110 - nothing more to save
            pass
    if failed is not None:
        _tell_failed(conn, failed)
        raise SystemExit(3)


GC_THRESHOLD0 = 50_000  # allocations between young collections in the recorder process (CPython: 700)


def _quiet_collector() -> None:
    """Collect garbage seldom in the recorder process: formatting allocates lists and tuples
    that die young by reference counting (no cycles), and with CPython's thresholds a paper
    run's 500 episodes cost 947 young, 86 middle and 8 full collections (~0.15 s of CPU), the
    full ones walking everything the process keeps (its modules and caches, moved to the
    permanent generation here). Cycles are still collected, later."""
    import gc

    gc.freeze()
    _, g1, g2 = gc.get_threshold()
    gc.set_threshold(GC_THRESHOLD0, g1, g2)


def _start_deaf_to_ctrl_c(proc) -> None:
    """Start the recorder process with SIGINT ignored from its first instruction.

    Ctrl-C in a terminal reaches every process of the foreground group, the recorder too: it stopped
    mid-episode, or mid-import while it started (the trainer then warned "recording stopped
    (KeyboardInterrupt: ); training went on without it" and left the backlog uncommitted). The trainer's
    interrupt closes the recorder, which then commits what was journaled, as when the trainer is killed.
    An ignored signal stays ignored across the spawn's exec, and Python then installs no handler of its
    own; a signal's handler is set only from the main thread (elsewhere `_recorder_main` ignores it itself,
    once it runs)."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        proc.start()
        return
    before = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        proc.start()
    finally:
        signal.signal(signal.SIGINT, signal.SIG_DFL if before is None else before)  # None: not set from Python


def _tell_failed(conn, e: BaseException) -> None:
    """Send the parent why recording stopped (it reads it at close); never raises."""
    try:
        conn.send(("failed", f"{type(e).__name__}: {e}" if not isinstance(e, KbsError) else str(e)))
    except BaseException:  # noqa: BLE001, S110 - the parent is gone
        pass


class RecorderProcess:
    """A `RunRecorder` in a child process, so formatting and committing overlap the training.

    The training loop pays only for writing each finished episode's arrays to the run's journal
    (`kbs.records.journal`, ~0.5 ms an episode) and sending the file's name down a pipe; the child turns
    it into RDF and commits it, on the machine's other core. `close()` waits until every episode
    is committed. If the trainer is killed, the child records what was journaled and exits; if
    both are, the next read-write open of the store commits the journal.

    If the child stops (killed, its store failed, its endpoint stayed down), training goes on:
    each episode is still written to the journal, and `close()` does not raise but sets
    `problem` (what happened, how many episodes wait in the journal, and the command that
    commits them later: `kbs runs push NAME`) and `backlog` (the number of pending episodes).
    """

    def __init__(
        self,
        target,
        run_name: str,
        rules,
        config: dict,
        ontology_files,
        ontology_hash: str,
        run_dir: str | os.PathLike | None = None,
        create: bool | None = None,
    ):
        """`create`: True for a new run (its store is made), else as `kbs.records.local.LocalRunStore`."""
        import multiprocessing as mp

        from .journal import EpisodeJournal

        self.target = str(target)
        self.name = run_name
        self.journal = EpisodeJournal(run_dir if run_dir is not None else target)
        self.journal.save_vocabulary(vocabulary(rules))
        self.journal.save_run(
            {
                "name": run_name,
                "config": dict(config),
                "ontology_files": [str(f) for f in ontology_files],
                "ontology_hash": ontology_hash,
                "store": self.target if self.target.startswith(("http://", "https://")) else "",
                "started": _now(),
            }
        )
        from .journal import load_run, pending

        started = (load_run(self.journal.dir.parent) or {}).get("started")  # the first start, kept on resume
        leftovers = pending(self.journal.dir.parent)  # a killed run's: recorded first, in order
        ctx = mp.get_context("spawn")  # the child imports only kbs, never torch or the trainer's threads
        self._conn, child = ctx.Pipe()
        self._proc: Any = ctx.Process(
            target=_recorder_main,
            name=f"kbs-recorder-{run_name}",
            args=(
                child,
                str(target),
                run_name,
                vocabulary(rules),
                dict(config),
                [str(f) for f in ontology_files],
                ontology_hash,
                str(self.journal.dir.parent),
                create,
                started,
            ),
        )
        _start_deaf_to_ctrl_c(self._proc)
        child.close()
        self._down = False
        self.problem: str | None = None  # why recording stopped (set by close or when the child dies)
        self.backlog = 0  # episodes left in the journal after close
        for path in leftovers:
            self._send(("episode", str(path)))
        self.episodes_sent = 0
        self.send_seconds = 0.0  # what recording costs the training loop (journal file + pipe)
        self.stats: dict = {}  # the child's: format_s, commit_s, bytes (after close)

    def _send(self, msg) -> None:
        if self._down:
            return
        if not self._proc.is_alive():
            self._stopped()
            return
        try:
            self._conn.send(msg)
        except (BrokenPipeError, ConnectionResetError, EOFError, OSError):
            self._stopped()

    def _stopped(self) -> None:
        """The child is gone: keep journaling; say so once (stderr), the details at close."""
        if self._down:
            return
        self._down = True
        import sys

        code = self._proc.exitcode if self._proc is not None else None
        print(
            f"warning: the recorder process of run {self.name} stopped (exit code {code}); training goes on "
            f"and keeps every episode in {self.journal.dir}",
            file=sys.stderr,
            flush=True,
        )

    def start(self) -> None:
        self._send(("start",))

    def record_episode(self, ep: dict[str, Any]) -> None:
        t0 = time.perf_counter()
        path = self.journal.write(ep)  # whatever happens to the recorder, the episode is journaled
        self._send(("episode", str(path)))
        self.send_seconds += time.perf_counter() - t0
        self.episodes_sent += 1

    def close(self) -> int:
        """Wait until everything sent is committed; returns the number of episodes recorded.
        A recorder that stopped does not raise: see `problem` and `backlog`."""
        if self._proc is None:
            return self.episodes_sent
        from .journal import load_run

        n = 0
        reason = None
        try:
            ended = _now()
            try:
                self.journal.save_run({**(load_run(self.journal.dir.parent) or {}), "ended": ended})
            except OSError:
                # (a full disk, most likely) run.json keeps the end time only for a later rebuild; the
                # recorder still gets it with "close" below and puts it in the store, so it must be told
                pass
            if self._proc.is_alive() and not self._down:
                self._conn.send(("close", ended))
            while self._proc.is_alive() or self._conn.poll(0):
                if self._conn.poll(1.0):
                    msg = self._conn.recv()
                    if msg[0] == "closed":
                        _, n, self.stats = msg
                        break
                    if msg[0] == "failed":
                        reason = msg[1]
        except (BrokenPipeError, ConnectionResetError, EOFError, OSError):
            pass
        self._proc.join(timeout=60)
        code = self._proc.exitcode
        if code is None:  # pragma: no cover - a child that will not exit
            self._proc.kill()
            self._proc.join(10)
            code = self._proc.exitcode
        self._proc = None
        from .journal import pending

        self.backlog = len(pending(self.journal.dir.parent))
        if code != 0 or self.backlog:
            why = reason or (f"killed by signal {-code}" if code is not None and code < 0 else f"exit code {code}")
            where = f" --store {self.target}" if self.target.startswith(("http://", "https://")) else ""
            self.problem = (
                f"recording stopped ({why}); training went on without it; "
                f"{self.backlog} episode(s) not recorded are kept in {self.journal.dir}; "
                f"commit them later with `kbs runs push {self.name} --runs-dir {self.journal.dir.parent.parent}{where}`"
            )
        return n
