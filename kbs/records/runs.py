"""`kbs runs`: check, rebuild, push and list recorded runs.

    kbs runs list [--runs-dir DIR]                   the runs, with what each holds (cheap: no store opened)
    kbs runs check NAME [--runs-dir DIR] [--store URL]
    kbs runs rebuild NAME [--runs-dir DIR] [--force]
    kbs runs push NAME [--runs-dir DIR] [--store URL]

`check` compares the run's store (the episodes recorded), ``episodes.jsonl`` (the episodes
finished), the checkpoint (the epochs and episodes a `--resume` continues from) and the
journal (episodes waiting to be committed), prints what agrees and what does not with what to
do, and exits 0 when all agree, 5 when the run is damaged (8: its endpoint is down). A journal
file that cannot be read is moved to ``journal/bad/`` so the rest still loads.

`rebuild` writes the store anew from what the run directory still holds: the run's provenance
(``journal/run.json``: config, ontology files and hash, start time; or ``config.toml`` and
``ontology.json`` for runs recorded before it) and every episode file of the journal, committed
(``journal/done/``) or pending, the latest recording of each episode number winning (as in the
store a resumed run leaves). It builds the new store beside the old (``.rebuild/store``) and
swaps it in with a rename; the old store is kept as ``store.damaged-TIME``. It cannot recover an
episode whose journal file is gone (runs recorded before the journal kept committed files, or a
quarantined file), nor what a SPARQL Update wrote into the old store; when the old store still
opens and holds episodes the journal does not, it refuses unless ``--force``.

`push` commits the pending journal to the run's store, or to the endpoint (``--store URL``, by
default the one the run was trained with): after a recorder that stopped or an endpoint that
was down, nothing else is needed.

The checkpoint is inspected without running anything from it: its zip entries' checksums are
verified and its pickle is read by an unpickler that builds no object but dicts, lists and
plain values (every class it names is replaced by an inert stub; tensors are never loaded).
"""

from __future__ import annotations

import json
import os
import pickle
import time
import zipfile
from pathlib import Path

from kbs.errors import EXIT_DAMAGED, EXIT_OK, EXIT_UNAVAILABLE, DamagedRunError, RefusedError, UsageError
from kbs.ontology import ontology_files_in


# ---------------------------------------------------------------------------------------- checkpoint
class _Stub:
    """What a class named in a checkpoint's pickle becomes: inert, it accepts anything."""

    def __init__(self, *args, **kw):
        self.args = args

    def __setstate__(self, state):
        pass

    def __setitem__(self, key, value):
        pass

    def append(self, x):
        pass

    def extend(self, xs):
        pass


class _InertUnpickler(pickle.Unpickler):
    def find_class(self, module, name):
        if (module, name) in (("collections", "OrderedDict"), ("builtins", "dict")):
            return dict
        if (module, name) in (("builtins", "list"),):
            return list
        return type(name, (_Stub,), {})

    def persistent_load(self, pid):
        return _Stub(pid)


def checkpoint_info(path: str | os.PathLike) -> dict:
    """{"epoch": last epoch done (1-based), "episodes": episodes done, "global_step": ...} of a
    checkpoint; a missing, truncated or garbled one raises DamagedRunError naming it."""
    path = Path(path)
    run_dir = path.parent
    hint = (
        f"what to do: `kbs runs check {run_dir.name} --runs-dir {run_dir.parent}`; the run cannot be "
        f"resumed from it: restore {path.name} from a copy, or train again under a new --name"
    )
    try:
        with zipfile.ZipFile(path) as z:
            bad = z.testzip()
            if bad is not None:
                raise DamagedRunError(f"{path} is damaged (entry {bad} fails its checksum)\n  {hint}")
            pkl = next((n for n in z.namelist() if n.endswith("/data.pkl") or n == "data.pkl"), None)
            if pkl is None:
                raise DamagedRunError(f"{path} is not a checkpoint of kbs train (no data.pkl)\n  {hint}")
            state = _InertUnpickler(z.open(pkl)).load()
    except FileNotFoundError:
        raise DamagedRunError(f"{path} is missing\n  {hint}") from None
    except (zipfile.BadZipFile, EOFError, OSError, pickle.UnpicklingError, ValueError, KeyError) as e:
        raise DamagedRunError(f"{path} is truncated or not a checkpoint ({type(e).__name__}: {e})\n  {hint}") from None
    if not isinstance(state, dict) or not isinstance(state.get("episodes"), list) or "epoch" not in state:
        raise DamagedRunError(f"{path} does not hold a kbs train checkpoint\n  {hint}")
    return {
        "epoch": int(state["epoch"]) + 1,
        "episodes": len(state["episodes"]),
        "global_step": state.get("global_step"),
    }


# ---------------------------------------------------------------------------------------- helpers
def _run_dir(name: str, runs_dir: str | os.PathLike) -> Path:
    from kbs.paths import child_dir

    d = child_dir(runs_dir, name, "run name")  # the one check every command uses (symlinks out included)
    if not d.is_dir():
        there = sorted(p.name for p in Path(runs_dir).iterdir() if p.is_dir()) if Path(runs_dir).is_dir() else []
        raise UsageError(f"no run named {name!r} in {runs_dir}; the runs there are: {', '.join(there) or 'none'}")
    if (d / "CURRENT").is_file() and any(d.glob("MANIFEST-*")):  # a run's RocksDB store, not a run
        raise UsageError(
            f"{d} is a run's store, not a run: --runs-dir {d.resolve().parent.parent} {d.resolve().parent.name}"
        )
    return d


def _config(run_dir: Path) -> dict:
    import tomllib

    try:
        return tomllib.loads((run_dir / "config.toml").read_text())
    except (OSError, ValueError):
        return {}


def _store_url(run_dir: Path, store: str | None) -> str:
    from .journal import load_run

    if store:
        return store
    prov = load_run(run_dir) or {}
    return prov.get("store") or str(_config(run_dir).get("store") or "")


def _jsonl_rows(p: Path) -> list[dict]:
    if not p.is_file():
        return []
    rows = []
    for line in p.read_text(errors="replace").splitlines():
        try:
            rows.append(json.loads(line))
        except ValueError:
            break  # a torn last line (a kill mid-write): `--resume` rewrites it
    return rows


def _span(ns) -> str:
    ns = sorted(ns)
    if not ns:
        return "none"
    out, start, prev = [], ns[0], ns[0]
    for n in ns[1:] + [None]:
        if n is not None and n == prev + 1:
            prev = n
            continue
        out.append(str(start) if start == prev else f"{start}-{prev}")
        if n is not None:
            start = prev = n
    return ", ".join(out[:6]) + (", ..." if len(out) > 6 else "")


def _recorded_by_journal(files) -> dict[int, Path]:
    """Episode number -> its latest journal file (a resumed run records the replayed episodes again)."""
    from .journal import episode_of, sequence_of

    out: dict[int, Path] = {}
    for p in sorted(files, key=sequence_of):
        out[episode_of(p)] = p
    return out


def store_locked(store_dir: Path) -> bool:
    """Whether a process holds the store open for writing (RocksDB's fcntl lock on LOCK)."""
    import fcntl

    lock = store_dir / "LOCK"
    if not lock.exists():
        return False
    with open(lock, "rb+") as f:
        try:
            fcntl.lockf(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            return True
        fcntl.lockf(f, fcntl.LOCK_UN)
    return False


# ---------------------------------------------------------------------------------------- check
def check_run(run_dir: str | os.PathLike, *, store: str | None = None, quarantine: bool = True) -> dict:
    """What agrees and what does not in a run directory (see the module doc). Returns
    {"rows": [(what, status, detail)], "todo": [...], "code": exit status, "quarantined": [...]}."""
    from . import journal as J
    from .endpoint import SparqlEndpointStore
    from .errors import StoreError
    from .local import LocalRunStore
    from .stores import is_url

    d = Path(run_dir)
    name = d.name
    rows: list[tuple[str, str, str]] = []
    todo: list[str] = []
    code = EXIT_OK
    where = f" --runs-dir {d.parent}"

    def damaged(what, detail, do=None):
        nonlocal code
        rows.append((what, "DAMAGED", detail))
        if do:
            todo.append(do)
        code = EXIT_DAMAGED if code == EXIT_OK else code

    # the checkpoint
    ck = None
    if (d / "checkpoint.pt").exists():
        try:
            ck = checkpoint_info(d / "checkpoint.pt")
            rows.append(("checkpoint.pt", "ok", f"{ck['epoch']} epoch(s), episodes 1-{ck['episodes']} done"))
        except DamagedRunError as e:
            damaged(
                "checkpoint.pt",
                str(e).splitlines()[0],
                "the checkpoint cannot be read: restore it from a copy, or train again under a new --name "
                "(model.pt, if present, is the final model)",
            )
    else:
        rows.append(("checkpoint.pt", "none", "no epoch finished yet" if not (d / "model.pt").exists() else "absent"))
    # episodes.jsonl
    eps = _jsonl_rows(d / "episodes.jsonl")
    n_ck = ck["episodes"] if ck else None
    detail = f"{len(eps)} episode(s) finished"
    if n_ck is not None and len(eps) > n_ck:
        detail += f"; {len(eps) - n_ck} after the checkpoint (played again by --resume)"
    finished = (d / "summary.json").is_file()
    if n_ck is not None and len(eps) < n_ck and finished:  # no --resume will write it again
        damaged(
            "episodes.jsonl",
            f"{len(eps)} of the finished run's {n_ck} episodes: the file was cut short or edited",
            "every episode is still in the run's store (kbs query); restore episodes.jsonl from a copy",
        )
    else:
        if n_ck is not None and len(eps) < n_ck:
            detail += f"; fewer than the checkpoint's {n_ck} (`--resume` rewrites it from the checkpoint)"
        rows.append(("episodes.jsonl", "ok", detail))
    expected = set(range(1, (n_ck if n_ck is not None else len(eps)) + 1))
    # the journal
    moved = []
    pend = J.pending(d)
    readable = []
    for p in pend:
        try:
            J.read(p)
            readable.append(p)
        except (ValueError, OSError) as e:
            if quarantine:
                dest = J.quarantine(p)
                moved.append(dest)
                damaged("journal", f"{p.name} is unreadable ({e}); moved to {dest.parent}")
            else:
                damaged("journal", f"{p} is unreadable ({e})", f"`kbs runs check {name}{where}` moves it aside")
    if pend and J.load_vocabulary(d) is None:
        damaged(
            "journal",
            f"{d / 'journal' / J.VOCABULARY_FILE} is missing or unreadable: pending episodes cannot be formatted",
        )
    done = J.committed(d)
    # the committed files a rebuild would read (each episode's latest file, pending ones included): read, as it would
    bad_done = []
    for ep_no, p in _recorded_by_journal(done + readable).items():
        if p in readable:
            continue  # (read above)
        try:
            J.read(p)
        except (ValueError, OSError) as e:
            bad_done.append((ep_no, p, e))
    if bad_done:
        ep_no, p, why = bad_done[0]
        more = f" (and {len(bad_done) - 1} more)" if len(bad_done) > 1 else ""
        damaged(
            "journal",
            f"{p} is unreadable ({why}){more}: the store may hold episode {ep_no}, but `kbs runs rebuild` "
            f"could not recover {'it' if len(bad_done) == 1 else 'them'} from the journal",
            "keep the store (do not rebuild it) until the run's journal files are restored from a backup",
        )
    pending_eps = set(_recorded_by_journal(readable))
    journal_eps = set(_recorded_by_journal(done + readable))
    rows.append(
        (
            "journal",
            "ok" if not moved else "quarantined",
            f"{len(readable)} pending (episodes {_span(pending_eps)}), {len(done)} committed file(s) kept, "
            f"{len(J.quarantined(d))} in journal/bad/",
        )
    )
    if readable:
        todo.append(
            f"`kbs runs push {name}{where}` commits the {len(readable)} pending episode(s) (any query of the run also does)"
        )
    # the store
    cfg = _config(d)
    url = _store_url(d, store)
    recorded = None
    if cfg.get("record") is False and not (d / "store").exists():
        rows.append(("store", "none", "the run was trained without recording (record = false)"))
    elif is_url(url):
        try:
            ep = SparqlEndpointStore(url, timeout=10, retries=1)
            recorded = set(ep.episode_numbers(name))
            rows.append(("store", "ok", f"endpoint {url}: episodes {_span(recorded)}"))
        except StoreError as e:
            rows.append(("store", "UNAVAILABLE", f"endpoint {url}: {e}"))
            todo.append(f"start the endpoint, then `kbs runs check {name}{where} --store {url}`")
            code = EXIT_UNAVAILABLE if code == EXIT_OK else code
    else:
        try:
            st = LocalRunStore(d, read_only=True)
            try:
                recorded = set(st.episode_numbers(st.name))
            finally:
                st.close()
            rows.append(("store", "ok", f"{d / 'store'}: episodes {_span(recorded)}"))
        except StoreError as e:
            first = str(e).splitlines()[0]
            if not (d / "store").exists() and not expected and not journal_eps:
                rows.append(("store", "none", "not created yet"))
            else:
                damaged("store", first, f"`kbs runs rebuild {name}{where}` writes it anew from the journal")
    if recorded is not None:
        missing = expected - recorded - pending_eps
        if missing:
            can = missing & journal_eps
            damaged(
                "store vs episodes",
                f"episodes {_span(missing)} finished but are neither in the store nor pending",
                f"`kbs runs rebuild {name}{where}` recovers {len(can)} of them from journal/done/"
                + (f"; {len(missing - can)} have no journal file left and are lost" if missing - can else "")
                if not is_url(url)
                else f"`kbs runs rebuild` rebuilds only embedded stores; {len(missing & journal_eps)} are in journal/done/",
            )
        else:
            extra = recorded - expected
            rows.append(
                (
                    "store vs episodes",
                    "ok",
                    "every finished episode is recorded or pending"
                    + (f"; {len(extra)} after the checkpoint (replaced by --resume)" if extra else ""),
                )
            )
    elif not any(r[0] == "store" and r[1] == "none" for r in rows) and code == EXIT_DAMAGED:
        lost = expected - journal_eps
        if any(r[0] == "store" for r in rows):
            todo.append(
                f"rebuild can recover {len(expected & journal_eps)} of the {len(expected)} finished episodes"
                + (f" ({len(lost)} have no journal file left)" if lost else "")
            )
    return {"rows": rows, "todo": list(dict.fromkeys(todo)), "code": code, "quarantined": moved}


def format_check(name: str, result: dict) -> str:
    rows = result["rows"]
    w0 = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in rows)
    out = [f"run {name}:"]
    out += [f"  {a.ljust(w0)}  {b.ljust(w1)}  {c}" for a, b, c in rows]
    verdict = {EXIT_OK: "all agree", EXIT_DAMAGED: "DAMAGED", EXIT_UNAVAILABLE: "endpoint unavailable"}
    out.append(f"verdict: {verdict.get(result['code'], result['code'])}")
    out += [f"  what to do: {t}" for t in result["todo"]]
    return "\n".join(out)


# ---------------------------------------------------------------------------------------- rebuild
def _provenance(d: Path) -> dict:
    from .journal import load_run

    prov = load_run(d)
    if prov:
        return prov
    cfg = _config(d)
    try:
        onto = json.loads((d / "ontology.json").read_text())
    except (OSError, ValueError):
        onto = {}
    files = onto.get("copies") or [str(p) for p in ontology_files_in(d / "ontologies")]
    return {
        "name": d.name,
        "config": cfg,
        "ontology_files": files,
        "ontology_hash": onto.get("hash", ""),
        "started": None,
    }


def rebuild_run(run_dir: str | os.PathLike, *, force: bool = False, log=print) -> dict:
    """Write the run's store anew from its journal and swap it in (see the module doc). Refused
    (RunBusyError, exit 9) while another process trains or rebuilds the run."""
    from .runlock import lock_run

    with lock_run(run_dir, "rebuilding"):
        return _rebuild_run(Path(run_dir), force=force, log=log)


def _rebuild_run(d: Path, *, force: bool, log) -> dict:
    import shutil

    from . import journal as J
    from .errors import StoreError, StoreLockedError
    from .iris import PROV, _dt_lit
    from .local import STORE_DIR, STORE_MARKER, LocalRunStore
    from .quads import RunRecorder

    name = d.name
    old = d / STORE_DIR
    if old.is_dir() and store_locked(old):
        raise StoreLockedError(f"the run store {old} is open for writing (a run still recording?): stop it first")
    vocab = J.load_vocabulary(d)
    files = J.committed(d) + J.pending(d)
    if vocab is None:
        raise DamagedRunError(
            f"{d / 'journal' / J.VOCABULARY_FILE} is missing or unreadable: the journal's episodes cannot be "
            "formatted, so the store cannot be rebuilt"
        )
    usable, bad = {}, []
    for ep_no, p in _recorded_by_journal(files).items():
        try:
            ep = J.read(p)
            usable[ep_no] = {**ep, "ended_at": J.ended_at(ep, p)}
        except (ValueError, OSError) as e:
            bad.append((p, e))
    old_eps: set[int] = set()
    if old.is_dir():
        try:
            st = LocalRunStore(d, read_only=True)
            old_eps = set(st.episode_numbers(st.name))
            st.close()
        except StoreError:
            pass
    lost = old_eps - set(usable)
    if lost and not force:
        raise RefusedError(
            f"the store {old} still opens and holds episodes {_span(lost)} that the journal has no file for: "
            "a rebuild would lose them (pass --force to rebuild anyway)"
        )
    prov = _provenance(d)
    name = prov.get("name") or name  # the run's own name (its IRIs), even in a renamed directory
    tmp_run = d / ".rebuild"
    shutil.rmtree(tmp_run, ignore_errors=True)
    tmp_run.mkdir()
    st = LocalRunStore(tmp_run, name=name, create=True)
    try:
        files_ok = [f for f in prov.get("ontology_files", []) if Path(f).is_file()]
        rec = RunRecorder(
            st,
            name,
            vocab,
            prov.get("config") or {},
            files_ok,
            prov.get("ontology_hash", ""),
            background=False,
            started=prov.get("started"),
        )
        rec.start()
        for n in sorted(usable):
            rec.record_episode(usable[n])
        stamp = prov.get("ended")  # when the recorder was closed (run.json)
        if not stamp and (d / "model.pt").is_file():  # older runs: when the run wrote its summary
            end = d / "summary.json" if (d / "summary.json").is_file() else d / "model.pt"
            stamp = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(end.stat().st_mtime)) + "Z"
        if stamp:
            st.set_run_end(name, f"<{rec.run}> <{PROV}endedAtTime> {_dt_lit(stamp)} .\n".encode())
        st.flush()
    finally:
        st.close()
    kept = None
    if old.exists():
        kept = d / f"store.damaged-{time.strftime('%Y%m%d-%H%M%S')}"
        os.replace(old, kept)
    os.replace(tmp_run / STORE_DIR, old)
    shutil.rmtree(tmp_run, ignore_errors=True)
    (J.journal_dir(d) / STORE_MARKER).touch()
    for p in J.pending(d):  # now in the new store
        if J.episode_of(p) in usable:
            J.mark_committed(p)
    return {"episodes": sorted(usable), "bad": bad, "kept": kept, "lost": sorted(lost)}


# ---------------------------------------------------------------------------------------- push
def push_run(run_dir: str | os.PathLike, *, store: str | None = None) -> int:
    """Commit the run's pending journal to its store or endpoint; returns how many episodes. Refused
    (RunBusyError, exit 9) while another process trains or rebuilds the run: its recorder commits."""
    from .runlock import lock_run

    with lock_run(run_dir, "pushing"):
        return _push_run(Path(run_dir), store=store)


def _push_run(d: Path, *, store: str | None) -> int:
    from . import journal as J
    from .endpoint import SparqlEndpointStore
    from .local import LocalRunStore
    from .quads import RunRecorder
    from .replay import replay_journal
    from .stores import is_url, open_store

    url = _store_url(d, store)
    if not is_url(url):
        st = open_store(d, recover=False)  # created if the run never had one (its recorder died first)
        assert isinstance(st, LocalRunStore)
        try:
            return st.recover()
        finally:
            st.close()
    files = J.pending(d)
    if not files:
        return 0
    vocab = J.load_vocabulary(d)
    prov = _provenance(d)
    ep = SparqlEndpointStore(url)
    files_ok = [f for f in prov.get("ontology_files", []) if Path(f).is_file()]
    rec = RunRecorder(
        ep, d.name, vocab or {}, prov.get("config") or {}, files_ok, prov.get("ontology_hash", ""), background=False
    )
    rec.start()  # the run's provenance (idempotent), in case the endpoint was down from the start
    return replay_journal(ep, d.name, d, files)


# ---------------------------------------------------------------------------------------- list
def list_runs(runs_dir: str | os.PathLike) -> list[tuple]:
    from . import journal as J
    from .runlock import holder

    d = Path(runs_dir)
    out: list[tuple] = []
    if not d.is_dir():
        return out
    for p in sorted(d.iterdir()):
        if not p.is_dir() or not any((p / f).exists() for f in ("config.toml", "store", "journal")):
            continue
        epochs = len(_jsonl_rows(p / "metrics.jsonl"))
        eps = len(_jsonl_rows(p / "episodes.jsonl"))
        url = _store_url(p, None)
        store = url if url else ("store/" if (p / "store").is_dir() else "-")
        busy = holder(p)
        state = (
            busy.get("what", "training")
            if busy is not None
            else "finished"
            if (p / "model.pt").is_file()
            else ("checkpointed" if (p / "checkpoint.pt").is_file() else "started")
        )
        out.append((p.name, state, epochs, eps, store, len(J.pending(p)), len(J.committed(p))))
    return out


# ---------------------------------------------------------------------------------------- resume
def check_resumable(
    run_dir: str | os.PathLike, *, store: str = "", record: bool = True, checkpoint: bool = True
) -> None:
    """Before `kbs train --resume`: raise DamagedRunError (naming the file and what to do) if the
    checkpoint (unless `checkpoint=False`: the trainer loads it itself, weights-only), the journal
    or the run's embedded store is damaged. Writes nothing."""
    from . import journal as J
    from .errors import DamagedStoreError, StoreError, what_to_do
    from .local import LocalRunStore
    from .stores import is_url

    d = Path(run_dir)
    if checkpoint and (d / "checkpoint.pt").exists():
        checkpoint_info(d / "checkpoint.pt")
    if not record:
        return
    pend = J.pending(d)
    for p in pend:
        try:
            J.read(p)
        except (ValueError, OSError) as e:
            raise DamagedStoreError(f"{e}\n  {what_to_do(d)} (check moves it to journal/bad/)") from None
    if pend and J.load_vocabulary(d) is None:
        raise DamagedStoreError(f"{d / 'journal' / J.VOCABULARY_FILE} is missing or unreadable\n  {what_to_do(d)}")
    if is_url(store):
        return
    try:
        LocalRunStore(d, read_only=True).close()
    except DamagedStoreError:
        raise
    except StoreError:
        pass  # no store yet, and none expected: the recorder creates it
