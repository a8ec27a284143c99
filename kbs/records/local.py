"""The embedded on-disk Oxigraph store of one run (runs/NAME/store/): opening it safely, journal
recovery, atomic swaps for updates that name a graph.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from kbs.diskspace import check_free_space

from .base import RunStore
from .errors import (
    DamagedStoreError,
    QuerySyntaxError,
    ReadOnlyError,
    StoreError,
    StoreLockedError,
    UnknownRunError,
    what_to_do,
)
from .guard import check_timeout
from .iris import RUN, check_run_name, run_iri
from .sparql import (
    PREFIXES,
    Result,
    _delete_episode_update,
    _execute,
    _fmt,
    _with_deadline,
    check_sparql,
    graph_free,
    mentions_graphs,
    syntax_error,
)

STORE_DIR = "store"


_DAMAGED_FILE = re.compile(r"([^\s:]+?(?:\.sst|\.log|MANIFEST-\d+|CURRENT|OPTIONS-\d+))\b")


def check_store_files(path: str | os.PathLike) -> None:
    """Refuse a store directory RocksDB would misread or rewrite: CURRENT missing, empty or cut
    short, or naming a MANIFEST that is not there (opening it for writing would write a new
    MANIFEST, and the store's data would be lost for good), or a table file the MANIFEST lists
    missing or of another size (`kbs.records.manifest`: RocksDB would notice only when a query
    reads it)."""
    path = Path(path)
    run_dir = path.parent
    current = path / "CURRENT"
    if not current.is_file():
        what = "is empty" if not any(path.iterdir()) else "has no CURRENT file"
        raise DamagedStoreError(f"the run store {path} {what} (deleted?): it cannot be opened\n  {what_to_do(run_dir)}")
    text = current.read_bytes()
    if not text.endswith(b"\n") or not re.fullmatch(rb"MANIFEST-\d+\n", text):
        raise DamagedStoreError(f"{current} is truncated or not a RocksDB CURRENT file\n  {what_to_do(run_dir)}")
    manifest = path / text.strip().decode()
    if not manifest.is_file() or manifest.stat().st_size == 0:
        raise DamagedStoreError(
            f"{manifest} (named by {current}) is {'empty' if manifest.is_file() else 'missing'}\n  {what_to_do(run_dir)}"
        )
    from .manifest import missing_table_files

    bad = missing_table_files(path, manifest)  # (RocksDB itself opens a store without looking at them)
    if bad:
        shown = ", ".join(bad[:5]) + (f" and {len(bad) - 5} more" if len(bad) > 5 else "")
        raise DamagedStoreError(
            f"the run store {path} lacks table files its {manifest.name} lists: {shown}\n  {what_to_do(run_dir)}"
        )


STORE_MARKER = "store-created"  # in journal/: written when a run's store is created


def store_expected(run_dir: str | os.PathLike) -> str | None:
    """Why a run directory must already have a store (its creation was noted in the journal, or
    the journal has committed episodes; for runs recorded before that note, a checkpoint, a model
    or finished episodes), or None."""
    from .journal import RUN_FILE, committed, journal_dir

    d = Path(run_dir)
    j = journal_dir(d)
    if (j / STORE_MARKER).exists():
        return f"{j / STORE_MARKER} says it was created"
    if committed(d):
        return f"{j / 'done'} holds committed episodes"
    if (j / RUN_FILE).exists():
        return None  # recorded by this version: the note above would be there
    for f in ("checkpoint.pt", "model.pt"):
        if (d / f).is_file():
            return f"{d / f} exists"
    ep = d / "episodes.jsonl"
    if ep.is_file() and ep.stat().st_size > 0:
        return f"{ep} lists finished episodes"
    return None


def _open_error(e: BaseException, path: Path) -> StoreError:
    """A StoreError for pyoxigraph's failure to open `path` (RocksDB's message names the file)."""
    msg = str(e)
    if "lock" in msg.lower():
        return StoreLockedError(
            f"the run store {path} is open for writing by another process (a run still recording?): {msg}"
        )
    if "Corruption" in msg or "No such file" in msg or "corrupt" in msg.lower() or "mismatch" in msg:
        m = _DAMAGED_FILE.search(msg)
        what = f"{m.group(1)} is missing or damaged" if m else f"the run store {path} is damaged"
        first = msg.splitlines()[0][:300]
        return DamagedStoreError(f"{what} (RocksDB: {first})\n  {what_to_do(path.parent)}")
    return StoreError(f"cannot open the run store {path}: {msg}")


# ------------------------------------------------------------------ atomic store swap (updates)
SWAP_NEW, SWAP_OLD, SWAP_MARKER, SWAP_LOCK = "store.new", "store.old", "store.swap", "store.lock"


@contextlib.contextmanager
def _swap_lock(run_dir: Path):
    import fcntl

    fd = os.open(run_dir / SWAP_LOCK, os.O_CREAT | os.O_RDWR, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)  # released by the kernel if its process dies
        yield
    finally:
        os.close(fd)


def _fsync_dir(d: Path) -> None:
    fd = os.open(d, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_tree(d: Path) -> None:
    for f in d.rglob("*"):
        if f.is_file():
            fd = os.open(f, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
    _fsync_dir(d)


def recover_swap(run_dir: str | os.PathLike) -> str | None:
    """Finish or roll back a store swap that a killed update left in ``run_dir`` (see
    `LocalRunStore._swap_in`): "finished", "rolled back", or None if there was none."""
    d = Path(run_dir)
    if not ((d / SWAP_MARKER).exists() or (d / SWAP_NEW).exists() or (d / SWAP_OLD).exists()):
        return None
    with _swap_lock(d):
        return _recover_swap_locked(d)


def _recover_swap_locked(d: Path) -> str | None:
    cur, new, old, marker = d / STORE_DIR, d / SWAP_NEW, d / SWAP_OLD, d / SWAP_MARKER
    if marker.exists():  # store.new/ is complete: finish the renames
        if new.is_dir():
            if cur.exists():
                if old.exists():
                    shutil.rmtree(old)
                os.rename(cur, old)
            os.rename(new, cur)
            _fsync_dir(d)
        os.unlink(marker)
        _fsync_dir(d)
        shutil.rmtree(old, ignore_errors=True)
        return "finished"
    if new.exists() or old.exists():  # a new store never completed, or an old one not yet deleted
        shutil.rmtree(new, ignore_errors=True)
        shutil.rmtree(old, ignore_errors=True)
        return "rolled back"
    return None


class LocalRunStore(RunStore):
    """One run's embedded store: ``RUN_DIR/store/`` (Oxigraph), journal ``RUN_DIR/journal/``.

    The store holds one run, as its default graph: Oxigraph keeps three indexes for default-graph
    triples and six for named-graph quads, so this halves what recording writes (bulk loads take
    ~37% less CPU). To SPARQL the run is still the named graph ``<https://w3id.org/kbs/run/NAME>``:
    a query whose GRAPH patterns name the run or a variable is rewritten to the default graph and
    read from the store directly (`kbs.records.sparql.graph_free`: exact while the store holds no
    named graph of its own); any other query or update that names graphs (FROM, USING, WITH, an
    update's GRAPH) is evaluated over an in-memory view holding the run in that named graph (exact;
    it costs a copy of the run, ~1 s per million triples, and an update through it writes a new
    store and swaps it in, see `_swap_in`); any other reads the store directly.
    Exports carry the named graph. Stores written before this layout (the run in its named graph)
    are read as they are.
    """

    def __init__(
        self,
        run_dir: str | os.PathLike,
        *,
        read_only: bool = False,
        name: str | None = None,
        create: bool | None = None,
    ):
        """Open ``RUN_DIR/store/``. `create`: None (default) creates it only for a new run (see
        `store_expected`), True always when absent, False never. The journal is not committed
        here: the functions that open a store do it (`open_store`; `recover`)."""
        import pyoxigraph as ox

        self.run_dir: Path = Path(run_dir)
        self.name = check_run_name(name or self.run_dir.resolve().name)
        self.path = self.run_dir / STORE_DIR
        self.read_only = read_only
        self.graph = ox.NamedNode(run_iri(self.name))
        self._lock = threading.Lock()
        self._view_store: Any = None
        self._st: Any = None  # the pyoxigraph.Store, once open
        try:
            recover_swap(self.run_dir)  # an update killed while swapping in its new store
        except OSError as e:
            raise StoreError(f"an update of {self.path} was interrupted and cannot be finished: {e}") from None
        # (first: an interrupted swap may have left store/ missing, with store.new/ complete beside it)
        fresh = not self.path.is_dir() or not any(self.path.iterdir())
        if fresh:
            why = store_expected(self.run_dir)
            if read_only or create is False or (create is None and why):
                if why:
                    raise DamagedStoreError(
                        f"the run store {self.path} is {'missing' if not self.path.is_dir() else 'empty'}, "
                        f"though {why}; it is not created anew (that would hide the loss)\n  {what_to_do(self.run_dir)}"
                    )
                raise StoreError(f"no run store at {self.path}")
        else:
            check_store_files(self.path)
        try:
            if read_only:
                self._st = ox.Store.read_only(str(self.path))
            else:
                self.path.mkdir(parents=True, exist_ok=True)
                self._st = ox.Store(str(self.path))
        except (OSError, RuntimeError) as e:
            raise _open_error(e, self.path) from None
        if fresh and not read_only:  # from now on a missing store is a loss, not a new run
            from .journal import journal_dir

            if journal_dir(self.run_dir).is_dir():  # (a synchronous recorder keeps no journal)
                (journal_dir(self.run_dir) / STORE_MARKER).touch()
        # the layout: the run in the default graph, or (stores of older kbs versions) in its named graph
        self.legacy = self._st.contains_named_graph(self.graph)
        self._target = self.graph if self.legacy else ox.DefaultGraph()
        if not self.legacy and name is None:  # the run's own name, even in a renamed or copied directory
            for sol in self._st.query(f"SELECT ?n {{ ?r a <{RUN}Run> ; <{RUN}runName> ?n }} LIMIT 1"):
                self.name = check_run_name(sol[0].value)
                self.graph = ox.NamedNode(run_iri(self.name))

    # --- journal
    def pending(self) -> list[Path]:
        """The journal's episodes (`kbs.records.journal`): handed to a recorder, not yet committed."""
        from .journal import pending

        return pending(self.run_dir)

    def recover(self, run: str | None = None) -> int:
        """Commit the journal's episodes (left by a killed run or a stopped recorder) and move their
        files to ``journal/done/``; returns how many. Unreadable files are left where they are and
        raise a `DamagedStoreError` once the others are committed."""
        if self.read_only:
            return 0
        from .replay import replay_journal

        return replay_journal(self, self.name, self.run_dir)

    @property
    def store(self):
        """The underlying `pyoxigraph.Store`."""
        return self._st

    def _check(self, run: str):
        if run != self.name:
            raise UnknownRunError(run, [self.name], str(self.run_dir))

    def runs(self) -> list[str]:
        return [self.name]

    def add_run_quads(self, run: str, ntriples: bytes) -> None:
        import pyoxigraph as ox

        self._check(run)
        if self.read_only:
            raise ReadOnlyError(f"{self.path} is open read-only")
        self._view_store = None
        self._st.load(ntriples, format=ox.RdfFormat.N_TRIPLES, to_graph=self._target, lenient=True)

    def add_episode_quads(self, run: str, episode: int, ntriples: bytes, replace: bool = False) -> None:
        self._check(run)
        if replace:
            self.update(_delete_episode_update(run, episode, in_graph=self.legacy))
        self.add_run_quads(run, ntriples)

    def has_run(self, run: str) -> bool:
        self._check(run)
        return bool(self.query(f"ASK {{ <{run_iri(run)}> a run:Run }}").boolean)

    def episode_numbers(self, run: str) -> list[int]:
        self._check(run)
        r = self.query(f"SELECT ?n {{ ?e run:inRun <{run_iri(run)}> ; run:episodeNumber ?n }}")
        return sorted(int(v[0]) for v in r.values())

    def set_run_end(self, run: str, ntriples: bytes) -> None:
        self._check(run)
        self.update(f"DELETE WHERE {{ <{run_iri(run)}> prov:endedAtTime ?t }}")
        self.add_run_quads(run, ntriples)

    # --- the named-graph view (queries and updates that name graphs)
    def load_into(self, mem) -> None:
        """Add this run to another pyoxigraph store, as its named graph (and any other named graphs)."""
        import pyoxigraph as ox

        if self.legacy:
            mem.load(self._st.dump(format=ox.RdfFormat.N_QUADS), format=ox.RdfFormat.N_QUADS)
            return
        mem.load(
            self._st.dump(format=ox.RdfFormat.N_TRIPLES, from_graph=ox.DefaultGraph()),
            format=ox.RdfFormat.N_TRIPLES,
            to_graph=self.graph,
        )
        for g in self._st.named_graphs():
            mem.load(
                self._st.dump(format=ox.RdfFormat.N_TRIPLES, from_graph=g), format=ox.RdfFormat.N_TRIPLES, to_graph=g
            )

    def _view(self):
        import pyoxigraph as ox

        if self._view_store is None:
            mem = ox.Store()
            self.load_into(mem)
            self._view_store = mem
        return self._view_store

    def _swap_in(self, view) -> None:
        """Make the store hold what the view holds (after an update through the view), atomically.

        The view is bulk-loaded into a new store ``store.new/``, flushed and synced; then the marker
        ``store.swap`` says the new store is complete, ``store/`` is renamed ``store.old/`` and
        ``store.new/`` renamed ``store/``, the marker removed and ``store.old/`` deleted. A process
        killed before the marker leaves the old store (``store.new/`` is discarded when the store is
        next opened), after it the new one (`recover_swap` finishes the renames). The swap holds
        ``store.lock`` (flock), so an open in another process waits for it rather than racing it.
        """
        import gc

        import pyoxigraph as ox

        d = self.run_dir
        new, old, marker = d / SWAP_NEW, d / SWAP_OLD, d / SWAP_MARKER
        with _swap_lock(d):
            _recover_swap_locked(d)  # what an earlier killed update left
            st = ox.Store(str(new))
            try:
                st.bulk_load(
                    view.dump(format=ox.RdfFormat.N_TRIPLES, from_graph=self.graph),
                    format=ox.RdfFormat.N_TRIPLES,
                    to_graph=ox.DefaultGraph(),
                )
                for g in view.named_graphs():
                    if g != self.graph:
                        st.bulk_load(
                            view.dump(format=ox.RdfFormat.N_TRIPLES, from_graph=g),
                            format=ox.RdfFormat.N_TRIPLES,
                            to_graph=g,
                        )
                st.flush()
            finally:
                del st  # closes it (RocksDB)
                gc.collect()
            _fsync_tree(new)
            tmp = d / (SWAP_MARKER + ".tmp")
            with open(tmp, "w") as f:
                f.write(f"{SWAP_NEW}/ is complete: it replaces {STORE_DIR}/ (kbs.records.local.recover_swap)\n")
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, marker)
            _fsync_dir(d)
            self._st = None  # let go of the old store before renaming it
            gc.collect()
            try:
                os.rename(self.path, old)
                os.rename(new, self.path)
                _fsync_dir(d)
                os.unlink(marker)
                _fsync_dir(d)
                shutil.rmtree(old, ignore_errors=True)
            finally:
                if marker.exists():  # a rename failed: finish or undo it as an open would
                    _recover_swap_locked(d)
                self._st = ox.Store(str(self.path))

    def add_episodes(self, run: str, episodes: Sequence[tuple[int, bytes, bool]], bulk: bool = False) -> None:
        if bulk:
            self.add_episodes_bulk(run, episodes)
        else:
            for n, data, replace in episodes:
                self.add_episode_quads(run, n, data, replace=replace)

    def add_episodes_bulk(self, run: str, episodes: Sequence[tuple[int, bytes, bool]]) -> None:
        """Commit several journaled episodes with Oxigraph's bulk loader (SST files written
        directly: no write-ahead log, several times cheaper than transactions on a large store).

        Not one transaction: a process killed inside it may leave part of the batch. The
        episodes' journal files are deleted only after it returns, so the next read-write open
        replays them (each replay first deletes what the episode left): nothing is lost, and a
        reader of a store whose writer died may see a partial episode until then.
        """
        import pyoxigraph as ox

        self._check(run)
        if self.read_only:
            raise ReadOnlyError(f"{self.path} is open read-only")
        # An episode may come twice in one batch: a resumed run's journal leftover and its replay from the
        # checkpoint. The deletes all run before the one load, so only its last recording is loaded (with
        # both, their end times would stand side by side), replacing whatever an earlier batch stored.
        last: dict[int, tuple[bytes, bool]] = {}
        for n, data, replace in episodes:
            last[n] = (data, replace or n in last)
        data = b"".join(d for d, _ in last.values())
        # Refused before it starts (the episodes stay in the journal, as the caller says), rather than
        # RocksDB stalling on ENOSPC: the new table files take about the N-Triples' size (a paper run: 153 MB
        # for 1.2M quads), and as much again while RocksDB compacts them beside the old ones.
        check_free_space(self.path, 2 * len(data), f"committing {len(last)} episode(s) to the run store")
        for n, (_, replace) in last.items():
            if replace:
                self.update(_delete_episode_update(run, n, in_graph=self.legacy))
        self._view_store = None
        self._st.bulk_load(data, format=ox.RdfFormat.N_TRIPLES, to_graph=self._target, lenient=True)

    def query(self, sparql, runs=None, timeout=None, merge=False, allow_service=False) -> Result:
        timeout = check_timeout(timeout)
        for r in runs or ():
            self._check(r)

        def run():
            check_sparql(sparql, allow_service=allow_service)
            return self._evaluate(sparql)

        return _with_deadline(run, timeout, "the query")

    def _evaluate(self, sparql: str) -> Result:
        """Evaluate a query that `check_sparql` let through."""
        if self.legacy:
            return _execute(self._st, sparql, use_default_graph_as_union=True)
        if mentions_graphs(sparql):
            # the run as its named graph, without the view: GRAPH rewritten to the default graph (exact
            # while the store holds no named graph of its own; else, or for FROM and the like, the view)
            text = None if self._has_named_graphs() else graph_free(sparql, self.graph.value)
            if text is not None:
                try:
                    return _execute(self._st, text)
                except QuerySyntaxError:
                    pass  # reported on the text as written, below
            return _execute(self._view(), sparql, use_default_graph_as_union=True)
        return _execute(self._st, sparql)

    def _has_named_graphs(self) -> bool:
        return next(iter(self._st.named_graphs()), None) is not None

    def update(self, sparql: str, timeout: float | None = None, allow_service: bool = False) -> None:
        """Apply a SPARQL Update atomically: in one Oxigraph transaction, or (an update that names
        graphs, evaluated over the named-graph view) by writing a new store and swapping it in
        (`_swap_in`): a process killed at any moment leaves the old store or the new one."""
        if self.read_only:
            raise ReadOnlyError(f"{self.path} is open read-only")
        timeout = check_timeout(timeout)

        def run():
            check_sparql(sparql, allow_service=allow_service, update=True)
            if not self.legacy and mentions_graphs(sparql):
                view = self._view()
                try:
                    view.update(sparql, prefixes=PREFIXES)
                    self._swap_in(view)
                except BaseException:
                    self._view_store = None  # the view may be ahead of the store now
                    raise
            else:
                self._view_store = None
                self._st.update(sparql, prefixes=PREFIXES)  # one transaction

        try:
            _with_deadline(run, timeout, "the update")
        except SyntaxError as e:
            raise syntax_error(e, sparql, update=True) from None
        except OSError as e:
            raise StoreError(f"the update of {self.path} failed: {e}") from None

    def count(self) -> int:
        return len(self._st)

    def export(self, run: str | None, path, format: str = "nquads") -> Path:
        self._check(run or self.name)
        import pyoxigraph as ox

        path = Path(path)
        fmt = _fmt(format)
        src = self._st if self.legacy else self._view()  # quads in the run's named graph
        if fmt == ox.RdfFormat.TRIG:
            src.dump(str(path), format=fmt, prefixes=PREFIXES)
        else:
            src.dump(str(path), format=fmt)
        return path

    def dump_bytes(self) -> bytes:
        """The run as N-Quads, in its named graph."""
        import pyoxigraph as ox

        return (self._st if self.legacy else self._view()).dump(format=ox.RdfFormat.N_QUADS)

    def flush(self):
        if not self.read_only:
            self._st.flush()

    def close(self) -> None:
        """Flush memtables to disk (so a later open does not replay the write-ahead log) and let go."""
        if self._st is not None and not self.read_only:
            try:
                self._st.flush()
            except OSError:
                pass
        self._st = None


def _pending(run_dir: Path) -> list[Path]:
    from .journal import pending

    return pending(run_dir)
