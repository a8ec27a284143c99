"""The compiled tables give the same answers as HermiT on concrete states."""

import numpy as np
import pytest

from kbs import inquiry
from kbs.verify import State, verify_states


def random_states(n: int, seed: int = 0) -> list[State]:
    """Mixed grid sizes (square and not), agents pushed to boundaries and corners, shared prey cells."""
    rng = np.random.default_rng(seed)
    states = []
    shapes = [(3, 3), (4, 6), (5, 5), (2, 7), (6, 4), (1, 5)]
    for i in range(n):
        H, W = shapes[i % len(shapes)]
        Q = int(rng.integers(1, 3))
        P = int(rng.integers(1, min(4, H * W - Q) + 1))
        cells = [(r, c) for r in range(H) for c in range(W)]
        edge = [x for x in cells if x[0] in (0, H - 1) or x[1] in (0, W - 1)]
        pool = edge if i % 3 == 0 else cells  # a third of the states on the boundary only
        order = rng.permutation(len(pool))
        preds = [pool[k] for k in order[:P]]
        rest = [x for x in cells if x not in preds]
        prey = []
        for j in range(Q):
            if j == 0 and i % 2 == 0:
                prey.append(preds[0])  # share a cell with predator 0
            else:
                cand = [x for x in rest if x not in prey]
                prey.append(cand[int(rng.integers(len(cand)))])
        alive = np.ones(Q, bool)
        if Q == 2 and i % 5 == 4:
            alive[1] = False  # a captured prey no longer occupies its cell
        states.append(State((H, W), preds, prey, alive))
    return states


def captured_state():
    # corner capture with a predator on the prey's own cell too
    return State((3, 4), [(0, 1), (1, 0), (0, 0)], [(0, 0)])


@pytest.fixture(scope="module")
def verdicts(kb):
    states = random_states(60) + [captured_state()]
    return states, verify_states(kb, states)  # one HermiT call for all 61 states


def test_legal_actions_agree_with_hermit(kb, verdicts):
    states, vs = verdicts
    n_illegal = 0
    for s, v in zip(states, vs):
        compiled = inquiry.legal_action_mask(kb.rules, s.shape, s.predators, s.prey, s.prey_alive)[0]
        assert (v.legal | v.illegal).all(), f"HermiT left an option undecided in {s}"
        np.testing.assert_array_equal(compiled, v.legal, err_msg=str(s))
        np.testing.assert_array_equal(~compiled, v.illegal, err_msg=str(s))
        reasons = inquiry.illegality_reasons(kb.rules, s.shape, s.predators, s.prey, s.prey_alive)[0]
        np.testing.assert_array_equal(reasons, v.rule_hits, err_msg=str(s))
        n_illegal += int((~compiled).sum())
    assert n_illegal > 50  # the states exercise both rules, not only legal moves
    assert sum(v.rule_hits[..., 1].sum() for v in vs) > 5


def test_conflict_free_cells_agree_with_hermit(kb, verdicts):
    states, vs = verdicts
    for s, v in zip(states, vs):
        compiled = inquiry.conflict_free_cells(kb.rules, s.shape, s.predators, s.prey, s.prey_alive)[0]
        for p, (r, c) in enumerate(s.predators):
            expected = v.conflict_free.copy()
            expected[r, c] = True  # a predator's own cell is conflict-free for it
            np.testing.assert_array_equal(compiled[p], expected, err_msg=f"{s} predator {p}")
        np.testing.assert_array_equal(v.conflict, ~v.conflict_free)


def test_capture_agrees_with_hermit(kb, verdicts):
    states, vs = verdicts
    for s, v in zip(states, vs):
        compiled = inquiry.capture_mask(kb.rules, s.shape, s.predators, s.prey, s.prey_alive)[0]
        np.testing.assert_array_equal(compiled, v.captured, err_msg=str(s))
    assert vs[-1].captured[0]


# ---------------------------------------------------------------------------- kb.verify / kbs.verify.compare
# Each aspect compare() checks is shown to catch a wrong compiled answer: HermiT reasons over the
# real ontology files, the compiled side is given deliberately wrong tables (as a stale or tampered
# cache would hold), and the disagreement must name the state, predator, action or cell and both answers.

import dataclasses  # noqa: E402
import time  # noqa: E402

from kbs.kb import KnowledgeBase  # noqa: E402
from kbs.verify import compare  # noqa: E402
from rl.core import VERIFY, verify_answers  # noqa: E402

CORE = {"the game core": verify_answers}  # the game's batched core held against HermiT too (rl is above kbs)


def _rule(rules, name):
    return next(r for r in rules.illegality_rules if r.name == name)


def test_compare_agrees_and_says_what_it_checked(kb, verdicts):
    states, vs = verdicts
    report = compare(kb, states, vs, engines=CORE)
    assert report.ok, report.disagreements[:5]
    assert report.n_agree == len(states)
    assert [c.split(":")[0] for c in report.checked] == [
        "legal actions",
        "blocking rules",
        "conflict-free cells",
        "captures",
        "legal actions and captures also as the game core computes them",
    ]
    assert any("game core" in c for c in report.checked)
    # an engine with no step (only masks and captures): the step is not checked, and it says why
    assert report.not_checked == [
        "conflict outcomes and reward components: no engine of the game's step to compare HermiT with "
        "(none registered under the entry-point group kbs.verify_engines: rl registers the game core there; "
        "if it is missing, reinstall kbs: pip install -e .)"
    ]


def test_compare_catches_a_wrong_legal_mask(kb, verdicts):
    states, vs = verdicts
    r = kb.rules
    cb = _rule(r, "ConflictBlockedOption")
    wrong = dataclasses.replace(cb, applies_to=np.ones_like(cb.applies_to))  # stay blocked by the own cell
    tampered = dataclasses.replace(r, illegality_rules=tuple(wrong if x is cb else x for x in r.illegality_rules))
    report = compare(kb, states, vs, rules=tampered, engines=CORE)
    assert not report.ok and report.n_agree == 0  # every state has a predator that may stay
    stay = r.action_index("stay")
    line = next(d for d in report.disagreements if f"action 'stay' ({stay})" in d and "kbs.inquiry" in d)
    assert line.startswith("state 0 (3x3 grid, predators [")
    assert "predator 0" in line and "HermiT: legal; kbs.inquiry: illegal (ConflictBlockedOption)" in line
    assert any("HermiT: legal; the game core: illegal" in d for d in report.disagreements)


def test_compare_catches_a_wrong_blocking_rule(kb, verdicts):
    states, vs = verdicts
    r = kb.rules
    a, b = r.illegality_rules
    # the same masks, but each rule's name and IRI on the other's condition
    swapped = (
        dataclasses.replace(a, name=b.name, iri=b.iri, label=b.label),
        dataclasses.replace(b, name=a.name, iri=a.iri, label=a.label),
    )
    report = compare(kb, states, vs, rules=dataclasses.replace(r, illegality_rules=swapped))
    assert not report.ok
    assert all("is illegal by HermiT:" in d for d in report.disagreements)  # the masks still agree
    assert any(
        "is illegal by HermiT: BoundaryBlockedOption; kbs.inquiry: ConflictBlockedOption" in d
        for d in report.disagreements
    )


def test_compare_catches_wrong_conflict_free_cells(kb, verdicts):
    states, vs = verdicts
    # a stale table saying a prey never shares a cell with a predator (ConflictFreeCell compiled without prey)
    free = kb.rules.cell_classes["ConflictFreeCell"]
    no_prey = dataclasses.replace(free, table=np.array([[True, False], [False, False]]))
    stale = dataclasses.replace(kb.rules, cell_classes={**kb.rules.cell_classes, "ConflictFreeCell": no_prey})
    report = compare(kb, states, vs, rules=stale)
    assert not report.ok
    assert all(" for predator " in d and "cell (" in d for d in report.disagreements)
    assert any("HermiT: conflict-free; kbs.inquiry: not conflict-free" in d for d in report.disagreements)


@pytest.fixture(scope="module")
def moore8_dir(tmp_path_factory):
    """moore8 and the four diagonal moves (9 actions), saved the way Protégé saves: the game
    benchmarks/bench_verify.py times (one definition of the edit, so the bench measures what is tested)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_verify.py"
    spec = importlib.util.spec_from_file_location("bench_verify", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    return bench.moore8_copy(tmp_path_factory.mktemp("moore8") / "o")


def test_compare_catches_a_wrong_capture_from_a_stale_cache(kb, moore8_dir):
    import kbs

    # the moore8 files, but the 4-neighbourhood tables of the shipped ontologies (and 5 actions)
    files = kbs.load(moore8_dir, cache=False).files
    stale = KnowledgeBase(kb.rules, files, from_cache=True)
    corner = State((4, 4), [(0, 1), (1, 0)], [(0, 0)])  # the diagonal (1, 1) is empty
    report = compare(stale, [corner], engines=CORE)
    assert not report.ok
    assert report.verdicts[0].captured.tolist() == [False]
    assert report.disagreements == [
        "state 0 (4x4 grid, predators [(0, 1), (1, 0)], prey [(0, 0)]): prey 0 at (0, 0): "
        "HermiT: not captured; kbs.inquiry: captured",
        "state 0 (4x4 grid, predators [(0, 1), (1, 0)], prey [(0, 0)]): prey 0 at (0, 0): "
        "HermiT: not captured; the game core: captured",
    ]


def test_moore8_with_diagonal_moves_verifies_and_agrees(moore8_dir):
    """The moore8 + 9-action game agrees with HermiT on 8 states, captures and steps included.

    Measured 2026-12-18 on the loaded 2-core machine: about 12 s with the steps (it was ~11 minutes
    before the capture question got its own small ABox); benchmarks/bench_verify.py times the CLI.
    """
    import kbs

    kb8 = kbs.load(moore8_dir, cache=False)
    assert kb8.rules.n_actions == 9 and kb8.rules.neighbourhood == "moore8"
    down_left, down_right = kb8.rules.action_index("down-left"), kb8.rules.action_index("down-right")
    states = random_states(5, seed=3) + [
        State((3, 4), [(0, 1), (1, 0), (1, 1)], [(0, 0)]),  # every moore8 neighbour blocked
        State((3, 4), [(0, 1), (1, 0)], [(0, 0)]),  # the diagonal is free
        # two diagonal moves into (1, 1), both cancelled; the third predator stays beside the prey
        State((4, 4), [(0, 0), (0, 2), (2, 3)], [(3, 3)], actions=[down_right, down_left, 4]),
    ]
    t0 = time.perf_counter()
    report = kb8.verify(states, engines={"the game core": VERIFY})
    dt = time.perf_counter() - t0
    assert report.ok, report.disagreements[:5]
    assert [v.captured[0] for v in report.verdicts[-3:-1]] == [True, False]
    assert sum(int(v.illegal[:, 5:].sum()) for v in report.verdicts) > 5  # diagonal moves blocked somewhere
    assert [c.split(":")[0] for c in report.checked][-3:] == [
        "conflict outcomes",
        "reward components",
        "distance rewards",
    ]
    step = report.verdicts[-1].step
    assert [step.outcome(i) for i in range(3)] == ["cancelled", "cancelled", "executed"]
    assert step.winners == {(1, 1): 0}
    # HermiT's moves are diagonal too: (0, 0) is 2 moves from (2, 2), a free cell next to the prey at (3, 3);
    # predator 2 stands on one, (2, 3), which predator 1 therefore cannot use: its nearest is (2, 2) or (3, 2)
    assert step.distances == {((0, 0), (0, 2), (2, 3)): [(3, 2), (3, 2), (1, 0)]}
    assert dt < 120, f"moore8 verification took {dt:.0f} s"


def test_ontology_check_verify_names_each_disagreement(kb, capsys):
    """`kbs ontology check --verify N`'s comparison, given tables where the boundary blocks nothing."""
    from kbs.cli import _verify

    r = kb.rules
    bb = _rule(r, "BoundaryBlockedOption")
    wrong = dataclasses.replace(bb, applies_to=np.zeros_like(bb.applies_to))
    tampered = dataclasses.replace(r, illegality_rules=tuple(wrong if x is bb else x for x in r.illegality_rules))
    problems = _verify(KnowledgeBase(tampered, kb.files, from_cache=True), 3, engines={"the game core": VERIFY})
    out = capsys.readouterr().out
    assert "verify: 3 random states asked of HermiT" in out and "0 agree with the compiled tables" in out
    assert "checked: captures" in out and "checked: conflict outcomes" in out and "checked: reward components" in out
    assert "checked: distance rewards: distance_cost (BlockingCellDistanceEvent)" in out and "not checked" not in out
    assert problems and all(p.startswith("HermiT disagrees with the compiled game in state ") for p in problems)
    assert any("HermiT: illegal (BoundaryBlockedOption); kbs.inquiry: legal" in p for p in problems)
