"""New conflict resolutions a knowledge engineer defines in Protégé (loaded, changed, saved as RDF/XML): a
pu:ConflictResolution with pu:favours <an option class> lets the favoured contenders move (at random when more
of them choose one cell than it holds) and the others stay, with no code change; HermiT agrees on every outcome
(kbs.verify writes the resolution as axioms from its pu:favours); what cannot be evaluated is refused."""

import numpy as np
import pytest

import kbs
from kbs.errors import KbsError
from kbs.ontology import ACT, PU
from kbs.verify import State
from rl.core import VERIFY, PursuitCore
from tests.kbs.conftest import protege_edit
from tests.kbs.test_edits import _individual
from tests.kbs.test_edits_events import _option_class

UP, DOWN, LEFT, RIGHT, STAY = range(5)
ENGINES = {"the game core": VERIFY}


def _resolution(world, ns, name, favoured):
    """A new resolution `name` favouring the option class `favoured`, made the paper game's."""
    res = _individual(ns["pu"], world[PU + "ConflictResolution"], name, name, "Favours " + favoured.name)
    world[PU + "favours"][res] = [favoured]
    world[PU + "resolvesConflictsBy"][ns["pu"].paperGame] = [res]
    return res


def edit_vertical_right_of_way(world, ns):
    """Vertical moves have the right of way: of the predators moving into one cell, the vertical movers go."""
    vertical = _option_class(
        world,
        ns,
        "VerticalContender",
        world[PU + "ContenderOption"] & world[PU + "ofAction"].some(world[ACT + "VerticalMove"]),
    )
    _resolution(world, ns, "VerticalRightOfWay", vertical)


@pytest.fixture(scope="module")
def vertical_kb(tmp_path_factory):
    return kbs.load(protege_edit(tmp_path_factory.mktemp("row") / "o", edit_vertical_right_of_way), cache=False)


def _step(rules, predators, prey, actions, shape=(3, 5), draws=64):
    core = PursuitCore(
        rules,
        grid_size=shape,
        n_predators=len(predators),
        n_prey=len(prey),
        prey_mode="F",
        batch_size=draws,
        max_steps=None,
        seed=3,
    )
    core.set_state(predators, prey)
    _, _, _, _, info = core.step(np.broadcast_to(np.asarray(actions), (draws, len(actions))).copy())
    return core.predators, info


def test_a_new_resolution_compiles_from_its_favoured_class(vertical_kb):
    rules = vertical_kb.rules
    assert rules.conflict_resolution == "VerticalRightOfWay"
    assert rules.conflict_favours.definition == "pu:ContenderOption and pu:ofAction some act:VerticalMove"


def test_the_vertical_mover_goes_and_the_horizontal_one_stays(vertical_kb):
    # on a 3 x 5 grid (non-square: an axis swap shows), predator 0 moves down into (1, 3), predator 1 left into it
    cells, info = _step(vertical_kb.rules, [(0, 3), (1, 4), (2, 0)], [(2, 2)], [DOWN, LEFT, STAY])
    assert (cells[:, 0] == (1, 3)).all() and (cells[:, 1] == (1, 4)).all()  # in every draw
    assert not info["conflict"][:, 0].any() and info["conflict"][:, 1].all()
    assert (info["reward_parts"]["conflict_penalty"][:, 1] == -1).all()


def test_two_favoured_contenders_are_drawn_at_random(vertical_kb):
    # up and down into (1, 3): both vertical, one of them moves (either one, over the draws); the left mover stays
    cells, info = _step(vertical_kb.rules, [(0, 3), (2, 3), (1, 4)], [(2, 0)], [DOWN, UP, LEFT])
    won = (cells[:, :2] == (1, 3)).all(-1)  # (draws, 2)
    assert (won.sum(1) == 1).all() and won[:, 0].any() and won[:, 1].any()
    assert info["conflict"][:, 2].all() and (cells[:, 2] == (1, 4)).all()


def test_hermit_agrees_with_the_new_resolution(vertical_kb):
    states = [
        State((3, 5), [(0, 3), (1, 4), (2, 0)], [(2, 2)], actions=[DOWN, LEFT, STAY]),  # the vertical one goes
        State((3, 5), [(0, 3), (2, 3), (1, 4)], [(2, 0)], actions=[DOWN, UP, LEFT]),  # either vertical one
        State((3, 3), [(0, 0), (0, 2), (2, 2)], [(2, 0)], actions=[RIGHT, LEFT, STAY]),  # no favoured: all stay
    ]
    report = vertical_kb.verify(states, engines=ENGINES)
    assert report.ok, report.disagreements[:5]
    assert "VerticalRightOfWay" in report.checked[-3]  # the conflict outcomes line names the resolution
    first, second, third = (v.step for v in report.verdicts)
    assert [first.outcome(i) for i in range(3)] == ["executed", "cancelled", "executed"]
    assert [second.outcome(i) for i in range(3)] == ["either", "either", "cancelled"]
    assert second.winners == {(1, 3): 1}
    assert [third.outcome(i) for i in range(3)] == ["cancelled", "cancelled", "executed"]


def test_hermit_reports_a_core_that_ignores_the_favoured_class(vertical_kb):
    import dataclasses

    states = [State((3, 5), [(0, 3), (1, 4), (2, 0)], [(2, 2)], actions=[DOWN, LEFT, STAY])]
    asked = vertical_kb.verify(states, engines=ENGINES)
    # the compiled tables say RandomWinner (every contender favoured) while the files say VerticalRightOfWay
    wrong = dataclasses.replace(vertical_kb.rules, conflict_resolution="RandomWinner", conflict_favours=None)
    from kbs.verify import compare

    bad = compare(vertical_kb, states, asked.verdicts, rules=wrong, engines=ENGINES)
    assert any(
        "predator 1, conflict outcome of 'left' (2) towards (1, 3): HermiT: cancelled" in d for d in bad.disagreements
    ), bad.disagreements[:3]


def test_a_resolution_with_no_favoured_class_is_refused_naming_the_building_blocks(tmp_path):
    def edit(world, ns):
        res = _individual(ns["pu"], world[PU + "ConflictResolution"], "Mystery", "mystery", "no pu:favours")
        world[PU + "resolvesConflictsBy"][ns["pu"].paperGame] = [res]

    with pytest.raises(KbsError) as e:
        kbs.load(protege_edit(tmp_path / "o", edit), cache=False)
    msg = str(e.value)
    assert "pursuit.owl" in msg and "Mystery" in msg and "AllContendersStay, RandomWinner" in msg
    assert "names 0 option classes by pu:favours" in msg
    assert "pu:ContenderOption" in e.value.hint and "pu:ofAction some <an action class>" in e.value.hint


def test_a_favoured_class_that_reads_the_resolution_s_own_outcome_is_refused(tmp_path):
    def edit(world, ns):
        _resolution(world, ns, "Circular", world[PU + "ExecutedOption"])

    with pytest.raises(KbsError) as e:
        kbs.load(protege_edit(tmp_path / "o", edit), cache=False)
    msg = str(e.value)
    assert "Circular favours ExecutedOption" in msg and "depends on whether the contender's move is cancelled" in msg
