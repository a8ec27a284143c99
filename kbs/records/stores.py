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

    from kbs.records.stores import open_store, export
    from kbs.records.directory import open_runs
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
~8 quads (see `kbs.records.quads`), so a full paper-preset run (500 episodes, ~150k decisions) is ~1.2M
quads. Formatting costs ~1 us a quad; Oxigraph's bulk loader commits ~200k quads per CPU
second into the default graph in loads of ~100k quads (`kbs.records.committer`: one load an
episode costs over twice that; a transaction ~3x more),
and the store takes ~280 B a quad on disk. `kbs train` therefore never formats or commits in
its training loop: it writes each finished episode to the run's journal and a recorder process
at low priority on the other core does the rest (`kbs.records.recorder.RecorderProcess`); a run waits at
its end only for the episodes of its last moments.

Durability of the embedded store: see `kbs.records.quads`. The journal in ``runs/NAME/journal/``
holds episodes handed to the recorder but not yet committed (`kbs.records.journal`), and the functions
that open a store for writing (`open_store`, `RunsDirectory.store_of`, `export`) commit it
(`LocalRunStore.recover`; constructing a `LocalRunStore` never does).

Damage: opening an existing run's store never creates one, and never opens a store whose
RocksDB files are missing or cut short (RocksDB would write a new MANIFEST over them): a
`DamagedStoreError` (exit 5) names the file and what to do (`kbs runs check NAME`,
`kbs runs rebuild NAME`; see `kbs.records.runs`). A store is created only for a new run: a run
directory with a checkpoint, episodes or committed journal files had one.

Endpoints: every request has a connect timeout and a read timeout (`SparqlEndpointStore`,
defaults from ``KBS_HTTP_CONNECT_TIMEOUT`` = 10 s and ``KBS_HTTP_TIMEOUT`` = 60 s), and the
recorder's Graph Store Protocol POSTs (idempotent: RDF graphs are sets) are tried
``KBS_HTTP_RETRIES`` = 3 times with backoff; a request never reached the server (refused,
connect timeout) is tried again the same way.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from .base import RunStore
from .directory import RunsDirectory, _has_runs
from .endpoint import SparqlEndpointStore
from .errors import UnknownRunError
from .journal import JOURNAL_DIR as PENDING_DIR  # runs/NAME/journal/
from .local import STORE_DIR, LocalRunStore, _pending


# ---------------------------------------------------------------------------------------- opening
def is_url(target) -> bool:
    return isinstance(target, str) and re.match(r"https?://\S", target, re.I) is not None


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
