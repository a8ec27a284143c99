"""Ask HermiT directly about concrete states, to check the compiled tables against the reasoner.

Each state becomes an ABox: its grid cells (st:GridCell) and the off-grid cells just outside
them (st:OffGridCell), the agents and the cells they occupy, each cell's neighbours under the
game's neighbourhood, and one pu:Option per predator and action (its target cell is where the
action's displacement leads). OWL reasons under the open world, so the ABox also states what
is *not* there (closure axioms): each grid cell is occupied by exactly the agents listed
(``max 0`` for an empty cell, ``occupiedBy only Prey`` where only prey stand), and a prey's
cell has exactly the neighbours listed (``hasNeighbour only {n1, ..., nK}`` over K distinct cells).
Then HermiT classifies every option (pu:LegalOption, or the rule classes of pu:IllegalOption),
every cell (st:ConflictFreeCell) and every prey (pu:CapturedPrey). Each state is asked as two
small ontologies (its moves and cells; its captures), and the ontologies of several states go to
one HermiT command line (one JVM), which reasons over each on its own (see `_verify_chunk`).
"""

from __future__ import annotations

import io
import os
import re
from dataclasses import dataclass
from typing import Any

import numpy as np

from .ontology import ACT, PU, ST, load_world


@dataclass
class State:
    """One concrete grid state: shape (H, W), predators (P, 2), prey (Q, 2), which prey are alive."""

    shape: tuple[int, int]
    predators: np.ndarray
    prey: np.ndarray
    prey_alive: np.ndarray | None = None

    def __post_init__(self):
        self.shape = (int(self.shape[0]), int(self.shape[1]))
        self.predators = np.asarray(self.predators, dtype=np.int64).reshape(-1, 2)
        self.prey = np.asarray(self.prey, dtype=np.int64).reshape(-1, 2)
        if self.prey_alive is None:
            self.prey_alive = np.ones(len(self.prey), dtype=bool)
        self.prey_alive = np.asarray(self.prey_alive, dtype=bool)


@dataclass
class Verdict:
    """What HermiT concluded about one state."""

    legal: np.ndarray  #: (P, A) bool: option entailed to be a pu:LegalOption
    illegal: np.ndarray  #: (P, A) bool: option entailed to be a pu:IllegalOption
    rule_hits: np.ndarray  #: (P, A, R) bool: option entailed to be in rule class r
    conflict_free: np.ndarray  #: (H, W) bool: cell entailed to be a st:ConflictFreeCell
    conflict: np.ndarray  #: (H, W) bool: cell entailed to be a st:ConflictCell
    captured: np.ndarray  #: (Q,) bool: live prey entailed to be a pu:CapturedPrey
    rule_iris: tuple[str, ...] = ()  #: the rule classes of `rule_hits`' last axis, by IRI


def _cell_name(k: int, r: int, c: int) -> str:
    return f"s{k}_r{r}_c{c}".replace("-", "m")


def verify_states(kb, states: list[State], *, per_call: int = 8) -> list[Verdict]:
    """A Verdict per state; `per_call` states share one HermiT run (one JVM start).

    Each state's ABoxes are separate ontologies within the run (HermiT's realization grows
    faster than linearly with the ABox); `per_call` only bounds the temporary files and memory.
    """
    out: list[Verdict] = []
    for i in range(0, len(states), max(1, per_call)):
        out.extend(_verify_chunk(kb, states[i : i + per_call]))
    return out


def _verify_chunk(kb, states: list[State]) -> list[Verdict]:
    """One HermiT run (one JVM) for the chunk, over two small ontologies per state.

    Each state's questions go to HermiT as their own ontologies (the game's TBox plus one
    state's ABox), all given to one HermiT command line, which reasons over each separately:
    realization costs grow faster than linearly with the ABox, so 2 x 8 small ABoxes are far
    cheaper than one large one, and one JVM start serves them all.

    - the moves ABox: every grid cell, the agents, one pu:Option per predator and action
      (legal/illegal options, the rule classes, conflict-free cells);
    - the capture ABox: each live prey, its cell, that cell's neighbours (closed by
      ``hasNeighbour only {n1, ..., nK}`` over K distinct cells) and the agents on them. The closure made
      every realization test of every other individual pay for it: with moore8 (K = 8) in the
      same ABox as the options, one state took 28 s instead of 4 s. Its axioms are a subset of
      the full state's ABox (OWL is monotonic) and the closure axioms make the answer the one
      the full ABox gives.
    """
    world = load_world(kb.files)
    tbox = list(world.ontologies.values())
    moves = [_MovesAbox(kb, world, k, s) for k, s in enumerate(states)]
    caps = [_CaptureAbox(kb, world, k, s) for k, s in enumerate(states)]
    caps_asked = [c for c in caps if c.prey]
    types = hermit_types(world, tbox, [m.onto for m in moves] + [c.onto for c in caps_asked])
    out = []
    for m, c in zip(moves, caps):
        legal, illegal, hits, cfc, cc = m.read(types)
        out.append(
            Verdict(
                legal=legal, illegal=illegal, rule_hits=hits, conflict_free=cfc, conflict=cc, captured=c.read(types)
            )
        )
    return out


_TYPE_LINE = re.compile(r"^(Type|SubClassOf|EquivalentClasses)\( ((?:<[^>]+>\s*)+)\)$", re.MULTILINE)


def hermit_types(world, tbox: list, aboxes: list) -> dict[str, set[str]]:
    """Run HermiT once over several ontologies, each the TBox `tbox` plus one of `aboxes`.

    Returns {individual IRI: the IRIs of all its entailed named classes} for the individuals
    of the ABoxes (their IRIs must differ between ABoxes). Raises InconsistentOntologyError when
    an ABox contradicts the ontologies and ReasonerUnavailableError when Java or HermiT fails.
    """
    import subprocess
    import tempfile

    import owlready2
    from owlready2 import owl_imports

    from .errors import InconsistentOntologyError, ReasonerUnavailableError
    from .ontology import java_executable

    java = java_executable()
    keep = lambda graph, s, p, o, d=None, *rest: p != owl_imports  # noqa: E731
    with tempfile.TemporaryDirectory(prefix="kbs-verify-") as tmp:
        buf = io.BytesIO()
        for o in tbox:
            o.save(buf, format="ntriples", filter=keep, commit=False)
        tbox_nt = buf.getvalue()
        paths = []
        for i, abox in enumerate(aboxes):
            path = os.path.join(tmp, f"state-{i}.nt")
            with open(path, "wb") as f:
                f.write(tbox_nt)
                abox.save(f, format="ntriples", filter=keep, commit=False)
            paths.append(path)
        here = os.path.dirname(owlready2.__file__)
        cp = os.pathsep.join([os.path.join(here, "hermit"), os.path.join(here, "hermit", "HermiT.jar")])
        cmd = [java, f"-Xmx{owlready2.reasoning.JAVA_MEMORY}M", "-cp", cp, "org.semanticweb.HermiT.cli.CommandLine"]
        cmd += ["-c", "-I"] + ["file://" + p for p in paths]
        try:
            run = subprocess.run(cmd, capture_output=True, check=False)
        except OSError as e:
            raise ReasonerUnavailableError(f"HermiT could not be started: {e}") from None
    output = run.stdout.decode("utf-8", "replace").replace("\r", "")
    if run.returncode != 0:
        err = (run.stderr or run.stdout).decode("utf-8", "replace")
        if "Inconsistent ontology" in err or "InconsistentOntology" in err:
            raise InconsistentOntologyError(
                "HermiT found a verification state inconsistent with the ontologies: no interpretation "
                "satisfies the ontologies together with the state's grid, agents and closure axioms",
                hint="the ontologies constrain cells, agents or options in a way the state breaks "
                "(e.g. a cell capacity below the state's occupants); check the last edit in Protégé",
            )
        raise ReasonerUnavailableError(f"HermiT failed to run under Java: {err.strip()[:2000]}")
    parents: dict[str, set[str]] = {}
    direct: dict[str, set[str]] = {}
    for rel, iris in _TYPE_LINE.findall(output):
        names = iris.strip()[1:-1].split("> <")
        if rel == "Type":
            direct.setdefault(names[0], set()).add(names[1])
        elif rel == "SubClassOf":
            parents.setdefault(names[0], set()).add(names[1])
        else:  # equivalent classes: each is a parent of the others
            for n in names:
                parents.setdefault(n, set()).update(x for x in names if x != n)
    closure: dict[str, set[str]] = {}

    def ancestors(c: str) -> set[str]:
        if c not in closure:
            closure[c] = {c}
            todo = [c]
            while todo:
                for q in parents.get(todo.pop(), ()):
                    if q not in closure[c]:
                        closure[c].add(q)
                        todo.append(q)
        return closure[c]

    return {ind: set().union(*(ancestors(c) for c in cs)) for ind, cs in direct.items()}


class _Abox:
    """One state's ABox, its own ontology in the shared world (individual IRIs differ per ABox)."""

    def __init__(self, kb, world, name: str):
        self.rules = kb.rules
        self.world = W_ = world
        self.c_GridCell, self.c_OffGrid = W_[ST + "GridCell"], W_[ST + "OffGridCell"]
        self.c_Pred, self.c_Prey = W_[ST + "Predator"], W_[ST + "Prey"]
        self.p_occupies, self.p_occupiedBy = W_[ST + "occupies"], W_[ST + "occupiedBy"]
        self.p_nb = W_[ST + "hasNeighbour"]
        self.onto = W_.get_ontology(f"http://kbs.invalid/verify-{name}#")

    def grid(self, k: int, s: State):
        """cell(r, c) -> the individual of state k's cell (grid or off-grid), created on first use."""
        H, Wd = s.shape
        cells: dict[tuple[int, int], Any] = {}

        def cell(r, c):
            key = (r, c)
            if key not in cells:
                inside = 0 <= r < H and 0 <= c < Wd
                cells[key] = (self.c_GridCell if inside else self.c_OffGrid)(_cell_name(k, r, c))
            return cells[key]

        return cells, cell

    def place(self, k: int, s: State, cell, keep=lambda rc: True):
        """The agents on cells `keep` accepts: (predator individuals by index, prey by index, occupants by cell)."""
        occupants: dict[tuple[int, int], list] = {}
        preds: dict[int, Any] = {}
        for i, (r, c) in enumerate(s.predators):
            rc = (int(r), int(c))
            if keep(rc):
                a = self.c_Pred(f"s{k}_predator_{i}")
                self.p_occupies[a] = [cell(*rc)]
                occupants.setdefault(rc, []).append(a)
                preds[i] = a
        prey: dict[int, Any] = {}
        for j, (r, c) in enumerate(s.prey):
            rc = (int(r), int(c))
            if (s.prey_alive is None or s.prey_alive[j]) and keep(rc):
                a = self.c_Prey(f"s{k}_prey_{j}")
                self.p_occupies[a] = [cell(*rc)]
                occupants.setdefault(rc, []).append(a)
                prey[j] = a
        return preds, prey, occupants

    def close(self, s: State, cells, occupants, predators) -> None:
        """Closure: every grid cell listed is occupied by exactly the agents listed."""
        H, Wd = s.shape
        pred_set = set(predators)
        for (r, c), ind in cells.items():
            if not (0 <= r < H and 0 <= c < Wd):
                continue
            occ = occupants.get((r, c), [])
            if not occ:
                ind.is_a.append(self.p_occupiedBy.max(0))
            elif not any(o in pred_set for o in occ):
                # only prey here: no predator can be (nominals would say more, at a high price)
                ind.is_a.append(self.p_occupiedBy.only(self.c_Prey))


class _MovesAbox(_Abox):
    """Every grid cell of state k, the agents, one pu:Option per predator and action; no neighbour relation."""

    def __init__(self, kb, world, k: int, s: State):
        super().__init__(kb, world, f"moves-{k}")
        W_, rules = self.world, self.rules
        c_Option = W_[PU + "Option"]
        p_ofAgent, p_ofAction = W_[PU + "ofAgent"], W_[PU + "ofAction"]
        p_from, p_target = W_[PU + "fromCell"], W_[PU + "targetCell"]
        self.actions = actions = [W_[iri] for iri in rules.action_iris]
        # displacements as the ontology states them (not the compiled table, which may be stale)
        self.deltas = {}
        for a_idx, act in enumerate(actions):
            if act is not None:
                dr, dc = W_[ACT + "rowDelta"][act], W_[ACT + "colDelta"][act]
                if len(dr) == 1 and len(dc) == 1:
                    self.deltas[a_idx] = (int(dr[0]), int(dc[0]))
        self.state = s
        with self.onto:
            H, Wd = s.shape
            self.cells, cell = self.grid(k, s)
            preds, _prey, occupants = self.place(k, s, cell)
            for r in range(H):
                for c in range(Wd):
                    cell(r, c)
            self.options = {}
            for i, (r, c) in enumerate(s.predators):
                for a_idx, act in enumerate(actions):
                    if act is None or a_idx not in self.deltas:
                        continue  # not an action of these ontologies: HermiT leaves it undecided
                    dr, dc = self.deltas[a_idx]
                    o = c_Option(f"s{k}_option_{i}_{a_idx}")
                    p_ofAgent[o] = [preds[i]]
                    p_ofAction[o] = [act]
                    p_from[o] = [cell(int(r), int(c))]
                    p_target[o] = [cell(int(r) + dr, int(c) + dc)]
                    self.options[(i, a_idx)] = o
            self.close(s, self.cells, occupants, preds.values())

    def read(self, types: dict[str, set[str]]):
        s = self.state
        rule_iris = [r.iri for r in self.rules.illegality_rules]
        H, Wd = s.shape
        P, A, R = len(s.predators), len(self.actions), len(rule_iris)
        legal = np.zeros((P, A), bool)
        illegal = np.zeros((P, A), bool)
        hits = np.zeros((P, A, R), bool)
        for (i, a), o in self.options.items():
            t = types.get(o.iri, set())
            legal[i, a] = PU + "LegalOption" in t
            illegal[i, a] = PU + "IllegalOption" in t
            for ri, iri in enumerate(rule_iris):
                hits[i, a, ri] = iri in t
        cfc = np.zeros((H, Wd), bool)
        cc = np.zeros((H, Wd), bool)
        for (r, c), ind in self.cells.items():
            if 0 <= r < H and 0 <= c < Wd:
                t = types.get(ind.iri, set())
                cfc[r, c] = ST + "ConflictFreeCell" in t
                cc[r, c] = ST + "ConflictCell" in t
        return legal, illegal, hits, cfc, cc


def _ontology_offsets(world, rules) -> list[tuple[int, int]]:
    """The game's neighbourhood offsets as the ontology asserts them (pu:usesNeighbourhood, st:hasOffset).

    Read from the files HermiT reasons over, not from the compiled tables (which may be stale);
    the compiled ones only when the ontology names no single neighbourhood (the compiler refuses that).
    """
    uses = list(world[PU + "usesNeighbourhood"].get_relations())
    hoods = {o for _s, o in uses}
    if len(hoods) != 1:
        return [(int(o[0]), int(o[1])) for o in rules.neighbour_offsets]
    out = []
    for off in world[ST + "hasOffset"][hoods.pop()]:
        r, c = world[ST + "rowOffset"][off], world[ST + "colOffset"][off]
        if len(r) == 1 and len(c) == 1:
            out.append((int(r[0]), int(c[0])))
    return out


class _CaptureAbox(_Abox):
    """State k's live prey, their cells and those cells' neighbours (closed), with the agents on them."""

    def __init__(self, kb, world, k: int, s: State):
        import owlready2

        super().__init__(kb, world, f"capture-{k}")
        offsets = _ontology_offsets(world, self.rules)
        self.state = s
        alive = s.prey_alive if s.prey_alive is not None else np.ones(len(s.prey), bool)
        homes = {(int(r), int(c)) for (r, c), a in zip(s.prey, alive) if a}
        near = set(homes) | {(r + dr, c + dc) for r, c in homes for dr, dc in offsets}
        with self.onto:
            cells, cell = self.grid(k, s)
            preds, self.prey, occupants = self.place(k, s, cell, keep=lambda rc: rc in near)
            for rc in sorted(near):
                cell(*rc)
            for j in self.prey:
                r, c = (int(x) for x in s.prey[j])
                home = cell(r, c)
                nbs = [cell(r + dr, c + dc) for dr, dc in offsets]
                self.p_nb[home] = nbs
                # closed: these K distinct cells and no others. In this small ABox a nominal is the
                # cheaper closure for HermiT (moore8, 8 states: 7 s against 36 s for `max K`)
                home.is_a.append(self.p_nb.only(owlready2.OneOf(nbs)))
                owlready2.AllDifferent(nbs)
            self.close(s, cells, occupants, preds.values())

    def read(self, types: dict[str, set[str]]):
        n = len(self.state.prey)
        return np.array(
            [j in self.prey and PU + "CapturedPrey" in types.get(self.prey[j].iri, set()) for j in range(n)]
        )


# ---------------------------------------------------------------------------- HermiT vs the compiled game
#: What `compare` checks, in the order it reports them.
ASPECTS = (
    ("legal actions", "each predator's legal actions: kbs.inquiry.legal_action_mask"),
    ("blocking rules", "the legality rule(s) that block each illegal action: kbs.inquiry.illegality_reasons"),
    ("conflict-free cells", "the cells each predator may stand on: kbs.inquiry.conflict_free_cells"),
    ("captures", "which live prey are captured: kbs.inquiry.capture_mask"),
)


@dataclass
class Report:
    """HermiT's verdicts on some states, compared with what the compiled game computes."""

    states: list[State]
    verdicts: list[Verdict]
    checked: list[str]  #: one line per aspect compared
    not_checked: list[str]  #: one line per aspect not compared, with the reason
    disagreements: list[str]  #: one line per disagreement: state, predator, action or cell, both answers
    disagreeing_states: set[int]  #: indices of the states with a disagreement

    @property
    def ok(self) -> bool:
        return not self.disagreements

    @property
    def n_agree(self) -> int:
        return len(self.states) - len(self.disagreeing_states)


def _describe(k: int, s: State) -> str:
    pred = [tuple(int(x) for x in p) for p in s.predators]
    alive = s.prey_alive if s.prey_alive is not None else np.ones(len(s.prey), bool)
    prey = [tuple(int(x) for x in q) + (() if a else ("captured",)) for q, a in zip(s.prey, alive)]
    return f"state {k} ({s.shape[0]}x{s.shape[1]} grid, predators {pred}, prey {prey})"


def compare(
    kb, states: list[State], verdicts: list[Verdict] | None = None, *, rules=None, engines: dict | None = None
) -> Report:
    """Ask HermiT about `states` (unless `verdicts` are given) and compare with the compiled game.

    `rules` (default ``kb.rules``) are the compiled tables compared against; HermiT always reasons
    over ``kb.files``. Besides kbs.inquiry, `engines` may name other implementations of the
    compiled game to hold against HermiT's answers (a higher layer's, which this module cannot
    import: ``{"the game core": rl.core.verify_answers}``): each maps ``(rules, state)`` to
    ``((action mask (P, A), captured (Q,)), None)`` or ``(None, why it cannot answer)``. A
    disagreement names the state, the predator and action (or cell, or prey) and both answers.
    """
    from . import inquiry

    rules = kb.rules if rules is None else rules
    if verdicts is None:
        verdicts = verify_states(kb, states)
    names = list(rules.action_names)
    rule_names = [r.name for r in rules.illegality_rules]
    bad: list[str] = []
    bad_states: set[int] = set()
    whys: set[str] = set()

    def rules_of(hits, iris=None) -> str:
        """The names of the rules `hits` marks (HermiT's: by the IRIs it was asked about)."""
        names_ = [i.rsplit("#", 1)[-1] for i in iris] if iris is not None else rule_names
        return ", ".join(sorted(n for n, h in zip(names_, hits) if h)) or "none"

    for k, (s, v) in enumerate(zip(states, verdicts)):
        where = _describe(k, s)
        P = len(s.predators)
        inq = inquiry.legal_action_mask(rules, s.shape, s.predators, s.prey, s.prey_alive)[0]
        reasons = inquiry.illegality_reasons(rules, s.shape, s.predators, s.prey, s.prey_alive)[0]
        others = []  # (name, (mask, captured)) of each engine that answered
        for name, engine in (engines or {}).items():
            answer, why = engine(rules, s)
            if why:
                whys.add(f"{name}: {why}")
            else:
                others.append((name, answer))
        n_before = len(bad)
        iris = v.rule_iris or tuple(r.iri for r in kb.rules.illegality_rules)
        # legal actions
        if v.legal.shape != inq.shape:
            bad.append(
                f"{where}: HermiT was asked about {v.legal.shape[1]} actions, the compiled tables have {len(names)}"
            )
            bad_states.add(k)
            continue
        for i in range(P):
            for a in range(len(names)):
                hermit = "legal" if v.legal[i, a] else "illegal" if v.illegal[i, a] else "undecided"
                hermit_full = hermit + (f" ({rules_of(v.rule_hits[i, a], iris)})" if hermit == "illegal" else "")
                for who, mask in [("kbs.inquiry", inq)] + [(n, ans[0]) for n, ans in others]:
                    compiled = "legal" if mask[i, a] else "illegal"
                    if compiled != hermit:
                        comp_full = compiled + (f" ({rules_of(reasons[i, a])})" if compiled == "illegal" else "")
                        bad.append(
                            f"{where}: predator {i}, action {names[a]!r} ({a}): "
                            f"HermiT: {hermit_full}; {who}: {comp_full}"
                        )
                # blocking rules (only where both call the action illegal: else the line above says it)
                if v.illegal[i, a] and not inq[i, a]:
                    said, ours = rules_of(v.rule_hits[i, a], iris), rules_of(reasons[i, a])
                    if said != ours:
                        bad.append(
                            f"{where}: predator {i}, action {names[a]!r} ({a}) is illegal by "
                            f"HermiT: {said}; kbs.inquiry: {ours}"
                        )
        # conflict-free cells (a predator's own cell is conflict-free for it)
        cfc = inquiry.conflict_free_cells(rules, s.shape, s.predators, s.prey, s.prey_alive)[0]
        H, W = s.shape
        for r in range(H):
            for c in range(W):
                if v.conflict_free[r, c] == v.conflict[r, c]:
                    bad.append(
                        f"{where}: cell ({r}, {c}): HermiT: "
                        + ("both st:ConflictFreeCell and st:ConflictCell" if v.conflict[r, c] else "undecided")
                    )
                    continue
                for i in range(P):
                    own = (r, c) == (int(s.predators[i][0]), int(s.predators[i][1]))
                    hermit_free = bool(v.conflict_free[r, c] or own)
                    if hermit_free != bool(cfc[i, r, c]):
                        yes = lambda x: "conflict-free" if x else "not conflict-free"  # noqa: E731
                        bad.append(
                            f"{where}: cell ({r}, {c}) for predator {i}: HermiT: {yes(hermit_free)}; "
                            f"kbs.inquiry: {yes(cfc[i, r, c])}"
                        )
        # captures
        cap = inquiry.capture_mask(rules, s.shape, s.predators, s.prey, s.prey_alive)[0]
        for j in range(len(s.prey)):
            at = tuple(int(x) for x in s.prey[j])
            for who, got in [("kbs.inquiry", cap)] + [(n, ans[1]) for n, ans in others]:
                if bool(got[j]) != bool(v.captured[j]):
                    cap_word = lambda x: "captured" if x else "not captured"  # noqa: E731
                    bad.append(
                        f"{where}: prey {j} at {at}: HermiT: {cap_word(v.captured[j])}; {who}: {cap_word(got[j])}"
                    )
        if len(bad) > n_before:
            bad_states.add(k)
    checked = [f"{name}: {what}" for name, what in ASPECTS]
    if engines:
        checked.append(f"legal actions and captures also as {', '.join(engines)} computes them")
    not_checked = [
        f"conflict outcomes (the ontology gives no class for it: {rules.conflict_resolution} is an individual "
        "of pu:ConflictResolution, and no class of joint moves says who moves, so HermiT has nothing to classify)",
        "reward components (the ontology gives no class for it: each pu:RewardComponent is an individual paid on "
        "an individual of pu:RewardEvent (here: "
        + ", ".join(sorted({r.event for r in rules.rewards}))
        + "), not a class of transitions HermiT could classify)",
    ]
    if whys:
        not_checked.append("other engines' masks and captures (" + "; ".join(sorted(whys)) + ")")
    return Report(
        states=list(states),
        verdicts=list(verdicts),
        checked=checked,
        not_checked=not_checked,
        disagreements=bad,
        disagreeing_states=bad_states,
    )
