"""The run store: the rdflib view (oxrdflib), export, several runs as named graphs, and a real
`oxigraph serve` SPARQL 1.1 endpoint (Protocol, Update, Graph Store Protocol) on 127.0.0.1."""

import contextlib
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pyoxigraph as ox
import pytest

from kbs.records.directory import open_runs
from kbs.records.endpoint import SparqlEndpointStore
from kbs.records.errors import ReadOnlyError, UnknownRunError
from kbs.records.iris import run_iri
from kbs.records.local import LocalRunStore
from kbs.records.quads import RunRecorder
from kbs.records.sparql import is_per_run
from kbs.records.stores import export, open_store, rdflib_dataset
from tests.kbs.fixtures import FIXTURE_RUN, fixture_run, generate_episodes, record_fixture  # noqa: F401

COUNT_DECISIONS = "SELECT (COUNT(*) AS ?n) WHERE { GRAPH ?g { ?d a run:Decision } }"


def n_decisions(eps):
    return sum(3 * len(e["steps"]) for e in eps)


def test_rdflib_reads_the_embedded_store(fixture_run, tmp_path):  # noqa: F811
    """Through rdflib (oxrdflib) the run is the store's default graph; through kbs.records it is the
    run's named graph as well (GRAPH queries, exports)."""
    runs_dir, eps = fixture_run
    copy = tmp_path / "copy"
    shutil.copytree(runs_dir / FIXTURE_RUN, copy)  # its own RocksDB: the session's handles stay open
    ds = rdflib_dataset(copy)
    try:
        rows = list(ds.query("PREFIX run: <https://w3id.org/kbs/run#> SELECT (COUNT(*) AS ?n) { ?d a run:Decision }"))
        assert int(rows[0][0]) == n_decisions(eps)
        q = "PREFIX run: <https://w3id.org/kbs/run#> SELECT ?n WHERE { ?e run:episodeNumber ?n } ORDER BY ?n"
        assert [int(r[0]) for r in ds.query(q)] == [e["episode"] for e in eps]
    finally:
        ds.close()
    st = LocalRunStore(copy, read_only=True)
    assert st.query(COUNT_DECISIONS).values() == [(n_decisions(eps),)]
    ((g,),) = st.query("SELECT DISTINCT ?g { GRAPH ?g { ?d a run:Decision } }").values()
    assert g == run_iri(FIXTURE_RUN) and not st.legacy
    st.close()


@pytest.mark.parametrize("fmt", ["nquads", "trig"])
def test_export(fixture_run, tmp_path, fmt):  # noqa: F811
    runs_dir, eps = fixture_run
    path = export(FIXTURE_RUN, tmp_path / f"run.{fmt}", fmt, runs_dir=runs_dir)
    st = ox.Store()
    st.load(path=str(path), format=ox.RdfFormat.N_QUADS if fmt == "nquads" else ox.RdfFormat.TRIG)
    ro = LocalRunStore(runs_dir / FIXTURE_RUN, read_only=True)
    try:
        assert len(st) == ro.count() > 0
    finally:
        ro.close()
    assert [g.value for g in st.named_graphs()] == [run_iri(FIXTURE_RUN)]
    assert int(
        next(iter(st.query("PREFIX run: <https://w3id.org/kbs/run#> " + COUNT_DECISIONS)))[0].value
    ) == n_decisions(eps)


@pytest.fixture(scope="module")
def two_runs(kb, fixture_run, tmp_path_factory):  # noqa: F811
    runs_dir = tmp_path_factory.mktemp("tworuns")
    a = record_fixture(kb, runs_dir / "a", n_epochs=1, episodes_per_epoch=3, seed=1)
    b = record_fixture(kb, runs_dir / "b", n_epochs=1, episodes_per_epoch=4, seed=2)
    return runs_dir, a, b


def test_runs_are_named_graphs_and_their_union(two_runs):
    runs_dir, a, b = two_runs
    st = open_runs(runs_dir)
    try:
        assert st.runs() == ["a", "b"]
        per = st.query("SELECT ?g ?d WHERE { GRAPH ?g { ?d a run:Decision } }")
        assert "run by run" in per.note and len(per) == n_decisions(a) + n_decisions(b)
        assert {r[0] for r in per.values()} == {run_iri("a"), run_iri("b")}
        # an aggregate is evaluated over the union, and matches the per-run rows
        agg = st.query("SELECT ?g (COUNT(?d) AS ?n) WHERE { GRAPH ?g { ?d a run:Decision } } GROUP BY ?g ORDER BY ?g")
        assert "union" in agg.note
        assert agg.values() == [(run_iri("a"), n_decisions(a)), (run_iri("b"), n_decisions(b))]
        total = st.query("SELECT (COUNT(*) AS ?n) { ?d a run:Decision }")
        assert total.values() == [(n_decisions(a) + n_decisions(b),)]
        # the same non-aggregate query, run by run and merged, gives the same rows
        q = "SELECT ?e ?score { ?e a run:Episode ; run:score ?score }"
        assert sorted(st.query(q).values()) == sorted(st.query(q, merge=True).values())
        assert st.query(q, runs=["b"]).values() and all("/run/b/" in e for e, _ in st.query(q, runs=["b"]).values())
        assert st.query("ASK { ?e run:episodeNumber 4 }").boolean is True
        assert st.query("ASK { ?e run:episodeNumber 4 }", runs=["a"]).boolean is False
        with pytest.raises(UnknownRunError, match="the runs there are: a, b"):
            st.query("ASK {}", runs=["c"])
    finally:
        st.close()


def test_a_union_past_its_quad_limit_is_refused_with_what_to_do(two_runs, capsys):
    """A query over several runs that needs their union in memory is refused past --max-union-quads
    (exit 7, naming the runs counted and the ways out) before anything is copied; per-run queries and
    one run are not limited; a run named twice is one run."""
    from kbs.cli import main
    from kbs.errors import EXIT_RESOURCES, ResourceLimitError

    runs_dir, a, b = two_runs
    agg = "SELECT (COUNT(*) AS ?n) { ?d a run:Decision }"
    sizes = {}
    for name in ("a", "b"):
        st = LocalRunStore(runs_dir / name, read_only=True)
        sizes[name] = st.count()
        st.close()
    st = open_runs(runs_dir, max_union_quads=sizes["a"] + sizes["b"])  # exactly enough
    try:
        assert st.query(agg).values() == [(n_decisions(a) + n_decisions(b),)]
    finally:
        st.close()
    st = open_runs(runs_dir, max_union_quads=sizes["a"] + sizes["b"] - 1)
    try:
        with pytest.raises(ResourceLimitError, match=r"--max-union-quads.*--run NAME.*kbs.records.export"):
            st.query(agg)
        assert st.query(agg, runs=["b", "b"]).values() == [(n_decisions(b),)]  # one run: no union
        per = st.query("SELECT ?d { ?d a run:Decision }")
        assert "run by run" in per.note and len(per) == n_decisions(a) + n_decisions(b)
    finally:
        st.close()
    rc = main(["query", agg, "--runs-dir", str(runs_dir), "--max-union-quads", str(sizes["a"])])
    err = capsys.readouterr().err
    assert rc == EXIT_RESOURCES and "hold" in err and "quads" in err and "Traceback" not in err, err
    assert main(["query", agg, "--runs-dir", str(runs_dir), "--max-union-quads", "0"]) == 2


def test_per_run_detection():
    assert is_per_run("SELECT ?d { ?d a run:Decision }")
    assert is_per_run('SELECT ?d { ?d rdfs:label "ORDER BY" } # LIMIT 3')
    for q in (
        "SELECT (COUNT(*) AS ?n) {}",
        "SELECT ?d {} ORDER BY ?d",
        "SELECT DISTINCT ?d {}",
        "SELECT ?d {} LIMIT 1",
    ):
        assert not is_per_run(q), q


def test_read_only_store_refuses_writes(fixture_run):  # noqa: F811
    runs_dir, _ = fixture_run
    ro = LocalRunStore(runs_dir / FIXTURE_RUN, read_only=True)
    try:
        with pytest.raises(ReadOnlyError):
            ro.update("INSERT DATA { <urn:a> <urn:b> <urn:c> }")
        with pytest.raises(ReadOnlyError, match="SPARQL Update"):
            ro.query("INSERT DATA { <urn:a> <urn:b> <urn:c> }")
    finally:
        ro.close()


# ---------------------------------------------------------------------- a real SPARQL 1.1 endpoint
def oxigraph_binary() -> str:
    """The `oxigraph` server binary of the PyPI package `oxigraph` (beside this Python, or on PATH)."""
    here = Path(sys.executable).parent / "oxigraph"
    if here.is_file():
        return str(here)
    found = shutil.which("oxigraph")
    if not found:
        pytest.fail(
            "the `oxigraph` server binary is missing: pip install oxigraph (the PyPI package ships "
            "the CLI server as a wheel)",
            pytrace=False,
        )
    return found


@contextlib.contextmanager
def oxigraph_serve(location):
    """A real `oxigraph serve` on a free 127.0.0.1 port, data in `location`: yields its URL, stops it after."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen(
        [oxigraph_binary(), "serve", "--location", str(location), "--bind", f"127.0.0.1:{port}"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + 30
        while True:
            try:
                with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                    break
            except OSError:
                if proc.poll() is not None or time.monotonic() > deadline:
                    proc.kill()
                    pytest.fail(f"oxigraph serve did not start: {proc.stderr.read().decode()[:2000]}")
                time.sleep(0.05)
        yield f"http://127.0.0.1:{port}"
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()


@pytest.fixture(scope="module")
def endpoint(tmp_path_factory):
    with oxigraph_serve(tmp_path_factory.mktemp("oxigraph-serve")) as url:
        yield url


def test_external_endpoint_records_and_queries(endpoint, kb, fixture_run, tmp_path):  # noqa: F811
    _, local_eps = fixture_run
    st = open_store(endpoint)
    assert isinstance(st, SparqlEndpointStore)
    eps = generate_episodes(kb.rules, n_epochs=2, episodes_per_epoch=3, seed=4)
    rec = RunRecorder(st, "remote", kb.rules, {"seed": 4}, kb.files, kb.rules.ontology_hash)
    rec.start()
    for e in eps:
        rec.record_episode(e)  # one Graph Store Protocol POST per episode
    rec.close()
    rec2 = RunRecorder(st, "other", kb.rules, {}, [], "")
    rec2.record_episode(eps[0])
    rec2.close()
    assert st.runs() == ["other", "remote"]
    assert st.episode_numbers("remote") == [1, 2, 3, 4, 5, 6]
    r = st.query("SELECT (COUNT(*) AS ?n) { ?d a run:Decision }", runs=["remote"])
    assert r.values() == [(n_decisions(eps),)]
    both = st.query("SELECT ?g (COUNT(*) AS ?n) { GRAPH ?g { ?d a run:Decision } } GROUP BY ?g ORDER BY ?g")
    assert both.values() == [(run_iri("other"), n_decisions(eps[:1])), (run_iri("remote"), n_decisions(eps))]
    # the same answers as the embedded store for the same episodes
    local = open_store(tmp_path / "remote")
    lrec = RunRecorder(local, "remote", kb.rules, {"seed": 4}, kb.files, kb.rules.ontology_hash)
    for e in eps:
        lrec.record_episode(e)
    lrec.close()
    from tests.kbs.test_query import QUERIES

    for name in ("asr_per_epoch.rq", "illegal_actions_by_rule.rq", "episode_steps.rq", "guidance_followed.rq"):
        q = (QUERIES / name).read_text().replace("run:episodeNumber 12", "run:episodeNumber 5")
        same = lambda r: [tuple(map(repr, row)) for row in r.values()]  # noqa: E731 - NaN == NaN here
        assert same(st.query(q, runs=["remote"])) == same(local.query(q)), name
    # SPARQL Update through the endpoint; resume replaces an episode
    st.update(f'INSERT DATA {{ GRAPH <{run_iri("remote")}> {{ <urn:note> rdfs:label "checked" }} }}')
    assert st.query('ASK { <urn:note> rdfs:label "checked" }', runs=["remote"]).boolean
    rec3 = RunRecorder(st, "remote", kb.rules, {"seed": 4}, kb.files, kb.rules.ontology_hash)
    rec3.start()
    rec3.record_episode(eps[0] | {"episode": 2})
    rec3.close()
    assert st.query(
        "SELECT (COUNT(*) AS ?n) { ?e run:episodeNumber 2 . ?s run:inEpisode ?e }", runs=["remote"]
    ).values() == [(len(eps[0]["steps"]),)]
    # export from the endpoint
    path = export(st, tmp_path / "remote.nq", "nquads", name="other")
    mem = ox.Store()
    mem.load(path=str(path), format=ox.RdfFormat.N_QUADS)
    assert [g.value for g in mem.named_graphs()] == [run_iri("other")] and len(mem) > 1000
    with pytest.raises(UnknownRunError, match="other, remote"):
        st.query("ASK {}", runs=["missing"])
    local.close()


def test_cli_against_the_endpoint(endpoint, capsys):
    from kbs.cli import main

    rc = main(
        [
            "query",
            "--store",
            endpoint,
            "--format",
            "csv",
            "SELECT ?n { GRAPH ?g { ?r a run:Run ; run:runName ?n } } ORDER BY ?n",
        ]
    )
    out = capsys.readouterr().out
    assert rc == 0 and out.splitlines()[0] == "n"
    rc = main(["query", "--store", endpoint, "SELECT * {\n ?x ?y }"])
    err = capsys.readouterr().err
    assert rc == 2 and "line 2" in err


def test_kbs_train_records_into_the_endpoint(endpoint, tmp_path):
    """`kbs train --store URL`: the recorder process posts every episode to the endpoint (the
    journal stays in the run directory until each is in)."""
    import json
    import sys

    from kbs.records.journal import pending

    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "kbs",
            "train",
            "--name",
            "to-endpoint",
            "--runs-dir",
            str(tmp_path),
            "--store",
            endpoint,
            "--grid-size",
            "5",
            "--epochs",
            "2",
            "--episodes-per-epoch",
            "4",
            "--train-episodes",
            "2",
            "--max-steps",
            "20",
            "--no-progress",
            "--no-tensorboard",
            "--batch-size",
            "16",
            "--learning-starts",
            "16",
            "--replay-size",
            "2000",
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    finished = [json.loads(x) for x in (tmp_path / "to-endpoint" / "episodes.jsonl").read_text().splitlines()]
    st = open_store(endpoint)
    assert st.episode_numbers("to-endpoint") == list(range(1, len(finished) + 1))
    steps = dict(
        st.query(
            "SELECT ?n (COUNT(?s) AS ?k) { ?e run:episodeNumber ?n . ?s run:inEpisode ?e } GROUP BY ?n",
            runs=["to-endpoint"],
        ).values()
    )
    assert steps == {i: e["steps"] for i, e in enumerate(finished, 1)}
    assert not pending(tmp_path / "to-endpoint") and not (tmp_path / "to-endpoint" / "store").exists()


def _recorded_store(kb, tmp_path, name: str, episodes: int, seed: int):
    """A one-run store of `episodes` fixture episodes, recorded in the foreground; (store, episodes)."""
    eps = generate_episodes(kb.rules, n_epochs=1, episodes_per_epoch=episodes, seed=seed)
    st = open_store(tmp_path / name)
    rec = RunRecorder(st, name, kb.rules, {}, [], "", background=False)
    for e in eps:
        rec.record_episode(e)
    rec.close()
    return st, eps


def test_one_run_store_layout_graph_queries_updates_and_legacy_stores(kb, tmp_path):
    """The run is the store's default graph, and its named graph to SPARQL: GRAPH queries and
    updates go through the named-graph view, and an update through it lands in the store. A store
    of the older layout (the run in its named graph) reads the same."""
    st, eps = _recorded_store(kb, tmp_path, "lay", episodes=2, seed=8)
    g = run_iri("lay")
    raw = st.store
    assert not st.legacy and len(raw) > 0 and not list(raw.named_graphs())  # everything in the default graph
    del raw  # (it holds the store's lock)
    plain = st.query("SELECT (COUNT(*) AS ?n) { ?d a run:Decision }").values()
    assert st.query(COUNT_DECISIONS).values() == plain == [(n_decisions(eps),)]
    assert st.query(f"ASK {{ GRAPH <{g}> {{ <{g}> a run:Run }} }}").boolean
    assert not st.query("ASK { GRAPH <urn:other> { ?s ?p ?o } }").boolean
    st.update(
        f'INSERT DATA {{ GRAPH <{g}> {{ <urn:x> rdfs:label "in the run" }} }} ;'
        f'INSERT DATA {{ GRAPH <urn:notes> {{ <urn:y> rdfs:label "elsewhere" }} }}'
    )
    st.update(f"DELETE WHERE {{ GRAPH <{g}> {{ <{g}/e1> run:score ?s }} }}")
    st.close()
    st = open_store(tmp_path / "lay")
    assert st.query('ASK { <urn:x> rdfs:label "in the run" }').boolean  # in the default graph
    assert st.query('ASK { GRAPH <urn:notes> { <urn:y> rdfs:label "elsewhere" } }').boolean
    assert not st.query(f"ASK {{ <{g}/e1> run:score ?s }}").boolean
    assert st.query(f"ASK {{ <{g}/e2> run:score ?s }}").boolean
    assert st.query(COUNT_DECISIONS).values() == plain
    path = export(st, tmp_path / "lay.nq", "nquads", name="lay")
    mem = ox.Store()
    mem.load(path=str(path), format=ox.RdfFormat.N_QUADS)
    assert {q.graph_name.value for q in mem} == {g, "urn:notes"}
    st.close()
    # the older layout: the same triples in the run's named graph
    old = tmp_path / "old" / "store"
    old.mkdir(parents=True)
    legacy = ox.Store(str(old))
    legacy.load(path=str(path), format=ox.RdfFormat.N_QUADS)
    legacy.flush()
    del legacy
    st = LocalRunStore(tmp_path / "old", read_only=True, name="lay")
    assert st.legacy
    assert st.query("SELECT (COUNT(*) AS ?n) { ?d a run:Decision }").values() == plain
    assert st.query(COUNT_DECISIONS).values() == plain and st.episode_numbers("lay") == [1, 2]
    st.close()


def test_which_queries_name_graphs():
    """Only queries that name graphs take the (slower) named-graph view; every example query reads the store directly."""
    from kbs.records.sparql import mentions_graphs
    from tests.kbs.test_query import QUERIES

    assert not any(mentions_graphs(f.read_text()) for f in QUERIES.glob("*.rq"))
    for q in (
        "SELECT * FROM <a> { ?s ?p ?o }",
        "SELECT * { GRAPH ?g { ?s ?p ?o } }",
        "select * { graph <x> {?s ?p ?o}}",
        "WITH <g> DELETE { ?s ?p ?o } WHERE { ?s ?p ?o }",
        "DELETE { ?s ?p ?o } USING <g> WHERE { ?s ?p ?o }",
    ):
        assert mentions_graphs(q), q
    for q in (
        "SELECT ?from { ?s ex:graph ?from }",
        'SELECT * { ?s rdfs:label "GRAPH" } # GRAPH',
        "DELETE WHERE { ?s :from ?o }",
        "SELECT * { <urn:graph> ?p $with }",
    ):
        assert not mentions_graphs(q), q


def test_graph_queries_are_answered_without_a_view(kb, tmp_path):
    """A query naming the run's graph (GRAPH ?g, GRAPH <run>, a prefixed name for it) is rewritten to the
    store's default graph (kbs.records.sparql.graph_free): the same answers as the in-memory named-graph
    view, and no view is built. Another graph's IRI matches nothing; FROM, or a store that holds named
    graphs of its own, still goes through the view."""
    from kbs.records.sparql import graph_free

    st, eps = _recorded_store(kb, tmp_path, "gq", episodes=3, seed=9)
    g = run_iri("gq")
    queries = [
        "SELECT ?g (COUNT(*) AS ?n) { GRAPH ?g { ?d a run:Decision ; run:choice/run:reward ?r } } GROUP BY ?g",
        f"SELECT ?e ?n {{ GRAPH <{g}> {{ ?e run:episodeNumber ?n }} }} ORDER BY ?n",
        f"PREFIX me: <{g}/>\nSELECT ?n {{ GRAPH <{g}> {{ me:e2 run:episodeNumber ?n }} }}",
        "SELECT ?g ?h ?n { GRAPH ?g { ?e run:episodeNumber ?n GRAPH ?h { ?e run:success ?s } } } ORDER BY ?n",
        "SELECT ?n { GRAPH <urn:other> { ?e run:episodeNumber ?n } }",
        "SELECT ?n { GRAPH ?g { ?e run:episodeNumber ?n # a } in a comment\n FILTER(?n > 1) } } ORDER BY ?n",
        'SELECT ?g ?s { GRAPH ?g { ?r run:runName ?s FILTER(?s != "}{") } }',
        "ASK { GRAPH ?g { ?r a run:Run } }",
    ]
    view = st._view()
    from kbs.records.sparql import _execute

    want = [_execute(view, q, use_default_graph_as_union=True) for q in queries]
    st._view_store = None
    for q, w in zip(queries, want):
        assert graph_free(q, g) is not None, q
        got = st.query(q)
        assert (got.values(), got.boolean) == (w.values(), w.boolean), q
        assert st._view_store is None, q  # answered on the store itself
    assert st.query(queries[0]).values() == [(g, n_decisions(eps))]
    assert st.query(queries[4]).values() == []
    for q in (f"SELECT ?n FROM <{g}> {{ ?e run:episodeNumber ?n }}", "SELECT * { SERVICE <urn:x> { ?s ?p ?o } }"):
        assert graph_free(q, g) is None
    assert graph_free("SELECT * { GRAPH ?g { ?s ?p ?o ", g) is None  # unbalanced: left to the parser's error
    from kbs.records.errors import QuerySyntaxError

    with pytest.raises(QuerySyntaxError) as err:  # a mistake is reported on the text as written
        st.query("SELECT * {\n GRAPH ?g { ?s ?p ?o }")
    assert "VALUES" not in str(err.value)
    # a named graph of the store's own: the view, which holds it beside the run
    st.update('INSERT DATA { GRAPH <urn:notes> { <urn:y> rdfs:label "elsewhere" } }')
    got = st.query("SELECT ?g { GRAPH ?g { ?s rdfs:label ?l } FILTER(?s = <urn:y>) }").values()
    assert got == [("urn:notes",)]
    st.close()
