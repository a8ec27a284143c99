"""The run store: recorded runs as RDF, queried with SPARQL 1.1.

Two kinds of store, one API (`RunStore`):

- embedded (the default, no server): each run has its own on-disk Oxigraph store (pyoxigraph,
  RocksDB) at ``runs/NAME/store/``; to SPARQL the run is the named graph
  ``https://w3id.org/kbs/run/NAME`` (the run's IRI), though the store keeps it as its default
  graph, which halves the indexes written (`LocalRunStore`). `RunsDirectory` is the union of the
  runs of a ``runs/`` directory, each run a named graph.
- external: ``open_store("http://host:port")`` talks to a SPARQL 1.1 endpoint — queries with
  the SPARQL 1.1 Protocol (``URL/query``), changes with SPARQL 1.1 Update (``URL/update``), each
  episode posted to the run's graph with the Graph Store Protocol (``URL/store?graph=G``):
  Oxigraph's ``oxigraph serve`` layout. Other servers: pass the three URLs to
  `SparqlEndpointStore`.

    from kbs.store import open_store, open_runs, export
    st = open_store("runs/demo")                        # one run, read-write
    st.query("SELECT (COUNT(*) AS ?n) { ?d a run:Decision }").rows
    runs = open_runs("runs")                            # every run under runs/, read-only
    runs.query(q, runs=["a", "b"], timeout=10)
    export("runs/demo", "demo.nq", "nquads")            # or "trig": for Fuseki, GraphDB, ...

Queries see our prefixes predeclared (act:, st:, pu:, run:, prov:, rdf:, rdfs:, xsd:, owl:),
and the union of the selected runs as their default graph (``GRAPH ?g {...}`` names the run).

Querying several embedded runs: each run's store is opened read-only. A query whose solutions
are per run — no aggregate, GROUP BY, HAVING, ORDER BY, LIMIT/OFFSET, DISTINCT or REDUCED, none
of which can be computed run by run — is evaluated on each store and the solutions are
concatenated in run order; this is exactly what the union of the runs as one dataset would
give, because every resource a run describes (cells, predators, decisions, ...) has an IRI of
its own run (``https://w3id.org/kbs/run/NAME/...``), so no solution joins triples of two runs.
(The one shared subject is an ontology file's content-hash IRI, described identically by every
run that used it.) Any other query is evaluated once over an in-memory dataset holding the
selected runs (exact, at the cost of copying them: about 1 s per million quads). Pass
``merge=True`` to always do that.

Cost (benchmarks/bench_store.py, bench_train.py; this project's 2-core machine): a decision is
~13 quads (see `kbs.record`), so a full paper-preset run (500 episodes, ~150k decisions) is ~2M
quads. Formatting costs under 1 us a quad; Oxigraph's bulk loader commits ~170k quads per CPU
second into a named graph (RocksDB writes six indexes per quad; a transaction is ~3x slower),
and the store takes ~280 B a quad on disk. `kbs train` therefore never formats or commits in
its training loop: it writes each finished episode to the run's journal and a recorder process
at low priority on the other core does the rest (`kbs.record.RecorderProcess`); a run waits at
its end only for the episodes of its last moments.

Durability of the embedded store: see `kbs.record`. The journal in ``runs/NAME/journal/``
holds episodes handed to the recorder but not yet committed (`kbs.journal`), and the functions
that open a store for writing (`open_store`, `RunsDirectory.store_of`, `export`) commit it
(`LocalRunStore.recover`; constructing a `LocalRunStore` never does).

Damage: opening an existing run's store never creates one, and never opens a store whose
RocksDB files are missing or cut short (RocksDB would write a new MANIFEST over them): a
`DamagedStoreError` (exit 5) names the file and what to do (`kbs runs check NAME`,
`kbs runs rebuild NAME`; see `kbs.runs`). A store is created only for a new run: a run
directory with a checkpoint, episodes or committed journal files had one.

Endpoints: every request has a connect timeout and a read timeout (`SparqlEndpointStore`,
defaults from ``KBS_HTTP_CONNECT_TIMEOUT`` = 10 s and ``KBS_HTTP_TIMEOUT`` = 60 s), and the
recorder's Graph Store Protocol POSTs (idempotent: RDF graphs are sets) are tried
``KBS_HTTP_RETRIES`` = 3 times with backoff; a request never reached the server (refused,
connect timeout) is tried again the same way.
"""

from __future__ import annotations

import contextlib
import http.client
import json
import os
import re
import shutil
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from .errors import (
    EXIT_REFUSED,
    EXIT_TIMEOUT,
    EXIT_UNAVAILABLE,
    EXIT_USAGE,
    DamagedRunError,
    KbsError,
    RefusedError,
    UsageError,
)
from .record import RUN, RUN_DATA, check_run_name, run_iri
from .sparql_guard import RDFLIB_CHECK_MAX_CHARS, Shape, check_timeout, shape
from .sparql_guard import QueryTooLargeError as QueryTooLargeError  # a ResourceLimitError (exit 7), raised here too

PREFIXES = {
    "act": "https://w3id.org/kbs/action#",
    "st": "https://w3id.org/kbs/state#",
    "pu": "https://w3id.org/kbs/pursuit#",
    "run": RUN,
    "prov": "http://www.w3.org/ns/prov#",
    "rdf": "http://www.w3.org/1999/02/22-rdf-syntax-ns#",
    "rdfs": "http://www.w3.org/2000/01/rdf-schema#",
    "xsd": "http://www.w3.org/2001/XMLSchema#",
    "owl": "http://www.w3.org/2002/07/owl#",
}
STORE_DIR = "store"
from .journal import JOURNAL_DIR as PENDING_DIR  # noqa: E402  (runs/NAME/journal/)


# ---------------------------------------------------------------------------------------- errors
class StoreError(KbsError):
    """A store that cannot be opened or written."""


class DamagedStoreError(StoreError, DamagedRunError):
    """A run's store, or its journal, is damaged (exit 5): the message names the file and what to do."""


class StoreLockedError(StoreError):
    """The store is open for writing by another process (a run still recording)."""


class EndpointUnavailableError(StoreError):
    """A SPARQL endpoint that cannot be reached, or does not answer in time (exit 8)."""

    exit_code = EXIT_UNAVAILABLE


def what_to_do(run_dir: str | os.PathLike) -> str:
    """The commands that diagnose and repair a damaged run (named with its runs directory)."""
    d = Path(run_dir)
    where = "" if d.parent.name == "runs" and not d.parent.is_absolute() else f" --runs-dir {d.parent}"
    return (
        f"what to do: `kbs runs check {d.name}{where}` shows what agrees and what does not; "
        f"`kbs runs rebuild {d.name}{where}` writes the store anew from the run's journal"
    )


_DAMAGED_FILE = re.compile(r"([^\s:]+?(?:\.sst|\.log|MANIFEST-\d+|CURRENT|OPTIONS-\d+))\b")


def check_store_files(path: str | os.PathLike) -> None:
    """Refuse a store directory RocksDB would misread or rewrite: CURRENT missing, empty or cut
    short, or naming a MANIFEST that is not there (opening it for writing would write a new
    MANIFEST, and the store's data would be lost for good)."""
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


class QuerySyntaxError(StoreError, UsageError):
    """A SPARQL text that does not parse; ``line`` and ``column`` are 1-based."""

    exit_code = EXIT_USAGE

    def __init__(self, message: str, query: str = "", line: int | None = None, column: int | None = None):
        self.detail, self.query, self.line, self.column = message, query, line, column
        super().__init__(self.render())

    def render(self) -> str:
        if self.line is None:
            return f"bad SPARQL: {self.detail}"
        out = f"bad SPARQL at line {self.line}, column {self.column}: {self.detail}"
        lines = self.query.splitlines()
        if 1 <= self.line <= len(lines):
            src = lines[self.line - 1]
            out += f"\n  {self.line:>4} | {src}\n       | {' ' * max(0, (self.column or 1) - 1)}^"
        return out


class UnknownRunError(StoreError, UsageError):
    exit_code = EXIT_USAGE

    def __init__(self, name: str, known: Sequence[str], where: str = ""):
        self.name, self.known = name, list(known)
        there = ", ".join(self.known) if self.known else "none"
        super().__init__(f"no run named {name!r}{' in ' + where if where else ''}; the runs there are: {there}")


class QueryTimeout(StoreError):
    """A query or update that did not finish within its timeout (exit 3)."""

    exit_code = EXIT_TIMEOUT


class ReadOnlyError(StoreError, RefusedError):
    """An update of a store opened read-only, or given where only queries are allowed (exit 6)."""

    exit_code = EXIT_REFUSED


class ServiceRefusedError(StoreError, RefusedError):
    """A SERVICE or LOAD (network access) that was not allowed (exit 6)."""

    exit_code = EXIT_REFUSED


_POS = re.compile(r"error at (\d+):(\d+):\s*(.*)", re.S)
_POS2 = re.compile(r"line (\d+) column (\d+):?\s*(.*)", re.S)


def syntax_error(e: Exception, text: str, update: bool = False) -> QuerySyntaxError:
    """A QuerySyntaxError for pyoxigraph's SyntaxError on `text`, with the best position we have.

    Oxigraph's parser reports the furthest point it reached (often the end of the text);
    rdflib's parser (pyparsing) points at the start of the construct that fails, which is
    closer to the mistake, so its position is used when it also rejects the text.
    """
    msg = str(e.args[0] if e.args else e)
    line = col = None
    detail = msg
    for rx in (_POS, _POS2):
        m = rx.search(msg)
        if m:
            line, col, detail = int(m.group(1)), int(m.group(2)), m.group(3).strip()
            break
    if "Prefix not found" in detail:
        declared = set(PREFIXES) | {m.group(1) for m in re.finditer(r"PREFIX\s+([\w.-]*):", text, re.I)}
        body = _STRIP.sub(lambda m: " " * len(m.group(0)), text)
        for m in re.finditer(r"(?<![\w?$:])([A-Za-z][\w.-]*)?:[\w-]*", body):
            if (m.group(1) or "") not in declared:
                before = text[: m.start()]
                line, col = before.count("\n") + 1, m.start() - (before.rfind("\n") + 1) + 1
                return QuerySyntaxError(
                    f"unknown prefix {(m.group(1) or '')}: (predeclared: {', '.join(p + ':' for p in PREFIXES)})",
                    text,
                    line,
                    col,
                )
        detail = "unknown prefix"
    detail = detail.splitlines()[0] if detail else detail
    if len(detail) > 160:
        detail = detail[:160].rsplit(",", 1)[0] + ", ..."
    try:
        from rdflib.plugins.sparql.parser import parseQuery, parseUpdate

        if len(text) <= RDFLIB_CHECK_MAX_CHARS:  # pure Python: slow on long texts
            (parseUpdate if update else parseQuery)(text)
    except Exception as pe:  # noqa: BLE001 - pyparsing's ParseException and friends
        ln, cl = getattr(pe, "lineno", None), getattr(pe, "col", None)
        if isinstance(ln, int) and isinstance(cl, int):
            near = ""
            src = text.splitlines()[ln - 1] if 0 < ln <= len(text.splitlines()) else ""
            tok = re.match(r"\S+", src[cl - 1 :]) if src else None
            if tok:
                near = f"near {tok.group(0)[:30]!r}: "
            line, col, detail = ln, cl, near + detail
    return QuerySyntaxError(detail, text, line, col)


# ---------------------------------------------------------------------------------------- results
@dataclass
class Result:
    """A query's answer: ``kind`` is "select" (variables, rows of pyoxigraph terms or None),
    "ask" (boolean) or "graph" (triples)."""

    kind: str
    variables: list[str] = field(default_factory=list)
    rows: list[tuple] = field(default_factory=list)
    boolean: bool | None = None
    triples: list = field(default_factory=list)
    note: str = ""

    def __len__(self):
        return len(self.rows) if self.kind == "select" else len(self.triples)

    def values(self) -> list[tuple]:
        """Rows as plain Python values (ints, floats, bools, strings; IRIs as strings)."""
        return [tuple(python_value(t) for t in r) for r in self.rows]

    def column(self, name: str) -> list:
        i = self.variables.index(name)
        return [python_value(r[i]) for r in self.rows]

    # --- SPARQL 1.1 results formats
    def to_json(self) -> dict:
        if self.kind == "ask":
            return {"head": {}, "boolean": bool(self.boolean)}
        bindings = []
        for r in self.rows:
            b = {}
            for v, t in zip(self.variables, r):
                if t is not None:
                    b[v] = term_json(t)
            bindings.append(b)
        return {"head": {"vars": list(self.variables)}, "results": {"bindings": bindings}}

    def serialize(self, fmt: str = "table") -> str:
        import pyoxigraph as ox

        if self.kind == "graph":
            return ox.serialize(self.triples, format=ox.RdfFormat.N_TRIPLES).decode() if self.triples else ""
        if fmt == "table":
            if self.kind == "ask":
                return "true" if self.boolean else "false"
            return format_table(self.variables, self.rows)
        if fmt not in ("json", "csv", "tsv"):
            raise ValueError(f"unknown results format {fmt!r} (table, csv, tsv, json)")
        data = json.dumps(self.to_json()).encode()
        if fmt == "json" or self.kind == "ask" and fmt != "json":
            if self.kind == "ask" and fmt != "json":
                return "true" if self.boolean else "false"
            return (
                ox.parse_query_results(data, format=ox.QueryResultsFormat.JSON)
                .serialize(format=ox.QueryResultsFormat.JSON)
                .decode()
            )
        f = ox.QueryResultsFormat.CSV if fmt == "csv" else ox.QueryResultsFormat.TSV
        return ox.parse_query_results(data, format=ox.QueryResultsFormat.JSON).serialize(format=f).decode()


def term_json(t) -> dict:
    import pyoxigraph as ox

    if isinstance(t, ox.NamedNode):
        return {"type": "uri", "value": t.value}
    if isinstance(t, ox.BlankNode):
        return {"type": "bnode", "value": t.value}
    if isinstance(t, ox.Literal):
        d = {"type": "literal", "value": t.value}
        if t.language:
            d["xml:lang"] = t.language
        elif t.datatype.value != "http://www.w3.org/2001/XMLSchema#string":
            d["datatype"] = t.datatype.value
        return d
    return {"type": "literal", "value": str(t)}


_XSD = "http://www.w3.org/2001/XMLSchema#"
_INTS = {
    _XSD + x
    for x in (
        "integer",
        "int",
        "long",
        "short",
        "byte",
        "nonNegativeInteger",
        "positiveInteger",
        "negativeInteger",
        "nonPositiveInteger",
        "unsignedInt",
        "unsignedLong",
    )
}


def python_value(t):
    import pyoxigraph as ox

    if t is None:
        return None
    if isinstance(t, ox.Literal):
        dt = t.datatype.value
        try:
            if dt in _INTS:
                return int(t.value)
            if dt in (_XSD + "double", _XSD + "float", _XSD + "decimal"):
                v = t.value
                return float({"INF": "inf", "-INF": "-inf", "NaN": "nan"}.get(v, v))
            if dt == _XSD + "boolean":
                return t.value in ("true", "1")
        except ValueError:
            pass
        return t.value
    return t.value


def short(t) -> str:
    import pyoxigraph as ox

    if t is None:
        return ""
    if isinstance(t, ox.NamedNode):
        v = t.value
        for p, ns in PREFIXES.items():
            if v.startswith(ns) and re.fullmatch(r"[A-Za-z_][\w.-]*", v[len(ns) :] or "-"):
                return f"{p}:{v[len(ns) :]}"
        if v.startswith(RUN_DATA):
            return "<…/" + v[len(RUN_DATA) :] + ">"
        return f"<{v}>"
    if isinstance(t, ox.BlankNode):
        return f"_:{t.value}"
    if isinstance(t, ox.Literal):
        if t.language:
            return f"{t.value}@{t.language}"
        return t.value
    return str(t)


def format_table(variables: Sequence[str], rows: Sequence[tuple]) -> str:
    cells = [[short(x) for x in r] for r in rows]
    head = [f"?{v}" for v in variables]
    widths = [max([len(h)] + [len(c[i]) for c in cells]) for i, h in enumerate(head)]
    line = lambda r: "  ".join(x.ljust(w) for x, w in zip(r, widths)).rstrip()  # noqa: E731
    out = [line(head), "  ".join("-" * w for w in widths)] + [line(c) for c in cells]
    out.append(f"({len(rows)} row{'s' if len(rows) != 1 else ''})")
    return "\n".join(out)


# ---------------------------------------------------------------------------------------- query text
_STRIP = re.compile(
    r'"""[\s\S]*?"""|\'\'\'[\s\S]*?\'\'\'|"(?:[^"\\\n]|\\.)*"|\'(?:[^\'\\\n]|\\.)*\'|<[^<>"\s{}|^`\\]*>|#[^\n]*'
)
_GLOBAL = re.compile(
    r"\b(GROUP\s+BY|ORDER\s+BY|LIMIT|OFFSET|DISTINCT|REDUCED|HAVING|COUNT|SUM|AVG|MIN|MAX|SAMPLE|"
    r"GROUP_CONCAT)\b",
    re.I,
)


def is_per_run(sparql: str) -> bool:
    """True if the query's solutions can be computed run by run and concatenated (see module doc)."""
    body = _STRIP.sub(" ", sparql)
    return not _GLOBAL.search(body)


def _query_form(sparql: str) -> str:
    """select | ask | graph | update, from the text's first keyword (`kbs.sparql_guard`); runs nothing."""
    return shape(sparql).form


def check_sparql(sparql: str, *, allow_service: bool = False, update: bool = False) -> Shape:
    """The text's `Shape`, after refusing what it may not do: a text too long or too deeply nested
    (QueryTooLargeError), SERVICE or LOAD unless `allow_service` (ServiceRefusedError), an update
    where a query is expected (ReadOnlyError). Runs nothing, so nothing reaches the network."""
    sh = shape(sparql)
    if sh.load and not allow_service:
        raise ServiceRefusedError(
            "this SPARQL Update uses LOAD, which fetches a document over the network; refused unless "
            "asked: `kbs query --allow-update --allow-service` (update(..., allow_service=True))"
        )
    if sh.service and not allow_service:
        raise ServiceRefusedError(
            "this SPARQL uses SERVICE, which sends the query to another endpoint over the network; "
            "refused unless asked: `kbs query --allow-service` (query(..., allow_service=True))"
        )
    if sh.form == "update" and not update:
        raise ReadOnlyError(
            "this is a SPARQL Update, and queries are read-only (use update(), or `kbs query --allow-update`)"
        )
    return sh


def _local_syntax_check(sparql: str, sh: Shape) -> None:
    """Parse the text with Oxigraph (line and column of a mistake) before sending it to an endpoint:
    evaluated on an empty in-memory store, so only for a text without SERVICE or LOAD."""
    import pyoxigraph as ox

    if sh.service or sh.load:
        return
    try:
        if sh.form == "update":
            ox.Store().update(sparql, prefixes=PREFIXES)
        else:
            ox.Store().query(sparql, prefixes=PREFIXES)
    except SyntaxError as e:
        raise syntax_error(e, sparql, update=sh.form == "update") from None
    except Exception:  # noqa: BLE001 - an evaluation error: the endpoint will say it again
        pass


def _execute(store, sparql: str, **kw) -> Result:
    """store.query(...) materialized; Oxigraph's SyntaxError and OSError as our errors."""
    try:
        return _materialize(store.query(sparql, prefixes=PREFIXES, **kw))
    except SyntaxError as e:
        raise syntax_error(e, sparql) from None
    except OSError as e:
        raise StoreError(f"the query failed: {e}") from None


def _materialize(r) -> Result:
    import pyoxigraph as ox

    if isinstance(r, ox.QuerySolutions):
        vs = [v.value for v in r.variables]
        rows = [tuple(s[i] for i in range(len(vs))) for s in r]
        return Result("select", vs, rows)
    if isinstance(r, ox.QueryBoolean):
        return Result("ask", boolean=bool(r))
    return Result("graph", triples=list(r))


def _with_deadline(fn, timeout: float | None, what: str):
    """Run fn() (which releases the GIL in pyoxigraph) with a wall-clock limit."""
    if timeout is None:
        return fn()
    box: dict = {}

    def work():
        try:
            box["v"] = fn()
        except BaseException as e:  # noqa: BLE001 - re-raised in the caller
            box["e"] = e

    th = threading.Thread(target=work, name="kbs-query", daemon=True)
    th.start()
    th.join(timeout)
    if th.is_alive():
        raise QueryTimeout(f"{what} did not finish within {timeout:g} s (--timeout)")
    if "e" in box:
        raise box["e"]
    return box["v"]


# ---------------------------------------------------------------------------------------- the API
class RunStore:
    """What every store offers (see `LocalRunStore`, `RunsDirectory`, `SparqlEndpointStore`)."""

    run_dir: Path | None = None

    def runs(self) -> list[str]:
        raise NotImplementedError

    def query(
        self,
        sparql: str,
        runs: Sequence[str] | None = None,
        timeout: float | None = None,
        merge: bool = False,
        allow_service: bool = False,
    ) -> Result:
        """Evaluate a SPARQL query. `timeout` (seconds, positive and finite) bounds all of it:
        the checks, opening the runs, building their union, evaluating. SERVICE is refused unless
        `allow_service` (`check_sparql`). A timed-out query leaves its worker thread to finish."""
        raise NotImplementedError

    def update(self, sparql: str, timeout: float | None = None, allow_service: bool = False) -> None:
        """Apply a SPARQL Update atomically (LOAD and SERVICE refused unless `allow_service`)."""
        raise NotImplementedError

    def add_run_quads(self, run: str, ntriples: bytes) -> None:
        """Add triples to the run's named graph (one transaction)."""
        raise NotImplementedError

    def add_episodes(self, run: str, episodes: Sequence[tuple[int, bytes, bool]], bulk: bool = False) -> None:
        """Add several episodes' N-Triples ``(number, data, replace)``; `bulk` lets a local store
        use its bulk loader (see `LocalRunStore.add_episodes_bulk`)."""
        for n, data, replace in episodes:
            self.add_episode_quads(run, n, data, replace=replace)

    def add_episode_quads(self, run: str, episode: int, ntriples: bytes, replace: bool = False) -> None:
        """Add one episode's N-Triples to the run's named graph in one transaction; with `replace`
        first remove what an earlier recording of that episode number left."""
        raise NotImplementedError

    def has_run(self, run: str) -> bool:
        g = run_iri(run)
        return bool(self.query(f"ASK {{ GRAPH <{g}> {{ <{g}> a run:Run }} }}", runs=None).boolean)

    def episode_numbers(self, run: str) -> list[int]:
        g = run_iri(run)
        r = self.query(f"SELECT ?n {{ GRAPH <{g}> {{ ?e run:inRun <{g}> ; run:episodeNumber ?n }} }}", runs=None)
        return sorted(int(v[0]) for v in r.values())

    def set_run_end(self, run: str, ntriples: bytes) -> None:
        g = run_iri(run)
        self.update(f"DELETE WHERE {{ GRAPH <{g}> {{ <{g}> prov:endedAtTime ?t }} }}")
        self.add_run_quads(run, ntriples)

    def export(self, run: str, path: str | os.PathLike, format: str = "nquads") -> Path:
        raise NotImplementedError

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _delete_episode_update(run: str, episode: int, in_graph: bool = True) -> str:
    """Delete what a recording of this episode left: the episode, its steps, their decisions and
    captures, and the decisions' attended entities (shared individuals stay: other episodes use them).
    `in_graph=False`: the run is the store's default graph (an embedded run store)."""
    g = run_iri(run)
    e = f"{g}/e{int(episode)}"
    body = (
        f"{{ BIND(<{e}> AS ?s) ?s ?p ?o }} UNION {{ ?s run:inEpisode <{e}> . ?s ?p ?o }} UNION "
        f"{{ ?t run:inEpisode <{e}> . ?s run:inStep ?t . ?s ?p ?o }} UNION "
        f"{{ ?t run:inEpisode <{e}> . ?d run:inStep ?t . ?d run:observes ?s . ?s ?p ?o }}"
    )
    if not in_graph:
        return f"DELETE {{ ?s ?p ?o }} WHERE {{ {body} }}"
    return f"DELETE {{ GRAPH <{g}> {{ ?s ?p ?o }} }} WHERE {{ GRAPH <{g}> {{ {body} }} }}"


_NOT_KEYWORDS = re.compile(
    r'"""[\s\S]*?"""|\'\'\'[\s\S]*?\'\'\'|"(?:[^"\\\n]|\\.)*"|\'(?:[^\'\\\n]|\\.)*\''
    r'|<[^<>"{}|^`\\\s]*>|#[^\n]*'
    r"|[?$]\w+|[A-Za-z_][\w.-]*:[\w.:%-]*|:[\w.:%-]+"
)  # and variables, prefixed names
_GRAPH_WORDS = re.compile(r"\b(GRAPH|FROM|USING|WITH)\b", re.I)


def mentions_graphs(sparql: str) -> bool:
    """Whether a query or update names graphs (the keywords GRAPH, FROM, USING or WITH; not inside
    strings, IRIs, comments, variable names such as ?from, or prefixed names such as ex:graph)."""
    return bool(_GRAPH_WORDS.search(_NOT_KEYWORDS.sub(" ", sparql)))


def _fmt(format: str):
    import pyoxigraph as ox

    f = format.lower().replace("-", "")
    if f in ("nquads", "nq"):
        return ox.RdfFormat.N_QUADS
    if f in ("trig",):
        return ox.RdfFormat.TRIG
    raise ValueError(f"unknown export format {format!r}: nquads or trig")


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
    a query or update that names graphs (GRAPH, FROM, USING, WITH) is evaluated over an in-memory
    view holding the run in that named graph (exact; it costs a copy of the run, ~1 s per million
    triples, and an update through it writes a new store and swaps it in, see `_swap_in`); any
    other reads the store directly.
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

        self.run_dir = Path(run_dir)
        self.name = check_run_name(name or self.run_dir.resolve().name)
        self.path = self.run_dir / STORE_DIR
        self.read_only = read_only
        self.graph = ox.NamedNode(run_iri(self.name))
        self._lock = threading.Lock()
        self._view_store = None
        self._st = None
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
            recover_swap(self.run_dir)  # an update killed while swapping in its new store
        except OSError as e:
            raise StoreError(f"an update of {self.path} was interrupted and cannot be finished: {e}") from None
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
        """The journal's episodes (`kbs.journal`): handed to a recorder, not yet committed."""
        from .journal import pending

        return pending(self.run_dir)

    def recover(self, run: str | None = None) -> int:
        """Commit the journal's episodes (left by a killed run or a stopped recorder) and move their
        files to ``journal/done/``; returns how many. Unreadable files are left where they are and
        raise a `DamagedStoreError` once the others are committed."""
        if self.read_only:
            return 0
        from .record import replay_journal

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
                f.write(f"{SWAP_NEW}/ is complete: it replaces {STORE_DIR}/ (kbs.store.recover_swap)\n")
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
        for n, _, replace in episodes:
            if replace:
                self.update(_delete_episode_update(run, n, in_graph=self.legacy))
        self._view_store = None
        self._st.bulk_load(
            b"".join(d for _, d, _ in episodes), format=ox.RdfFormat.N_TRIPLES, to_graph=self._target, lenient=True
        )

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
            return _execute(self._view(), sparql, use_default_graph_as_union=True)
        return _execute(self._st, sparql)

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


class RunsDirectory(RunStore):
    """Every run under a ``runs/`` directory, each a named graph; stores opened read-only, lazily."""

    def __init__(self, runs_dir: str | os.PathLike = "runs", *, recover: bool = True):
        self.runs_dir = Path(runs_dir)
        self._open: dict[str, LocalRunStore] = {}
        self._recover = recover

    def runs(self) -> list[str]:
        if not self.runs_dir.is_dir():
            return []
        return sorted(
            p.name
            for p in self.runs_dir.iterdir()
            if p.is_dir() and ((p / STORE_DIR).is_dir() or (p / PENDING_DIR).is_dir() or (p / SWAP_MARKER).exists())
        )

    def store_of(self, name: str) -> LocalRunStore:
        if name not in self._open:
            known = self.runs()
            if name not in known:
                raise UnknownRunError(name, known, str(self.runs_dir))
            d = self.runs_dir / name
            st = None
            if self._recover and bool(_pending(d)):
                try:  # a killed run left episodes in its journal: commit them first
                    st = LocalRunStore(d, create=False)
                except StoreLockedError:
                    st = None  # still being recorded: the live recorder commits them
                if st is not None:
                    try:
                        st.recover()
                    except BaseException:
                        st.close()
                        raise
            self._open[name] = st or LocalRunStore(d, read_only=True)
        return self._open[name]

    def query(self, sparql, runs=None, timeout=None, merge=False, allow_service=False) -> Result:
        timeout = check_timeout(timeout)
        return _with_deadline(lambda: self._query(sparql, runs, merge, allow_service), timeout, "the query")

    def _query(self, sparql, runs, merge, allow_service) -> Result:
        check_sparql(sparql, allow_service=allow_service)
        names = list(runs) if runs else self.runs()
        known = self.runs()
        for n in names:
            if n not in known:
                raise UnknownRunError(n, known, str(self.runs_dir))
        if not names:
            import pyoxigraph as ox

            return _execute(ox.Store(), sparql)
        if len(names) == 1:
            return self.store_of(names[0])._evaluate(sparql)
        if merge or not is_per_run(sparql):
            import pyoxigraph as ox

            mem = ox.Store()
            for n in names:
                self.store_of(n).load_into(mem)
            res = _execute(mem, sparql, use_default_graph_as_union=True)
            res.note = f"evaluated over an in-memory union of {len(names)} runs"
            return res
        parts = [self.store_of(n)._evaluate(sparql) for n in names]
        out = parts[0]
        if out.kind == "ask":
            return Result("ask", boolean=any(p.boolean for p in parts))
        for p in parts[1:]:
            if out.kind == "select":
                if p.variables != out.variables:  # SELECT * may order variables differently
                    idx = [p.variables.index(v) if v in p.variables else None for v in out.variables]
                    out.rows.extend(tuple(r[i] if i is not None else None for i in idx) for r in p.rows)
                else:
                    out.rows.extend(p.rows)
            else:
                out.triples.extend(p.triples)
        out.note = f"evaluated run by run over {len(names)} runs"
        return out

    def update(
        self,
        sparql: str,
        timeout: float | None = None,
        runs: Sequence[str] | None = None,
        allow_service: bool = False,
    ) -> None:
        """Apply the update to each selected run's store (each atomically; run by run)."""
        timeout = check_timeout(timeout)

        def run():
            check_sparql(sparql, allow_service=allow_service, update=True)
            names = list(runs) if runs else self.runs()
            for n in names:
                st = self.store_of(n)
                if st.read_only:
                    st.close()
                    self._open[n] = st = LocalRunStore(self.runs_dir / n, create=False)
                    st.recover()
                st.update(sparql, allow_service=allow_service)

        _with_deadline(run, timeout, "the update")

    def export(self, run, path, format="nquads") -> Path:
        return self.store_of(run).export(run, path, format)

    def close(self):
        for s in self._open.values():
            s.close()
        self._open.clear()


class SparqlEndpointStore(RunStore):
    """An external SPARQL 1.1 endpoint (Protocol, Update, Graph Store Protocol).

    ``SparqlEndpointStore("http://127.0.0.1:7878")`` uses Oxigraph's layout (``/query``,
    ``/update``, ``/store``); for another server pass ``query_url``, ``update_url``, ``gsp_url``.
    """

    def __init__(
        self,
        url: str,
        *,
        query_url: str | None = None,
        update_url: str | None = None,
        gsp_url: str | None = None,
        timeout: float | None = None,
        connect_timeout: float | None = None,
        retries: int | None = None,
    ):
        base = url.rstrip("/")
        for suffix in ("/query", "/sparql"):
            if base.endswith(suffix) and query_url is None:
                query_url, base = base, base[: -len(suffix)]
        self.url = base
        self.query_url = query_url or base + "/query"
        self.update_url = update_url or base + "/update"
        self.gsp_url = gsp_url or base + "/store"
        self.http_timeout = _env_float("KBS_HTTP_TIMEOUT", 60.0) if timeout is None else float(timeout)
        self.connect_timeout = (
            _env_float("KBS_HTTP_CONNECT_TIMEOUT", 10.0) if connect_timeout is None else float(connect_timeout)
        )
        self.retries = max(1, int(_env_float("KBS_HTTP_RETRIES", 3) if retries is None else retries))

    def _request(
        self,
        url,
        data: bytes | None,
        content_type: str | None,
        accept: str | None,
        timeout: float | None,
        method: str = "POST",
        idempotent: bool = False,
    ) -> bytes:
        """One HTTP request with a connect timeout and a read timeout (`timeout`, else the
        store's). A request that never reached the server (refused, connect timeout) is tried
        `retries` times with backoff; an `idempotent` one (the recorder's GSP POSTs: RDF graphs
        are sets) also after a read timeout, a dropped connection or an HTTP 5xx."""
        read_timeout = timeout or self.http_timeout
        headers = {}
        if content_type:
            headers["Content-Type"] = content_type
        if accept:
            headers["Accept"] = accept
        last: BaseException | None = None
        for attempt in range(self.retries):
            if attempt:
                time.sleep(min(8.0, 0.5 * 2 ** (attempt - 1)))
            try:
                return _http(method, url, data, headers, self.connect_timeout, read_timeout)
            except _HttpStatus as e:
                if e.code >= 500 and idempotent:
                    last = e
                    continue
                raise StoreError(f"the endpoint {url} answered HTTP {e.code}: {e.body.strip()}") from None
            except _ConnectFailed as e:
                last = e
                continue
            except (TimeoutError, OSError, http.client.HTTPException) as e:
                if idempotent:
                    last = e
                    continue
                if isinstance(e, TimeoutError) or "timed out" in str(e):
                    raise QueryTimeout(f"the endpoint {url} did not answer within {read_timeout:g} s") from None
                raise EndpointUnavailableError(f"the SPARQL endpoint {url} failed: {e}") from None
        tries = f"{self.retries} tr{'ies' if self.retries != 1 else 'y'}"
        if isinstance(last, _ConnectFailed):
            raise EndpointUnavailableError(
                f"cannot reach the SPARQL endpoint {url} ({last}; {tries}, connect timeout {self.connect_timeout:g} s)"
            ) from None
        if isinstance(last, _HttpStatus):
            raise EndpointUnavailableError(
                f"the endpoint {url} answered HTTP {last.code} ({tries}): {last.body.strip()[:300]}"
            ) from None
        if isinstance(last, TimeoutError) or "timed out" in str(last):
            raise EndpointUnavailableError(
                f"the endpoint {url} did not answer within {read_timeout:g} s ({tries})"
            ) from None
        raise EndpointUnavailableError(f"the SPARQL endpoint {url} failed ({tries}): {last}") from None

    @staticmethod
    def _with_prefixes(sparql: str) -> str:
        return "".join(f"PREFIX {p}: <{ns}>\n" for p, ns in PREFIXES.items()) + sparql

    def runs(self, timeout: float | None = None) -> list[str]:
        r = self.query(
            "SELECT DISTINCT ?g ?n WHERE { GRAPH ?g { ?g a run:Run ; run:runName ?n } }", runs=[], timeout=timeout
        )
        return sorted({str(v[1]) for v in r.values()})

    def query(self, sparql, runs=None, timeout=None, merge=False, allow_service=False) -> Result:
        timeout = check_timeout(timeout)
        deadline = None if timeout is None else time.monotonic() + timeout
        left = lambda: None if deadline is None else max(0.001, deadline - time.monotonic())  # noqa: E731
        return _with_deadline(lambda: self._query(sparql, runs, left, allow_service), timeout, "the query")

    def _query(self, sparql, runs, left, allow_service) -> Result:
        import pyoxigraph as ox

        sh = check_sparql(sparql, allow_service=allow_service)  # nothing leaves this machine before it
        _local_syntax_check(sparql, sh)  # line and column of a mistake
        form = sh.form
        params = []
        if runs:
            known = self.runs(timeout=left())
            for n in runs:
                if n not in known:
                    raise UnknownRunError(n, known, self.url)
            for n in runs:
                params += [("default-graph-uri", run_iri(n)), ("named-graph-uri", run_iri(n))]
        else:
            params.append(("union-default-graph", ""))  # Oxigraph: the default graph is the union
        url = self.query_url + ("?" + urllib.parse.urlencode(params) if params else "")
        accept = "application/n-triples" if form == "graph" else "application/sparql-results+json"
        body = self._request(url, self._with_prefixes(sparql).encode(), "application/sparql-query", accept, left())
        if form == "graph":
            return Result(
                "graph",
                triples=[q.triple for q in ox.parse(body, format=ox.RdfFormat.N_TRIPLES)] if body.strip() else [],
            )
        return _materialize(ox.parse_query_results(body, format=ox.QueryResultsFormat.JSON))

    def update(self, sparql: str, timeout: float | None = None, allow_service: bool = False) -> None:
        timeout = check_timeout(timeout)

        def run():
            sh = check_sparql(sparql, allow_service=allow_service, update=True)
            _local_syntax_check(sparql, Shape("update", sh.service, sh.load))  # a query is a syntax error here
            data = self._with_prefixes(sparql).encode()
            self._request(self.update_url, data, "application/sparql-update", None, timeout)

        _with_deadline(run, timeout, "the update")

    def add_run_quads(self, run: str, ntriples: bytes) -> None:
        url = self.gsp_url + "?" + urllib.parse.urlencode({"graph": run_iri(run)})
        # GSP POST: merge into the graph (idempotent, so tried again after a timeout)
        self._request(url, ntriples, "application/n-triples", None, None, idempotent=True)

    def add_episode_quads(self, run: str, episode: int, ntriples: bytes, replace: bool = False) -> None:
        if replace:
            self.update(_delete_episode_update(run, episode))
        self.add_run_quads(run, ntriples)

    def add_episodes(self, run: str, episodes: Sequence[tuple[int, bytes, bool]], bulk: bool = False) -> None:
        """One Graph Store Protocol POST for the batch (after deleting the episodes it replaces)."""
        for n, _, replace in episodes:
            if replace:
                self.update(_delete_episode_update(run, n))
        if episodes:
            self.add_run_quads(run, b"".join(d for _, d, _ in episodes))

    def has_run(self, run: str) -> bool:
        g = run_iri(run)
        return bool(self.query(f"ASK {{ GRAPH <{g}> {{ <{g}> a run:Run }} }}").boolean)

    def export(self, run: str, path, format: str = "nquads") -> Path:
        import pyoxigraph as ox

        g = run_iri(run)
        url = self.gsp_url + "?" + urllib.parse.urlencode({"graph": g})
        body = self._request(url, None, None, "application/n-triples", None, method="GET")
        graph = ox.NamedNode(g)
        quads = [
            ox.Quad(q.subject, q.predicate, q.object, graph) for q in ox.parse(body, format=ox.RdfFormat.N_TRIPLES)
        ]
        path = Path(path)
        fmt = _fmt(format)
        path.write_bytes(
            ox.serialize(quads, format=fmt, prefixes=PREFIXES)
            if fmt == ox.RdfFormat.TRIG
            else ox.serialize(quads, format=fmt)
        )
        return path


def _env_float(name: str, default: float) -> float:
    try:
        v = float(os.environ.get(name, default))
    except ValueError:
        return default
    import math

    return v if v > 0 and math.isfinite(v) else default


class _ConnectFailed(OSError):
    """The request never reached the server (refused, unreachable, connect timeout)."""


class _HttpStatus(Exception):
    def __init__(self, code: int, body: str):
        self.code, self.body = code, body
        super().__init__(f"HTTP {code}")


def _http(method: str, url: str, data, headers: dict, connect_timeout: float, read_timeout: float) -> bytes:
    """One request: connect within `connect_timeout`, then each read within `read_timeout`."""
    u = urllib.parse.urlsplit(url)
    cls = http.client.HTTPSConnection if u.scheme == "https" else http.client.HTTPConnection
    conn = cls(u.hostname, u.port, timeout=connect_timeout)
    try:
        try:
            conn.connect()
        except OSError as e:
            raise _ConnectFailed(str(e) or type(e).__name__) from None
        conn.sock.settimeout(read_timeout)
        target = u.path or "/"
        if u.query:
            target += "?" + u.query
        conn.request(method, target, body=data, headers=headers)
        resp = conn.getresponse()
        body = resp.read()
        if resp.status >= 400:
            raise _HttpStatus(resp.status, body.decode(errors="replace")[:2000])
        return body
    finally:
        conn.close()


# ---------------------------------------------------------------------------------------- opening
def is_url(target) -> bool:
    return isinstance(target, str) and re.match(r"https?://", target) is not None


def open_store(
    target: str | os.PathLike, *, read_only: bool = False, recover: bool = True, create: bool | None = None
) -> RunStore:
    """A run directory (``runs/NAME``: its embedded store; created only for a new run, see
    `LocalRunStore`), a runs directory (every run in it), or an ``http(s)://`` SPARQL endpoint.
    Opened for writing, a run's store first commits what its journal holds (`recover`)."""
    if is_url(target):
        return SparqlEndpointStore(str(target))
    p = Path(target)
    if (p / STORE_DIR).is_dir() or (p / PENDING_DIR).is_dir() or not p.exists() or not read_only and not _has_runs(p):
        st = LocalRunStore(p, read_only=read_only, create=create)
        if recover and not read_only:
            try:
                st.recover()
            except BaseException:
                st.close()
                raise
        return st
    return RunsDirectory(p)


def _has_runs(p: Path) -> bool:
    return p.is_dir() and any((c / STORE_DIR).is_dir() for c in p.iterdir() if c.is_dir())


def open_runs(runs_dir: str | os.PathLike = "runs") -> RunsDirectory:
    return RunsDirectory(runs_dir)


def export(
    run: str | os.PathLike | RunStore,
    path: str | os.PathLike,
    format: str = "nquads",
    *,
    runs_dir: str | os.PathLike = "runs",
    name: str | None = None,
) -> Path:
    """Write one run as N-Quads or TriG: ``export("runs/demo", "demo.nq")``, ``export("demo", "d.trig",
    "trig")`` (a name under `runs_dir`), or ``export(store, path, fmt, name=NAME)``."""
    if isinstance(run, RunStore):
        return run.export(name or run.runs()[0], path, format)
    p = Path(run)
    if not (p / STORE_DIR).is_dir():
        p = Path(runs_dir) / str(run)
    if not (p / STORE_DIR).is_dir():
        raise UnknownRunError(str(run), RunsDirectory(runs_dir).runs(), str(runs_dir))
    st = LocalRunStore(p, read_only=not _pending(p), create=False)
    try:
        st.recover()
        return st.export(st.name, path, format)
    finally:
        st.close()


def rdflib_dataset(run_dir: str | os.PathLike):
    """The run's store through rdflib's API (oxrdflib): an ``rdflib.Dataset`` on the same files,
    the run being its default graph (see `LocalRunStore`). Close the pyoxigraph handle first:
    RocksDB allows one writer."""
    import rdflib

    ds = rdflib.Dataset(store="Oxigraph")
    ds.open(str(Path(run_dir) / STORE_DIR))
    return ds


def _pending(run_dir: Path) -> list[Path]:
    from .journal import pending

    return pending(run_dir)
