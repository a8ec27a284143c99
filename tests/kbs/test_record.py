"""RunRecorder: the RDF it writes matches the episode records; provenance; replace on resume;
a run killed with SIGKILL leaves a store that opens and holds every episode recorded before."""

import hashlib
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from kbs.records.errors import RecordError
from kbs.records.iris import file_iri, run_iri
from kbs.records.journal import pending
from kbs.records.local import LocalRunStore
from kbs.records.quads import RunRecorder
from kbs.records.stores import open_store
from tests.conftest import REPO
from tests.kbs.fixtures import FIXTURE_CONFIG, FIXTURE_RUN, fixture_run, generate_episodes  # noqa: F401

G = run_iri(FIXTURE_RUN)


@pytest.fixture(scope="module")
def store(fixture_run):  # noqa: F811
    runs_dir, eps = fixture_run
    st = LocalRunStore(runs_dir / FIXTURE_RUN, read_only=True)
    yield st
    st.close()


def one(store, q):
    rows = store.query(q).values()
    assert len(rows) == 1, rows
    return rows[0]


def test_provenance_is_prov_o(store, kb):
    name, h, cfg = one(
        store,
        f"SELECT ?n ?h ?json {{ <{G}> a run:Run ; run:runName ?n ; run:ontologyHash ?h ; "
        f"run:configuration ?c . ?c a run:Configuration ; run:configJson ?json }}",
    )
    assert name == FIXTURE_RUN and h == kb.rules.ontology_hash
    import json

    assert json.loads(cfg) == FIXTURE_CONFIG
    files = store.query(
        f"SELECT ?f ?name ?sha {{ <{G}> run:ontologyFile ?f . ?f a run:OntologyFile ; "
        f"run:fileName ?name ; run:sha256 ?sha }} ORDER BY ?name"
    ).values()
    want = sorted((f.name, hashlib.sha256(f.read_bytes()).hexdigest()) for f in kb.files)
    assert [(n, s) for _, n, s in files] == want
    assert all(f == file_iri(s) and f.startswith("ni:///sha-256;") for f, _, s in files)
    settings = dict(
        store.query("SELECT ?k ?v { ?c run:setting ?s . ?s run:settingKey ?k ; run:settingValue ?v }").values()
    )
    assert settings["lr"] == "6.25e-05" and settings["preset"] == '"fixture"'
    assert one(store, f"SELECT (COUNT(?t) AS ?n) {{ <{G}> prov:startedAtTime ?t }}") == (1,)
    assert one(store, f"SELECT (COUNT(?t) AS ?n) {{ <{G}> prov:endedAtTime ?t }}") == (1,)


def test_counts_match_the_records(store, fixture_run, rules):  # noqa: F811
    _, eps = fixture_run
    decisions = sum(len(e["steps"]) * 3 for e in eps)
    A = rules.n_actions
    assert one(store, "SELECT (COUNT(*) AS ?n) { ?e a run:Episode }") == (len(eps),)
    assert one(store, "SELECT (COUNT(*) AS ?n) { ?s a run:Step }") == (sum(len(e["steps"]) for e in eps),)
    assert one(store, "SELECT (COUNT(*) AS ?n) { ?d a run:Decision }") == (decisions,)
    legal = sum(int(np.sum(st["legal"])) for e in eps for st in e["steps"])
    assert one(store, "SELECT (COUNT(*) AS ?n) { ?d run:choice/run:legalActions/run:member ?a }") == (legal,)
    assert one(store, "SELECT (COUNT(*) AS ?n) { ?d run:choice/run:option ?o . ?o a pu:IllegalOption }") == (
        decisions * A - legal,
    )
    assert one(store, "SELECT (COUNT(*) AS ?n) { ?d run:qValues ?q }") == (decisions,)
    alive = sum(int(np.sum(st["prey_alive"])) for e in eps for st in e["steps"])
    assert one(
        store, "SELECT (COUNT(*) AS ?n) { ?s run:position [ a run:Position ; run:ofAgent ?a ; run:atCell ?c ] }"
    ) == (alive,)
    explored = sum(int(np.sum(st["explored"])) for e in eps for st in e["steps"])
    assert one(store, "SELECT (COUNT(*) AS ?n) { ?d run:explored true }") == (explored,) and explored > 0
    blocked = sum(int(np.sum(st["blocked_by"])) for e in eps for st in e["steps"])
    assert one(store, "SELECT (COUNT(*) AS ?n) { ?d run:choice/run:option/run:blockedBy ?r }") == (blocked,)
    captures = sum(int(np.sum(st["captured"])) for e in eps for st in e["steps"])
    assert one(store, "SELECT (COUNT(*) AS ?n) { ?c a run:Capture }") == (captures,) and captures > 0
    assert one(store, "SELECT (COUNT(*) AS ?n) { ?s run:salientCell ?c }") == (
        sum(len(st["guidance"]) for e in eps for st in e["steps"]),
    )


def test_one_decision_in_detail(store, fixture_run, rules):  # noqa: F811
    _, eps = fixture_run
    ep = eps[0]
    t = next(i for i, st in enumerate(ep["steps"]) if st["guidance"] and not st["legal"].all())
    st = ep["steps"][t]
    p = int(np.flatnonzero(~st["legal"].all(axis=1))[0])
    D = f"{G}/e{ep['episode']}/t{t}/p{p}"
    row = one(
        store,
        f"SELECT ?a ?fr ?fc ?tr ?tc ?x ?rw ?who {{ <{D}> a run:Decision ; run:choice [ a run:Choice ; run:chosenAction ?a ; "
        f"run:fromCell [ st:row ?fr ; st:col ?fc ] ; run:toCell [ st:row ?tr ; st:col ?tc ] ; "
        f"run:reward ?rw ; run:decidedBy ?who ] ; run:inStep/run:stepIndex {t} "
        f"OPTIONAL {{ <{D}> run:explored ?x }} }}",
    )
    assert row[0] == rules.action_iris[st["action"][p]]
    assert row[1:5] == (*map(int, st["predators"][p]), *map(int, st["next_predators"][p]))
    assert bool(row[5]) == bool(st["explored"][p]) and row[6] == float(st["reward"][p])
    assert row[7] == f"{G}/predator_{p}"
    legal = {a for (a,) in store.query(f"SELECT ?a {{ <{D}> run:choice/run:legalActions/run:member ?a }}").values()}
    illegal = {
        a
        for (a,) in store.query(
            f"SELECT ?a {{ <{D}> run:choice/run:option ?o . ?o a pu:IllegalOption ; pu:ofAction ?a }}"
        ).values()
    }
    assert legal == {rules.action_iris[k] for k in np.flatnonzero(st["legal"][p])}
    assert illegal == {rules.action_iris[k] for k in np.flatnonzero(~st["legal"][p])} and illegal
    (order,) = one(store, f"SELECT ?o {{ <{G}> run:actionOrder ?o }}")
    assert order.split() == list(rules.action_iris)
    qs, imp = one(store, f"SELECT ?q ?i {{ <{D}> run:qValues ?q ; run:importance ?i }}")
    q = np.array([float(x) for x in qs.split()])
    assert (q.astype(np.float32) == st["q"][p]).all()  # 9 significant digits: the float32 round-trips
    lq = st["q"][p][st["legal"][p]].astype(np.float64)
    assert imp == pytest.approx(lq.max() - lq.min())
    rules_of = store.query(
        f"SELECT ?a ?r {{ <{D}> run:choice/run:option ?o . ?o pu:ofAction ?a ; run:blockedBy ?r }}"
    ).values()
    want = {(rules.action_iris[a], rules.illegality_rules[r].iri) for a, r in zip(*np.nonzero(st["blocked_by"][p]))}
    assert set(rules_of) == want and want
    ((pr, pc, who),) = store.query(
        f"SELECT ?r ?c ?a {{ <{G}/e{ep['episode']}/t{t}> run:position "
        f"[ run:ofAgent ?a ; run:atCell [ st:row ?r ; st:col ?c ] ] }}"
    ).values()
    assert (pr, pc) == tuple(map(int, st["prey"][0])) and who == f"{G}/prey_0"
    ents = store.query(
        f"SELECT ?cls ?w ?agent ?r ?c {{ <{D}> run:observes ?n . ?n a ?cls ; run:attentionWeight ?w "
        f"OPTIONAL {{ ?n run:observedAgent ?agent }} "
        f"OPTIONAL {{ ?n run:atCell [ st:row ?r ; st:col ?c ] }} }}"
    ).values()
    by = {(cls.split("#")[1], agent, r, c): np.float32(w) for cls, w, agent, r, c in ents}
    types = ep["entity_types"]
    assert by[("SelfLocation", None, None, None)] == st["attention"][p, 0]
    assert by[("PreyLocation", f"{G}/prey_0", None, None)] == st["attention"][p, 1]
    others = [j for j in range(3) if j != p]
    for k, j in enumerate(others):
        assert by[("OtherPredatorLocation", f"{G}/predator_{j}", None, None)] == st["attention"][p, 2 + k]
    gr, gc = st["guidance"][0]
    assert by[("SalientCellLocation", None, gr, gc)] == st["attention"][p, types.index("SalientCellLocation")]
    parts = dict(
        store.query(
            f"SELECT ?comp ?v {{ <{D}> run:choice/run:rewardBreakdown/run:rewardPart ?rp . ?rp run:component ?comp ; run:partValue ?v }}"
        ).values()
    )
    want_parts = {
        next(r.iri for r in rules.rewards if r.name == n): float(v[p])
        for n, v in st["reward_parts"].items()
        if v[p] != 0
    }
    assert parts == want_parts and sum(parts.values()) == pytest.approx(float(st["reward"][p]))


def test_every_decision_reaches_its_own_record_through_its_shared_choice(store, fixture_run, rules):  # noqa: F811
    """Each decision has one run:Choice, and the choice holds that decision's predator, cells,
    action, reward and legal and illegal actions; decisions alike share it (fewer choices)."""
    _, eps = fixture_run
    rows = store.query(
        """SELECT ?d ?who ?fr ?fc ?tr ?tc ?a ?rw (COUNT(DISTINCT ?legal) AS ?nl) (COUNT(DISTINCT ?o) AS ?no)
           WHERE { ?d a run:Decision ; run:choice ?c .
                   ?c a run:Choice ; run:decidedBy/run:agentIndex ?who ; run:chosenAction ?a ; run:reward ?rw ;
                      run:fromCell [ st:row ?fr ; st:col ?fc ] ; run:toCell [ st:row ?tr ; st:col ?tc ] ;
                      run:legalActions/run:member ?legal .
                   OPTIONAL { ?c run:option ?o } }
           GROUP BY ?d ?who ?fr ?fc ?tr ?tc ?a ?rw"""
    ).values()
    got = {d: tuple(v) for d, *v in rows}
    want = {}
    for e in eps:
        for t, st in enumerate(e["steps"]):
            for p in range(3):
                want[f"{G}/e{e['episode']}/t{t}/p{p}"] = (
                    p,
                    *map(int, st["predators"][p]),
                    *map(int, st["next_predators"][p]),
                    rules.action_iris[st["action"][p]],
                    float(st["reward"][p]),
                    int(st["legal"][p].sum()),
                    int((~st["legal"][p]).sum()),
                )
    assert got.keys() == want.keys()
    for d in want:
        assert got[d][:6] == want[d][:6] and got[d][6] == pytest.approx(want[d][6]) and got[d][7:] == want[d][7:], d
    (n_choices,) = one(store, "SELECT (COUNT(DISTINCT ?c) AS ?n) { ?d run:choice ?c }")
    assert one(store, "SELECT (COUNT(*) AS ?n) { ?c a run:Choice }") == (n_choices,)
    assert n_choices < len(want)  # shared: the fixture's 5x5 grid repeats choices
    assert one(store, "SELECT (COUNT(*) AS ?n) { ?d run:choice ?c1, ?c2 FILTER(?c1 != ?c2) }") == (0,)


def test_a_choice_has_the_same_iri_in_every_recorder(kb):
    """A resumed run's recorder (a new process, nothing cached) names a choice as the first did,
    so the run keeps one individual per choice."""
    eps = generate_episodes(kb.rules, n_epochs=1, episodes_per_epoch=3, seed=11)

    class NoStore:
        def has_run(self, run):
            return False

        def add_run_quads(self, run, data):
            pass

    def choices(rec, ep):
        lines = rec.format_episode({**ep, "ended_at": "2024-01-01T00:00:00.000Z"}).decode().splitlines()
        return {ln.split()[2] for ln in lines if "#choice>" in ln.split()[1]}

    first = RunRecorder(NoStore(), "same", kb.rules, {}, [], "h", background=False)
    first.start()
    seen = set().union(*(choices(first, e) for e in eps))
    again = RunRecorder(NoStore(), "same", kb.rules, {}, [], "h", background=False)
    again.start()
    assert choices(again, eps[2]) <= seen and choices(again, eps[2])


def test_start_is_idempotent_and_episodes_are_replaced_on_resume(kb, tmp_path):
    eps = generate_episodes(kb.rules, n_epochs=1, episodes_per_epoch=3, seed=5)
    st = open_store(tmp_path / "r")
    rec = RunRecorder(st, "r", kb.rules, {"seed": 5}, kb.files, kb.rules.ontology_hash, background=False)
    rec.start()
    for e in eps:
        rec.record_episode(e)
    rec.close()
    n_quads = st.count()
    # resume: a new recorder replays episode 3 from a checkpoint, with different decisions
    again = generate_episodes(kb.rules, n_epochs=1, episodes_per_epoch=3, seed=99)[2]
    rec2 = RunRecorder(st, "r", kb.rules, {"seed": 5}, kb.files, kb.rules.ontology_hash)
    rec2.start()
    rec2.record_episode(again)
    rec2.close()
    q = lambda s: st.query(s).values()  # noqa: E731
    assert q(f"SELECT (COUNT(?t) AS ?n) {{ <{run_iri('r')}> prov:startedAtTime ?t }}") == [(1,)]
    assert q("SELECT (COUNT(*) AS ?n) { ?e a run:Episode }") == [(3,)]
    assert q("SELECT (COUNT(*) AS ?n) { ?s run:inEpisode ?e . ?e run:episodeNumber 3 }") == [(len(again["steps"]),)]
    assert q("SELECT ?score { ?e run:episodeNumber 3 ; run:score ?score }") == [(again["score"],)]
    assert q("SELECT (COUNT(*) AS ?n) { ?d a run:Decision }") == [
        (3 * sum(len(e["steps"]) for e in eps[:2] + [again]),)
    ]
    assert n_quads > 0
    st.close()


def test_a_replaced_episode_keeps_no_guidance_mark_of_its_first_recording(kb, tmp_path):
    """A web-guided run killed after an episode was recorded replays it on resume: person-1 had
    marked (1, 2) at step 0, the new session's person-2 marks (3, 3). The replaced episode kept the
    first mark's triples, and its IRI (e3/t0/mark0) is the new mark's: the store said (1, 2) and (3, 3),
    each marked by person-1 and by person-2. Now only the new recording's mark is there."""
    eps = generate_episodes(kb.rules, n_epochs=1, episodes_per_epoch=3, seed=5)
    person = lambda n: {f"person-{n}": {"kind": "person", "label": f"a person ({n})"}}  # noqa: E731
    first = {**eps[2], "guides": person(1), "marks": [[0, 1, 2, "person-1", 80.0]]}
    again = {**eps[2], "guides": person(2), "marks": [[0, 3, 3, "person-2", None]]}
    q = """SELECT ?r ?c ?id ?lat { ?s run:guidanceMark ?m ; run:stepIndex 0 ; run:inEpisode/run:episodeNumber 3 .
        ?m run:atCell ?cell ; prov:wasAttributedTo ?g . ?cell st:row ?r ; st:col ?c . ?g run:guideId ?id
        OPTIONAL { ?m run:latencyMs ?lat } }"""
    for bulk in (False, True):
        st = open_store(tmp_path / str(bulk) / "r")
        rec = RunRecorder(st, "r", kb.rules, {"seed": 5}, kb.files, kb.rules.ontology_hash, background=False)
        rec.start()
        for e in [*eps[:2], first]:
            rec.record_episode(e)
        if bulk:  # the recorder process's way: a later batch replaces it
            st.add_episodes_bulk("r", [(3, rec.format_episode(again), True)])
        else:
            rec2 = RunRecorder(st, "r", kb.rules, {"seed": 5}, kb.files, kb.rules.ontology_hash)
            rec2.start()
            rec2.record_episode(again)
            rec2.close()
        assert st.query(q).values() == [(3, 3, "person-2", None)], bulk
        rec.close()
        st.close()


def test_an_episode_twice_in_one_bulk_batch_is_stored_once(kb, tmp_path):
    """A resumed run commits its journal's leftover of an episode and the episode replayed from the
    checkpoint, often in one bulk batch: only the last recording is stored (one end time, its own
    decisions), whether or not an earlier batch had stored the episode already."""
    eps = generate_episodes(kb.rules, n_epochs=1, episodes_per_epoch=3, seed=5)
    again = generate_episodes(kb.rules, n_epochs=1, episodes_per_epoch=3, seed=99)[2]
    st = open_store(tmp_path / "r")
    rec = RunRecorder(st, "r", kb.rules, {"seed": 5}, kb.files, kb.rules.ontology_hash, background=False)
    rec.start()
    first, second = (
        rec.format_episode({**e, "ended_at": t})
        for e, t in ((eps[2], "2026-01-01T00:00:00Z"), (again, "2026-01-02T00:00:00Z"))
    )
    for batch in ([(3, first, False), (3, second, True)], [(3, first, True), (3, second, True)]):
        st.add_episodes_bulk("r", [(1, rec.format_episode(eps[0]), True)] + batch)
        q = lambda s: st.query(s).values()  # noqa: E731
        assert q("SELECT ?t { ?e run:episodeNumber 3 ; prov:endedAtTime ?t }") == [("2026-01-02T00:00:00Z",)]
        assert q("SELECT ?score { ?e run:episodeNumber 3 ; run:score ?score }") == [(again["score"],)]
        assert q("SELECT (COUNT(*) AS ?n) { ?s run:inEpisode ?e . ?e run:episodeNumber 3 }") == [(len(again["steps"]),)]
        assert q("SELECT (COUNT(*) AS ?n) { ?e a run:Episode }") == [(2,)]
    st.close()


def test_bad_records_are_refused(kb):
    rec = RunRecorder(None, "x", kb.rules, {}, [], "")
    ep = generate_episodes(kb.rules, n_epochs=1, episodes_per_epoch=1)[0]
    with pytest.raises(RecordError, match="kind"):
        rec.format_episode({**ep, "kind": "practice"})
    with pytest.raises(RecordError, match="bad episode record"):
        rec.format_episode({k: v for k, v in ep.items() if k != "steps"})
    bad = {**ep, "steps": [{**ep["steps"][0], "reward_parts": {"bonus": np.ones(3)}}]}
    with pytest.raises(RecordError, match="bonus.*reward component"):
        rec.format_episode(bad)
    with pytest.raises(RecordError, match="state ontology"):
        rec.format_episode({**ep, "entity_types": ["SelfLocation", "Banana"] + ep["entity_types"][2:]})
    with pytest.raises(ValueError, match="run name"):
        RunRecorder(None, "a/b", kb.rules, {}, [], "")


def test_background_and_synchronous_recording_write_the_same_graph(kb, tmp_path):
    eps = generate_episodes(kb.rules, n_epochs=1, episodes_per_epoch=2, seed=3)
    dumps = []
    for bg, mode in ((True, "transaction"), (True, "bulk"), (False, "transaction")):
        st = open_store(tmp_path / f"bg{bg}{mode}" / "same")
        rec = RunRecorder(st, "same", kb.rules, {}, [], "h", background=bg, commit=mode)
        for e in eps:
            rec.record_episode(e)
        rec.close()
        q = "CONSTRUCT { ?s ?p ?o } WHERE { ?s ?p ?o FILTER(?p NOT IN (prov:startedAtTime, prov:endedAtTime)) }"
        dumps.append(sorted(str(t) for t in st.query(q).triples))
        assert (tmp_path / f"bg{bg}{mode}" / "same" / "journal").is_dir() == bg
        assert not pending(tmp_path / f"bg{bg}{mode}" / "same")
        st.close()
    assert dumps[0] == dumps[1] == dumps[2] and len(dumps[0]) > 1000


KILL_SCRIPT = r"""
import sys, time
import kbs
from kbs.records.quads import RunRecorder
from kbs.records.stores import open_store
from tests.kbs.fixtures import generate_episodes
kb = kbs.load(sys.argv[2])
eps = generate_episodes(kb.rules, n_epochs=1, episodes_per_epoch=400, max_steps=40, shape=(8, 8), fixed_steps=True)
store = open_store(sys.argv[1])
rec = RunRecorder(store, "killed", kb.rules, {"n": 400}, kb.files, kb.rules.ontology_hash)
rec.start()
print("started", flush=True)
for e in eps:
    rec.record_episode(e)
    print("recorded", e["episode"], flush=True)
print("finished", flush=True)
"""


def test_sigkill_mid_run_leaves_a_store_with_every_recorded_episode(tmp_path):
    from tests.conftest import ONTOLOGIES

    run_dir = tmp_path / "runs" / "killed"
    proc = subprocess.Popen(
        [sys.executable, "-c", KILL_SCRIPT, str(run_dir), str(ONTOLOGIES)],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    recorded = 0
    t0 = time.monotonic()
    try:
        for line in proc.stdout:
            if line.startswith("recorded"):
                recorded = int(line.split()[1])
                if recorded >= 12:
                    break
            assert time.monotonic() - t0 < 120, "the recording subprocess is too slow"
        else:
            pytest.fail(f"the subprocess ended early: {proc.stderr.read()}")
        os.kill(proc.pid, signal.SIGKILL)  # mid-run: it is recording the next episodes
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    # the store opens as it was left (read-only: before any replay), with whole episodes only
    ro = LocalRunStore(run_dir, read_only=True)
    committed = ro.episode_numbers("killed")
    steps = dict(
        ro.query("SELECT ?n (COUNT(?s) AS ?k) { ?e run:episodeNumber ?n . ?s run:inEpisode ?e } GROUP BY ?n").values()
    )
    decisions = dict(
        ro.query(
            "SELECT ?n (COUNT(?d) AS ?k) { ?e run:episodeNumber ?n . ?s run:inEpisode ?e . "
            "?d run:inStep ?s ; a run:Decision } GROUP BY ?n"
        ).values()
    )
    ro.close()
    assert committed == list(range(1, len(committed) + 1))
    assert all(steps[n] == 40 and decisions[n] == 120 for n in committed), (steps, decisions)
    # opening it read-write commits what the journal still held: every episode recorded before the kill
    st = open_store(run_dir)
    after = st.episode_numbers("killed")
    assert after[:recorded] == list(range(1, recorded + 1)), (recorded, after)
    counts = dict(
        st.query(
            "SELECT ?n (COUNT(?d) AS ?k) { ?e run:episodeNumber ?n . ?s run:inEpisode ?e . "
            "?d run:inStep ?s ; a run:Decision } GROUP BY ?n"
        ).values()
    )
    assert all(counts[n] == 120 for n in after), (counts, after, recorded)
    assert not pending(run_dir)
    assert st.query('ASK { ?r a run:Run ; run:runName "killed" }').boolean
    st.close()


def test_journal_round_trip_and_replay_on_open(kb, tmp_path):
    """An episode read back from the journal formats to the same triples, and a store opened for
    writing commits what a killed recorder left in the journal (no ontologies needed)."""
    from kbs.records.journal import EpisodeJournal, read
    from kbs.records.quads import vocabulary

    eps = generate_episodes(kb.rules, n_epochs=1, episodes_per_epoch=3, seed=11)
    journal = EpisodeJournal(tmp_path / "j")
    journal.save_vocabulary(vocabulary(kb.rules))

    def lines(rules, ep):  # a fresh recorder each time: a recorder declares cells and agents once
        data = RunRecorder(None, "j", rules, {}, [], "").format_episode(ep)
        return sorted(x for x in data.splitlines() if b"endedAtTime" not in x)

    for e in eps:
        back = read(journal.write(e))
        assert lines(vocabulary(kb.rules), back) == lines(kb.rules, e) and len(lines(kb.rules, e)) > 100
    assert len(pending(tmp_path / "j")) == 3
    st = open_store(tmp_path / "j")  # read-write: replays the journal
    assert st.episode_numbers("j") == [1, 2, 3] and not pending(tmp_path / "j")
    n = sum(3 * len(e["steps"]) for e in eps)
    assert st.query("SELECT (COUNT(*) AS ?n) { ?d a run:Decision }").values() == [(n,)]
    st.close()


# ---------------------------------------------------------------------- issue 12: what the record left out
@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    """A tiny run trained and recorded by rl.train (real environment, real epsilon-greedy, mode R prey)."""
    from rl.config import TrainConfig
    from rl.train import Trainer

    tmp = tmp_path_factory.mktemp("trained")
    cfg = TrainConfig(
        grid_size=5, epochs=2, episodes_per_epoch=6, train_episodes=2, max_steps=15, progress=False,
        tensorboard=False, record=True, replay_size=2000, batch_size=16, learning_starts=16, target_update=50,
        runs_dir=str(tmp), name="gaps", prey_mode="R", eps_start=0.6, eps_end=0.3, test_epsilon=0.3, seed=4,
    )  # fmt: skip
    tr = Trainer(cfg, log=lambda *a: None)
    tr.run()
    st = LocalRunStore(tmp / "gaps", read_only=True)
    yield tr, st
    st.close()


def test_the_last_steps_distance_cost_is_recomputed_from_the_store(trained_run):
    """run:positionAfter on an episode's last step: with the predators' run:toCell it gives back the
    distance cost the environment paid at that step (pu:BlockingCellDistanceEvent, rl.core)."""
    from rl.core import PursuitCore

    tr, st = trained_run
    cfg = tr.cfg
    per_move = tr.kb.rules.reward_value("blocking_distance")
    rows = st.query(
        """SELECT ?n ?s ?p ?tr ?tc ?part WHERE {
          ?e run:episodeNumber ?n ; run:stepsTaken ?T . ?s run:inEpisode ?e ; run:stepIndex ?t .
          FILTER(?t = ?T - 1)
          ?d run:inStep ?s ; run:choice [ run:decidedBy/run:agentIndex ?p ; run:toCell [ st:row ?tr ; st:col ?tc ] ] .
          OPTIONAL { ?d run:choice/run:rewardBreakdown/run:rewardPart [ run:component pu:distance_cost ; run:partValue ?part ] }
        }"""
    ).values()
    after = st.query(
        """SELECT ?s ?k ?r ?c WHERE { ?s run:positionAfter [ run:ofAgent/run:agentIndex ?k ; run:atCell [ st:row ?r ; st:col ?c ] ] }"""
    ).values()
    prey_after: dict = {}
    for s, k, r, c in after:
        prey_after.setdefault(str(s), {})[int(k)] = (int(r), int(c))
    episodes = {int(n) for n, *_ in rows}
    assert len(episodes) == 12  # every episode has its last step's decisions
    env = PursuitCore(tr.kb.rules, grid_size=cfg.shape, n_predators=cfg.n_predators, n_prey=cfg.n_prey)
    H, W = env.shape
    by_step: dict = {}
    for _n, s, p, r, c, part in rows:
        by_step.setdefault(str(s), {})[int(p)] = (int(r), int(c), 0.0 if part is None else float(part))
    truncated = 0
    for s, decs in by_step.items():
        live = prey_after.get(s, {})
        truncated += bool(live)
        pred = np.array([[decs[p][0] * W + decs[p][1] for p in range(cfg.n_predators)]])
        alive = np.array([[k in live for k in range(cfg.n_prey)]])
        prey = np.array([[live[k][0] * W + live[k][1] if k in live else 0 for k in range(cfg.n_prey)]])
        env._pred, env._prey, env.prey_alive = pred, prey, alive
        want = env._blocking_distance_counts(None)[0] * per_move
        got = np.array([decs[p][2] for p in range(cfg.n_predators)])
        assert np.allclose(got, want, atol=1e-6), (s, got, want)
    assert truncated  # some episode ended with its prey alive: its cell after the last step was needed


def test_exploration_draws_are_recorded_beside_explored(trained_run):
    """run:explorationDraw (a draw happened) vs run:explored (the choice differed from the greedy one): every
    explored decision drew, and some draws landed on the greedy action (recorded as draws, not explored)."""
    tr, st = trained_run
    (n_dec, n_draw, n_exp, n_exp_not_drawn, n_drawn_greedy) = (
        int(v)
        for v in st.query(
            """SELECT (COUNT(?d) AS ?n) (SUM(?dr) AS ?draws) (SUM(?ex) AS ?explored)
                      (SUM(IF(?ex = 1 && ?dr = 0, 1, 0)) AS ?exNoDraw) (SUM(IF(?ex = 0 && ?dr = 1, 1, 0)) AS ?drawGreedy)
               WHERE { ?d a run:Decision ; run:choice/run:legalActions/run:member [] .
                 OPTIONAL { ?d run:explorationDraw ?a } OPTIONAL { ?d run:explored ?b }
                 BIND(IF(BOUND(?a), 1, 0) AS ?dr) BIND(IF(BOUND(?b), 1, 0) AS ?ex) }"""
        ).values()[0]
    )
    assert n_dec > 100 and n_exp > 0
    assert n_exp_not_drawn == 0  # a choice other than the greedy one was always a draw
    assert n_drawn_greedy > 0  # a draw may pick the greedy action: explored alone undercounts the draws
    assert n_draw == n_exp + n_drawn_greedy
    # the share of draws is near epsilon (0.3 to 0.6 over training, 0.3 in tests)
    assert 0.2 < n_draw / n_dec < 0.7


def test_explain_says_whether_a_decision_drew(trained_run):
    import explain
    from explain.describe import choice

    tr, st = trained_run
    (row,) = st.query(
        "SELECT ?n ?t WHERE { ?d run:explorationDraw true ; run:inStep [ run:stepIndex ?t ; run:inEpisode "
        "[ run:episodeNumber ?n ] ] FILTER NOT EXISTS { ?d run:explored true } } ORDER BY ?n ?t LIMIT 1"
    ).values()
    ep = explain.load_episode(st, int(row[0]), run="gaps", steps=[int(row[1])])
    texts = [choice(d) for s in ep.steps for d in s.decisions]
    assert any("an exploration draw, which landed on the greedy action" in t for t in texts), texts
    assert not any("an exploration draw: drawn at random" in t for t in texts if "landed" in t)


# The N-Triples the recorder wrote for these episodes before its formatting was vectorised
# (session 9): the same bytes now. A deliberate change of the layout changes the digest: update it then.
GOLDEN_SHA256 = "a456318843826faaf2786b9303454512ef7f00d65689200bee9c448aae3c5a96"


def _corner_episodes(rules):
    """Fixture episodes with the rare parts: exploration draws, a step without any legal action
    (no run:importance), an episode without Q-values or attention."""
    eps = generate_episodes(rules, n_epochs=1, episodes_per_epoch=3, seed=21)
    eps += generate_episodes(rules, n_epochs=1, episodes_per_epoch=1, seed=22, with_q=False, with_attention=False)
    eps[-1]["episode"] = 4
    ep = eps[1]
    for k, st in enumerate(ep["steps"]):
        st["exploration_draw"] = np.array([k % 2 == 0, k % 3 == 0, False])[: len(st["action"])]
    ep["steps"][0]["legal"] = np.zeros_like(ep["steps"][0]["legal"])
    return eps


def test_formatting_is_byte_for_byte_unchanged(kb):
    class NoStore:
        def has_run(self, run):
            return False

        def add_run_quads(self, run, data):
            pass

    rec = RunRecorder(NoStore(), "golden", kb.rules, {}, [], "h", background=False)
    rec.start()
    eps = _corner_episodes(kb.rules)
    h = hashlib.sha256()
    text = b""
    for ep in eps:
        data = rec.format_episode({**ep, "ended_at": "2024-01-01T00:00:00.000Z"})
        h.update(data)
        text += data
    # the corners are there: draws, a decision without importance, decisions without Q-values
    assert b"#explorationDraw>" in text and b"#explored>" in text
    n_dec = text.count(b"#Decision> .")
    assert text.count(b"#importance>") < text.count(b"#qValues>") < n_dec
    assert h.hexdigest() == GOLDEN_SHA256


def test_the_recorder_process_collects_garbage_seldom_and_still_collects_cycles():
    """`_quiet_collector` (the recorder process's setup): young collections every GC_THRESHOLD0
    allocations, the setup frozen; a reference cycle made afterwards is still freed, by the
    collector running on its own."""
    import gc
    import weakref

    from kbs.records.recorder import GC_THRESHOLD0, _quiet_collector

    before = gc.get_threshold()
    try:
        _quiet_collector()
        assert gc.get_threshold()[0] == GC_THRESHOLD0 and gc.get_freeze_count() > 0

        class Node:
            pass

        gc.collect()  # the young generation empty: the cycle below is in it until the next collection
        a, b = Node(), Node()
        a.other, b.other = b, a
        gone = weakref.ref(a)
        del a, b
        assert gone() is not None  # a cycle: reference counting does not free it
        alive = [[] for _ in range(2 * GC_THRESHOLD0)]  # allocations past the threshold: a young collection
        assert gone() is None and gc.isenabled() and alive
    finally:
        gc.unfreeze()
        gc.set_threshold(*before)


def test_the_recorder_process_closes_when_the_run_file_cannot_be_written(kb, tmp_path):
    """At close the trainer writes the run's end time to journal/run.json, then tells the recorder to
    finish. When that write failed (a full disk; here run.json is a directory), the recorder was never
    told: close waited a minute for it and killed it (an experiment's group of 10: ten minutes, seemingly
    hung), and its backlog stayed uncommitted. Now it is told anyway and commits everything."""
    from kbs.records.journal import RUN_FILE
    from kbs.records.recorder import RecorderProcess

    d = tmp_path / "r"
    episodes = generate_episodes(kb.rules, n_epochs=1, episodes_per_epoch=3)
    rp = RecorderProcess(
        d, "r", kb.rules, FIXTURE_CONFIG, [str(f) for f in kb.files], kb.rules.ontology_hash, run_dir=d, create=True
    )
    rp.start()
    for ep in episodes:
        rp.record_episode(ep)
    run_file = rp.journal.dir / RUN_FILE
    run_file.unlink()
    run_file.mkdir()
    t0 = time.monotonic()
    assert rp.close() == len(episodes)
    assert rp.problem is None and rp.backlog == 0 and time.monotonic() - t0 < 50
    st = open_store(d, read_only=True)
    assert st.episode_numbers("r") == [e["episode"] for e in episodes]
    st.close()


def test_ctrl_c_reaching_the_recorder_process_does_not_stop_it(kb, tmp_path):
    """A terminal's Ctrl-C is sent to the whole foreground group: the recorder process died of it, and the
    interrupted `kbs train` warned 'recording stopped (KeyboardInterrupt: ); training went on without it',
    its backlog left uncommitted. It now ignores SIGINT from its start: the trainer's own interrupt closes it."""
    from kbs.records.recorder import RecorderProcess

    d = tmp_path / "r"
    episodes = generate_episodes(kb.rules, n_epochs=1, episodes_per_epoch=3)
    rp = RecorderProcess(
        d, "r", kb.rules, FIXTURE_CONFIG, [str(f) for f in kb.files], kb.rules.ontology_hash, run_dir=d, create=True
    )
    os.kill(rp._proc.pid, signal.SIGINT)  # while it starts (importing kbs, opening the store)
    rp.start()
    rp.record_episode(episodes[0])
    time.sleep(3)  # it has started and waits for the next episode
    os.kill(rp._proc.pid, signal.SIGINT)
    for ep in episodes[1:]:
        rp.record_episode(ep)
    assert rp.close() == len(episodes)
    assert rp.problem is None and rp.backlog == 0
    st = open_store(d, read_only=True)
    assert st.episode_numbers("r") == [e["episode"] for e in episodes]
    st.close()
