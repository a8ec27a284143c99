"""The example queries (examples/queries/*.rq) on the fixture run, checked against values computed
in Python from the fixture's own records; `kbs query` on the command line."""

import json
import math
import subprocess
import sys
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
import pytest

from kbs.cli import main
from kbs.records.directory import open_runs
from tests.conftest import REPO
from tests.kbs.fixtures import FIXTURE_RUN, fixture_run  # noqa: F401 - a pytest fixture

QUERIES = REPO / "examples" / "queries"


def run_query(runs_dir, name):
    st = open_runs(runs_dir)
    try:
        return st.query((QUERIES / name).read_text(), runs=[FIXTURE_RUN])
    finally:
        st.close()


def f32(x):
    return float(np.float32(x))


def test_there_are_at_least_eight_example_queries():
    names = sorted(p.name for p in QUERIES.glob("*.rq"))
    assert len(names) >= 8, names
    # a person's guidance needs the page: that query is answered on a browser-guided run there
    elsewhere = {"person_guided_steps.rq": "tests/rl/test_guide_web.py"}
    assert set(names) <= set(EXPECTED) | set(elsewhere), f"queries without a test: {set(names) - set(EXPECTED)}"


# ---------------------------------------------------------------------- expected answers, from the records
def exp_episode_steps(eps, rules):
    ep = next(e for e in eps if e["episode"] == 12)
    rows = []
    for st in ep["steps"]:
        for p in range(len(st["predators"])):
            a = int(st["action"][p])
            rows.append(
                (
                    FIXTURE_RUN,
                    st["t"],
                    f"predator_{p}",
                    *map(int, st["predators"][p]),
                    rules.action_names[a],
                    *map(int, st["next_predators"][p]),
                    float(st["reward"][p]),
                    bool(st["explored"][p]),
                )
            )
    return sorted(rows, key=lambda r: (r[1], r[2]))


def exp_asr_per_epoch(eps, rules):
    rows = []
    for epoch in sorted({e["epoch"] for e in eps}):
        tests = [e for e in eps if e["epoch"] == epoch and e["kind"] == "test"]
        ok = [e for e in tests if e["success"]]
        asst = sum(e["score"] for e in ok) / len(ok) if ok else None  # unbound, not NaN
        rows.append(
            (
                FIXTURE_RUN,
                epoch,
                len(tests),
                len(ok),
                len(ok) / len(tests),
                asst,
                sum(e["score"] for e in tests) / len(tests),
            )
        )
    return rows


def exp_mean_reward(eps, rules):
    rows = []
    for e in eps:
        r = [float(x) for st in e["steps"] for x in st["reward"]]
        rows.append((FIXTURE_RUN, e["episode"], e["kind"], len(r), sum(r) / len(r), sum(r)))
        assert sum(r) == pytest.approx(e["score"])
    return rows


def exp_illegal(eps, rules):
    illegal, chosen = Counter(), Counter()
    for e in eps:
        for st in e["steps"]:
            b = np.asarray(st["blocked_by"])
            for p, a, r in zip(*np.nonzero(b)):
                key = (rules.action_names[a], rules.illegality_rules[r].name)
                illegal[key] += 1
                chosen[key] += int(st["action"][p] == a)
    rows = [(a, r, n, chosen[(a, r)]) for (a, r), n in illegal.items()]
    return sorted(rows, key=lambda x: (-x[2], x[0], x[1]))


def exp_stays(eps, rules):
    stay = int(np.flatnonzero(rules.is_stay)[0])
    rows = []
    for e in eps:
        for st in e["steps"]:
            for p in range(len(st["action"])):
                if st["action"][p] == stay:
                    moves = int(np.sum(st["legal"][p] & ~rules.is_stay))
                    if moves:
                        rows.append(
                            (FIXTURE_RUN, e["episode"], st["t"], f"predator_{p}", bool(st["explored"][p]), moves)
                        )
    return sorted(rows, key=lambda r: r[1:4])


def exp_guidance(eps, rules):
    rows = []
    for e in eps:
        for st in e["steps"]:
            for p in range(len(st["action"])):
                fr, fc = map(int, st["predators"][p])
                tr, tc = map(int, st["next_predators"][p])
                for sr, sc in st["guidance"]:
                    before, after = abs(fr - sr) + abs(fc - sc), abs(tr - sr) + abs(tc - sc)
                    if after < before:
                        rows.append((FIXTURE_RUN, e["episode"], st["t"], f"predator_{p}", sr, sc, before, after))
    return sorted(set(rows), key=lambda r: r[1:])


def exp_captures(eps, rules):
    c = Counter()
    for e in eps:
        H, W = e["shape"]
        for st in e["steps"]:
            for q in np.flatnonzero(st["captured"]):
                r, col = map(int, st["prey"][q])
                b = (r in (0, H - 1)) + (col in (0, W - 1))
                c[{2: "corner", 1: "edge", 0: "interior"}[b]] += 1
    return [(FIXTURE_RUN, w, n) for w, n in sorted(c.items())]


def exp_attention(eps, rules):
    weights = defaultdict(list)
    per_decision = defaultdict(float)
    for e in eps:
        for st in e["steps"]:
            P, Q = len(st["predators"]), len(st["prey"])
            for p in range(P):
                seen = Counter()
                for k, cls in enumerate(e["entity_types"]):
                    i = seen[cls]
                    seen[cls] += 1
                    present = {
                        "PreyLocation": i < Q and bool(st["prey_alive"][min(i, Q - 1)]),
                        "SalientCellLocation": i < len(st["guidance"]),
                        "OtherPredatorLocation": i < P - 1,
                    }.get(cls, True)
                    if present:
                        w = f32(st["attention"][p, k])
                        weights[cls].append(w)
                        per_decision[(cls, e["episode"], st["t"], p)] += w
    rows = []
    for cls in sorted(weights):
        n_dec = sum(1 for k in per_decision if k[0] == cls)
        rows.append((FIXTURE_RUN, cls, len(weights[cls]), float(np.mean(weights[cls])), sum(weights[cls]) / n_dec))
    return rows


def exp_highlights(eps, rules):
    rows = []
    for e in eps:
        for st in e["steps"]:
            for p in range(len(st["action"])):
                q = [f32(v) for v, ok in zip(st["q"][p], st["legal"][p]) if ok]
                rows.append((FIXTURE_RUN, e["episode"], st["t"], f"predator_{p}", max(q) - min(q), len(q)))
    return sorted(rows, key=lambda r: (-r[4], r[1], r[2], r[3]))[:10]


def exp_unguided(eps, rules):
    return [
        (FIXTURE_RUN, e["episode"], st["t"])
        for e in eps
        if e["kind"] == "train"
        for st in e["steps"]
        if not st["guidance"]
    ]


def exp_provenance(eps, rules):
    import hashlib

    return sorted((f.name, hashlib.sha256(f.read_bytes()).hexdigest()) for f in map(Path, rules.ontology_files))


EXPECTED = {
    "episode_steps.rq": exp_episode_steps,
    "asr_per_epoch.rq": exp_asr_per_epoch,
    "mean_reward_per_episode.rq": exp_mean_reward,
    "illegal_actions_by_rule.rq": exp_illegal,
    "stays_with_free_neighbour.rq": exp_stays,
    "guidance_followed.rq": exp_guidance,
    "captures_corner_edge.rq": exp_captures,
    "attention_by_entity.rq": exp_attention,
    "highlights.rq": exp_highlights,
    "unguided_training_steps.rq": exp_unguided,
    "run_provenance.rq": exp_provenance,
}


def same(a, b):
    if isinstance(b, float) and isinstance(a, (int, float)):
        return (math.isnan(a) and math.isnan(b)) or a == pytest.approx(b, rel=1e-6, abs=1e-9)
    return a == b


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_example_query_answers(fixture_run, rules, name):  # noqa: F811
    runs_dir, eps = fixture_run
    res = run_query(runs_dir, name)
    got = res.values()
    want = EXPECTED[name](eps, rules)
    if name == "run_provenance.rq":
        assert sorted((r[3], r[4]) for r in got) == want
        assert all(r[0] == FIXTURE_RUN and r[1] and r[2] and r[5] == rules.ontology_hash for r in got)
        return
    assert want, f"the fixture gives {name} nothing to find: make it richer"
    if name == "asr_per_epoch.rq":  # an epoch without a success: its ASST is unbound (None), not the double NaN
        assert any(w[5] is None for w in want) and any(w[5] is not None for w in want)
    assert len(got) == len(want), (name, got[:5], want[:5])
    for g, w in zip(got, want):
        assert len(g) == len(w) and all(same(x, y) for x, y in zip(g, w)), (name, g, w)


# ---------------------------------------------------------------------- the command line
def cli(capsys, *argv):
    rc = main(["query", *argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_cli_formats(fixture_run, capsys):  # noqa: F811
    runs_dir, eps = fixture_run
    q = "SELECT ?n ?e { ?e run:episodeNumber ?n } ORDER BY ?n LIMIT 3"
    rc, out, _ = cli(capsys, q, "--runs-dir", str(runs_dir), "--format", "csv")
    assert rc == 0
    lines = out.strip().splitlines()
    assert lines[0] == "n,e" and lines[1].startswith("1,https://w3id.org/kbs/run/fixture/e1")
    rc, out, _ = cli(capsys, q, "--runs-dir", str(runs_dir), "--format", "tsv")
    assert out.splitlines()[0] == "?n\t?e" and out.splitlines()[1].startswith(
        "1\t<https://w3id.org/kbs/run/fixture/e1>"
    )
    rc, out, _ = cli(capsys, q, "--runs-dir", str(runs_dir), "--format", "json")
    j = json.loads(out)
    assert j["head"]["vars"] == ["n", "e"]
    assert j["results"]["bindings"][0]["n"] == {
        "type": "literal",
        "value": "1",
        "datatype": "http://www.w3.org/2001/XMLSchema#integer",
    }
    rc, out, _ = cli(
        capsys, "-f", str(QUERIES / "captures_corner_edge.rq"), "--runs-dir", str(runs_dir), "--run", FIXTURE_RUN
    )
    assert rc == 0 and out.splitlines()[0].split() == ["?run", "?where", "?captures"] and "rows)" in out
    rc, out, _ = cli(capsys, "ASK { ?d a run:Decision }", "--runs-dir", str(runs_dir), "--format", "json")
    assert json.loads(out)["boolean"] is True
    q = "CONSTRUCT { ?e run:episodeNumber ?n } WHERE { ?e run:episodeNumber ?n } LIMIT 2"
    rc, out, err = cli(capsys, q, "--runs-dir", str(runs_dir), "--format", "csv")
    assert rc == 0 and out.count(" .\n") == 2 and "written as N-Triples: --format csv is for SELECT and ASK" in err


def test_results_formats_are_oxigraphs_own_bytes(fixture_run):  # noqa: F811
    """csv, tsv and json answers are assembled cell by cell from Oxigraph's writer (each distinct term
    once): byte for byte what Oxigraph writes for the whole answer, on every example query over the
    fixture run and on terms its quoting and escaping must handle (commas, quotes, newlines, tabs,
    languages, datatypes, blank nodes, unbound cells, no rows, no variables)."""
    import pyoxigraph as ox

    from kbs.records.sparql import Result

    runs_dir, _ = fixture_run
    runs = open_runs(runs_dir)
    try:
        answers = [runs.query(f.read_text(), runs=[FIXTURE_RUN]) for f in sorted(QUERIES.glob("*.rq"))]
    finally:
        runs.close()
    assert sum(len(a.rows) for a in answers) > 100
    lit, iri, xsd = ox.Literal, ox.NamedNode, "http://www.w3.org/2001/XMLSchema#"
    odd = [
        iri("http://example.org/a,b"),
        ox.BlankNode("b1"),
        lit('with "quotes", a comma\na newline\r\ta tab'),
        lit("chat", language="fr"),
        lit("1", datatype=iri(xsd + "integer")),
        lit("1.5e3", datatype=iri(xsd + "double")),
        lit("-0.0", datatype=iri(xsd + "decimal")),
        lit("true", datatype=iri(xsd + "boolean")),
        lit("x", datatype=iri("http://example.org/dt")),
        lit("é ☃ \\ back"),
        lit(""),
        None,
    ]
    answers.append(
        Result("select", ["a", "b", "c"], [tuple(odd[(i + j) % len(odd)] for j in range(3)) for i in range(len(odd))])
    )
    answers += [Result("select", ["a"], []), Result("select", [], [()]), Result("ask", boolean=False)]
    answers.append(Result("select", ["é", "o"], [(odd[4], odd[1])]))  # (Oxigraph writes UTF-8, not \u escapes)
    for a in answers:
        for fmt in ("csv", "tsv", "json"):
            assert a.serialize(fmt) == a._oxigraph_serialize(fmt), (fmt, a.variables, a.rows[:3])


def test_cli_names_an_empty_query_a_run_given_as_runs_dir_and_a_missing_runs_dir(fixture_run, capsys, tmp_path):  # noqa: F811
    runs_dir, _ = fixture_run
    for text in ("", "  \n", "# only a comment\n"):
        rc, _, err = cli(capsys, text, "--runs-dir", str(runs_dir))
        assert rc == 2 and "the query is empty" in err, err
    rc, _, err = cli(capsys, "ASK {}", "--runs-dir", str(runs_dir / FIXTURE_RUN))
    assert rc == 2 and f"is a run, not a directory of runs: --runs-dir {runs_dir.resolve()} --run {FIXTURE_RUN}" in err
    (tmp_path / "a-file").write_text("x")
    for where, what in ((tmp_path / "none", "does not exist"), (tmp_path / "a-file", "is a file")):
        assert main(["runs", "list", "--runs-dir", str(where)]) == 2
        assert what in capsys.readouterr().err


def test_cli_syntax_error_points_at_line_and_column(fixture_run, capsys):  # noqa: F811
    runs_dir, _ = fixture_run
    q = "SELECT ?d\nWHERE { ?d a run:Decision .\n  FILTER(?d = ) }"
    rc, out, err = cli(capsys, q, "--runs-dir", str(runs_dir))
    assert rc == 2 and out == ""
    assert "line 3, column 3" in err, err
    src, caret = err.splitlines()[1:3]
    assert src.endswith("  FILTER(?d = ) }") and caret.index("^") == src.index("FILTER")
    rc, _, err = cli(capsys, "SELECT * { ?x a nope:Thing }", "--runs-dir", str(runs_dir))
    assert rc == 2 and "unknown prefix nope:" in err and "line 1, column 17" in err


def test_cli_unknown_run_names_the_runs(fixture_run, capsys):  # noqa: F811
    runs_dir, _ = fixture_run
    rc, _, err = cli(capsys, "ASK {}", "--runs-dir", str(runs_dir), "--run", "nosuch")
    assert rc == 2 and "nosuch" in err and "the runs there are: fixture" in err


def test_cli_is_read_only_unless_allowed(kb, tmp_path, capsys):
    from tests.kbs.fixtures import record_fixture

    record_fixture(kb, tmp_path / "w", n_epochs=1, episodes_per_epoch=2)
    upd = 'INSERT DATA { GRAPH <https://w3id.org/kbs/run/w> { <urn:x> rdfs:label "hello" } }'
    rc, _, err = cli(capsys, upd, "--runs-dir", str(tmp_path))
    assert rc == 6 and "read-only" in err
    rc, _, err = cli(capsys, 'ASK { <urn:x> rdfs:label "hello" }', "--runs-dir", str(tmp_path), "--format", "json")
    rc, out, _ = cli(capsys, 'ASK { <urn:x> rdfs:label "hello" }', "--runs-dir", str(tmp_path), "--format", "json")
    assert json.loads(out)["boolean"] is False
    rc, out, err = cli(capsys, upd, "--runs-dir", str(tmp_path), "--allow-update")
    assert rc == 0, err
    rc, out, _ = cli(capsys, 'ASK { <urn:x> rdfs:label "hello" }', "--runs-dir", str(tmp_path), "--format", "json")
    assert json.loads(out)["boolean"] is True


def test_cli_timeout_exits_3(fixture_run):  # noqa: F811
    # a subprocess: a timed-out query keeps computing in its thread until the process exits
    runs_dir, _ = fixture_run
    slow = "SELECT (COUNT(*) AS ?n) { ?a ?b ?c . ?d ?e ?f . ?g ?h ?i }"
    p = subprocess.run(
        [sys.executable, "-m", "kbs", "query", slow, "--runs-dir", str(runs_dir), "--timeout", "0.5"],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO,
    )
    assert p.returncode == 3, p.stderr
    assert "0.5 s" in p.stderr
