"""HermiT on a state's step: conflict outcomes and reward components, against the game core (rl.core).

The step's classes are the ontology's (pursuit.owl: pu:ChosenOption, pu:ContestedCell,
pu:ContenderOption, pu:CancelledOption, pu:ExecutedOption, the resolutions' axioms, the events'
pu:occursAs); the compiled side is the batched core's step (`rl.core.VERIFY`, 32 draws). Each check
is also shown to fail: the compiled tables altered in memory (as a stale or tampered cache would
hold them) while HermiT reasons over the real files.
"""

import dataclasses

import numpy as np
import pytest

from kbs.verify import DRAWS, Engine, State, compare, verify_states
from rl.core import VERIFY

ENGINES = {"the game core": VERIFY}
UP, DOWN, LEFT, RIGHT, STAY = range(5)  # the shipped action indices (asserted below)


def step_states() -> list[State]:
    """States with a joint action each: conflicts of 2 and 3 predators, a capture by a move, an illegal move."""
    return [
        # predators 0 and 1 both move into (0, 1); predator 2 stays
        State((3, 3), [(0, 0), (0, 2), (2, 2)], [(2, 0)], actions=[RIGHT, LEFT, STAY]),
        # three predators move into (1, 1); the prey at (2, 2) is not touched
        State((3, 3), [(0, 1), (1, 0), (1, 2)], [(2, 2)], actions=[DOWN, RIGHT, LEFT]),
        # predator 1 fills the corner prey's last free neighbour: a capture in the step
        State((3, 4), [(0, 1), (2, 0)], [(0, 0)], actions=[STAY, UP]),
        # predator 0 walks off the grid (illegal: carried out as a stay); predator 1 moves freely
        State((4, 4), [(0, 0), (2, 2)], [(3, 3)], actions=[UP, LEFT]),
        # a contest next to a captured prey (it no longer occupies its cell) and a live one
        State((4, 5), [(1, 1), (1, 3), (3, 4)], [(0, 0), (1, 2)], prey_alive=[True, False], actions=[RIGHT, LEFT, UP]),
    ]


@pytest.fixture(scope="module")
def shipped(kb):
    """One HermiT run over the hand-made steps and 3 random states with joint_actions' contending moves."""
    from tests.kbs.test_verify import random_states

    assert kb.rules.action_names == ("up", "down", "left", "right", "stay")
    states = step_states() + random_states(3, seed=5)  # 8 states: one HermiT run (per_call=8)
    report = compare(kb, states, engines=ENGINES)
    return states, report


def test_the_shipped_game_agrees_on_conflict_outcomes_and_rewards(shipped):
    states, report = shipped
    assert report.ok, report.disagreements[:5]
    checked = [c.split(":")[0] for c in report.checked]
    assert checked[-3:] == ["conflict outcomes", "reward components", "distance rewards"]
    assert "capture_reward (CaptureEvent: CapturedPrey)" in report.checked[-2]
    assert "conflict_penalty (ConflictEvent: CancelledOption)" in report.checked[-2]
    assert report.checked[-1].startswith("distance rewards: distance_cost (BlockingCellDistanceEvent) for that step")
    assert report.not_checked == []  # every reward component of the shipped game is held against HermiT
    steps = [v.step for v in report.verdicts]
    assert [steps[0].outcome(i) for i in range(3)] == ["cancelled", "cancelled", "executed"]  # AllContendersStay
    assert [steps[1].outcome(i) for i in range(3)] == ["cancelled"] * 3
    assert [steps[2].outcome(i) for i in range(2)] == ["executed", "executed"]
    assert [steps[3].outcome(i) for i in range(2)] == ["illegal", "executed"]
    assert [steps[4].outcome(i) for i in range(3)] == ["cancelled", "cancelled", "executed"]
    # how many of those choosing a contested cell get into it: none under AllContendersStay
    assert steps[0].winners == {(0, 1): 0} and steps[1].winners == {(1, 1): 0} and steps[2].winners == {}
    # the conflict penalty's occurrences: entailed in or out of pu:CancelledOption, never left open
    cancelled = "https://w3id.org/kbs/pursuit#CancelledOption"
    assert [steps[0].count(i, cancelled) for i in range(3)] == [1, 1, 0]
    assert steps[3].count(0, cancelled) == 0  # an illegal option is no contender
    # the capture by predator 1's move: HermiT's pu:CapturedPrey in the state after the move
    after = steps[2].after[((0, 1), (1, 0))]
    assert "https://w3id.org/kbs/pursuit#CapturedPrey" in after[0]
    # the random states got contending moves too
    assert sum(s.outcome(i) == "cancelled" for s in steps[5:] for i in range(len(s.actions))) >= 2


def _with_component(rules, name, **change):
    return dataclasses.replace(
        rules, rewards=tuple(dataclasses.replace(c, **change) if c.name == name else c for c in rules.rewards)
    )


def test_a_wrong_reward_value_is_reported(kb, shipped):
    states, report = shipped
    wrong = _with_component(kb.rules, "conflict_penalty", value=-2.0)
    bad = compare(kb, states, report.verdicts, rules=wrong, engines=ENGINES)
    assert not bad.ok
    assert all("reward component 'conflict_penalty' (paid on ConflictEvent)" in d for d in bad.disagreements)
    assert bad.disagreements[0] == (
        "state 0 (3x3 grid, predators [(0, 0), (0, 2), (2, 2)], prey [(2, 0)]), joint action [right, left, stay]: "
        "predator 0, reward component 'conflict_penalty' (paid on ConflictEvent), draw 0 of 32: "
        "HermiT: 1 occurrence (CancelledOption) x -1 = -1; the game core: -2"
    )


def test_a_reward_paid_on_the_wrong_event_is_reported(kb, shipped):
    states, report = shipped
    # the capture reward paid every step instead of per prey captured
    wrong = _with_component(kb.rules, "capture_reward", event="step")
    bad = compare(kb, states, report.verdicts, rules=wrong, engines=ENGINES)
    assert not bad.ok
    line = next(d for d in bad.disagreements if d.startswith("state 0 "))
    assert "predator 0, reward component 'capture_reward' (paid on CaptureEvent)" in line
    assert "HermiT: 0 occurrence(s) (CapturedPrey after the move to [(0, 0), (0, 2), (2, 2)]) x 10 = +0" in line
    assert line.endswith("the game core: +10")
    # where the step does capture, both pay 10 to each predator: state 2 agrees on it
    assert not any(d.startswith("state 2 ") for d in bad.disagreements)


def test_a_wrong_conflict_resolution_is_reported(kb, shipped):
    states, report = shipped
    wrong = dataclasses.replace(kb.rules, conflict_resolution="RandomWinner")  # the ontology says AllContendersStay
    bad = compare(kb, states, report.verdicts, rules=wrong, engines=ENGINES)
    assert not bad.ok
    outcome = [d for d in bad.disagreements if "conflict outcome" in d]
    assert outcome[0].startswith(
        "state 0 (3x3 grid, predators [(0, 0), (0, 2), (2, 2)], prey [(2, 0)]), joint action [right, left, stay]: "
        "predator 0, conflict outcome of 'right' (3) towards (0, 1): "
        "HermiT: cancelled (pu:CancelledOption: the predator stays); the game core: cancelled in "
    )
    assert f"executed in {DRAWS - int(outcome[0].split('cancelled in ')[1].split()[0])} of {DRAWS} draws" in outcome[0]
    assert (
        "state 0 (3x3 grid, predators [(0, 0), (0, 2), (2, 2)], prey [(2, 0)]), joint action [right, left, stay]: "
        "cell (0, 1), predators carried into it of the 2 choosing it (predators [0, 1]): HermiT: 0; "
        "the game core: 1 in 32 of 32 draws"
    ) in bad.disagreements
    # the winner is not penalised: the conflict penalty disagrees in the draws it wins
    assert any("reward component 'conflict_penalty'" in d and "the game core: +0" in d for d in bad.disagreements)


def test_the_step_is_asked_only_with_an_engine_that_steps(kb):
    s = step_states()[:1]
    (v,) = verify_states(kb, s)
    assert v.step is None
    rep = compare(kb, s, [v], engines=ENGINES)
    assert rep.ok
    assert any("HermiT was not asked about the steps" in n for n in rep.not_checked)


# ---------------------------------------------------------------------------- RandomWinner


@pytest.fixture(scope="module")
def random_winner(tmp_path_factory):
    import kbs
    from kbs.ontology import PU
    from tests.kbs.conftest import protege_edit

    def edit(world, ns):
        world[PU + "resolvesConflictsBy"][ns["pu"].paperGame] = [world[PU + "RandomWinner"]]

    kbr = kbs.load(protege_edit(tmp_path_factory.mktemp("rw") / "o", edit), cache=False)
    assert kbr.rules.conflict_resolution == "RandomWinner"
    states = step_states()[:2]
    return kbr, states, compare(kbr, states, engines=ENGINES)


def test_random_winner_leaves_each_contender_possible_and_agrees(random_winner):
    kbr, states, report = random_winner
    assert report.ok, report.disagreements[:5]
    s0, s1 = (v.step for v in report.verdicts[:2])
    assert [s0.outcome(i) for i in range(3)] == ["either", "either", "executed"]
    assert [s1.outcome(i) for i in range(3)] == ["either"] * 3
    assert s0.winners == {(0, 1): 1} and s1.winners == {(1, 1): 1}  # exactly one of them moves
    cancelled = "https://w3id.org/kbs/pursuit#CancelledOption"
    assert s0.count(0, cancelled) is None and s0.count(2, cancelled) == 0  # the penalty: 0 or 1 for a contender


def test_random_winner_tables_that_let_all_contenders_stay_are_reported(random_winner):
    kbr, states, report = random_winner
    wrong = dataclasses.replace(kbr.rules, conflict_resolution="AllContendersStay")
    bad = compare(kbr, states, report.verdicts, rules=wrong, engines=ENGINES)
    assert not bad.ok
    assert bad.disagreements[0] == (
        "state 0 (3x3 grid, predators [(0, 0), (0, 2), (2, 2)], prey [(2, 0)]), joint action [right, left, stay]: "
        "predator 0, conflict outcome of 'right' (3) towards (0, 1): HermiT: either (pu:ContenderOption, neither "
        "cancelled nor executed entailed: the resolution draws); the game core: cancelled in 32 of 32 draws"
    )
    assert any(
        "cell (1, 1), predators carried into it of the 3 choosing it" in d and "HermiT: 1; " in d
        for d in bad.disagreements
    )


def test_pyproject_registers_the_game_core_as_a_verify_engine():
    """kb.verify and `kbs ontology check --verify` find rl's engine under this entry point once kbs is installed."""
    import importlib
    import tomllib

    from kbs.verify import ENGINE_GROUP, Engine
    from tests.conftest import REPO

    eps = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["entry-points"][ENGINE_GROUP]
    mod, attr = eps["core"].split(":")
    engine = getattr(importlib.import_module(mod), attr)
    assert isinstance(engine, Engine) and engine is VERIFY
    assert engine.name == "the game core" and engine.answers and engine.transition


def test_a_loser_that_does_not_stay_is_reported(random_winner):
    """An engine whose RandomWinner loser still lands on the contested cell (its penalty paid)."""
    from kbs.verify import Engine

    kbr, states, report = random_winner

    def loser_moves(rules, state, actions):
        ans, why = VERIFY.transition(rules, state, actions)
        if ans is not None:
            ans = dataclasses.replace(ans, cells=ans.cells.copy())
            target = state.predators + rules.action_delta[actions]
            ans.cells[ans.conflict] = np.broadcast_to(target, ans.cells.shape)[ans.conflict]
        return ans, why

    bad = compare(
        kbr, states, report.verdicts, engines={"a broken core": Engine("a broken core", transition=loser_moves)}
    )
    assert not bad.ok
    first = bad.disagreements[0]
    assert first.startswith(
        "state 0 (3x3 grid, predators [(0, 0), (0, 2), (2, 2)], prey [(2, 0)]), joint action [right, left, stay]: "
        "predator 0, conflict outcome of 'right' (3) towards (0, 1): HermiT: either (pu:ContenderOption, "
        "neither cancelled nor executed entailed: the resolution draws); a broken core: cancelled but ended on (0, 1) in "
    )
    assert any("cell (0, 1), predators carried into it of the 2 choosing it" in d for d in bad.disagreements)


# ---------------------------------------------------------------------------- the distance rewards
def test_hermit_counts_the_moves_to_the_prey_and_to_the_cells_a_predator_could_fill(shipped):
    """pu:BlockingCellDistanceEvent: moves to the nearest neighbour cell of a live prey no other predator holds."""
    _states, report = shipped
    steps = [v.step for v in report.verdicts]
    # state 0: both contenders stay (AllContendersStay); the prey at (2, 0) of a 3x3 grid has two neighbour
    # cells on the grid, (1, 0) and (2, 1), both free: (moves to the prey, moves to the nearest free cell)
    assert steps[0].distances == {((0, 0), (0, 2), (2, 2)): [(2, 1), (4, 3), (2, 1)]}
    # state 2: the move captures the only prey: no live prey after the step, so no distance to count
    assert steps[2].distances == {((0, 1), (1, 0)): [(None, None), (None, None)]}
    # state 4: prey 1 was captured before; predator 2 moves up to (2, 4), next to nothing; prey 0 at (0, 0) has
    # (1, 0) and (0, 1) on the grid, neither held after the move (the contenders stay at (1, 1) and (1, 3))
    (key,) = steps[4].distances
    assert key == ((1, 1), (1, 3), (2, 4))
    assert steps[4].distances[key] == [(2, 1), (4, 3), (6, 5)]


def test_a_free_cell_held_by_the_predator_itself_counts_zero_and_by_another_is_skipped(kb):
    # prey at (0, 0) of a 3x3 grid: neighbour cells (1, 0) and (0, 1); predator 0 holds (1, 0), predator 1 at (2, 2)
    s = State((3, 3), [(1, 0), (2, 2)], [(0, 0)], actions=[STAY, STAY])
    report = compare(kb, [s], engines=ENGINES)
    assert report.ok, report.disagreements[:3]
    # predator 0 fills (1, 0) itself: 0 moves; predator 1 cannot use (1, 0) (held by predator 0): (0, 1) is 3 away
    assert report.verdicts[0].step.distances == {((1, 0), (2, 2)): [(1, 0), (4, 3)]}


def test_a_wrong_distance_is_reported(kb, shipped):
    states, report = shipped

    def one_move_too_many(rules, state, actions):
        ans, why = VERIFY.transition(rules, state, actions)
        if ans is not None:
            ans.parts["distance_cost"] = ans.parts["distance_cost"] - np.float32(0.1)
        return ans, why

    broken = {"a broken core": Engine("a broken core", transition=one_move_too_many)}
    bad = compare(kb, states, report.verdicts, engines=broken)
    assert not bad.ok
    lines = [d for d in bad.disagreements if "distance_cost" in d]
    assert lines and all("reward component 'distance_cost' (paid on BlockingCellDistanceEvent)" in d for d in lines)
    assert lines[0] == (
        "state 0 (3x3 grid, predators [(0, 0), (0, 2), (2, 2)], prey [(2, 0)]), joint action [right, left, stay]: "
        "predator 0 at (0, 0) after the move, reward component 'distance_cost' (paid on BlockingCellDistanceEvent), "
        "draw 0 of 32: HermiT: 2 moves to the nearest live prey, 1 to the nearest cell it could fill: "
        "1 x -0.1 = -0.1; a broken core: -0.2"
    )
    # where no prey is left (state 2), HermiT counts no moves: 0 x -0.1, and the broken core's -0.1 disagrees
    assert any(
        d.startswith("state 2 ") and "HermiT: no live prey after the step: 0 x -0.1 = +0; a broken core: -0.1" in d
        for d in lines
    )


def test_the_distance_to_the_prey_itself_once_the_ontology_pays_on_it(tmp_path_factory):
    """An edit: the distance cost paid on pu:DistanceEvent (the moves to the prey, at least one) agrees with HermiT."""
    import kbs
    from kbs.ontology import PU
    from tests.kbs.conftest import protege_edit

    def edit(world, ns):
        world[PU + "paidOn"][ns["pu"].distance_cost] = [world[PU + "DistanceEvent"]]

    kbd = kbs.load(protege_edit(tmp_path_factory.mktemp("dist") / "o", edit), cache=False)
    assert {c.name: c.event for c in kbd.rules.rewards}["distance_cost"] == "distance"
    states = step_states()[:1]
    report = compare(kbd, states, engines=ENGINES)
    assert report.ok, report.disagreements[:3]
    assert report.checked[-1].startswith("distance rewards: distance_cost (DistanceEvent)")
    # the same step with the compiled tables still paying the blocking-cell distance: HermiT says otherwise
    wrong = _with_component(kbd.rules, "distance_cost", event="blocking_distance")
    bad = compare(kbd, states, report.verdicts, rules=wrong, engines=ENGINES)
    assert any(
        "predator 0 at (0, 0) after the move, reward component 'distance_cost' (paid on DistanceEvent)" in d
        and "HermiT: 2 moves to the nearest live prey: 2 x -0.1 = -0.2; the game core: -0.1" in d
        for d in bad.disagreements
    ), bad.disagreements[:3]
