"""Cell classes that look at a cell's neighbours (st:hasNeighbour) or tell the asking predator from the
others (st:AskingPredator), defined the way a knowledge engineer defines them in Protégé (loaded, changed,
saved as RDF/XML) and compiled from their class expressions (kbs.cell_expr) with no code change: played by
the game core (its compiled loops and its numpy path), kbs.inquiry and HermiT (kbs.verify), which agree."""

import numpy as np
import owlready2
import pytest

import kbs
from kbs import inquiry
from kbs.errors import KbsError
from kbs.grid import cell_class_at, grid_tables, occupancy_counts
from kbs.ontology import PU, ST
from kbs.verify import State
from rl import core as core_module
from rl.core import VERIFY, PursuitCore
from tests.kbs.conftest import protege_edit
from tests.kbs.test_edits_cells import _cell_class, _new_rule

UP, DOWN, LEFT, RIGHT, STAY = range(5)
SHAPE = (5, 7)  # not square: a row/column mix-up shows


def _core(rules, predators, prey, shape=SHAPE, **kw):
    core = PursuitCore(rules, grid_size=shape, n_predators=len(predators), n_prey=len(prey), prey_mode="F", **kw)
    core.set_state(predators, prey)
    return core


def _brute(rules, shape, predators, prey, cell, test, asking=None):
    """The class's meaning by hand: `test(occupants, neighbour occupants)` on one cell (r, c)."""
    H, W = shape

    def occ(rc):
        r, c = rc
        if not (0 <= r < H and 0 <= c < W):
            return None  # off the grid
        return (
            sum(tuple(p) == rc for p in predators),
            sum(tuple(q) == rc for q in prey),
            int(asking is not None and tuple(asking) == rc),
        )

    nbs = [occ((cell[0] + dr, cell[1] + dc)) for dr, dc in rules.neighbour_offsets.tolist()]
    return test(occ(tuple(cell)), nbs)


@pytest.fixture(params=[True, False], ids=["jit", "numpy"])
def jit(request, monkeypatch):
    monkeypatch.setattr(core_module, "USE_JIT", request.param)
    return request.param


# ------------------------------------------------------------------------------------- a legality rule
def edit_beside_prey(world, ns):
    """BesidePreyCell ≡ GridCell ⊓ ∃hasNeighbour.PreyCell, and a rule: a move onto it is illegal."""
    beside = _cell_class(
        world, ns, "BesidePreyCell", world[ST + "GridCell"] & world[ST + "hasNeighbour"].some(world[ST + "PreyCell"])
    )
    _new_rule(world, ns, "BesidePreyBlockedOption", beside)


@pytest.fixture(scope="module")
def beside_kb(tmp_path_factory):
    return kbs.load(protege_edit(tmp_path_factory.mktemp("beside") / "o", edit_beside_prey), cache=False)


def test_a_legality_rule_over_a_neighbourhood_class(beside_kb, jit):
    """A move onto a cell next to a prey is illegal: the core, kbs.inquiry and HermiT agree, on a 5 x 7 grid."""
    rules = beside_kb.rules
    cls = rules.cell_class("BesidePreyCell")
    assert not cls.local and [d.definition for d in cls.neighbours] == ["st:PreyCell"], cls.neighbours
    assert cls.neighbours[0].table.tolist() == rules.cell_class("PreyCell").table.tolist()
    assert cls.definition == "st:GridCell and st:hasNeighbour some st:PreyCell"
    # prey at (1, 5); predator 0 at (3, 5): up leads to (2, 5), beside the prey; left to (3, 4), not
    predators, prey = [(3, 5), (0, 0), (4, 6)], [(1, 5)]
    core = _core(rules, predators, prey)
    mask = core.action_mask[0]
    assert not mask[0, UP] and mask[0, LEFT] and mask[0, RIGHT] and mask[0, DOWN]
    # the rows and columns are not mixed: (0, 0) -> right (0, 1) is legal; predator 2 (4, 6) -> up (3, 6) too
    assert mask[1, RIGHT] and mask[2, UP]
    assert np.array_equal(inquiry.legal_action_mask(rules, SHAPE, [predators], [prey]), core.action_mask)
    reasons = inquiry.illegality_reasons(rules, SHAPE, [predators], [prey])[0]
    names = [r.name for r in rules.illegality_rules]
    assert [names[i] for i in np.flatnonzero(reasons[0, UP])] == ["BesidePreyBlockedOption"]
    # the predator is carried out as a stay, and flagged
    _, _, _, _, info = core.step(np.array([UP, STAY, STAY]))
    assert info["illegal"][0].tolist() == [True, False, False] and tuple(core.predators[0, 0]) == (3, 5)
    # random states: the core and kbs.inquiry against the class's meaning, by hand
    rng = np.random.default_rng(0)
    H, W = SHAPE
    for _ in range(30):
        cells = rng.choice(H * W, size=4, replace=False)
        preds, pry = [divmod(int(c), W) for c in cells[:3]], [divmod(int(cells[3]), W)]
        got = _core(rules, preds, pry).action_mask[0]
        for i, p in enumerate(preds):
            for a, (dr, dc) in enumerate(rules.action_delta.tolist()):
                t = (p[0] + dr, p[1] + dc)
                beside = _brute(
                    rules, SHAPE, preds, pry, t, lambda me, nbs: me is not None and any(n and n[1] for n in nbs)
                )
                off = not (0 <= t[0] < H and 0 <= t[1] < W)
                conflict = t in preds and t != p
                want = not (a != STAY and (off or conflict or beside))
                assert got[i, a] == want, (preds, pry, i, a)
        assert np.array_equal(inquiry.legal_action_mask(rules, SHAPE, [preds], [pry])[0], got)
    if not jit:
        return  # HermiT once: the core's paths agree above
    states = [
        State(SHAPE, predators, prey),
        State(SHAPE, [(1, 1), (0, 3)], [(0, 1)]),  # the prey in the top row: off-grid neighbours
        State((3, 4), [(2, 0), (1, 2)], [(0, 2)], actions=[UP, UP]),
    ]
    report = beside_kb.verify(states, engines={"the game core": VERIFY})
    assert report.ok, report.disagreements[:5]
    assert report.verdicts[0].rule_hits[0, UP].any() and not report.verdicts[0].illegal[0, LEFT]


# ------------------------------------------------------------------------------------- the asking predator
def edit_other_predator(world, ns):
    """OtherPredatorCell ≡ GridCell ⊓ ∃occupiedBy.(Predator ⊓ ¬AskingPredator) replaces ConflictCell in the
    conflict rule, and a rule over MyNeighbourhoodCell ≡ GridCell ⊓ ∃hasNeighbour.(∃occupiedBy.AskingPredator)
    ⊓ ≥2 hasNeighbour.(∃occupiedBy.Predator): a move onto a cell where I would be next to another predator."""
    from kbs.ontology import ACT

    occ, pred, me = world[ST + "occupiedBy"], world[ST + "Predator"], world[ST + "AskingPredator"]
    other = _cell_class(world, ns, "OtherPredatorCell", world[ST + "GridCell"] & occ.some(pred & owlready2.Not(me)))
    rule = world[PU + "ConflictBlockedOption"]
    rule.equivalent_to[0] = (
        world[PU + "Option"] & world[PU + "ofAction"].some(world[ACT + "Move"]) & world[PU + "targetCell"].some(other)
    )
    nb = world[ST + "hasNeighbour"]
    crowd = _cell_class(world, ns, "CrowdedCell", world[ST + "GridCell"] & nb.min(2, occ.some(pred)))
    _new_rule(world, ns, "CrowdedBlockedOption", crowd)


@pytest.fixture(scope="module")
def other_kb(tmp_path_factory):
    return kbs.load(protege_edit(tmp_path_factory.mktemp("other") / "o", edit_other_predator), cache=False)


def test_a_legality_rule_over_the_asking_predator(other_kb, jit):
    """A predator's own cell is no OtherPredatorCell for it, another's is; CrowdedCell (two predators
    around, me among them where I stand next to it) counts me: the core, kbs.inquiry and HermiT agree."""
    rules = other_kb.rules
    other = rules.cell_class("OtherPredatorCell")
    assert other.reads_self and not other.neighbours and not other.local
    assert other.definition == "st:GridCell and st:occupiedBy some (st:Predator and not st:AskingPredator)"
    tables = grid_tables(rules, *SHAPE)
    pc, qc = occupancy_counts(tables, np.array([[2 * 7 + 3]]), np.zeros((1, 0), np.int64))
    cell = np.array([[2 * 7 + 3]])
    assert not cell_class_at(other, tables, cell, pc, qc, asking=2 * 7 + 3)[0, 0]  # my own cell
    assert cell_class_at(other, tables, cell, pc, qc, asking=0)[0, 0]  # someone else's
    assert cell_class_at(other, tables, cell, pc, qc)[0, 0]  # nobody asks: every predator is another
    # predators at (2, 2) and (2, 4); (2, 3) between them has two predator neighbours: crowded for both
    # (each is one of the two); predator 2 at (0, 3): moving down to (1, 3) has one predator neighbour
    # (none is below: (2, 3) is empty), legal
    predators, prey = [(2, 2), (2, 4), (0, 3)], [(4, 6)]
    core = _core(rules, predators, prey)
    mask = core.action_mask[0]
    assert not mask[0, RIGHT] and not mask[1, LEFT] and mask[2, DOWN]
    names = [r.name for r in rules.illegality_rules]
    reasons = inquiry.illegality_reasons(rules, SHAPE, [predators], [prey])[0]
    assert [names[i] for i in np.flatnonzero(reasons[0, RIGHT])] == ["CrowdedBlockedOption"]
    assert np.array_equal(inquiry.legal_action_mask(rules, SHAPE, [predators], [prey]), core.action_mask)
    # a move onto another predator: the conflict rule over OtherPredatorCell blocks it
    predators2 = [(1, 1), (1, 2), (4, 0)]
    mask2 = _core(rules, predators2, prey).action_mask[0]
    reasons2 = inquiry.illegality_reasons(rules, SHAPE, [predators2], [prey])[0]
    assert not mask2[0, RIGHT] and names[np.flatnonzero(reasons2[0, RIGHT])[0]] == "ConflictBlockedOption"
    if not jit:
        return
    states = [
        State(SHAPE, predators, prey),
        State(SHAPE, predators2, prey),
        State((3, 3), [(0, 0), (1, 1)], [(2, 2)]),
    ]
    report = other_kb.verify(states, engines={"the game core": VERIFY})
    assert report.ok, report.disagreements[:5]
    assert report.verdicts[0].illegal[0, RIGHT] and report.verdicts[0].legal[2, DOWN]
    # the steps too: each chosen option's legality asked per predator first, then asserted in the step's ABox
    assert report.not_checked == [] and report.checked[-3].startswith("conflict outcomes")
    assert all(v.step is not None for v in report.verdicts)


# ------------------------------------------------------------------------------------- a capture condition
def edit_surrounded(world, ns, moore=False):
    """HemmedCell ≡ GridCell ⊓ ≥2 hasNeighbour.(ConflictCell ⊔ OffGridCell) joins CaptureBlockingCell:
    a neighbour of a prey blocks its escape also when two of its own neighbours are predators or the edge."""
    if moore:
        world[PU + "usesNeighbourhood"][world[PU + "paperGame"]] = [world[ST + "moore8"]]
    nb = world[ST + "hasNeighbour"]
    hemmed = _cell_class(
        world,
        ns,
        "HemmedCell",
        world[ST + "GridCell"] & nb.min(2, world[ST + "ConflictCell"] | world[ST + "OffGridCell"]),
    )
    cbc = world[PU + "CaptureBlockingCell"]
    cbc.equivalent_to[0] = owlready2.Or([*cbc.equivalent_to[0].Classes, hemmed])


def _hemmed(me, nbs):
    return me is not None and sum(n is None or n[0] > 0 for n in nbs) >= 2


@pytest.mark.parametrize("moore", [False, True], ids=["vonNeumann4", "moore8"])
def test_a_capture_condition_over_a_neighbourhood_class(tmp_path, jit, moore):
    """The capture rule over HemmedCell, on a 5 x 7 grid with the 4- and the 8-neighbourhood: the core's
    capture and its observation's blocked flags (compiled loop and numpy), kbs.inquiry and HermiT agree."""
    kb = kbs.load(protege_edit(tmp_path / "o", lambda w, ns: edit_surrounded(w, ns, moore)), cache=False)
    rules = kb.rules
    assert rules.capture_blocking[-1] == "HemmedCell" and len(rules.neighbour_offsets) == (8 if moore else 4)
    H, W = SHAPE
    rng = np.random.default_rng(1 + moore)
    n_captured = 0
    for trial in range(40):
        cells = rng.choice(H * W, size=5, replace=False)
        preds, pry = [divmod(int(c), W) for c in cells[:3]], [divmod(int(c), W) for c in cells[3:]]
        want = []
        for q in pry:
            blocks = []
            for dr, dc in rules.neighbour_offsets.tolist():
                t = (q[0] + dr, q[1] + dc)
                off = not (0 <= t[0] < H and 0 <= t[1] < W)
                blocks.append(off or t in preds or _brute(rules, SHAPE, preds, pry, t, _hemmed))
            want.append(all(blocks))
        got = inquiry.capture_mask(rules, SHAPE, [preds], [pry])[0]
        assert got.tolist() == want, (preds, pry)
        core = _core(rules, preds, pry, prey_neighbours=True)
        fields = core.observe()[0, 0, core._nb_col0 :]
        K = core.K
        for j, q in enumerate(pry):
            flags = []
            for dr, dc in rules.neighbour_offsets.tolist():
                t = (q[0] + dr, q[1] + dc)
                off = not (0 <= t[0] < H and 0 <= t[1] < W)
                flags.append(float(off or t in preds or _brute(rules, SHAPE, preds, pry, t, _hemmed)))
            assert fields[j * (K + 2) : j * (K + 2) + K].tolist() == flags, (trial, j)
        core.step(np.full(3, STAY))
        assert (~core.prey_alive[0]).tolist() == want
        n_captured += sum(want)
    # a prey in the corner (0, 0): (0, 1) is hemmed by the edge and the predator at (1, 1); (1, 0) holds one
    preds, pry = [(1, 0), (1, 1), (4, 6)], [(0, 0)]
    if moore:
        preds = [(1, 0), (0, 2), (1, 1)]  # (1, 1) holds one too, (0, 1) is hemmed by the edge and (0, 2)
    assert inquiry.capture_mask(rules, SHAPE, [preds], [pry]).tolist() == [[True]]
    assert not inquiry.capture_mask(kbs.load(cache=False).rules, SHAPE, [preds], [pry]).any() or moore
    if not jit:
        return
    states = [State(SHAPE, preds, pry), State(SHAPE, [(0, 1), (2, 2)], [(1, 1)]), State((3, 4), [(1, 0)], [(0, 0)])]
    report = kb.verify(states, engines={"the game core": VERIFY})
    assert report.ok, report.disagreements[:5]
    assert report.verdicts[0].captured.tolist() == [True]


# ------------------------------------------------------------------------------------- refused
@pytest.mark.parametrize(
    "what, expr, said",
    [
        (
            "nested",
            lambda w: w[ST + "GridCell"] & w[ST + "hasNeighbour"].some(w[ST + "hasNeighbour"].some(w[ST + "PreyCell"])),
            "hasNeighbour inside a class of a neighbour",
        ),
        ("value", lambda w: w[ST + "GridCell"] & w[ST + "hasNeighbour"].value(w[ST + "moore8"]), "hasNeighbour value"),
        (
            "other property",
            lambda w: w[ST + "GridCell"] & w[ST + "hasOffset"].some(w[ST + "NeighbourOffset"]),
            "hasOffset",
        ),
    ],
)
def test_what_cannot_be_evaluated_is_refused_naming_the_building_blocks(tmp_path, what, expr, said):
    def edit(world, ns):
        _new_rule(world, ns, "OddBlockedOption", _cell_class(world, ns, "OddCell", expr(world)))

    with pytest.raises(KbsError) as e:
        kbs.load(protege_edit(tmp_path / "o", edit), cache=False)
    msg = str(e.value)
    assert "OddCell" in msg and said in msg and "state.owl" in msg, msg
    assert "st:hasNeighbour some / min n / max n / exactly n / only" in msg and "st:AskingPredator" in msg, msg


def test_only_is_closed_like_the_game(tmp_path):
    """ExposedCell ≡ GridCell ⊓ ¬∀hasNeighbour.(GridCell ⊓ ¬∃occupiedBy.Prey): a cell at the edge (an
    off-grid neighbour is no GridCell) or beside a prey. `only` under the game's closed world, which
    kbs.verify gives HermiT too."""

    def edit(world, ns):
        safe = world[ST + "GridCell"] & owlready2.Not(world[ST + "occupiedBy"].some(world[ST + "Prey"]))
        exposed = world[ST + "GridCell"] & owlready2.Not(world[ST + "hasNeighbour"].only(safe))
        _new_rule(world, ns, "ExposedBlockedOption", _cell_class(world, ns, "ExposedCell", exposed))

    kb = kbs.load(protege_edit(tmp_path / "o", edit), cache=False)
    rules = kb.rules
    assert rules.cell_class("ExposedCell").definition.startswith("st:GridCell and not (st:hasNeighbour only ")
    predators, prey = [(2, 5), (4, 0)], [(3, 6)]
    mask = inquiry.legal_action_mask(rules, SHAPE, [predators], [prey])[0]
    assert not mask[0, DOWN] and mask[0, LEFT] and mask[0, UP]  # (3, 5) is beside the prey; (2, 4), (1, 5) not
    assert not mask[0, RIGHT]  # (2, 6): at the right edge
    assert not mask[1, UP] and not mask[1, RIGHT]  # (3, 0), (4, 1): at the edge
    report = kb.verify([State(SHAPE, predators, prey)], engines={"the game core": VERIFY})
    assert report.ok, report.disagreements[:5]
    assert report.verdicts[0].illegal[0, DOWN] and report.verdicts[0].legal[0, LEFT]


def test_an_explanation_says_who_stands_around(beside_kb):
    """kbs explain's reason for a move blocked by the rule over BesidePreyCell says what the class means and
    who stands on the target's neighbours (explain.reader._reason, as `kbs explain` phrases an option)."""
    from explain.model import StepExplanation
    from explain.ontology import OntologyView
    from explain.reader import _reason

    rules = beside_kb.rules
    rule = next(r for r in rules.illegality_rules if r.name == "BesidePreyBlockedOption")
    step = StepExplanation(t=0, predators={"predator_0": (3, 5), "predator_1": (0, 0)}, prey={"prey_0": (1, 5)})
    reason = _reason(OntologyView(rules), rule.iri, (2, 5), (-1, 0), SHAPE, step, "predator_0")
    assert reason.holds, reason
    assert "is a BesidePreyCell (st:GridCell and st:hasNeighbour some st:PreyCell)" in reason.fact, reason.fact
    assert reason.fact.endswith("because prey_0 and itself stand on its neighbours"), reason.fact
    # the prey gone elsewhere: the class does not hold, and the explanation says so
    step.prey["prey_0"] = (4, 0)
    assert not _reason(OntologyView(rules), rule.iri, (2, 5), (-1, 0), SHAPE, step, "predator_0").holds


def test_an_option_class_over_a_neighbourhood_class_is_refused(tmp_path):
    """A new reward event's option class reads only its target cell's own occupants: one over a class that
    looks at neighbours is refused, saying so (and the compiled game is not silently wrong)."""
    from tests.kbs.test_edits_events import _event, _option_class

    def edit(world, ns):
        edit_beside_prey(world, ns)
        near = world[PU + "ExecutedOption"] & world[PU + "targetCell"].some(world[ST + "BesidePreyCell"])
        _event(world, ns, "NearEvent", _option_class(world, ns, "NearOption", near), "near_bonus", 0.5)

    with pytest.raises(KbsError) as e:
        kbs.load(protege_edit(tmp_path / "o", edit), cache=False)
    msg = str(e.value)
    assert "NearOption" in msg and "looks at the cell's neighbours" in msg, msg
