"""Explanations of recorded runs, checked against the record (independent SPARQL), the compiled
tables (kbs.inquiry), the synthetic fixture's own episode records, and HermiT."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import explain
from explain import plugin
from explain.errors import EpisodeOutOfRange, StepOutOfRange, UnknownAgentError, UnknownFormatError, UnknownRunError
from kbs import inquiry
from tests.explain.conftest import kbs_cmd


# ---------------------------------------------------------------------------------------- helpers
def recorded_options(run_dir, run, episode):
    """{(t, agent, action): (legal, q, {rules})} straight from the store (not through explain)."""
    from kbs.records.directory import open_runs

    runs = open_runs(run_dir.parent)
    try:
        ((order,),) = runs.query("SELECT ?o { ?r a run:Run ; run:actionOrder ?o }", runs=[run]).values()
        acts = [a.rsplit("#", 1)[1] for a in order.split()]
        rows = runs.query(
            f"""
            SELECT ?t ?agent ?qs ?legal ?illegal ?rule WHERE {{
              ?e run:episodeNumber {episode} . ?s run:inEpisode ?e ; run:stepIndex ?t .
              ?d run:inStep ?s ; run:choice/run:decidedBy/rdfs:label ?agent ; run:qValues ?qs .
              {{ ?d run:choice/run:legalActions/run:member ?legal }} UNION
              {{ ?d run:choice/run:option ?o . ?o a pu:IllegalOption ; pu:ofAction ?illegal OPTIONAL {{ ?o run:blockedBy ?rule }} }}
            }}""",
            runs=[run],
        ).values()
    finally:
        runs.close()
    out = {}
    for t, agent, qs, legal, illegal, rule in rows:
        a = (legal or illegal).rsplit("#", 1)[1]
        q = dict(zip(acts, map(float, qs.split())))[a]
        was_legal, q0, rules = out.get((t, agent, a), (legal is not None, q, set()))
        if rule:
            rules.add(rule.rsplit("#", 1)[1])
        out[(t, agent, a)] = (was_legal, q0, rules)
    return out


def state_arrays(ex, step):
    preds = np.array([step.predators[n] for n in ex.episode.predators])
    prey_names = sorted(set(ex.episode.prey))
    prey = np.array([step.prey.get(n, (0, 0)) for n in prey_names]).reshape(-1, 2)
    alive = np.array([n in step.prey for n in prey_names], dtype=bool)
    return preds, prey, alive


@pytest.fixture(scope="module")
def real_ex(real_run, kb):
    runs_dir, run_dir = real_run
    return explain.load_episode(run_dir, 1)


# ---------------------------------------------------------------------------------------- legality
@pytest.mark.parametrize("episode", [1, 2, 3])
def test_illegal_actions_have_the_recorded_rule_and_the_right_fact(real_run, kb, episode):
    runs_dir, run_dir = real_run
    ex = explain.load_episode(run_dir, episode)
    rec = recorded_options(run_dir, "real", episode)
    rules = kb.rules
    rule_index = {r.name: i for i, r in enumerate(rules.illegality_rules)}
    n_illegal = 0
    assert ex.steps and len(ex.steps) == ex.episode.steps_taken
    for s in ex.steps:
        preds, prey, alive = state_arrays(ex, s)
        reasons = inquiry.illegality_reasons(rules, ex.episode.shape, preds, prey, alive)[0]  # (P, A, R)
        mask = inquiry.legal_action_mask(rules, ex.episode.shape, preds, prey, alive)[0]
        for d in s.decisions:
            p = ex.episode.predators.index(d.agent)
            assert len(d.options) == rules.n_actions
            for o in d.options:
                a = rules.action_index(o.action.name)
                legal, q, rec_rules = rec[(s.t, d.agent, o.action.name)]
                assert o.legal == legal == bool(mask[p, a])
                assert o.q == pytest.approx(q)
                assert {r.rule.name for r in o.reasons} == rec_rules
                assert rec_rules == {rules.illegality_rules[r].name for r in np.flatnonzero(reasons[p, a])}
                for r in o.reasons:
                    n_illegal += 1
                    assert reasons[p, a, rule_index[r.rule.name]]
                    assert r.holds is True
                    target = tuple(np.asarray(d.cell) + rules.action_delta[a])
                    assert r.target == target
                    rule = rules.illegality_rules[rule_index[r.rule.name]]
                    assert r.cell_class.name == rule.cell
                    assert r.rule.path[:2] == [rule.name, "IllegalOption"]
                    if rule.cell == "OffGridCell":
                        assert r.off_grid and "is an OffGridCell" in r.fact and "boundary" in r.fact
                    elif rule.cell == "ConflictCell":
                        there = [n for n, c in s.predators.items() if tuple(c) == target]
                        assert there and r.occupants == there
                        assert f"is a ConflictCell because {there[0]} occupies it" in r.fact
    assert n_illegal > 0  # a 5x5 grid with three predators always has some


def test_wording_of_a_blocked_move(real_ex):
    facts = [r.fact for s in real_ex.steps for d in s.decisions for o in d.options for r in o.reasons]
    for f in facts:
        assert f.startswith(
            ("the cell above (", "the cell below (", "the cell to the left (", "the cell to the right (")
        )


# ---------------------------------------------------------------------------------------- the choice
def test_chosen_action_class_path_q_and_margin(real_run, kb):
    runs_dir, run_dir = real_run
    for episode in (1, 2):
        ex = explain.load_episode(run_dir, episode)
        rec = recorded_options(run_dir, "real", episode)
        for s in ex.steps:
            for d in s.decisions:
                assert d.chosen.path == kb.class_path(d.chosen.name)
                assert d.chosen.path[-1] == "Action" and d.chosen.qname == f"act:{d.chosen.name}"
                legal_q = {a: q for (t, ag, a), (lg, q, _) in rec.items() if t == s.t and ag == d.agent and lg}
                assert d.q == pytest.approx(rec[(s.t, d.agent, d.chosen.name)][1])
                others = {a: q for a, q in legal_q.items() if a != d.chosen.name}
                if others:
                    best = max(others, key=others.get)
                    assert d.runner_up == best
                    assert d.margin == pytest.approx(d.q - others[best])
                else:
                    assert d.margin is None
                assert d.importance == pytest.approx(max(legal_q.values()) - min(legal_q.values()))
                if not d.explored:  # a greedy choice is the legal argmax, so its margin is >= 0
                    assert d.chosen.name == max(legal_q, key=legal_q.get)
                    assert d.margin is None or d.margin >= 0


def test_the_record_is_explained_as_it_was_played(synthetic_run, kb):
    """Against the fixture's own episode records: positions, choice, exploration, reward parts,
    attention per entity, guidance and captures."""
    runs_dir, run_dir, episodes = synthetic_run
    rules = kb.rules
    captures_seen = guidance_seen = conflicts_seen = 0
    for ep in episodes:
        ex = explain.load_episode(run_dir, ep["episode"])
        assert ex.episode.kind == ep["kind"] and ex.episode.success == ep["success"]
        assert [s.t for s in ex.steps] == [st["t"] for st in ep["steps"]]
        for s, st in zip(ex.steps, ep["steps"]):
            assert list(s.predators.values()) == [tuple(x) for x in st["predators"].tolist()]
            assert s.salient == [tuple(g) for g in st["guidance"]]
            assert sorted(c.prey for c in s.captures) == [f"prey_{q}" for q in np.flatnonzero(st["captured"])]
            captures_seen += len(s.captures)
            for p, d in enumerate(s.decisions):
                assert d.agent == f"predator_{p}"
                assert d.chosen.name == rules.action_names[st["action"][p]]
                assert d.explored == bool(st["explored"][p])
                assert d.to_cell == tuple(st["next_predators"][p])
                assert d.reward == pytest.approx(float(st["reward"][p]), abs=1e-6)
                parts = {rp.component.name: rp.value for rp in d.reward_parts}
                assert parts == pytest.approx({k: float(v[p]) for k, v in st["reward_parts"].items() if v[p] != 0})
                # attention: slot 0 is self, slot 1 prey_0, slots 2.. the other predators, last the salient cell
                att = st["attention"][p]
                by_name = {o.name: o.attention for o in d.observations}
                assert by_name["self"] == pytest.approx(att[0], rel=1e-6)
                if st["prey_alive"][0]:
                    assert by_name["prey_0"] == pytest.approx(att[1], rel=1e-6)
                others = [j for j in range(len(st["predators"])) if j != p]
                for k, j in enumerate(others):
                    assert by_name[f"predator_{j}"] == pytest.approx(att[2 + k], rel=1e-6)
                assert [o.attention for o in d.attention] == sorted((o.attention for o in d.attention), reverse=True)
                for g in d.guidance:
                    guidance_seen += 1
                    before = abs(d.cell[0] - g.cell[0]) + abs(d.cell[1] - g.cell[1])
                    after = abs(d.to_cell[0] - g.cell[0]) + abs(d.to_cell[1] - g.cell[1])
                    assert (g.distance_before, g.distance_after, g.toward) == (before, after, after < before)
                    if g.toward:
                        assert d.toward is not None
                # the chosen action's own illegality: the game carried it out as a stay
                if not st["legal"][p, st["action"][p]]:
                    assert not d.chosen_legal and "carried it out as a stay" in d.moved
                elif st["reward_parts"]["conflict_penalty"][p] != 0:
                    assert "was cancelled by a conflict" in d.moved
                    conflicts_seen += 1
    assert guidance_seen > 0 and captures_seen > 0 and conflicts_seen > 0


# ---------------------------------------------------------------------------------------- highlights
def test_highlights_rank_steps_by_q_spread(synthetic_run, kb):
    runs_dir, run_dir, episodes = synthetic_run
    ep = max(episodes, key=lambda e: len(e["steps"]))
    ex = explain.load_episode(run_dir, ep["episode"])
    spread = {}
    for st in ep["steps"]:
        q, legal = st["q"].astype(np.float64), st["legal"]
        spread[st["t"]] = max(q[p][legal[p]].max() - q[p][legal[p]].min() for p in range(len(q)) if legal[p].any())
    top = explain.highlights(ex, k=4)
    assert top.summary == "highlights" and len(top.steps) == min(4, len(spread))
    want = sorted(spread, key=lambda t: (-spread[t], t))[:4]
    assert [s.t for s in top.steps] == want
    assert [s.rank for s in top.steps] == list(range(1, len(want) + 1))
    imps = [s.importance for s in top.steps]
    assert imps == sorted(imps, reverse=True)
    assert imps == pytest.approx([spread[t] for t in want], rel=1e-6)
    # a highlight keeps its full explanation
    assert all(s.decisions and s.decisions[0].options for s in top.steps)
    assert len(ex.steps) == len(ep["steps"])  # the original is untouched


# ---------------------------------------------------------------------------------------- renderers
def test_every_format_renders(real_ex):
    assert set(plugin.names()) >= {"text", "markdown", "json", "html"}
    text = explain.render(real_ex, "text")
    assert "⊑ Move ⊑ Action" in text or "stay ⊑ Stay ⊑ Action" in text
    assert "step 0" in text and "predator_0 stood on" in text and "attention:" in text
    md = explain.render(real_ex, "markdown")
    assert md.startswith("# Episode 1 of run real") and "| action | class path | legal | Q | why illegal |" in md
    data = json.loads(explain.render(real_ex, "json"))
    assert data["schema"] == "kbs-explanation/1" and data["episode"]["number"] == 1
    assert len(data["steps"]) == len(real_ex.steps)
    d0 = data["steps"][0]["decisions"][0]
    assert {"agent", "cell", "observations", "options", "chosen", "margin", "explored", "reward_parts"} <= set(d0)
    page = explain.render(real_ex, "html")
    assert page.startswith("<!DOCTYPE html>") and page.count("<svg") == len(real_ex.steps)
    assert "<script" not in page and "http://" not in page.replace("http://www.w3.org/2000/svg", "")
    assert "<link" not in page and "<style>" in page


def test_attention_is_named_and_typed(real_ex):
    d = real_ex.steps[0].decisions[0]
    names = {o.name: o.entity_class.qname for o in d.attention}
    assert names["self"] == "st:SelfLocation" and names["prey_0"] == "st:PreyLocation"
    assert names["predator_1"] == "st:OtherPredatorLocation"
    assert sum(o.attention for o in d.attention) == pytest.approx(1.0, abs=1e-4)  # softmax over the entities


def test_html_escapes_what_it_shows(real_ex):
    import copy

    ex = copy.deepcopy(real_ex)
    evil = "<script>alert('x')</script>"
    ex.run.name = evil
    d = ex.steps[0].decisions[0]
    d.observations[1].name = evil
    d.options[0].action.path = [evil, "Move"]
    page = explain.render(ex, "html")
    assert "<script>" not in page and "&lt;script&gt;alert(&#x27;x&#x27;)&lt;/script&gt;" in page
    md = explain.render(ex, "markdown")
    assert "<script>" not in md


def test_html_escapes_a_label_from_the_store(synthetic_run, tmp_path, kb):
    """A predator's rdfs:label in the record is `<script>`; the page shows it as text."""
    import shutil

    from kbs.records.stores import open_store

    runs_dir, run_dir, _ = synthetic_run
    copy_dir = tmp_path / "runs" / "synthetic"
    shutil.copytree(run_dir, copy_dir)
    st = open_store(copy_dir)
    g = "https://w3id.org/kbs/run/synthetic"
    st.update(f"""DELETE {{ GRAPH <{g}> {{ <{g}/predator_0> rdfs:label ?l }} }}
                  INSERT {{ GRAPH <{g}> {{ <{g}/predator_0> rdfs:label "<script>alert(1)</script>" }} }}
                  WHERE {{ GRAPH <{g}> {{ <{g}/predator_0> rdfs:label ?l }} }}""")
    st.close()
    ex = explain.load_episode(copy_dir, 1, steps=[0])
    assert ex.episode.predators[0] == "<script>alert(1)</script>"
    page = explain.render(ex, "html")
    assert "<script>" not in page and "&lt;script&gt;alert(1)&lt;/script&gt;" in page


def test_a_renderer_can_be_registered(real_ex, tmp_path, monkeypatch):
    mod = tmp_path / "my_renderer.py"
    mod.write_text("def render(ex, **kw):\n    return f'{ex.run.name}:{len(ex.steps)}'\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    plugin.register("count", "my_renderer")
    try:
        assert explain.render(real_ex, "count") == f"real:{len(real_ex.steps)}"
    finally:
        plugin._plugins.pop("count")
    with pytest.raises(UnknownFormatError, match="the formats are: html, json, markdown, text"):
        explain.render(real_ex, "count")


# ---------------------------------------------------------------------------------------- filters, errors
def test_step_and_agent_filters(real_run):
    runs_dir, run_dir = real_run
    ex = explain.load_episode(runs_dir, 2, run="real", steps=[1, 3], agent="predator_2")
    assert [s.t for s in ex.steps] == [1, 3]
    assert all([d.agent for d in s.decisions] == ["predator_2"] for s in ex.steps)
    # the other predators still stand where they stood (the facts need them)
    assert all(len(s.predators) == 3 for s in ex.steps)
    with pytest.raises(StepOutOfRange, match=r"step 99 is not in episode 2: it has \d+ steps \(t = 0-\d+\)"):
        explain.load_episode(run_dir, 2, steps=[99])
    with pytest.raises(UnknownAgentError, match="the predators are: predator_0, predator_1, predator_2"):
        explain.load_episode(run_dir, 2, agent="predator_7")
    with pytest.raises(EpisodeOutOfRange, match=r"it has 3 episodes \(1-3\)"):
        explain.load_episode(run_dir, 4)
    with pytest.raises(UnknownRunError, match="the runs there are: real"):
        explain.load_episode(runs_dir, 1, run="nope")


def test_cli_filters_and_formats(real_run, capsys, tmp_path):
    from explain.cli import main

    runs_dir, _ = real_run
    assert main(["--episode", "2", "--runs-dir", str(runs_dir), "--step", "1", "--agent", "predator_1"]) == 0
    out = capsys.readouterr().out
    assert "run real (the most recent run in" in out
    assert "step 1\n" in out and "step 0\n" not in out and "step 2\n" not in out
    assert "predator_1 stood on" in out and "predator_0 stood on" not in out
    target = tmp_path / "e2.html"
    assert (
        main(
            [
                "--episode",
                "2",
                "--runs-dir",
                str(runs_dir),
                "--format",
                "html",
                "-o",
                str(target),
                "--summary",
                "highlights",
                "--k",
                "2",
            ]
        )
        == 0
    )
    page = target.read_text()
    assert page.count("<svg") == 2 and "#1: step" in page
    assert (
        main(["--episode", "2", "--runs-dir", str(runs_dir), "--format", "json", "--summary", "highlights", "--k", "3"])
        == 0
    )
    data = json.loads(capsys.readouterr().out)
    assert data["summary"] == "highlights" and [s["rank"] for s in data["steps"]] == [1, 2, 3]
    # an output file that cannot be written is bad input (exit 2), named, with nothing else printed
    bad = tmp_path / "no" / "such" / "dir" / "x.txt"
    assert main(["--episode", "2", "--runs-dir", str(runs_dir), "-o", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: cannot write -o {bad}: No such file or directory") and "Errno" not in err


def test_an_ontologies_directory_asked_for_must_load(real_run, capsys, tmp_path):
    """--ontologies names the files to label with: one that is missing or broken is an error (2, or the
    ontology's own 4 naming the file), not an explanation quietly without labels."""
    import shutil

    from explain.cli import main
    from tests.conftest import ONTOLOGIES

    runs_dir, _ = real_run
    args = ["--episode", "2", "--runs-dir", str(runs_dir), "--step", "1"]
    assert main([*args, "--ontologies", str(tmp_path / "none")]) == 2
    assert "--ontologies" in capsys.readouterr().err
    broken = tmp_path / "broken"
    shutil.copytree(ONTOLOGIES, broken)
    (broken / "action.owl").write_text("<rdf:RDF")
    assert main([*args, "--ontologies", str(broken)]) == 4
    assert "action.owl" in capsys.readouterr().err
    assert main([*args, "--ontologies", str(ONTOLOGIES)]) == 0


def test_a_run_copied_under_another_name_is_explained(real_run, capsys, tmp_path):
    """A run directory renamed or copied keeps the IRIs it was recorded under (its store's own name)."""
    import shutil

    from explain.cli import main

    runs_dir, _ = real_run
    shutil.copytree(runs_dir / "real", tmp_path / "runs" / "copied")
    assert main(["--episode", "2", "--runs-dir", str(tmp_path / "runs"), "--run", "copied", "--step", "1"]) == 0
    out = capsys.readouterr().out
    assert "run copied" in out and "predator_1 stood on" in out
    # an experiment's directory named as a run: the --runs-dir and run names to use
    shutil.copytree(runs_dir / "real", tmp_path / "runs" / "exp1" / "baseline-R-s0")
    assert main(["--episode", "2", "--runs-dir", str(tmp_path / "runs"), "--run", "exp1"]) == 2
    err = capsys.readouterr().err
    assert f"is a directory of runs (an experiment), not a run: --runs-dir {tmp_path / 'runs' / 'exp1'}" in err
    assert "baseline-R-s0" in err


def test_cli_errors_exit_2(real_run, capsys):
    from explain.cli import main

    runs_dir, _ = real_run
    cases = [
        (["--episode", "1", "--run", "nope"], "no run named 'nope' in", "the runs there are: real"),
        (["--episode", "40"], "episode 40 is not recorded in run 'real': it has 3 episodes (1-3)", ""),
        (["--episode", "1", "--step", "500"], "step 500 is not in episode 1", ""),
        (["--episode", "1", "--agent", "wolf"], "no predator named 'wolf'", "predator_0, predator_1, predator_2"),
        (["--episode", "1", "--format", "pdf"], "unknown explanation format 'pdf'", "html, json, markdown, text"),
        (["--episode", "1", "--summary", "highlights", "--k", "0"], "--k must be at least 1", ""),
        (["--episode", "x"], "invalid int value: 'x'", ""),
    ]
    for args, msg, more in cases:
        assert main(["--runs-dir", str(runs_dir), *args]) == 2, args
        err = capsys.readouterr().err
        assert msg in err and more in err, err
    assert main(["--episode", "1", "--runs-dir", str(runs_dir.parent / "no-such-dir")]) == 2
    assert "no run or runs directory at" in capsys.readouterr().err


def test_cli_error_from_the_shell_has_no_traceback(real_run):
    from tests.explain.conftest import kbs_cmd

    runs_dir, _ = real_run
    p = kbs_cmd("explain", "--runs-dir", str(runs_dir), "--episode", "1", "--run", "nope")
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert p.stderr.strip() == f"error: no run named 'nope' in {runs_dir}; the runs there are: real"


def test_default_run_is_the_most_recent(synthetic_run, tmp_path, kb):
    import os
    import shutil

    runs_dir, run_dir, _ = synthetic_run
    d = tmp_path / "runs"
    shutil.copytree(run_dir, d / "synthetic")
    from tests.kbs.fixtures import record_fixture

    record_fixture(kb, d / "later", n_epochs=1, episodes_per_epoch=2, max_steps=5, seed=9)
    old = os.stat(d / "synthetic").st_mtime - 100
    for p in [d / "synthetic", d / "synthetic" / "store"]:
        os.utime(p, (old, old))
    ex = explain.load_episode(d, 1)
    assert ex.run.name == "later" and ex.run.chosen_as.startswith(f"the most recent run in {d}/ (of 2")
    assert "run later (the most recent run in" in explain.render(ex, "text")


# ---------------------------------------------------------------------------------------- HermiT
def test_verify_agrees_with_hermit(real_run, capsys):
    from explain.cli import main

    runs_dir, run_dir = real_run
    ex = explain.load_episode(run_dir, 1)
    t = max(ex.steps, key=lambda s: sum(len(d.illegal) for d in s.decisions)).t  # the most constrained step
    code = main(["--episode", "1", "--runs-dir", str(runs_dir), "--step", str(t), "--verify", "--format", "json"])
    data = json.loads(capsys.readouterr().out)
    assert code == 0, data["verification"]
    v = data["verification"]
    assert v["step"] == t and v["agrees"] is True and len(v["per_agent"]) == 3
    for a in v["per_agent"]:
        d = ex.step(t).decision(a["agent"])
        assert sorted(a["hermit"]) == sorted(a["recorded"]) == sorted(o.action.name for o in d.options if o.legal)
        assert a["hermit_rules"] == a["recorded_rules"]
        assert a["recorded_rules"] == {o.action.name: [r.rule.name for r in o.reasons] for o in d.illegal}
    from explain.model import Verification
    from explain.renderers.text import verification_lines

    assert (
        f"step {t}: the reasoner's legal actions and the recorded ones agree"
        in verification_lines(Verification(**v))[0]
    )


# ---------------------------------------------------------------------------------------- lean imports
def test_explain_never_imports_torch_rl_or_owlready2(real_run):
    import subprocess
    import sys

    from tests.explain.conftest import REPO

    runs_dir, _ = real_run
    code = (
        "import sys; from explain.cli import main; "
        f"rc = main(['--episode', '1', '--runs-dir', {str(runs_dir)!r}, '--format', 'json', '-o', '/dev/null']); "
        "bad = [m for m in sys.modules if m.split('.')[0] in ('torch', 'rl', 'owlready2', 'rdflib', 'tyro')]; "
        "print(rc, bad)"
    )
    p = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert p.stdout.strip() == "0 []", p.stdout + p.stderr


def test_queries_use_only_terms_of_the_closed_vocabularies():
    """Every act:/st:/pu:/run: term in explain's SPARQL is defined by the ontologies (kbs.vocab)."""
    import re
    from pathlib import Path

    from kbs.vocab import ACT, PU, RUN, ST

    ns = {"act": ACT, "st": ST, "pu": PU, "run": RUN}
    src = (Path(explain.__file__).parent / "reader.py").read_text()
    used = set(re.findall(r"\b(act|st|pu|run):([A-Za-z_]\w*)", src))
    assert used
    for prefix, term in used:
        getattr(ns[prefix], term)  # AttributeError if the ontology does not define it


def test_no_nan_in_json(real_ex):
    data = json.loads(explain.render(real_ex, "json"))

    def walk(x):
        if isinstance(x, float):
            assert math.isfinite(x)
        elif isinstance(x, dict):
            for v in x.values():
                walk(v)
        elif isinstance(x, list):
            for v in x:
                walk(v)

    walk(data)


# ---------------------------------------------------------------------------------------- ontologies
DIAGONAL_OWL = """<?xml version="1.0"?>
<rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#" xmlns:owl="http://www.w3.org/2002/07/owl#"
         xmlns:rdfs="http://www.w3.org/2000/01/rdf-schema#" xmlns:act="https://w3id.org/kbs/action#">
<owl:Ontology rdf:about="https://w3id.org/kbs/diagonal">
  <owl:imports rdf:resource="https://w3id.org/kbs/action"/>
</owl:Ontology>
<owl:NamedIndividual rdf:about="https://w3id.org/kbs/action#upright">
  <rdf:type rdf:resource="https://w3id.org/kbs/action#DiagonalMove"/>
  <act:actionIndex rdf:datatype="http://www.w3.org/2001/XMLSchema#integer">5</act:actionIndex>
  <act:rowDelta rdf:datatype="http://www.w3.org/2001/XMLSchema#integer">-1</act:rowDelta>
  <act:colDelta rdf:datatype="http://www.w3.org/2001/XMLSchema#integer">1</act:colDelta>
  <rdfs:label xml:lang="en">upright</rdfs:label>
</owl:NamedIndividual>
</rdf:RDF>
"""


def test_changed_or_missing_ontologies_are_said(synthetic_run, tmp_path, monkeypatch):
    import shutil

    from tests.conftest import ONTOLOGIES

    runs_dir, run_dir, _ = synthetic_run
    ex = explain.load_episode(run_dir, 1, steps=[0])
    assert ex.run.ontology_note.startswith("ontologies: the run's own")
    assert all(f["matches"] for f in ex.run.ontology_files) and len(ex.run.ontology_files) == 4
    # the knowledge engineer edited a label since the run: explanations use the edit and say so
    edited = tmp_path / "onto"
    shutil.copytree(ONTOLOGIES, edited)
    pursuit = edited / "pursuit.owl"
    pursuit.write_text(pursuit.read_text().replace(">Boundary-blocked option<", ">Edge-blocked option<"))
    ex2 = explain.load_episode(run_dir, 1, ontologies=edited)
    assert "differ from the run's (pursuit.owl changed since it was recorded)" in ex2.run.ontology_note
    labels = {r.rule.label for s in ex2.steps for d in s.decisions for o in d.options for r in o.reasons}
    assert "Edge-blocked option" in labels and "Boundary-blocked option" not in labels
    # the run's files unchanged, and one more beside them (a diagonal move): another game, not the run's own
    more = tmp_path / "more"
    shutil.copytree(ONTOLOGIES, more)
    (more / "diagonal.owl").write_text(DIAGONAL_OWL)
    ex4 = explain.load_episode(run_dir, 1, steps=[0], ontologies=more)
    assert "differ from the run's (diagonal.owl not the run's)" in ex4.run.ontology_note
    # no ontologies at all (none kept with the run, none where it loaded them, none by default): still an
    # explanation, from the names in the record
    bare = tmp_path / "runs" / "bare"
    shutil.copytree(run_dir, bare)
    shutil.rmtree(bare / "ontologies", ignore_errors=True)
    (bare / "ontology.json").unlink(missing_ok=True)
    monkeypatch.setenv("KBS_ONTOLOGIES", str(tmp_path / "nowhere"))
    monkeypatch.chdir(tmp_path)
    ex3 = explain.load_episode(bare, 1, steps=[0])
    d = ex3.steps[0].decisions[0]
    assert d.chosen.path == [d.chosen.name] and "could not be loaded" in ex3.run.ontology_note
    assert all(r.rule.name.endswith("BlockedOption") and r.holds for o in d.options for r in o.reasons)
    assert "step 0" in explain.render(ex3, "text")


# ---------------------------------------------------------------------------------------- an endpoint
def test_a_run_on_a_sparql_endpoint_explains_the_same(kb, synthetic_run, tmp_path):
    from tests.kbs.fixtures import record_fixture
    from tests.kbs.test_store import oxigraph_serve

    runs_dir, run_dir, _ = synthetic_run
    with oxigraph_serve(tmp_path / "ox") as url:
        record_fixture(
            kb, url, name="synthetic", n_epochs=1, episodes_per_epoch=4, train_per_epoch=2, max_steps=20, seed=5
        )
        remote = explain.load_episode(url, 1, ontologies=kb.files[0].parent).to_dict()
        local = explain.load_episode(run_dir, 1).to_dict()
        assert remote["run"]["source"] == url
        for k in ("name", "iri", "ontology_hash", "network"):
            assert remote["run"][k] == local["run"][k]
        assert [f["sha256"] for f in remote["run"]["ontology_files"]] == [
            f["sha256"] for f in local["run"]["ontology_files"]
        ]
        remote.pop("run"), local.pop("run")
        assert remote == local and len(remote["steps"]) == 10


# ---------------------------------------------------------------------------------------- distances
def test_distances_count_the_ontologys_moves_with_diagonal_moves(tmp_path):
    """Four diagonal moves added as Protégé saves them: an explanation's distances are the fewest of those
    moves (Chebyshev here), not |rows| + |cols|, for what a predator saw and for the salient cells."""
    from kbs.ontology import ACT
    from tests.explain.conftest import kbs_cmd
    from tests.kbs.conftest import protege_edit
    from tests.kbs.test_edits import _individual

    diagonals = {"up_left": (-1, -1), "up_right": (-1, 1), "down_left": (1, -1), "down_right": (1, 1)}

    def edit(world, ns):
        for i, (name, (dr, dc)) in enumerate(diagonals.items()):
            _individual(
                ns["act"],
                world[ACT + "DiagonalMove"],
                name,
                name.replace("_", "-"),
                "Move one cell diagonally.",
                **{ACT + "rowDelta": dr, ACT + "colDelta": dc, ACT + "actionIndex": 5 + i},
            )

    onto = protege_edit(tmp_path / "o", edit)
    runs = tmp_path / "runs"
    p = kbs_cmd(
        *("train", "--runs-dir", str(runs), "--name", "diag", "--ontologies", str(onto), "--grid-size", "7"),
        *("--epochs", "1", "--episodes-per-epoch", "2", "--train-episodes", "1", "--max-steps", "12"),
        *("--guidance", "oracle", "--no-progress", "--no-tensorboard"),
    )
    assert p.returncode == 0, p.stderr[-3000:]
    seen = differs = guided = 0
    for episode in (1, 2):
        ex = explain.load_episode(runs / "diag", episode)
        for s in ex.steps:
            for d in s.decisions:
                me = s.predators[d.agent]
                for o in d.observations:
                    if o.cell is None or o.name == "self":
                        continue
                    dr, dc = abs(o.cell[0] - me[0]), abs(o.cell[1] - me[1])
                    assert o.distance == max(dr, dc), (o.name, o.cell, me)
                    seen += 1
                    differs += min(dr, dc) > 0  # where Manhattan would say more
                for g in d.guidance:
                    assert g.distance_before == max(abs(g.cell[0] - me[0]), abs(g.cell[1] - me[1]))
                    guided += 1
    assert seen and differs and guided


@pytest.mark.parametrize("tokens", [False, True])
def test_a_predator_saw_the_salient_cells_only_when_they_were_in_its_input(tmp_path, tokens):
    """Guided training's salient cells steer exploration; they enter a predator's input only with
    salient_tokens (default off). `kbs explain` listed them under what each predator saw (a
    st:SalientCellLocation) either way; now only when seen, while "guidance:" names them always."""
    args = ["train", "--runs-dir", str(tmp_path), "--name", "g", "--guidance", "oracle", "--replay", "aper"]
    args += ["--grid-size", "5", "--epochs", "1", "--episodes-per-epoch", "2", "--train-episodes", "1"]
    args += ["--max-steps", "6", "--no-progress", "--no-tensorboard", "--seed", "2"]
    args += ["--salient-tokens"] if tokens else []
    p = kbs_cmd(*args, cwd=tmp_path)
    assert p.returncode == 0, p.stderr[-3000:]
    out = kbs_cmd("explain", "--runs-dir", str(tmp_path), "--run", "g", "--episode", "1", cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "guidance: moved toward the salient cell" in out.stdout or "guidance: salient cell" in out.stdout
    assert ("(st:SalientCellLocation) at" in out.stdout) == tokens


def test_a_mark_names_the_step_the_person_saw_when_it_took_effect_later():
    """A click takes effect at the next step the trainer asks for guidance; at full speed that is often
    later than the step the page showed (run:shownStep). The latency is counted from the step shown, so
    the explanation names that step unless it is this one (before: always 'after the step was shown')."""
    from explain.describe import marked
    from explain.model import StepExplanation

    here = StepExplanation(t=7, episode=12)
    assert marked(("person-1", 412.0, (12, 7)), here) == " marked by person-1 (412 ms after this step was shown)"
    assert marked(("person-1", 412.0, (12, 3)), here) == " marked by person-1 (clicked 412 ms after step 3 was shown)"
    assert marked(("person-2", 80.4, (11, 97)), here) == (
        " marked by person-2 (clicked 80 ms after step 97 of episode 11 was shown)"
    )
    assert marked(("person-1", 412.0, None), here) == " marked by person-1 (412 ms after the step shown on the page)"
    assert marked(("oracle", None, None), here) == " marked by oracle"
    assert marked(("person-1", 5.0), here) == " marked by person-1 (5 ms after the step shown on the page)"
