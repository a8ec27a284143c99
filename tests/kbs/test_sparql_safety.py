"""SPARQL never reaches the network unless asked, `--timeout` bounds all of a query, store errors
carry the exit-code table's codes, and an update that names a graph is atomic under kill -9.

The network probes count the connections a real listener on 127.0.0.1 accepts."""

import json
import math
import random
import shutil
import socket
import subprocess
import sys
import threading
import time

import pytest

from kbs.cli import main
from kbs.errors import EXIT_REFUSED, EXIT_RESOURCES, EXIT_TIMEOUT, EXIT_USAGE, UsageError, exit_code_of
from kbs.records.directory import open_runs
from kbs.records.errors import (
    QuerySyntaxError,
    QueryTimeout,
    QueryTooLargeError,
    ReadOnlyError,
    ServiceRefusedError,
    UnknownRunError,
)
from kbs.records.guard import MAX_QUERY_BYTES, check_timeout, shape
from kbs.records.local import LocalRunStore
from tests.conftest import REPO
from tests.kbs.fixtures import FIXTURE_RUN, fixture_run  # noqa: F401 - a pytest fixture

EMPTY_RESULTS = json.dumps({"head": {"vars": ["s", "p", "o"]}, "results": {"bindings": []}}).encode()


class Listener:
    """A TCP server on 127.0.0.1 that counts the connections it accepts. `hang`: accept and never
    answer; otherwise answer each request with an empty SPARQL JSON result (or a 200 for LOAD)."""

    def __init__(self, hang: bool = False):
        self.hang = hang
        self.count = 0
        self.sock = socket.socket()
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(64)
        self.port = self.sock.getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}/sparql"
        self._held = []
        self._stop = False
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self):
        while not self._stop:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            self.count += 1
            if self.hang:
                self._held.append(conn)
                continue
            try:
                conn.settimeout(2)
                conn.recv(65536)
                conn.sendall(
                    b"HTTP/1.1 200 OK\r\nContent-Type: application/sparql-results+json\r\n"
                    + f"Content-Length: {len(EMPTY_RESULTS)}\r\nConnection: close\r\n\r\n".encode()
                    + EMPTY_RESULTS
                )
            except OSError:
                pass
            finally:
                conn.close()

    def close(self):
        self._stop = True
        self.sock.close()
        for c in self._held:
            c.close()


@pytest.fixture
def listener():
    lst = Listener()
    yield lst
    lst.close()


def cli(capsys, *argv):
    rc = main(["query", *argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def network_queries(url: str) -> list[str]:
    """SERVICE in every query form and nesting, in any case; SERVICE in an update's WHERE."""
    return [
        f"SELECT * {{ SERVICE <{url}> {{ ?s ?p ?o }} }}",
        f"select * {{ ?d a run:Decision . optional {{ {{ select * {{ service <{url}> {{ ?s ?p ?o }} }} }} }} }}",
        f"SELECT * {{ {{ ?s ?p ?o }} UNION {{ SeRvIcE SILENT <{url}> {{ ?s ?p ?o }} }} }}",
        f"ASK {{ FILTER EXISTS {{ SERVICE <{url}> {{ ?s ?p ?o }} }} }}",
        f"CONSTRUCT {{ ?s ?p ?o }} WHERE {{ MINUS {{ ?x ?y ?z }} SERVICE <{url}> {{ ?s ?p ?o }} }}",
        f"DESCRIBE ?s WHERE {{ SERVICE <{url}> {{ ?s ?p ?o }} }}",
        f"PREFIX svc: <{url}> SELECT * {{ SERVICE svc: {{ ?s ?p ?o }} }}",
        f"PREFIX : <{url}> SELECT * {{ SERVICE:x {{ ?s ?p ?o }} }}",  # Oxigraph reads SERVICE :x
        f"SELECT * {{ VALUES ?u {{ <{url}> }} SERVICE ?u {{ ?s ?p ?o }} }}",
    ]


def test_service_and_load_are_refused_without_the_flag_and_nothing_is_sent(fixture_run, listener, capsys):  # noqa: F811
    runs_dir, _ = fixture_run
    base = ["--runs-dir", str(runs_dir)]
    for q in network_queries(listener.url):
        for extra in ([], ["--run", FIXTURE_RUN], ["--allow-update"]):
            rc, out, err = cli(capsys, q, *base, *extra)
            assert rc == EXIT_REFUSED and out == "", (q, extra, rc, err)
            assert "SERVICE" in err and "--allow-service" in err, err
    upd = f"DELETE {{ ?s ?p ?o }} WHERE {{ SERVICE <{listener.url}> {{ ?s ?p ?o }} }}"
    rc, _, err = cli(capsys, upd, *base, "--allow-update")
    assert rc == EXIT_REFUSED and "--allow-service" in err, err
    for extra in ([], ["--allow-update"], ["--allow-service"]):  # LOAD needs both flags
        rc, _, err = cli(capsys, f"LOAD <{listener.url}>", *base, *extra)
        assert rc == EXIT_REFUSED, (extra, err)
        assert ("--allow-update" in err) and ("LOAD" in err or "read-only" in err), err
    rc, _, err = cli(capsys, f"load<{listener.url}> INTO GRAPH <urn:g>", *base, "--allow-update")
    assert rc == EXIT_REFUSED and "--allow-update --allow-service" in err, err
    time.sleep(0.3)
    assert listener.count == 0, f"{listener.count} connections reached the listener"


def test_the_library_refuses_network_by_default(fixture_run, listener):  # noqa: F811
    runs_dir, _ = fixture_run
    runs = open_runs(runs_dir)
    try:
        for q in network_queries(listener.url):
            with pytest.raises(ServiceRefusedError, match="allow-service"):
                runs.query(q)
            with pytest.raises(ServiceRefusedError):
                runs.query(q, runs=[FIXTURE_RUN], timeout=30)
        with pytest.raises(ServiceRefusedError, match="LOAD"):
            runs.update(f"LOAD <{listener.url}>")
        # allowed, SERVICE reaches the listener (its empty answer joins with the run)
        res = runs.query(
            f"SELECT * {{ SERVICE <{listener.url}> {{ ?s ?p ?o }} }}", runs=[FIXTURE_RUN], allow_service=True
        )
        assert res.kind == "select" and res.rows == []
    finally:
        runs.close()
    assert listener.count >= 1


def test_allow_service_reaches_the_listener(fixture_run, listener, capsys):  # noqa: F811
    runs_dir, _ = fixture_run
    q = f"SELECT * {{ SERVICE <{listener.url}> {{ ?s ?p ?o }} }}"
    rc, out, err = cli(capsys, q, "--runs-dir", str(runs_dir), "--run", FIXTURE_RUN, "--allow-service")
    assert rc == 0, err
    assert "(0 rows)" in out
    assert listener.count >= 1


def test_the_letters_in_strings_comments_iris_and_names_are_not_service(fixture_run, capsys):  # noqa: F811
    runs_dir, _ = fixture_run
    for q in (
        "SELECT ?d { ?d a run:Decision } LIMIT 1 # SERVICE <http://127.0.0.1:9/> { }",
        'ASK { BIND("SERVICE <http://127.0.0.1:9/> { ?s ?p ?o }" AS ?x) }',
        "ASK { BIND('''LOAD <http://127.0.0.1:9/>''' AS ?x) }",
        "SELECT ?service ?loaded { ?service <http://example.org/service> ?loaded } LIMIT 1",
        'ASK { BIND("x"@en AS ?l) BIND(<urn:load:service> AS ?i) }',
    ):
        sh = shape(q)
        assert not sh.service and not sh.load, q
        rc, _, err = cli(capsys, q, "--runs-dir", str(runs_dir))
        assert rc == 0, (q, err)


def test_the_lexer_agrees_with_rdflibs_parse_tree():
    """On texts rdflib parses, the lexer finds SERVICE and LOAD exactly where rdflib's syntax tree has them."""
    from kbs.records.guard import _parsed_network_forms
    from tests.kbs.test_query import QUERIES

    texts = (
        [f.read_text() for f in QUERIES.glob("*.rq")]
        + network_queries("http://127.0.0.1:9/")
        + [
            'SELECT * { ?s ?p "service" } # load',
            "LOAD <http://x/y>",
            "LOAD SILENT <http://x/y> INTO GRAPH <urn:g>",
            "INSERT DATA { <urn:a> <urn:b> 'LOAD' }",
        ]
    )
    for t in texts:
        sh = shape(t)
        s2, l2 = _parsed_network_forms(t, sh.form == "update")
        if "SERVICE:x" in t:  # rdflib reads it as a prefixed name; Oxigraph as SERVICE :x
            assert sh.service
            continue
        assert (sh.service, sh.load) == (s2, l2), t


def test_service_and_load_through_an_endpoint_send_nothing(listener, capsys, tmp_path):
    from tests.kbs.test_store import oxigraph_serve

    with oxigraph_serve(tmp_path / "ox") as url:
        for q in network_queries(listener.url)[:4]:
            rc, _, err = cli(capsys, "--store", url, q)
            assert rc == EXIT_REFUSED and "--allow-service" in err, err
        rc, _, err = cli(capsys, "--store", url, "--allow-update", f"LOAD <{listener.url}>")
        assert rc == EXIT_REFUSED and "--allow-service" in err, err
        rc, out, err = cli(capsys, "--store", url, "ASK { ?s ?p ?o }", "--format", "json")
        assert rc == 0 and json.loads(out)["boolean"] is False, err
    time.sleep(0.3)
    assert listener.count == 0


# ---------------------------------------------------------------------- timeouts and limits
def kbs_query(*args, timeout=60):
    t0 = time.monotonic()
    p = subprocess.run(
        [sys.executable, "-m", "kbs", "query", *args], capture_output=True, text=True, timeout=timeout, cwd=REPO
    )
    return p, time.monotonic() - t0


def test_timeout_bounds_a_values_bomb_and_a_hanging_service(fixture_run, tmp_path):  # noqa: F811
    runs_dir, _ = fixture_run
    rows = " ".join(f"({i})" for i in range(60_000))  # ~0.45 MB: two blocks joined, 3.6e9 solutions
    bomb = f"SELECT (COUNT(*) AS ?n) {{ VALUES (?x) {{ {rows} }} VALUES (?y) {{ {rows} }} }}"
    assert len(bomb) < MAX_QUERY_BYTES
    (tmp_path / "bomb.rq").write_text(bomb)
    for extra in ([], ["--run", FIXTURE_RUN]):
        p, dt = kbs_query("-f", str(tmp_path / "bomb.rq"), "--runs-dir", str(runs_dir), "--timeout", "2", *extra)
        assert p.returncode == EXIT_TIMEOUT, p.stderr
        assert dt < 2 + 3, f"the VALUES bomb took {dt:.1f} s with --timeout 2"
        assert "did not finish within 2 s" in p.stderr
    hang = Listener(hang=True)
    try:
        q = f"SELECT * {{ SERVICE <{hang.url}> {{ ?s ?p ?o }} }}"
        p, dt = kbs_query(q, "--runs-dir", str(runs_dir), "--timeout", "2", "--allow-service", "--run", FIXTURE_RUN)
        assert p.returncode == EXIT_TIMEOUT, p.stderr
        assert dt < 2 + 3, f"the hanging SERVICE took {dt:.1f} s with --timeout 2"
        assert hang.count >= 1  # it did reach the listener, which never answered
    finally:
        hang.close()


def test_ctrl_c_ends_a_query_that_has_no_timeout(fixture_run, tmp_path):  # noqa: F811
    """Without --timeout, Ctrl-C still ends a query in the middle of Oxigraph's evaluation (native
    code holding the thread that runs it): exit 130 at once, not when the evaluation returns."""
    import signal

    runs_dir, _ = fixture_run
    rows = " ".join(f"({i})" for i in range(60_000))  # 3.6e9 solutions: minutes of evaluation
    (tmp_path / "bomb.rq").write_text(
        f"SELECT (COUNT(*) AS ?n) {{ VALUES (?x) {{ {rows} }} VALUES (?y) {{ {rows} }} }}"
    )
    p = subprocess.Popen(
        [sys.executable, "-m", "kbs", "query", "-f", str(tmp_path / "bomb.rq"), "--runs-dir", str(runs_dir)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,
    )
    try:
        time.sleep(6)  # (the interpreter's start and the runs' opening: the evaluation is under way)
        assert p.poll() is None, p.communicate()
        p.send_signal(signal.SIGINT)
        t0 = time.monotonic()
        _, err = p.communicate(timeout=20)
        assert time.monotonic() - t0 < 5
        assert p.returncode == 130, err
        assert "interrupted" in err and "Traceback" not in err
    finally:
        if p.poll() is None:
            p.kill()


def test_a_service_that_refuses_the_connection_is_one_error_line(fixture_run):  # noqa: F811
    """An allowed SERVICE whose endpoint is down: the error, and no stray line from the answer's
    iterator dropped on another thread (with and without --timeout, which run the query on others)."""
    runs_dir, _ = fixture_run
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    q = f"SELECT * {{ SERVICE <http://127.0.0.1:{port}/sparql> {{ ?s ?p ?o }} }}"
    for extra in ([], ["--timeout", "20"]):
        p, _ = kbs_query(q, "--runs-dir", str(runs_dir), "--run", FIXTURE_RUN, "--allow-service", *extra)
        assert p.returncode == 1 and p.stderr.startswith("error: the query failed:"), p.stderr
        assert "RuntimeError" not in p.stderr and "Traceback" not in p.stderr and len(p.stderr.splitlines()) == 1


def test_store_option_takes_only_an_endpoint_url(fixture_run, tmp_path, capsys):  # noqa: F811
    """`--store` names an http(s):// endpoint; anything else (a host:port, a file: URL, a run directory)
    is refused with what to use instead, and nothing is created or opened for writing."""
    runs_dir, _ = fixture_run
    run_dir = runs_dir / FIXTURE_RUN
    before = {f.name: f.stat().st_mtime_ns for f in (run_dir / "store").iterdir()}
    for target in ("localhost:7878", "file:///etc/passwd", "not a url", str(tmp_path / "new"), str(run_dir)):
        assert main(["query", "--store", target, "ASK { ?s ?p ?o }"]) == EXIT_USAGE
        err = capsys.readouterr().err
        assert "not an http(s):// endpoint URL" in err and "--runs-dir" in err, err
        assert main(["runs", "push", FIXTURE_RUN, "--runs-dir", str(runs_dir), "--store", target]) == EXIT_USAGE
        capsys.readouterr()
    assert not (tmp_path / "new").exists() and not (REPO / "localhost:7878").exists()
    assert {f.name: f.stat().st_mtime_ns for f in (run_dir / "store").iterdir()} == before


def test_bad_timeouts_are_refused(fixture_run, capsys):  # noqa: F811
    runs_dir, _ = fixture_run
    for t in ("-1", "0", "nan", "inf", "-inf", "soon"):
        assert main(["query", "ASK {}", "--runs-dir", str(runs_dir), f"--timeout={t}"]) == EXIT_USAGE
        assert "--timeout" in capsys.readouterr().err
    for t in (-1, 0, math.nan, math.inf, "5", True):
        with pytest.raises(UsageError):
            check_timeout(t)
    runs = open_runs(runs_dir)
    try:
        with pytest.raises(UsageError):
            runs.query("ASK {}", timeout=-1)
        with pytest.raises(UsageError):
            runs.query("ASK {}", timeout=math.nan)
    finally:
        runs.close()


def test_query_text_size_and_nesting_are_limited(fixture_run, capsys):  # noqa: F811
    runs_dir, _ = fixture_run
    huge = "SELECT * { VALUES ?x { " + " ".join(str(i) for i in range(200_000)) + " } }"
    assert len(huge) > MAX_QUERY_BYTES
    t0 = time.monotonic()
    rc, _, err = cli(capsys, huge, "--runs-dir", str(runs_dir))
    assert rc == EXIT_RESOURCES and "limit is 1,000,000" in err, err
    assert time.monotonic() - t0 < 5
    deep = "SELECT * { " + "{ " * 3000 + "?s ?p ?o" + " }" * 3000 + " }"  # crashed Oxigraph's parser (SIGSEGV)
    rc, _, err = cli(capsys, deep, "--runs-dir", str(runs_dir))
    assert rc == EXIT_RESOURCES and "nests" in err, err
    with pytest.raises(QueryTooLargeError):
        open_runs(runs_dir).query(huge)


def test_store_errors_carry_the_exit_code_table():
    from kbs.records.errors import StoreError

    assert exit_code_of(QuerySyntaxError("x")) == EXIT_USAGE
    assert exit_code_of(UnknownRunError("x", [])) == EXIT_USAGE
    assert exit_code_of(QueryTimeout("x")) == EXIT_TIMEOUT
    assert exit_code_of(ReadOnlyError("x")) == EXIT_REFUSED
    assert exit_code_of(ServiceRefusedError("x")) == EXIT_REFUSED
    assert exit_code_of(QueryTooLargeError("x")) == EXIT_RESOURCES
    for cls in (QuerySyntaxError, UnknownRunError, QueryTimeout, ReadOnlyError, ServiceRefusedError):
        assert issubclass(cls, StoreError)


def test_cli_update_refused_is_exit_6_and_syntax_error_2(fixture_run, capsys):  # noqa: F811
    runs_dir, _ = fixture_run
    rc, _, err = cli(capsys, "INSERT DATA { <urn:a> <urn:b> <urn:c> }", "--runs-dir", str(runs_dir))
    assert rc == EXIT_REFUSED and "--allow-update" in err
    rc, _, err = cli(capsys, "SELECT * { ?s ?p }", "--runs-dir", str(runs_dir))
    assert rc == EXIT_USAGE and "bad SPARQL" in err


# ---------------------------------------------------------------------- atomic updates under kill -9
N_TRIPLES = 60_000
UPDATER = """
import os, sys, time
from kbs.records.local import LocalRunStore
_rename = os.rename
def slow_rename(a, b):  # widen the swap's window (marker, two renames) so that kills land in it
    time.sleep(0.4)
    _rename(a, b)
    time.sleep(0.4)
os.rename = slow_rename
st = LocalRunStore(sys.argv[1])
print("ready", flush=True)
st.update(sys.argv[2])
st.close()
print("done", flush=True)
"""


def _make_store(run_dir, name="killme"):
    import pyoxigraph as ox

    from kbs.records.iris import RUN, run_iri

    g = run_iri(name)
    lines = [f'<{g}> a <{RUN}Run> ; <{RUN}runName> "{name}" .']
    lines += [f'<{g}/d{i}> <{RUN}qValue> "{i}" .' for i in range(N_TRIPLES)]
    (run_dir / "store").mkdir(parents=True)
    st = ox.Store(str(run_dir / "store"))
    st.bulk_load("\n".join(lines).encode(), format=ox.RdfFormat.TURTLE)
    st.flush()
    del st


def _count(run_dir) -> tuple[int, int]:
    st = LocalRunStore(run_dir)
    try:
        n = st.count()
        q = st.query("SELECT (COUNT(*) AS ?n) { ?s ?p ?o }").values()[0][0]
        return n, q
    finally:
        st.close()


def test_an_update_that_names_a_graph_survives_kill_9_at_any_moment(tmp_path):
    """An update through the named-graph view (it rewrites the store) killed at seeded random
    moments leaves the old store or the new one, never a half-written one (before: clear, then
    reload in place: killed in between, the store was left empty)."""
    from kbs.records.iris import run_iri

    base = tmp_path / "base" / "killme"
    _make_store(base)
    old_n = _count(base)[0]
    g = run_iri("killme")
    update = f'INSERT DATA {{ GRAPH <{g}> {{ <urn:x> <urn:p> "added" }} }}'

    def start(run_dir):
        p = subprocess.Popen(
            [sys.executable, "-c", UPDATER, str(run_dir), update],
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        assert p.stdout.readline().strip() == "ready", p.stderr.read()
        return p, time.monotonic()

    # uninterrupted: how long the update takes, and the new count
    full = tmp_path / "full" / "killme"
    shutil.copytree(base, full)
    p, t0 = start(full)
    assert p.wait(120) == 0, p.stderr.read()
    duration = time.monotonic() - t0
    new_n = _count(full)[0]
    assert new_n == old_n + 1
    rng = random.Random(20240807)
    k = 7
    kill_at = [duration * (i + rng.random()) / k for i in range(k)]  # one in each seventh of the update
    seen = []
    for i, when in enumerate(kill_at):
        run_dir = tmp_path / f"k{i}" / "killme"
        shutil.copytree(base, run_dir)
        p, t0 = start(run_dir)
        time.sleep(max(0.0, when - (time.monotonic() - t0)))
        p.kill()
        p.wait(30)
        n, q = _count(run_dir)  # opening the store finishes or rolls back an interrupted swap
        assert n in (old_n, new_n), (
            f"killed at {when:.2f} s of {duration:.2f} s: {n} triples (old {old_n}, new {new_n})"
        )
        assert q == n
        assert not (run_dir.parent / "killme" / "store.new").exists()
        seen.append(n)
    print(f"update {duration:.2f} s; kills at {[round(x, 2) for x in kill_at]} s -> {seen}")


def test_an_interrupted_swap_is_finished_or_rolled_back_when_the_store_opens(tmp_path):
    """Each state a kill can leave between writing store.new/ and deleting store.old/."""
    from kbs.records.local import SWAP_MARKER, SWAP_NEW, SWAP_OLD

    base = tmp_path / "base" / "killme"
    _make_store(base)
    old_n = _count(base)[0]
    newer = tmp_path / "newer" / "killme"
    shutil.copytree(base, newer)
    st = LocalRunStore(newer)
    st.update("INSERT DATA { <urn:x> <urn:p> 'one more' }")  # in place, one transaction
    st.close()
    new_n = old_n + 1

    def state(name, dirs, marker):
        d = tmp_path / name / "killme"
        d.mkdir(parents=True)
        for target, src in dirs.items():
            shutil.copytree(src / "store", d / target)
        if marker:
            (d / SWAP_MARKER).write_text("complete\n")
        return d

    cases = {
        "partial-new": (state("a", {"store": base, SWAP_NEW: newer}, False), old_n),  # before the marker
        "marked": (state("b", {"store": base, SWAP_NEW: newer}, True), new_n),  # marker, no rename yet
        "first-rename": (state("c", {SWAP_OLD: base, SWAP_NEW: newer}, True), new_n),  # store/ missing
        "second-rename": (state("d", {SWAP_OLD: base, "store": newer}, True), new_n),
        "old-left": (state("e", {SWAP_OLD: base, "store": newer}, False), new_n),  # marker gone
    }
    for what, (d, want) in cases.items():
        assert _count(d) == (want, want), what
        assert not any((d / x).exists() for x in (SWAP_NEW, SWAP_OLD, SWAP_MARKER)), what
    # a run whose store/ is missing mid-swap is still listed, and reads the new store
    d = state("f", {SWAP_OLD: base, SWAP_NEW: newer}, True)
    runs = open_runs(d.parent)
    try:
        assert runs.runs() == ["killme"]
        assert runs.query("SELECT (COUNT(*) AS ?n) { ?s ?p ?o }").values() == [(new_n,)]
    finally:
        runs.close()
