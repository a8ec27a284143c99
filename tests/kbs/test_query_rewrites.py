"""The example queries rewritten for speed (examples/queries/*.rq: subqueries that limit or group
before they join) against their straightforward formulations (tests/kbs/reference_queries/, the
texts they replaced): the same answers, row for row, on small recorded runs, so a rewrite cannot
drift from what it means. Timing is benchmarks/bench_store.py --queries, not a test."""

import numpy as np
import pytest

from kbs.records.local import LocalRunStore
from tests.conftest import REPO
from tests.kbs.fixtures import FIXTURE_CONFIG, FIXTURE_RUN, fixture_run, generate_episodes  # noqa: F401

QUERIES = REPO / "examples" / "queries"
REFERENCE = REPO / "tests" / "kbs" / "reference_queries"
REWRITTEN = sorted(p.stem for p in REFERENCE.glob("*.rq"))


def answers(run_dir, text):
    st = LocalRunStore(run_dir, read_only=True)
    try:
        res = st.query(text)
        return res.variables, res.rows
    finally:
        st.close()


def test_every_rewrite_has_its_reference():
    assert set(REWRITTEN) == {
        "highlights",
        "illegal_actions_by_rule",
        "mean_reward_per_episode",
        "stays_with_free_neighbour",
    }
    for name in REWRITTEN:
        assert (QUERIES / f"{name}.rq").read_text() != (REFERENCE / f"{name}.rq").read_text(), name


@pytest.mark.parametrize("name", REWRITTEN)
def test_rewrite_equals_reference_on_the_fixture_run(fixture_run, name):  # noqa: F811
    runs_dir, _ = fixture_run
    run_dir = runs_dir / FIXTURE_RUN
    want = answers(run_dir, (REFERENCE / f"{name}.rq").read_text())
    got = answers(run_dir, (QUERIES / f"{name}.rq").read_text())
    assert want[1], f"the fixture gives {name} nothing to find"
    assert got == want  # the same variables, the same terms (datatypes too), in the same order


@pytest.fixture(scope="module")
def tied_run(kb, tmp_path_factory):
    """A run where most decisions tie in importance: Q-values constant except for a few decisions
    (importance 0 for all others, so the 10th largest importance is a tie of hundreds), and a few
    exact ties among the large ones too."""
    from kbs.records.quads import RunRecorder
    from kbs.records.stores import open_store

    eps = generate_episodes(kb.rules, n_epochs=2, episodes_per_epoch=4, train_per_epoch=1, seed=5)
    rng = np.random.default_rng(1)
    for e in eps:
        for st in e["steps"]:
            st["q"] = np.zeros_like(st["q"])
    picks = [(rng.integers(len(eps)), p) for p in range(3) for _ in range(2)]
    for k, (i, p) in enumerate(picks):  # 6 decisions above 0, two pairs of them equal
        st = eps[i]["steps"][k % len(eps[i]["steps"])]
        st["q"][p] = np.where(st["legal"][p], np.arange(st["q"].shape[1]) * (1 + k // 2), 0.0)
    run_dir = tmp_path_factory.mktemp("tied") / "tied"
    store = open_store(run_dir)
    rec = RunRecorder(store, "tied", kb.rules, FIXTURE_CONFIG, [], kb.rules.ontology_hash)
    rec.start()
    for ep in eps:
        rec.record_episode(ep)
    rec.close()
    store.close()
    return run_dir


def test_highlights_breaks_ties_at_the_cut_as_the_reference(tied_run):
    want = answers(tied_run, (REFERENCE / "highlights.rq").read_text())
    got = answers(tied_run, (QUERIES / "highlights.rq").read_text())
    assert len(want[1]) == 10
    imp = [r[4].value for r in want[1]]
    assert float(imp[-1]) == 0.0 and float(imp[0]) > 0.0  # the cut is a tie of many decisions
    assert got == want


@pytest.mark.parametrize("name", ["stays_with_free_neighbour", "illegal_actions_by_rule", "mean_reward_per_episode"])
def test_rewrite_equals_reference_on_another_run(tied_run, name):
    want = answers(tied_run, (REFERENCE / f"{name}.rq").read_text())
    assert want[1]
    assert answers(tied_run, (QUERIES / f"{name}.rq").read_text()) == want
