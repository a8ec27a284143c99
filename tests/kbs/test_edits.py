"""Editing the ontologies (as Protégé does: load, change, save RDF/XML) changes the game, no code change."""

import numpy as np
import owlready2

import kbs
from kbs import inquiry
from rl import pursuit
from tests.kbs.conftest import protege_edit


def _individual(onto, cls, name, label, comment, **data):
    with onto:
        ind = cls(name)
        ind.label = [label]
        ind.comment = [comment]
    world = onto.world
    for prop, value in data.items():
        world[prop][ind] = [value]
    return ind


def test_added_diagonal_move_appears_in_every_action_space(tmp_path):
    from kbs.ontology import ACT

    def edit(world, ns):
        _individual(
            ns["act"],
            world[ACT + "DiagonalMove"],
            "up_right",
            "up-right",
            "Move one cell up and right.",
            **{ACT + "rowDelta": -1, ACT + "colDelta": 1, ACT + "actionIndex": 5},
        )

    kb = kbs.load(protege_edit(tmp_path / "o", edit), cache=False)
    assert kb.rules.action_names[-1] == "up-right"
    assert kb.class_path("up-right") == ["up-right", "DiagonalMove", "Move", "Action"]
    env = pursuit.parallel_env(grid_size=(5, 6), n_predators=3, rules=kb.rules)
    obs, infos = env.reset(seed=0, options={"predators": [(2, 2), (4, 0), (0, 5)], "prey": [(1, 3)]})
    assert env.action_names[-1] == "up-right"
    for agent in env.agents:
        assert env.action_space(agent).n == 6
    # it moves diagonally, is illegal across the boundary, and blocked by a conflict like any move
    assert infos["predator_0"]["action_mask"][5] and not infos["predator_2"]["action_mask"][5]
    env.step({"predator_0": 5, "predator_1": 4, "predator_2": 4})
    assert env.positions()["predator_0"] == (1, 3)


def edit_no_stay(world, ns):
    """Delete the action `stay`."""
    from kbs.ontology import ACT

    owlready2.destroy_entity(world[ACT + "stay"])


def test_removing_stay_removes_it(tmp_path):
    kb = kbs.load(protege_edit(tmp_path / "o", edit_no_stay), cache=False)
    assert kb.rules.action_names == ("up", "down", "left", "right")
    env = pursuit.parallel_env(grid_size=5, rules=kb.rules)
    env.reset(seed=1)
    assert env.action_space("predator_0").n == 4 and "stay" not in env.action_names


def test_eight_neighbourhood_changes_the_capture(tmp_path, rules):
    from kbs.ontology import PU, ST

    def edit(world, ns):
        world[PU + "usesNeighbourhood"][world[PU + "paperGame"]] = [world[ST + "moore8"]]

    kb = kbs.load(protege_edit(tmp_path / "o", edit), cache=False)
    assert kb.rules.neighbourhood == "moore8" and len(kb.rules.neighbour_offsets) == 8
    # corner prey with predators on its two edge neighbours: captured under 4-neighbours only
    preds, prey = [[0, 1], [1, 0]], [[0, 0]]
    assert inquiry.capture_mask(rules, (4, 4), preds, prey)[0, 0]
    assert not inquiry.capture_mask(kb.rules, (4, 4), preds, prey)[0, 0]
    assert inquiry.capture_mask(kb.rules, (4, 4), preds + [[1, 1]], prey)[0, 0]
    # and the environment follows: the diagonal neighbour must be blocked too
    for r, expect in ((rules, True), (kb.rules, False)):
        env = pursuit.parallel_env(grid_size=4, n_predators=2, prey_mode="F", rules=r)
        env.reset(seed=0, options={"predators": [(0, 1), (1, 0)], "prey": [(0, 0)]})
        _, _, term, _, _ = env.step({a: env.action_names.index("stay") for a in env.agents})
        assert all(term.values()) is expect


def edit_step_cost(world, ns):
    """The step cost's rewardValue -1 -> -2.5."""
    from kbs.ontology import PU

    world[PU + "rewardValue"][world[PU + "step_cost"]] = [-2.5]


def test_changed_reward_value_changes_the_score(tmp_path, rules):
    kb = kbs.load(protege_edit(tmp_path / "o", edit_step_cost), cache=False)
    scores = []
    for r in (rules, kb.rules):
        env = pursuit.parallel_env(grid_size=6, n_predators=3, prey_mode="F", rules=r)
        env.reset(seed=3, options={"predators": [(3, 3), (4, 4), (5, 5)], "prey": [(0, 3)]})
        stay = env.action_names.index("stay")
        total = 0.0
        for _ in range(4):
            _, rew, _, _, infos = env.step({a: stay for a in env.agents})
            total += sum(rew.values())
            assert infos["predator_0"]["reward_parts"]["step_cost"] == r.reward_value("step")
            # predators 2, 4 and 6 moves from the nearest free neighbour cell of the prey at (0, 3) ((1, 3),
            # (0, 4), (0, 2)): distance_cost -0.1 per move
            assert np.isclose(infos["predator_2"]["reward_parts"]["distance_cost"], -0.6)
        scores.append(total)
    # 4 steps x 3 predators x step cost, plus 4 x (2 + 4 + 6) x -0.1 distance cost
    assert np.allclose(scores, [4 * 3 * -1.0 - 4.8, 4 * 3 * -2.5 - 4.8])
