"""Cell classes a knowledge engineer defines in Protégé (loaded, changed, saved as RDF/XML), compiled from
their class expressions (kbs.cell_expr) with no code change: a legality rule over a new class, a count
class with cell capacity 2, a capture rule over a new class; and what cannot be evaluated is refused with
the building blocks that can."""

import numpy as np
import owlready2
import pytest

import kbs
from kbs import inquiry
from kbs.errors import KbsError
from kbs.ontology import ACT, PU, ST
from kbs.verify import State
from rl import core as core_module
from rl.core import VERIFY, PursuitCore
from tests.kbs.conftest import protege_edit
from tests.kbs.test_edits_more import set_capacity

UP, DOWN, LEFT, RIGHT, STAY = range(5)


def _cell_class(world, ns, name, definition):
    with ns["st"]:
        cls = type(name, (world[ST + "GridCell"],), {})
        cls.equivalent_to.append(definition)
    return cls


def _new_rule(world, ns, name, cell_cls):
    """A legality rule `name` ≡ Option ⊓ ∃ofAction.Move ⊓ ∃targetCell.cell_cls, added to IllegalOption's union."""
    with ns["pu"]:
        rule = type(name, (world[PU + "IllegalOption"],), {})
        rule.equivalent_to.append(
            world[PU + "Option"]
            & world[PU + "ofAction"].some(world[ACT + "Move"])
            & world[PU + "targetCell"].some(cell_cls)
        )
    world[PU + "IllegalOption"].equivalent_to[0].Classes.append(rule)
    return rule


def _core(rules, predators, prey, shape=(4, 5), **kw):
    core = PursuitCore(rules, grid_size=shape, n_predators=len(predators), n_prey=len(prey), prey_mode="F", **kw)
    core.set_state(predators, prey)
    return core


def edit_guarded_prey_cell(world, ns):
    """A legality rule LonePreyBlockedOption over a new cell class GuardedPreyCell (a prey alone on it)."""
    occ = world[ST + "occupiedBy"]
    lone_prey = owlready2.And(
        [world[ST + "GridCell"], occ.some(world[ST + "Prey"]), owlready2.Not(occ.some(world[ST + "Predator"]))]
    )
    guarded = _cell_class(world, ns, "GuardedPreyCell", lone_prey)
    _new_rule(world, ns, "LonePreyBlockedOption", guarded)


def test_a_legality_rule_over_a_new_cell_class_is_played_and_agrees_with_hermit(tmp_path):
    """GuardedPreyCell ≡ GridCell ⊓ ∃occupiedBy.Prey ⊓ ¬∃occupiedBy.Predator: a predator may no longer step
    onto a prey that stands alone. The game core, kbs.inquiry and HermiT agree on it."""
    kb = kbs.load(protege_edit(tmp_path / "o", edit_guarded_prey_cell), cache=False)
    cls = kb.rules.cell_class("GuardedPreyCell")
    assert cls.definition == ("st:GridCell and st:occupiedBy some st:Prey and not (st:occupiedBy some st:Predator)"), (
        cls.definition
    )
    assert cls.needs_prey and cls.needs_predators and not cls.off_grid
    # predator 0 beside the lone prey at (1, 2): moving right onto it is illegal now
    predators, prey = [(1, 1), (3, 0)], [(1, 2)]
    core = _core(kb.rules, predators, prey)
    mask = core.action_mask[0]
    assert not mask[0, RIGHT] and mask[0, UP] and mask[0, DOWN]
    assert np.array_equal(
        inquiry.legal_action_mask(kb.rules, (4, 5), np.array([predators]), np.array([prey])), core.action_mask
    )
    reasons = inquiry.illegality_reasons(kb.rules, (4, 5), np.array([predators]), np.array([prey]))[0]
    rule_names = [r.name for r in kb.rules.illegality_rules]
    assert rule_names[np.flatnonzero(reasons[0, RIGHT])[0]] == "LonePreyBlockedOption"
    # in the shipped game the same move is legal
    shipped = _core(kbs.load(cache=False).rules, predators, prey)
    assert shipped.action_mask[0, 0, RIGHT]
    states = [
        State((4, 5), predators, prey),
        State((4, 5), [(1, 1), (0, 2)], [(1, 2)]),
        State((3, 3), [(0, 0), (1, 1)], [(0, 1)], actions=[RIGHT, UP]),
    ]
    report = kb.verify(states, engines={"the game core": VERIFY})
    assert report.ok, report.disagreements[:5]
    assert any(v.illegal.any() for v in report.verdicts)


def edit_full_cell(world, ns):
    """Cell capacity 2, and ConflictBlockedOption over a new count class FullCell (>= 2 predators)."""
    grid_cell, predator, occ = world[ST + "GridCell"], world[ST + "Predator"], world[ST + "occupiedBy"]
    set_capacity(world, 2)  # with ConflictFreeCell and ContestedCell restating it
    full = _cell_class(world, ns, "FullCell", grid_cell & occ.min(2, predator))
    rule = world[PU + "ConflictBlockedOption"]
    rule.equivalent_to[0] = (
        world[PU + "Option"] & world[PU + "ofAction"].some(world[ACT + "Move"]) & world[PU + "targetCell"].some(full)
    )


def test_a_count_class_with_cell_capacity_two(tmp_path):
    """GridCell holds up to 2 predators, and the conflict rule blocks only a full cell:
    FullCell ≡ GridCell ⊓ ≥2 occupiedBy.Predator. A predator may join one other, not two."""
    rules = kbs.load(protege_edit(tmp_path / "o", edit_full_cell), cache=False).rules
    full = rules.cell_class("FullCell")
    assert full.needs_counts and full.definition == "st:GridCell and st:occupiedBy min 2 st:Predator"
    assert [bool(full.holds(False, n, 0)) for n in range(4)] == [False, False, True, True]
    core = _core(rules, [(1, 1), (1, 2), (0, 2)], [(3, 4)])
    mask = core.action_mask[0]
    assert mask[0, RIGHT]  # into (1, 2), which holds one predator
    _, _, _, _, info = core.step(np.array([RIGHT, STAY, STAY]))
    assert [tuple(c) for c in core.predators[0, :2]] == [(1, 2), (1, 2)] and not info["illegal"].any()
    mask = info["action_mask"][0]
    assert not mask[2, DOWN]  # (1, 2) is full now
    preds = core.predators.copy()
    assert np.array_equal(inquiry.legal_action_mask(rules, (4, 5), preds, core.prey), info["action_mask"])


def edit_herd_cell(world, ns):
    """A new cell class HerdCell (holds a prey) added to CaptureBlockingCell's union."""
    herd = _cell_class(
        world, ns, "HerdCell", world[ST + "GridCell"] & world[ST + "occupiedBy"].some(world[ST + "Prey"])
    )
    cbc = world[PU + "CaptureBlockingCell"]
    cbc.equivalent_to[0] = owlready2.Or([*cbc.equivalent_to[0].Classes, herd])


@pytest.mark.parametrize("jit", [True, False])
def test_a_capture_rule_over_a_new_cell_class(tmp_path, monkeypatch, jit):
    """CaptureBlockingCell ≡ OffGridCell ⊔ ConflictCell ⊔ HerdCell, HerdCell ≡ GridCell ⊓ ∃occupiedBy.Prey:
    another prey now blocks a neighbour too. The core (compiled loops and numpy), kbs.inquiry and HermiT agree."""
    monkeypatch.setattr(core_module, "USE_JIT", jit)

    kb = kbs.load(protege_edit(tmp_path / "o", edit_herd_cell), cache=False)
    rules = kb.rules
    assert rules.capture_blocking == ("OffGridCell", "ConflictCell", "HerdCell")
    # prey 0 in the corner (0, 0): (0, 1) holds prey 1, (1, 0) a predator: captured only under the edit
    predators, prey = [(1, 0), (3, 3), (2, 4)], [(0, 0), (0, 1), (1, 1)]
    got = inquiry.capture_mask(rules, (4, 5), np.array([predators]), np.array([prey]))
    assert got.tolist() == [[True, False, False]]
    shipped = kbs.load(cache=False).rules
    assert not inquiry.capture_mask(shipped, (4, 5), np.array([predators]), np.array([prey])).any()
    core = _core(rules, predators, prey, prey_neighbours=True)
    core.step(np.array([STAY, STAY, STAY]))
    assert core.prey_alive.tolist() == [[False, True, True]]
    # the observation's per-prey blocked flags: a neighbour is off the grid, holds a predator or a live prey
    fields = core.observe()[0, 0, core._nb_col0 :]
    K = core.K
    live = {tuple(c) for c, a in zip(prey, core.prey_alive[0]) if a}
    for q, cell in enumerate(prey):
        want = []
        for dr, dc in rules.neighbour_offsets.tolist():
            r, c = cell[0] + dr, cell[1] + dc
            blocks = not (0 <= r < 4 and 0 <= c < 5) or (r, c) in predators or (r, c) in live
            want.append(float(blocks and core.prey_alive[0, q]))
        assert fields[q * (K + 2) : q * (K + 2) + K].tolist() == want, q
    assert sum(fields[(K + 2) : (K + 2) + K]) == 2  # prey 1: off the grid north, prey 2 south
    states = [State((4, 5), predators, prey), State((3, 3), [(1, 0)], [(0, 0), (0, 1)])]
    report = kb.verify(states, engines={"the game core": VERIFY})
    assert report.ok, report.disagreements[:5]
    assert report.verdicts[0].captured.tolist() == [True, False, False]


def test_what_cannot_be_evaluated_is_refused_with_the_building_blocks(tmp_path):
    def edit(world, ns):
        # (not just `occupiedBy only Predator`: an off-grid cell, which holds nothing, would be one, and
        # HermiT would find OffGridCell unsatisfiable below GridCell)
        only = world[ST + "GridCell"] & world[ST + "occupiedBy"].only(world[ST + "Predator"])
        cls = _cell_class(world, ns, "OnlyPredatorCell", only)
        _new_rule(world, ns, "OnlyPredatorBlockedOption", cls)

    with pytest.raises(KbsError) as e:
        kbs.load(protege_edit(tmp_path / "o", edit), cache=False)
    msg = str(e.value)
    assert "OnlyPredatorCell" in msg and "occupiedBy only" in msg
    assert "state.owl" in msg and "min n / max n / exactly n" in msg


def test_an_explanation_says_what_a_new_cell_class_means(tmp_path):
    """kbs explain's reason for a move blocked by a rule over GuardedPreyCell names the class and its
    compiled definition, and who is there (explain.reader._reason, as `kbs explain` phrases an option)."""
    from explain.model import StepExplanation
    from explain.ontology import OntologyView
    from explain.reader import _reason

    rules = kbs.load(protege_edit(tmp_path / "o", edit_guarded_prey_cell), cache=False).rules
    rule = next(r for r in rules.illegality_rules if r.name == "LonePreyBlockedOption")
    step = StepExplanation(t=0, predators={"predator_0": (1, 1), "predator_1": (3, 0)}, prey={"prey_0": (1, 2)})
    reason = _reason(OntologyView(rules), rule.iri, (1, 2), (0, 1), (4, 5), step, "predator_0")
    assert reason.holds and reason.occupants == ["prey_0"]
    assert (
        "is a GuardedPreyCell (st:GridCell and st:occupiedBy some st:Prey and not (st:occupiedBy some st:Predator))"
        in (reason.fact)
    )
    assert reason.fact.endswith("because prey_0 occupies it")
    # the same cell with a predator on it as well is no GuardedPreyCell: the explanation says it does not hold
    step.predators["predator_1"] = (1, 2)
    assert not _reason(OntologyView(rules), rule.iri, (1, 2), (0, 1), (4, 5), step, "predator_0").holds


def test_renaming_a_cell_class_the_game_reads_by_name_is_refused_naming_it(tmp_path):
    """st:ConflictCell renamed in Protégé (Refactor > Rename entity: every use follows) was refused as 'a rule names
    the cell class st:ConflictCell', with no file, though no rule named it any more: the game reads it by name."""

    def edit(world, ns):
        world[ST + "ConflictCell"].name = "PredatorCell"

    d = protege_edit(tmp_path / "o", edit)
    assert "#ConflictCell" not in "".join(f.read_text() for f in d.glob("*.owl"))
    with pytest.raises(KbsError) as e:
        kbs.load(d, cache=False)
    err = e.value
    assert "does not define st:ConflictCell, which the game reads by its name" in str(err)
    assert err.file == str(d / "state.owl") and err.term == "ConflictCell" and "renamed?" in err.hint
