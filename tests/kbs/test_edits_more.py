"""More edits a knowledge engineer makes in Protégé (loaded, changed, saved as RDF/XML), each changing the
game with no code change: a 2-cell move class, RandomWinner, a new reward component, a new prey mode,
cell capacity 2, and a legality rule over a cell class the compiler cannot evaluate (refused by name)."""

import numpy as np
import owlready2
import pytest

import kbs
from kbs.errors import KbsError
from kbs.grid import move_distance
from kbs.ontology import ACT, PU, ST
from rl.core import PursuitCore
from tests.kbs.conftest import protege_edit
from tests.kbs.test_edits import _individual

UP, DOWN, LEFT, RIGHT, STAY = range(5)


def _core(rules, predators, prey, mode="F", shape=(5, 6), **kw):
    core = PursuitCore(rules, grid_size=shape, n_predators=len(predators), n_prey=len(prey), prey_mode=mode, **kw)
    core.set_state(predators, prey)
    return core


def edit_jump_move(world, ns):
    """A new move class JumpMove (under act:Move) and its individual jump-down: two cells down, actionIndex 5."""
    with ns["act"]:
        jump = type("JumpMove", (world[ACT + "Move"],), {})
        jump.label = ["jump move"]
        jump.comment = ["A move of two cells."]
    _individual(
        ns["act"],
        jump,
        "jump_down",
        "jump-down",
        "Two cells down.",
        **{ACT + "rowDelta": 2, ACT + "colDelta": 0, ACT + "actionIndex": 5},
    )


def test_a_new_move_class_with_a_two_cell_displacement(tmp_path):
    rules = kbs.load(protege_edit(tmp_path / "o", edit_jump_move), cache=False).rules
    assert rules.action_names[5] == "jump-down" and rules.action_classes[5][:2] == ("JumpMove", "Move")
    core = _core(rules, [(0, 0), (3, 5), (0, 3)], [(4, 2)])
    mask = core.set_state([(0, 0), (3, 5), (0, 3)], [(4, 2)])[1]["action_mask"][0]
    assert mask[0, 5] and not mask[1, 5]  # from row 3 two cells down is off a 5-row grid
    core.step(np.array([5, STAY, STAY]))
    assert tuple(core.predators[0, 0]) == (2, 0)
    assert move_distance(rules, (5, 6), (0, 0), (4, 0)) == 2  # two jumps, not four steps


def edit_random_winner(world, ns):
    """Conflicts resolved by pu:RandomWinner instead of AllContendersStay."""
    world[PU + "resolvesConflictsBy"][ns["pu"].paperGame] = [world[PU + "RandomWinner"]]


def test_random_winner_lets_one_contender_move(tmp_path):
    rules = kbs.load(protege_edit(tmp_path / "o", edit_random_winner), cache=False).rules
    assert rules.conflict_resolution == "RandomWinner"
    winners = set()
    for seed in range(12):
        core = _core(rules, [(2, 1), (2, 3), (4, 5)], [(0, 0)], seed=seed)
        _, _, _, _, info = core.step(np.array([RIGHT, LEFT, STAY]))  # both into (2, 2)
        at = [tuple(c) for c in core.predators[0, :2]]
        assert at.count((2, 2)) == 1 and info["conflict"][0, :2].sum() == 1
        winners.add(at.index((2, 2)))
    assert winners == {0, 1}  # either may win


def edit_idle_cost(world, ns):
    """A new reward component idle_cost, -0.5 paid on every step."""
    idle = _individual(ns["pu"], world[PU + "RewardComponent"], "idle_cost", "idle cost", "Paid each step.")
    world[PU + "paidOn"][idle] = [world[PU + "StepEvent"]]
    world[PU + "rewardValue"][idle] = [-0.5]
    world[PU + "hasRewardComponent"][ns["pu"].paperGame].append(idle)


def test_a_new_reward_component_is_paid(tmp_path):
    plain = kbs.load(cache=False).rules
    rules = kbs.load(protege_edit(tmp_path / "o", edit_idle_cost), cache=False).rules
    assert "idle_cost" in [r.name for r in rules.rewards]
    a, b = (_core(r, [(2, 1), (2, 3), (4, 5)], [(0, 0)]) for r in (plain, rules))
    _, ra, _, _, _ = a.step(np.array([UP, DOWN, STAY]))
    _, rb, _, _, info = b.step(np.array([UP, DOWN, STAY]))
    np.testing.assert_allclose(rb - ra, -0.5)
    np.testing.assert_allclose(info["reward_parts"]["idle_cost"], -0.5)


def edit_restless_prey(world, ns):
    """A new prey mode M (restless prey): escapes and may not stay."""
    mode = _individual(ns["pu"], world[PU + "PreyMode"], "restlessPrey", "restless prey", "Always moves.")
    world[PU + "modeCode"][mode] = ["M"]
    world[PU + "escapes"][mode] = [True]
    world[PU + "mayStay"][mode] = [False]
    world[PU + "supportsPreyMode"][ns["pu"].paperGame].append(mode)


def test_a_new_prey_mode(tmp_path):
    rules = kbs.load(protege_edit(tmp_path / "o", edit_restless_prey), cache=False).rules
    assert rules.prey_modes["M"].escapes and not rules.prey_modes["M"].may_stay
    core = _core(rules, [(4, 0), (4, 1), (4, 2)], [(1, 3)], mode="M", seed=0)
    for _ in range(10):  # a prey that may not stay moves every step it has a free neighbour
        before = tuple(core.prey[0, 0])
        core.step(np.array([STAY, STAY, STAY]))
        assert tuple(core.prey[0, 0]) != before


def set_capacity(world, n: int, *, restate: bool = True) -> None:
    """st:GridCell holds up to `n` predators; with `restate`, the two classes that restate the capacity follow
    (st:ConflictFreeCell: room for one more; pu:ContestedCell: a conflict starts at n + 1), as the README says."""
    grid_cell, predator, occ = world[ST + "GridCell"], world[ST + "Predator"], world[ST + "occupiedBy"]
    for r in grid_cell.is_a:
        if isinstance(r, owlready2.Restriction) and r.value is predator and r.type == owlready2.MAX:
            r.cardinality = n
    if restate:
        world[ST + "ConflictFreeCell"].equivalent_to = [grid_cell & occ.max(n - 1, predator)]
        for part in world[PU + "ContestedCell"].equivalent_to[0].Classes:
            if isinstance(part, owlready2.Restriction) and part.type == owlready2.MIN:
                part.cardinality = n + 1


def edit_capacity_two(world, ns):
    """Cell capacity 2, with the classes that restate it (set_capacity)."""
    set_capacity(world, 2)


def test_cell_capacity_two(tmp_path):
    kb = kbs.load(protege_edit(tmp_path / "o", edit_capacity_two), cache=False)
    rules = kb.rules
    assert rules.max_predators_per_cell == 2
    core = _core(rules, [(2, 1), (2, 3), (1, 2)], [(4, 5)])
    _, _, _, _, info = core.step(np.array([RIGHT, LEFT, STAY]))  # two into (2, 2): allowed now
    assert [tuple(c) for c in core.predators[0, :2]] == [(2, 2), (2, 2)] and not info["conflict"].any()
    mask = info["action_mask"][0]
    assert not mask[2, DOWN]  # a third one into the full cell: more than two
    _, _, _, _, info = core.step(np.array([STAY, STAY, DOWN]))
    assert tuple(core.predators[0, 2]) == (1, 2) and info["illegal"][0, 2]
    # HermiT agrees: conflict-free cells with room for one more, conflicts from three movers on
    from kbs.verify import State
    from rl.core import VERIFY

    states = [
        State((4, 5), [(2, 1), (2, 3), (1, 2)], [(3, 4)], actions=[RIGHT, LEFT, DOWN]),
        State((4, 5), [(2, 2), (2, 2), (0, 0)], [(3, 4)], actions=[STAY, UP, RIGHT]),
    ]
    report = kb.verify(states, engines={"the game core": VERIFY})
    assert report.ok, report.disagreements[:5]
    assert not report.verdicts[1].conflict_free[2, 2]  # two predators: full
    assert report.verdicts[0].conflict_free[2, 1] and report.verdicts[0].conflict[2, 1]  # one predator: both


def test_a_capacity_edit_without_the_classes_that_restate_it_is_refused(tmp_path):
    """GridCell's capacity changed alone: ConflictFreeCell (and ContestedCell) still say 1, so the game's
    conflicts and HermiT's would disagree; the compiler says which class to change, and to what."""

    def edit(world, ns):
        set_capacity(world, 2, restate=False)

    with pytest.raises(KbsError) as e:
        kbs.load(protege_edit(tmp_path / "o", edit), cache=False)
    msg = str(e.value)
    assert "state.owl:" in msg and "ConflictFreeCell" in msg and "capacity of 2" in msg
    assert "occupiedBy max 1 Predator" in msg

    def edit_contested_only(world, ns):
        set_capacity(world, 2)
        for part in world[PU + "ContestedCell"].equivalent_to[0].Classes:
            if isinstance(part, owlready2.Restriction) and part.type == owlready2.MIN:
                part.cardinality = 2

    with pytest.raises(KbsError) as e:
        kbs.load(protege_edit(tmp_path / "o2", edit_contested_only), cache=False)
    assert "pursuit.owl:" in str(e.value) and "ContestedCell" in str(e.value) and "`min 3`" in str(e.value)


def test_a_legality_rule_over_a_primitive_cell_class_is_refused_by_name(tmp_path):
    def edit(world, ns):
        with ns["st"]:
            swamp = type("SwampCell", (world[ST + "GridCell"],), {})
        with ns["pu"]:
            rule = type("SwampBlockedOption", (world[PU + "IllegalOption"],), {})
            rule.equivalent_to.append(world[PU + "Option"] & world[PU + "targetCell"].some(swamp))
        world[PU + "IllegalOption"].equivalent_to[0].Classes.append(rule)

    with pytest.raises(KbsError) as e:
        kbs.load(protege_edit(tmp_path / "o", edit), cache=False)
    assert "SwampCell" in str(e.value) and "OffGridCell" in str(e.value)


def _conflict_rule_parts(world, *parts):
    """pu:ConflictBlockedOption redefined as Option and the given parts (the targetCell part kept unless given)."""
    rule, option, target = world[PU + "ConflictBlockedOption"], world[PU + "Option"], world[PU + "targetCell"]
    cell = target.some(world[ST + "ConflictCell"])
    rule.equivalent_to = [
        owlready2.And([option, *parts, *([] if any(getattr(p, "property", None) is target for p in parts) else [cell])])
    ]


def test_a_legality_rule_for_one_action_by_value_blocks_only_that_action(tmp_path):
    """`ofAction value up` (Protégé: ofAction value up): the rule blocks `up` only. It was read as no ofAction
    part at all, a rule over every action: stay onto the predator's own cell was illegal too."""

    def edit(world, ns):
        _conflict_rule_parts(world, world[PU + "ofAction"].value(world[ACT + "up"]))

    rules = kbs.load(protege_edit(tmp_path / "o", edit), cache=False).rules
    rule = next(r for r in rules.illegality_rules if r.name == "ConflictBlockedOption")
    assert rule.applies_to.tolist() == [True, False, False, False, False]
    core = _core(rules, [(2, 2), (1, 2), (2, 3)], [(4, 5)])
    legal = core.action_mask[0, 0]
    assert not legal[UP] and legal[RIGHT] and legal[STAY]


@pytest.mark.parametrize(
    "part",
    [
        lambda w: w[PU + "ofAction"].only(w[ACT + "Move"]),  # only: not a rule's part
        lambda w: w[PU + "ofAction"].some(w[ACT + "Move"] & owlready2.Not(w[ACT + "VerticalMove"])),  # anonymous
        lambda w: owlready2.Not(w[PU + "ofAction"].some(w[ACT + "Stay"])),
        lambda w: w[PU + "ChosenOption"],
        lambda w: w[PU + "targetCell"].some(w[ST + "GridCell"]),  # a second targetCell beside ConflictCell
    ],
    ids=["ofAction-only", "anonymous-action-class", "not", "named-class", "two-targetCell"],
)
def test_a_legality_rule_part_the_compiler_cannot_read_is_refused_not_passed_over(tmp_path, part):
    def edit(world, ns):
        target = world[PU + "targetCell"]
        p = part(world)
        extra = [target.some(world[ST + "ConflictCell"])] if getattr(p, "property", None) is target else []
        _conflict_rule_parts(world, *extra, p)

    d = protege_edit(tmp_path / "o", edit)
    with pytest.raises(KbsError) as e:
        kbs.load(d, cache=False)
    err = e.value
    assert err.term == "ConflictBlockedOption" and err.file == str(d / "pursuit.owl")
    assert "which a rule cannot hold" in str(err) and "ofAction value <an action>" in str(err)
    # the line of the rule's own definition, not of its mention in pu:IllegalOption's union
    assert 'rdf:about="#ConflictBlockedOption"' in (d / "pursuit.owl").read_text().splitlines()[err.line - 1]
    assert not (d / "pursuit.owl").read_text().splitlines()[err.line - 1].rstrip().endswith("/>")


def test_two_prey_modes_with_one_code_are_refused_not_one_replacing_the_other(tmp_path):
    """A copy of randomEscapePrey made a lazy prey (escapes false) keeping modeCode R: `prey_mode = "R"` played the
    lazy one, and `kbs ontology check` listed R as it."""

    def edit(world, ns):
        edit_restless_prey(world, ns)
        world[PU + "modeCode"][ns["pu"].restlessPrey] = ["R"]

    d = protege_edit(tmp_path / "o", edit)
    with pytest.raises(KbsError) as e:
        kbs.load(d, cache=False)
    err = e.value
    assert "randomEscapePrey and restlessPrey share the modeCode 'R'" in str(err)
    assert err.term == "restlessPrey.modeCode" and err.file == str(d / "pursuit.owl")
    assert 'rdf:about="#restlessPrey"' in (d / "pursuit.owl").read_text().splitlines()[err.line - 1]


def test_a_reward_component_not_added_to_the_game_is_refused_not_ignored(tmp_path):
    def edit(world, ns):
        edit_idle_cost(world, ns)
        world[PU + "hasRewardComponent"][ns["pu"].paperGame].remove(ns["pu"].idle_cost)

    d = protege_edit(tmp_path / "o", edit)
    with pytest.raises(KbsError) as e:
        kbs.load(d, cache=False)
    err = e.value
    assert "reward component idle_cost is not one of paperGame's (pu:hasRewardComponent)" in str(err)
    assert err.term == "idle_cost" and "hasRewardComponent idle_cost" in err.hint
    assert 'rdf:about="#idle_cost"' in (d / "pursuit.owl").read_text().splitlines()[err.line - 1]


def test_a_rule_made_a_subclass_of_illegal_option_but_left_out_of_its_union_is_refused(tmp_path):
    """PreyBlockedOption ⊑ IllegalOption (Option and targetCell some PreyCell), not added to IllegalOption's union:
    `kbs ontology check` said ok and the game played without the rule (HermiT filed it under ConflictBlockedOption;
    --verify then called the states inconsistent)."""

    def edit(world, ns):
        with ns["pu"]:
            rule = type("PreyBlockedOption", (world[PU + "IllegalOption"],), {})
            rule.equivalent_to.append(world[PU + "Option"] & world[PU + "targetCell"].some(world[ST + "PreyCell"]))

    d = protege_edit(tmp_path / "o", edit)
    with pytest.raises(KbsError) as e:
        kbs.load(d, cache=False)
    err = e.value
    assert "PreyBlockedOption is a subclass of pu:IllegalOption but not one of the members of its union" in str(err)
    assert err.term == "PreyBlockedOption" and "ConflictBlockedOption or PreyBlockedOption" in err.hint
    assert 'rdf:about="#PreyBlockedOption"' in (d / "pursuit.owl").read_text().splitlines()[err.line - 1]


def test_a_cell_class_made_a_subclass_of_capture_blocking_cell_but_left_out_of_its_union_is_refused(tmp_path):
    def edit(world, ns):
        with ns["st"]:
            herd = type("HerdCell", (world[ST + "GridCell"],), {})
            herd.equivalent_to.append(world[ST + "GridCell"] & world[ST + "occupiedBy"].some(world[ST + "Prey"]))
        herd.is_a.append(world[PU + "CaptureBlockingCell"])

    d = protege_edit(tmp_path / "o", edit)
    with pytest.raises(KbsError) as e:
        kbs.load(d, cache=False)
    err = e.value
    assert "HerdCell is a subclass of pu:CaptureBlockingCell but not one of the members of its union" in str(err)
    assert "the capture rule would not read it" in str(err) and err.term == "HerdCell"
    assert "OffGridCell or ConflictCell or HerdCell" in err.hint and err.file == str(d / "state.owl")
