"""New reward events a knowledge engineer defines in Protégé (loaded, changed, saved as RDF/XML): a
pu:RewardEvent whose pu:occursAs is an option class built from the step's building blocks (kbs.cell_expr)
is paid with no code change, and HermiT agrees on every payment; what cannot be evaluated is refused."""

import numpy as np
import owlready2
import pytest

import kbs
from kbs.errors import KbsError
from kbs.ontology import ACT, PU, ST
from kbs.rules import OUTCOMES
from kbs.verify import State
from rl.core import VERIFY, PursuitCore
from tests.kbs.conftest import protege_edit
from tests.kbs.test_edits import _individual

UP, DOWN, LEFT, RIGHT, STAY = range(5)


def _event(world, ns, name, option_cls, component, value):
    """A new event `name` occurring as `option_cls`, and a reward component paid on it, in the paper game."""
    with ns["pu"]:
        ev = world[PU + "RewardEvent"](name)
    world[PU + "occursAs"][ev] = [option_cls]
    rc = _individual(ns["pu"], world[PU + "RewardComponent"], component, component.replace("_", " "), "Paid on " + name)
    world[PU + "paidOn"][rc] = [ev]
    world[PU + "rewardValue"][rc] = [value]
    world[PU + "hasRewardComponent"][ns["pu"].paperGame].append(rc)


def _option_class(world, ns, name, definition):
    with ns["pu"]:
        cls = type(name, (world[PU + "Option"],), {})
        cls.equivalent_to.append(definition)
    return cls


def _edit(world, ns):
    # staying, carried out: an idle predator pays 0.5
    idle = _option_class(
        world, ns, "IdleOption", world[PU + "ExecutedOption"] & world[PU + "ofAction"].some(world[ACT + "Stay"])
    )
    _event(world, ns, "IdleEvent", idle, "idle_penalty", -0.5)
    # choosing an illegal action (a named building block as the event's class)
    _event(world, ns, "BumpEvent", world[PU + "IllegalOption"], "bump_penalty", -2.0)
    # a carried-out move onto a prey's cell, the cell given as an anonymous expression
    onto_prey = owlready2.And(
        [
            world[PU + "ExecutedOption"],
            world[PU + "ofAction"].some(world[ACT + "Move"]),
            world[PU + "targetCell"].some(world[ST + "GridCell"] & world[ST + "occupiedBy"].some(world[ST + "Prey"])),
        ]
    )
    _event(world, ns, "PreyStepEvent", _option_class(world, ns, "PreyStepOption", onto_prey), "prey_step_bonus", 0.25)


@pytest.fixture(scope="module")
def events_kb(tmp_path_factory):
    return kbs.load(protege_edit(tmp_path_factory.mktemp("events") / "o", _edit), cache=False)


def test_new_reward_events_compile_from_their_option_classes(events_kb):
    rules = events_kb.rules
    assert set(rules.option_events) == {"IdleEvent", "BumpEvent", "PreyStepEvent"}
    assert {r.name: r.event for r in rules.rewards}["idle_penalty"] == "IdleEvent"
    idle = rules.option_events["IdleEvent"]
    assert idle.definition == "pu:ExecutedOption and pu:ofAction some act:Stay"
    assert rules.option_events["PreyStepEvent"].definition == (
        "pu:ExecutedOption and pu:ofAction some act:Move and "
        "pu:targetCell some (st:GridCell and st:occupiedBy some st:Prey)"
    )
    stay = rules.action_index("stay")
    executed, illegal = OUTCOMES.index("executed"), OUTCOMES.index("illegal")
    assert bool(idle.holds(executed, stay, False, 1, 0)) and not bool(idle.holds(illegal, stay, False, 1, 0))
    assert not bool(idle.holds(executed, rules.action_index("up"), False, 0, 0))


def test_new_reward_events_are_paid_by_the_game(events_kb):
    # p0 up across the boundary (illegal), p1 and p2 into (2, 3) (a conflict: both stay), p3 stays,
    # p4 steps onto the prey at (0, 3)
    core = PursuitCore(events_kb.rules, grid_size=(4, 5), n_predators=5, n_prey=1, prey_mode="F")
    core.set_state([(0, 0), (2, 2), (2, 4), (3, 0), (1, 3)], [(0, 3)])
    _, rew, _, _, info = core.step(np.array([UP, RIGHT, LEFT, STAY, UP]))
    parts = info["reward_parts"]
    assert parts["bump_penalty"][0].tolist() == [-2.0, 0, 0, 0, 0]
    assert parts["idle_penalty"][0].tolist() == [0, 0, 0, -0.5, 0]
    assert parts["prey_step_bonus"][0].tolist() == [0, 0, 0, 0, 0.25]
    assert parts["conflict_penalty"][0].tolist() == [0, -1.0, -1.0, 0, 0]
    np.testing.assert_allclose(rew, sum(parts.values()))


def test_new_reward_events_agree_with_hermit(events_kb):
    states = [
        State((4, 5), [(0, 0), (2, 2), (2, 4), (3, 0), (1, 3)], [(0, 3)], actions=[UP, RIGHT, LEFT, STAY, UP]),
        State((3, 4), [(0, 1), (2, 2)], [(1, 1)], actions=[DOWN, STAY]),
        State((3, 3), [(0, 0), (1, 1)], [(2, 2)], actions=[LEFT, DOWN]),
    ]
    report = events_kb.verify(states, engines={"the game core": VERIFY})
    assert report.ok, report.disagreements[:5]
    assert any("reward components" in c for c in report.checked)


def test_an_event_class_that_cannot_be_evaluated_is_refused(tmp_path):
    def edit(world, ns):
        by_cell = _option_class(
            world,
            ns,
            "FromPreyOption",
            world[PU + "ChosenOption"] & world[PU + "fromCell"].some(world[ST + "PreyCell"]),
        )
        _event(world, ns, "FromPreyEvent", by_cell, "from_prey_bonus", 1.0)

    with pytest.raises(KbsError) as e:
        kbs.load(protege_edit(tmp_path / "o", edit), cache=False)
    msg = str(e.value)
    assert "FromPreyOption" in msg and "fromCell" in msg and "pursuit.owl" in msg
    assert "pu:ExecutedOption" in msg and "pu:targetCell some" in msg
