"""Damaged runs, `kbs runs check/rebuild/push/list`, and recorder or endpoint failures (issue 8).

Real runs trained by `kbs train`, real RocksDB files damaged, real processes killed, a real
`oxigraph serve`, real sockets that refuse or never answer: no mocks."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from tests.rl.test_train import FAST

REPO = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
COUNT = "SELECT (COUNT(*) AS ?n) { ?e a run:Episode }"


def kbs(*args, cwd, timeout=300, env=None):
    return subprocess.run(
        [sys.executable, "-m", "kbs", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**ENV, **(env or {})},
    )


def with_epochs(n: int) -> list[str]:
    i = FAST.index("--epochs")
    return FAST[: i + 1] + [str(n)] + FAST[i + 2 :]


def clean_error(out, *needles):
    """One clear error: non-zero exit, no traceback, the file and what to do named."""
    assert out.returncode != 0, out.stdout
    assert "Traceback" not in out.stderr, out.stderr
    for n in needles:
        assert n in out.stderr, (n, out.stderr)


def listing(d: Path) -> dict:
    return {p.name: p.stat().st_size for p in d.iterdir()} if d.is_dir() else {}


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """One tiny finished run (2 epochs x 6 episodes), copied by each test as `copy(name)`."""
    base = tmp_path_factory.mktemp("trained")
    out = kbs("train", "--name", "base", "--runs-dir", str(base), *with_epochs(2), cwd=base)
    assert out.returncode == 0, out.stderr
    return base / "base"


def copy_run(src: Path, runs: Path, name: str) -> Path:
    """A copy of a run under another name (its config names its runs_dir and name: rewritten)."""
    d = runs / name
    shutil.copytree(src, d)
    cfg = (d / "config.toml").read_text().splitlines()
    cfg = [
        f'name = "{name}"' if x.startswith("name =") else f'runs_dir = "{runs}"' if x.startswith("runs_dir =") else x
        for x in cfg
    ]
    (d / "config.toml").write_text("\n".join(cfg) + "\n")
    return d


def _largest_sst(store: Path) -> Path:
    return max(store.glob("*.sst"), key=lambda p: p.stat().st_size)


DAMAGE = {
    "CURRENT deleted": (lambda s: (s / "CURRENT").unlink(), "CURRENT"),
    "MANIFEST deleted": (lambda s: next(s.glob("MANIFEST-*")).unlink(), "MANIFEST-"),
    "sst deleted": (lambda s: _largest_sst(s).unlink(), ".sst"),
    "sst truncated": (lambda s: (lambda p: p.write_bytes(p.read_bytes()[:1000]))(_largest_sst(s)), ".sst"),
    "store deleted": (lambda s: shutil.rmtree(s), "store"),
}


@pytest.mark.parametrize("damage", list(DAMAGE))
def test_a_damaged_store_gives_one_clear_error_and_resume_makes_nothing_worse(trained, tmp_path, damage):
    runs = tmp_path / "runs"
    runs.mkdir()
    d = copy_run(trained, runs, "dmg")
    hurt, named = DAMAGE[damage]
    hurt(d / "store")
    before = listing(d / "store")
    q = kbs("query", "--runs-dir", str(runs), "--run", "dmg", COUNT, cwd=tmp_path)
    clean_error(q, named, "kbs runs check dmg", "kbs runs rebuild dmg")
    r = kbs("train", "--resume", "dmg", "--runs-dir", str(runs), cwd=tmp_path)
    clean_error(r, named, "kbs runs check dmg")
    assert listing(d / "store") == before  # no new MANIFEST, no empty store made
    assert (d / "store").exists() == (damage != "store deleted")
    c = kbs("runs", "check", "dmg", "--runs-dir", str(runs), cwd=tmp_path)
    assert c.returncode == 5 and "DAMAGED" in c.stdout and "kbs runs rebuild dmg" in c.stdout, c.stdout + c.stderr
    if damage in ("CURRENT deleted", "store deleted"):
        e = kbs("explain", "--runs-dir", str(runs), "--run", "dmg", "--episode", "2", cwd=tmp_path)
        clean_error(e, named, "kbs runs check dmg")
        b = kbs("runs", "rebuild", "dmg", "--runs-dir", str(runs), cwd=tmp_path)
        assert b.returncode == 0, b.stdout + b.stderr
        assert "12 episode(s)" in b.stdout
        c = kbs("runs", "check", "dmg", "--runs-dir", str(runs), cwd=tmp_path)
        assert c.returncode == 0 and "all agree" in c.stdout, c.stdout
        q = kbs("query", "--runs-dir", str(runs), "--run", "dmg", "--format", "csv", COUNT, cwd=tmp_path)
        assert q.returncode == 0 and q.stdout.split()[-1] == "12", q.stdout + q.stderr


def test_rebuild_writes_the_same_graph_and_keeps_the_old_store(trained, tmp_path):
    from kbs.records.local import LocalRunStore
    from kbs.records.runs import rebuild_run

    runs = tmp_path / "runs"
    runs.mkdir()
    d = copy_run(trained, runs, "base")  # the same name: the same IRIs
    q = "CONSTRUCT { ?s ?p ?o } WHERE { ?s ?p ?o }"
    st = LocalRunStore(d, read_only=True)
    old = {str(t) for t in st.query(q).triples}
    st.close()
    (d / "store" / "CURRENT").unlink()
    for f in (d / "journal").rglob("*.ep"):  # a copy or a restore that did not keep the files' times
        os.utime(f, (1_000_000_000, 1_000_000_000))
    out = rebuild_run(d)
    assert out["episodes"] == list(range(1, 13)) and out["kept"].is_dir() and not out["lost"]
    st = LocalRunStore(d, read_only=True)
    new = {str(t) for t in st.query(q).triples}
    st.close()
    assert new == old  # episode end times are held in the journal files, the start time in run.json
    assert not (d / ".rebuild").exists()


def test_a_cut_committed_journal_file_is_named_by_check(trained, tmp_path):
    """A committed journal file is the store's backup for `kbs runs rebuild`: one cut short is damage
    check names (exit 5), though every query still answers from the store."""
    runs = tmp_path / "runs"
    runs.mkdir()
    d = copy_run(trained, runs, "cut")
    victim = sorted((d / "journal" / "done").glob("*.ep"))[3]
    victim.write_bytes(victim.read_bytes()[:100])
    c = kbs("runs", "check", "cut", "--runs-dir", str(runs), cwd=tmp_path)
    assert c.returncode == 5 and "DAMAGED" in c.stdout and victim.name in c.stdout, c.stdout
    assert "could not recover it" in c.stdout and "all agree" not in c.stdout
    q = kbs("query", "--runs-dir", str(runs), "--run", "cut", "--format", "csv", COUNT, cwd=tmp_path)
    assert q.returncode == 0 and q.stdout.split()[-1] == "12", q.stdout + q.stderr
    # a run's store named as a run
    c = kbs("runs", "check", "store", "--runs-dir", str(d), cwd=tmp_path)
    assert c.returncode == 2 and "is a run's store, not a run" in c.stderr, c.stdout + c.stderr
    # a finished run's episodes.jsonl cut mid-line: no --resume will write it again
    d2 = copy_run(trained, runs, "short")
    eps = d2 / "episodes.jsonl"
    eps.write_bytes(eps.read_bytes()[: len(eps.read_bytes()) // 2])
    c = kbs("runs", "check", "short", "--runs-dir", str(runs), cwd=tmp_path)
    assert c.returncode == 5 and "episodes.jsonl" in c.stdout and "of the finished run's 12 episodes" in c.stdout, (
        c.stdout
    )


def test_a_garbage_journal_file_is_named_then_quarantined_by_check(trained, tmp_path):
    runs = tmp_path / "runs"
    runs.mkdir()
    d = copy_run(trained, runs, "junk")
    bad = d / "journal" / "00000099-e99.ep"
    bad.write_bytes(b"\x00garbage, not a journal episode")
    q = kbs("query", "--runs-dir", str(runs), "--run", "junk", COUNT, cwd=tmp_path)
    clean_error(q, "00000099-e99.ep", "kbs runs check junk")
    r = kbs("train", "--resume", "junk", "--runs-dir", str(runs), cwd=tmp_path)
    clean_error(r, "00000099-e99.ep", "kbs runs check junk")
    c = kbs("runs", "check", "junk", "--runs-dir", str(runs), cwd=tmp_path)
    assert c.returncode == 5 and "journal/bad" in c.stdout, c.stdout
    assert not bad.exists() and (d / "journal" / "bad" / bad.name).is_file()
    c = kbs("runs", "check", "junk", "--runs-dir", str(runs), cwd=tmp_path)
    assert c.returncode == 0, c.stdout
    q = kbs("query", "--runs-dir", str(runs), "--run", "junk", "--format", "csv", COUNT, cwd=tmp_path)
    assert q.returncode == 0 and q.stdout.split()[-1] == "12", q.stderr


def test_a_truncated_checkpoint_is_named_by_resume_and_check(trained, tmp_path):
    runs = tmp_path / "runs"
    runs.mkdir()
    d = copy_run(trained, runs, "ck")
    ck = d / "checkpoint.pt"
    ck.write_bytes(ck.read_bytes()[:5000])
    before = ck.read_bytes()
    r = kbs("train", "--resume", "ck", "--runs-dir", str(runs), cwd=tmp_path)
    clean_error(r, "checkpoint.pt", "truncated", "kbs runs check ck")
    assert ck.read_bytes() == before
    c = kbs("runs", "check", "ck", "--runs-dir", str(runs), cwd=tmp_path)
    assert c.returncode == 5 and "checkpoint.pt" in c.stdout and "DAMAGED" in c.stdout, c.stdout


def test_check_reads_the_checkpoint_without_running_it(trained, tmp_path):
    """The checkpoint's pickle is read by an unpickler that builds no object: a payload that would
    write a file writes nothing."""
    import pickle
    import zipfile

    from kbs.records.runs import checkpoint_info

    info = checkpoint_info(trained / "checkpoint.pt")
    assert info["epoch"] == 2 and info["episodes"] == 12
    marker = tmp_path / "pwned"

    class Payload:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    evil = tmp_path / "evil" / "checkpoint.pt"
    evil.parent.mkdir()
    with zipfile.ZipFile(evil, "w") as z:
        z.writestr("archive/data.pkl", pickle.dumps({"epoch": 0, "episodes": [], "x": Payload()}))
    assert checkpoint_info(evil)["episodes"] == 0
    assert not marker.exists()


def test_opening_an_existing_run_never_creates_a_store_and_the_constructor_does_not_recover(trained, tmp_path):
    from kbs.errors import DamagedRunError
    from kbs.records import journal as J
    from kbs.records.local import LocalRunStore
    from kbs.records.stores import open_store

    runs = tmp_path / "runs"
    runs.mkdir()
    d = copy_run(trained, runs, "lib")
    shutil.rmtree(d / "store")
    with pytest.raises(DamagedRunError, match="kbs runs rebuild lib"):
        open_store(d)
    assert not (d / "store").exists()
    # a pending journal file: the constructor leaves it, open_store commits it
    d2 = copy_run(trained, runs, "pend")
    done = J.committed(d2)
    os.replace(done[-1], d2 / "journal" / done[-1].name)
    st = LocalRunStore(d2)
    assert len(J.pending(d2)) == 1
    st.close()
    st = open_store(d2)
    assert not J.pending(d2) and st.episode_numbers(st.name) == list(range(1, 13))
    st.close()


def test_record_error_is_a_kbs_error():
    from kbs.errors import KbsError
    from kbs.records.errors import RecordError

    assert issubclass(RecordError, KbsError) and issubclass(RecordError, ValueError)


def test_runs_list(trained, tmp_path):
    runs = tmp_path / "runs"
    runs.mkdir()
    copy_run(trained, runs, "one")
    out = kbs("runs", "list", "--runs-dir", str(runs), cwd=tmp_path)
    assert out.returncode == 0 and "one" in out.stdout and "finished" in out.stdout, out.stdout + out.stderr


# ---------------------------------------------------------------------------------------- failures
LONGER = with_epochs(8)


def _children(pid: int) -> list[int]:
    try:
        return [int(x) for x in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


def _recorder_pid(trainer: int) -> int | None:
    for c in _children(trainer):
        try:
            cmd = Path(f"/proc/{c}/cmdline").read_bytes().decode(errors="replace")
        except OSError:
            continue
        if "spawn_main" in cmd and "resource_tracker" not in cmd:
            return c
    return None


def test_a_recorder_killed_alone_does_not_stop_training_and_push_commits_the_backlog(tmp_path):
    from kbs.records import journal as J
    from kbs.records.stores import open_store

    runs = tmp_path / "runs"
    proc = subprocess.Popen(
        [sys.executable, "-m", "kbs", "train", "--name", "rk", "--runs-dir", str(runs), *LONGER],
        cwd=tmp_path,
        env=ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    eps = runs / "rk" / "episodes.jsonl"
    deadline = time.time() + 240
    rec = None
    while time.time() < deadline and proc.poll() is None:
        rec = rec or _recorder_pid(proc.pid)
        if rec and eps.exists() and len(eps.read_text().splitlines()) >= 6:
            break
        time.sleep(0.05)
    assert proc.poll() is None and rec, "the run finished before its recorder could be killed"
    os.kill(rec, signal.SIGKILL)  # the recorder alone
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    d = runs / "rk"
    assert (d / "model.pt").is_file()
    assert "Traceback" not in err and "kbs runs push rk" in err, err
    summary = json.loads((d / "summary.json").read_text())
    assert summary["recording"]["backlog"] == len(J.pending(d)) > 0
    # explain, while another process writes the store (as a recorder still committing after its trainer
    # was killed): not "trained with --no-record?" but where the episode is and what to do
    import pyoxigraph as ox

    last = max(J.episode_of(f) for f in J.pending(d))
    writer = ox.Store(str(d / "store"))
    try:
        ex = kbs("explain", "--runs-dir", str(runs), "--run", "rk", "--episode", str(last), cwd=tmp_path)
    finally:
        del writer
    assert ex.returncode == 2 and "Traceback" not in ex.stderr, ex.stderr
    assert f"episode {last} of run 'rk' is not in its store yet: it is in the journal" in ex.stderr
    assert "its recorder is committing it" in ex.stderr
    p = kbs("runs", "push", "rk", "--runs-dir", str(runs), cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    st = open_store(d, read_only=True)
    assert st.episode_numbers("rk") == list(range(1, 8 * 6 + 1))
    st.close()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def silent_listener():
    """A TCP listener on 127.0.0.1 that accepts connections and never answers."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(64)
    held, stop = [], threading.Event()

    def accept():
        srv.settimeout(0.2)
        while not stop.is_set():
            try:
                held.append(srv.accept()[0])
            except OSError:
                continue

    th = threading.Thread(target=accept, daemon=True)
    th.start()
    try:
        yield f"http://127.0.0.1:{srv.getsockname()[1]}"
    finally:
        stop.set()
        th.join(2)
        for c in held:
            c.close()
        srv.close()


def test_endpoint_requests_are_bounded_and_retried():
    from kbs.errors import EXIT_UNAVAILABLE
    from kbs.records.endpoint import SparqlEndpointStore
    from kbs.records.errors import EndpointUnavailableError

    st = SparqlEndpointStore(f"http://127.0.0.1:{_free_port()}", retries=3)
    t0 = time.monotonic()
    with pytest.raises(EndpointUnavailableError, match="3 tries") as e:
        st.add_run_quads("x", b"")
    assert e.value.exit_code == EXIT_UNAVAILABLE and time.monotonic() - t0 < 10
    with silent_listener() as url:
        st = SparqlEndpointStore(url, timeout=0.5, connect_timeout=0.5, retries=2)
        t0 = time.monotonic()
        with pytest.raises(EndpointUnavailableError, match="did not answer"):
            st.add_run_quads("x", b"")
        assert time.monotonic() - t0 < 5


@pytest.mark.parametrize("endpoint", ["nothing listens", "never answers"])
def test_training_finishes_when_its_endpoint_is_down_and_push_sends_the_backlog_later(tmp_path, endpoint):
    from kbs.records import journal as J
    from tests.kbs.test_store import oxigraph_serve

    runs = tmp_path / "runs"
    small = with_epochs(2)
    env = {"KBS_HTTP_TIMEOUT": "1", "KBS_HTTP_CONNECT_TIMEOUT": "1", "KBS_HTTP_RETRIES": "2"}
    with contextlib.ExitStack() as stack:
        url = (
            f"http://127.0.0.1:{_free_port()}"
            if endpoint == "nothing listens"
            else stack.enter_context(silent_listener())
        )
        t0 = time.monotonic()
        out = kbs("train", "--name", "ep", "--runs-dir", str(runs), "--store", url, *small, cwd=tmp_path, env=env)
        took = time.monotonic() - t0
    assert out.returncode == 0, out.stderr
    assert took < 120
    d = runs / "ep"
    assert (d / "model.pt").is_file() and "Traceback" not in out.stderr
    assert f"kbs runs push ep --runs-dir {runs} --store {url}" in out.stderr, out.stderr
    assert len(J.pending(d)) == 12  # every episode is kept
    with oxigraph_serve(tmp_path / "ox") as live:
        p = kbs("runs", "push", "ep", "--runs-dir", str(runs), "--store", live, cwd=tmp_path)
        assert p.returncode == 0, p.stderr
        assert not J.pending(d)
        from kbs.records.endpoint import SparqlEndpointStore

        st = SparqlEndpointStore(live)
        assert st.episode_numbers("ep") == list(range(1, 13))
        assert st.has_run("ep")
