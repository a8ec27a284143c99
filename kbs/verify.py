"""Ask HermiT directly about concrete states, to check the compiled tables against the reasoner.

Each state becomes an ABox: its grid cells (st:GridCell) and the off-grid cells just outside
them (st:OffGridCell), the agents and the cells they occupy, each cell's neighbours under the
game's neighbourhood, and one pu:Option per predator and action (its target cell is where the
action's displacement leads). OWL reasons under the open world, so the ABox also states what
is *not* there (closure axioms): each grid cell is occupied by exactly the agents listed
(``max 0`` for an empty cell, ``occupiedBy only Prey`` where only prey stand), and a prey's
cell has exactly the neighbours listed (``hasNeighbour only {n1, ..., nK}`` over K distinct cells).
Where a cell class counts neighbours (``st:hasNeighbour min 2 ...``) the cells it is asked of are closed
the same way (each has exactly its K distinct neighbours, an off-grid cell none, and a cell holding only
predators holds no prey), and where a legality rule reads ``st:AskingPredator`` each predator's options
are asked in an ABox of their own, that predator typed ``st:AskingPredator`` and the others not (the step's
ABox then gets each chosen option's legality from them: a first HermiT run, then the step's).
Then HermiT classifies every option (pu:LegalOption, or the rule classes of pu:IllegalOption),
every cell (st:ConflictFreeCell) and every prey (pu:CapturedPrey). Each state is asked as two
small ontologies (its moves and cells; its captures), and the ontologies of several states go to
one HermiT command line (one JVM), which reasons over each on its own (see `_verify_chunk`).

With an engine of the game's step (`Engine.transition`, e.g. rl.core's), each state's step under a
joint action is asked too, as more small ontologies: one pu:ChosenOption per predator
(`_StepAbox`: HermiT classifies each as pu:ExecutedOption, pu:CancelledOption, pu:ContenderOption or
pu:IllegalOption under the game's conflict resolution, and counts the executed options into each
cell two or more choose), and each state after the move the engine made (a capture ABox: the prey
that the move captures). `compare` holds these against the engine's step: the outcomes, and each
reward component as HermiT's occurrences of its event (pu:occursAs) times the ontology's rewardValue.
The distance events count moves, which no class classifies: per state after the move, HermiT finds the
cells next to each prey each predator could still fill (`_FreeCellsAbox`) and the fewest of the action
ontology's moves from each predator to each cell (`_DistanceAbox`: Horn chains, a breadth-first search).
"""

from __future__ import annotations

import io
import os
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .ontology import ACT, PU, ST, load_world
from .rules import REWARD_EVENTS


@dataclass
class State:
    """One concrete grid state: shape (H, W), predators (P, 2), prey (Q, 2), which prey are alive.

    `actions` (P,) is the joint action whose step (conflicts, rewards) is asked about; None: `compare`
    picks one (`joint_actions`: contending moves where two predators can reach one cell).
    """

    shape: tuple[int, int]
    predators: np.ndarray
    prey: np.ndarray
    prey_alive: np.ndarray | None = None
    actions: np.ndarray | None = None

    def __post_init__(self):
        self.shape = (int(self.shape[0]), int(self.shape[1]))
        self.predators = np.asarray(self.predators, dtype=np.int64).reshape(-1, 2)
        self.prey = np.asarray(self.prey, dtype=np.int64).reshape(-1, 2)
        if self.prey_alive is None:
            self.prey_alive = np.ones(len(self.prey), dtype=bool)
        self.prey_alive = np.asarray(self.prey_alive, dtype=bool)
        if self.actions is not None:
            self.actions = np.asarray(self.actions, dtype=np.int64).reshape(-1)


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
    step: StepVerdict | None = None  #: HermiT on the state's step under a joint action, when asked
    #: (H, W) bool: cell entailed to be outside st:ConflictFreeCell (None: read `conflict` as that, which is
    #: its complement only while a cell holds one predator)
    not_conflict_free: np.ndarray | None = None


#: prefix of a complement in `StepVerdict.option_types`: "not <IRI>" is entailed when the individual
#: is entailed to be outside the class <IRI> (the ABox defines a class equivalent to its complement)
NOT = "not "


@dataclass
class StepVerdict:
    """What HermiT concluded about one step: each predator's chosen option, and the prey after the move."""

    actions: np.ndarray  #: (P,) the joint action asked about
    targets: np.ndarray  #: (P, 2) each chosen option's target cell
    option_types: list[set[str]]  #: per predator: the chosen option's entailed classes (IRIs, complements as NOT + IRI)
    #: per state after the predators' move that was asked about (the predators' cells, as a tuple of
    #: (row, col)): per prey, the entailed classes of that prey (empty for a prey captured before)
    after: dict[tuple, list[set[str]]]
    #: per grid cell two or more chosen options move into: how many of them HermiT entails are carried
    #: out (a pu:ExecutedOption targeting it), None if no number is entailed
    winners: dict[tuple[int, int], int | None] = field(default_factory=dict)
    #: per state after the move asked about (the same keys as `after`), per predator: the fewest of the
    #: ontology's moves HermiT finds from its cell to a live prey's cell and to a free neighbour cell of
    #: a live prey (`_DistanceAbox`), None where no such cell is within reach
    distances: dict[tuple, list[tuple[int | None, int | None]]] = field(default_factory=dict)

    def outcome(self, i: int) -> str:
        """HermiT's outcome of predator i's chosen option.

        "illegal" (carried out as a stay), "cancelled" (a conflict cancelled the move: the predator
        stays), "executed" (it ends on its target), "either" (a contender no single outcome is entailed
        for: a random resolution decides), "undecided" (none of these).
        """
        t = self.option_types[i]
        if PU + "IllegalOption" in t:
            return "illegal"
        if PU + "CancelledOption" in t:
            return "cancelled"
        if PU + "ExecutedOption" in t:
            return "executed"
        if PU + "ContenderOption" in t:
            return "either"
        return "undecided"

    def count(self, i: int, cls: str) -> int | None:
        """1 if predator i's chosen option is entailed to be in class `cls`, 0 if outside it, None if neither."""
        t = self.option_types[i]
        return 1 if cls in t else 0 if NOT + cls in t else None


def _cell_name(k: int, r: int, c: int) -> str:
    return f"s{k}_r{r}_c{c}".replace("-", "m")


def verify_states(kb, states: list[State], *, per_call: int = 8, steps: list | None = None) -> list[Verdict]:
    """A Verdict per state; `per_call` states share one HermiT run (one JVM start).

    Each state's ABoxes are separate ontologies within the run (HermiT's realization grows
    faster than linearly with the ABox); `per_call` only bounds the temporary files and memory.
    `steps`, one per state (or None), asks about the state's step too: ``(actions (P,), [predator
    cells (P, 2) after the move, ...])``: each predator's chosen option (`_StepAbox`) and the live
    prey in each state after the move (a `_CaptureAbox` of it).
    """
    out: list[Verdict] = []
    n = max(1, per_call)
    for i in range(0, len(states), n):
        out.extend(_verify_chunk(kb, states[i : i + n], steps[i : i + n] if steps is not None else None))
    return out


def _verify_chunk(kb, states: list[State], steps: list | None = None) -> list[Verdict]:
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
    state_tbox = [o for o in tbox if o.base_iri == ST]
    # a legality rule over st:AskingPredator: one moves ABox per predator, the asking one typed as such
    per_predator = _legality_reads(kb.rules)[1]
    moves = [
        [_MovesAbox(kb, world, k, s, asker=i) for i in range(len(s.predators))]
        if per_predator
        else [_MovesAbox(kb, world, k, s)]
        for k, s in enumerate(states)
    ]
    caps = [_CaptureAbox(kb, world, k, s) for k, s in enumerate(states)]
    caps_asked = [c for c in caps if c.prey]
    asked = [m.onto for ms in moves for m in ms] + [c.onto for c in caps_asked]
    types: dict[str, set[str]] = {}
    legality: list = [None] * len(states)
    if per_predator and steps is not None:
        # a step's ABox holds every predator's chosen option, but st:AskingPredator has one member per ABox: the
        # legality of each chosen option is asked first (one moves ABox per predator), then asserted in the step's
        types = hermit_types(world, tbox, asked)
        asked = []
        for k, ms in enumerate(moves):
            if steps[k] is not None:
                legal_k, illegal_k = ms[0].read(types)[:2]
                for i, m in enumerate(ms[1:], 1):
                    legal_k[i], illegal_k[i] = (x[i] for x in m.read(types)[:2])
                acts = np.asarray(steps[k][0], dtype=np.int64).reshape(-1)
                legality[k] = [
                    True if legal_k[i, a] else False if illegal_k[i, a] else None for i, a in enumerate(acts)
                ]
    step_aboxes: list = []
    counts_moves = any(c.event in DISTANCE_EVENTS for c in kb.rules.rewards)
    for k, s in enumerate(states):
        st = steps[k] if steps is not None else None
        if st is None:
            step_aboxes.append(None)
            continue
        actions, afters = st
        after: dict[tuple, _CaptureAbox] = {}
        free: dict[tuple, tuple[_FreeCellsAbox, _DistanceAbox]] = {}
        for j, cells in enumerate(afters):
            key = tuple((int(r), int(c)) for r, c in np.asarray(cells).reshape(-1, 2))
            if key not in after:
                moved = State(s.shape, np.asarray(key).reshape(-1, 2), s.prey, s.prey_alive)
                after[key] = _CaptureAbox(kb, world, k, moved, tag=f"-after{j}")
                if counts_moves:
                    free[key] = (
                        _FreeCellsAbox(kb, world, k, moved, tag=f"-after{j}"),
                        _DistanceAbox(kb, world, k, moved, tag=f"-after{j}"),
                    )
        step_aboxes.append((_StepAbox(kb, world, k, s, actions, legality=legality[k]), after, free))
    for sa in step_aboxes:
        if sa is not None:
            asked.append(sa[0].onto)
            asked.extend(c.onto for c in sa[1].values() if c.prey)
            # the free cells need only the state ontology's terms: its TBox alone (1.6x faster); the moves, none
            asked.extend((fc.onto, state_tbox) for fc, _d in sa[2].values())
            asked.extend((d.onto, []) for _fc, d in sa[2].values())
    types = {**types, **hermit_types(world, tbox, asked)} if asked else types
    distances: list[dict] = [{} for _ in states]
    for k, sa in enumerate(step_aboxes):
        for key, (fc, dab) in sa[2].items() if sa is not None else []:
            moved = State(states[k].shape, np.asarray(key).reshape(-1, 2), states[k].prey, states[k].prey_alive)
            distances[k][key] = _distances(dab.read(types), fc.read(types), moved, sa[1][key].read(types))
    out = []
    for k, (ms, c, sa) in enumerate(zip(moves, caps, step_aboxes)):
        legal, illegal, hits, cfc, cc, ncfc = ms[0].read(types)
        for i, m in enumerate(ms[1:], 1):  # predator i's options from its own ABox
            legal[i], illegal[i], hits[i] = (x[i] for x in m.read(types)[:3])
        step = None
        if sa is not None:
            step_abox, after, _free = sa
            step = StepVerdict(
                actions=step_abox.actions_asked,
                targets=step_abox.targets,
                option_types=step_abox.read(types),
                winners=step_abox.read_winners(types),
                after={key: ab.read_types(types) for key, ab in after.items()},
                distances=distances[k],
            )
        out.append(
            Verdict(
                legal=legal,
                illegal=illegal,
                rule_hits=hits,
                conflict_free=cfc,
                conflict=cc,
                not_conflict_free=ncfc,
                captured=c.read(types),
                step=step,
            )
        )
    return out


_TYPE_LINE = re.compile(r"^(Type|SubClassOf|EquivalentClasses)\( ((?:<[^>]+>\s*)+)\)$", re.MULTILINE)


def hermit_types(world, tbox: list, aboxes: list) -> dict[str, set[str]]:
    """Run HermiT once over several ontologies, each the TBox `tbox` plus one of `aboxes`.

    An entry of `aboxes` may be a pair (ABox, TBox) to reason over another TBox (a part of the
    game's, where a question needs only that part: a smaller TBox is a faster realization).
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
        tbox_nt: dict[tuple, bytes] = {}
        paths = []
        for i, entry in enumerate(aboxes):
            abox, its_tbox = entry if isinstance(entry, tuple) else (entry, tbox)
            key = tuple(id(o) for o in its_tbox)
            if key not in tbox_nt:
                buf = io.BytesIO()
                for o in its_tbox:
                    o.save(buf, format="ntriples", filter=keep, commit=False)
                tbox_nt[key] = buf.getvalue()
            path = os.path.join(tmp, f"state-{i}.nt")
            with open(path, "wb") as f:
                f.write(tbox_nt[key])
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
        self.c_Asking = W_[ST + "AskingPredator"]
        self.onto = W_.get_ontology(f"http://kbs.invalid/verify-{name}#")

    def neighbours_of(self, cells) -> set[tuple[int, int]]:
        """The neighbour cells (as the ontology states the neighbourhood) of the grid cells among `cells`."""
        H, Wd = self.shape
        offsets = _ontology_offsets(self.world, self.rules)
        return {(r + dr, c + dc) for r, c in cells if 0 <= r < H and 0 <= c < Wd for dr, dc in offsets}

    def close_neighbours(self, cell, which) -> None:
        """Closure of the neighbourhood for a class that counts neighbours (st:hasNeighbour min 2 ...): each
        grid cell of `which` has exactly its K distinct neighbours (a nominal: ``hasNeighbour only {n1, ...,
        nK}``), an off-grid one none (``hasNeighbour max 0``), as the game has them."""
        import owlready2

        H, Wd = self.shape
        offsets = _ontology_offsets(self.world, self.rules)
        for r, c in sorted(which):
            home = cell(r, c)
            if not (0 <= r < H and 0 <= c < Wd):
                home.is_a.append(self.p_nb.max(0))
                continue
            nbs = [cell(r + dr, c + dc) for dr, dc in offsets]
            self.p_nb[home] = nbs
            home.is_a.append(self.p_nb.only(owlready2.OneOf(nbs)))
            if len(nbs) > 1:
                owlready2.AllDifferent(nbs)

    def type_asking(self, preds: dict, asker: int | None) -> None:
        """st:AskingPredator: predator `asker` is it, every other predator is not (None: nobody asks)."""
        import owlready2

        for i, a in preds.items():
            a.is_a.append(self.c_Asking if i == asker else owlready2.Not(self.c_Asking))

    def grid(self, k: int, s: State):
        """cell(r, c) -> the individual of state k's cell (grid or off-grid), created on first use."""
        self.shape = H, Wd = s.shape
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
        """Closure: every grid cell listed is occupied by exactly the agents listed. Where a cell class
        counts occupants (``occupiedBy min 2 Predator``) or a cell holds more than one predator, each
        cell's counts are closed too (``max n Predator``, ``max m Prey``) and the agents are pairwise
        different, so HermiT can count them."""
        import owlready2

        H, Wd = s.shape
        pred_set = set(predators)
        counts = self.rules.max_predators_per_cell > 1 or any(c.needs_counts for c in self.rules.cell_classes.values())
        complete = any(not c.local for c in self.rules.cell_classes.values())
        for (r, c), ind in cells.items():
            if not (0 <= r < H and 0 <= c < Wd):
                continue
            occ = occupants.get((r, c), [])
            if not occ:
                ind.is_a.append(self.p_occupiedBy.max(0))
            elif counts:
                n_pred = sum(o in pred_set for o in occ)
                ind.is_a.append(self.p_occupiedBy.max(n_pred, self.c_Pred))
                ind.is_a.append(self.p_occupiedBy.max(len(occ) - n_pred, self.c_Prey))
            elif not any(o in pred_set for o in occ):
                # only prey here: no predator can be (nominals would say more, at a high price)
                ind.is_a.append(self.p_occupiedBy.only(self.c_Prey))
            elif complete and all(o in pred_set for o in occ):
                # only predators here: no prey (a class of neighbours may ask any cell what it holds)
                ind.is_a.append(self.p_occupiedBy.only(self.c_Pred))
        agents = [a for occ in occupants.values() for a in occ]
        if counts and len(agents) > 1:
            owlready2.AllDifferent(agents)


def _reads(rules, names) -> tuple[bool, bool]:
    """Whether the cell classes `names` look at neighbours (st:hasNeighbour) and at the asking predator."""
    classes = [rules.cell_classes[n] for n in names if n in rules.cell_classes]
    return any(bool(c.neighbours) for c in classes), any(c.reads_self for c in classes)


def _legality_reads(rules) -> tuple[bool, bool]:
    return _reads(rules, [r.cell for r in rules.illegality_rules])


def _ontology_deltas(world, rules) -> dict[int, tuple[int, int]]:
    """Action index -> (rowDelta, colDelta) as the ontology files state them (not the compiled table, which may
    be stale), for the actions that state exactly one of each."""
    out = {}
    for a_idx, iri in enumerate(rules.action_iris):
        act = world[iri]
        if act is not None:
            dr, dc = world[ACT + "rowDelta"][act], world[ACT + "colDelta"][act]
            if len(dr) == 1 and len(dc) == 1:
                out[a_idx] = (int(dr[0]), int(dc[0]))
    return out


class _MovesAbox(_Abox):
    """Every grid cell of state k, the agents, one pu:Option per predator and action; the neighbour relation
    of the options' target cells only when a legality rule's class counts neighbours. When one reads the
    asking predator (st:AskingPredator) the ABox asks about one predator's options (`asker`): the state is
    then asked as one such ABox per predator."""

    def __init__(self, kb, world, k: int, s: State, asker: int | None = None):
        super().__init__(kb, world, f"moves-{k}" + ("" if asker is None else f"-p{asker}"))
        W_, rules = self.world, self.rules
        c_Option = W_[PU + "Option"]
        p_ofAgent, p_ofAction = W_[PU + "ofAgent"], W_[PU + "ofAction"]
        p_from, p_target = W_[PU + "fromCell"], W_[PU + "targetCell"]
        self.actions = actions = [W_[iri] for iri in rules.action_iris]
        self.deltas = _ontology_deltas(W_, rules)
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
                if asker is not None and i != asker:
                    continue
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
            nbhood, _self = _legality_reads(rules)
            if nbhood:  # the targets' neighbours (all grid cells are here already, their occupants closed)
                at = {(i, self.deltas[a]) for i, a in self.options}
                self.close_neighbours(
                    cell, {(int(s.predators[i][0]) + d[0], int(s.predators[i][1]) + d[1]) for i, d in at}
                )
            if asker is not None:
                self.type_asking(preds, asker)
            self.close(s, self.cells, occupants, preds.values())
            # a grid cell outside st:ConflictFreeCell, as HermiT says "inside" (with capacity above 1 a cell
            # can be both a ConflictCell and conflict-free: ConflictCell is no complement then)
            import types as pytypes

            import owlready2

            not_free: Any = pytypes.new_class("not_conflict_free", (owlready2.Thing,))
            self.not_free = not_free
            not_free.equivalent_to = [W_[ST + "GridCell"] & owlready2.Not(W_[ST + "ConflictFreeCell"])]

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
        ncfc = np.zeros((H, Wd), bool)
        for (r, c), ind in self.cells.items():
            if 0 <= r < H and 0 <= c < Wd:
                t = types.get(ind.iri, set())
                cfc[r, c] = ST + "ConflictFreeCell" in t
                cc[r, c] = ST + "ConflictCell" in t
                ncfc[r, c] = self.not_free.iri in t
        return legal, illegal, hits, cfc, cc, ncfc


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

    def __init__(self, kb, world, k: int, s: State, tag: str = ""):
        import owlready2

        super().__init__(kb, world, f"capture-{k}{tag}")
        offsets = _ontology_offsets(world, self.rules)
        self.state = s
        alive = s.prey_alive if s.prey_alive is not None else np.ones(len(s.prey), bool)
        homes = {(int(r), int(c)) for (r, c), a in zip(s.prey, alive) if a}
        near = set(homes) | {(r + dr, c + dc) for r, c in homes for dr, dc in offsets}
        nbhood, reads_self = _reads(self.rules, self.rules.capture_blocking)
        with self.onto:
            cells, cell = self.grid(k, s)
            # a class of the capture rule that counts neighbours: the prey's neighbours' neighbours too
            seen = near | self.neighbours_of(near - homes) if nbhood else near
            preds, self.prey, occupants = self.place(k, s, cell, keep=lambda rc: rc in seen)
            for rc in sorted(seen):
                cell(*rc)
            if reads_self:
                self.type_asking(preds, None)  # nobody asks about a capture
            if nbhood:
                self.close_neighbours(cell, near - homes)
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

    def read_types(self, types: dict[str, set[str]]) -> list[set[str]]:
        """Per prey (index order): its entailed classes; empty for a prey captured before."""
        return [
            set(types.get(self.prey[j].iri, set())) if j in self.prey else set() for j in range(len(self.state.prey))
        ]


#: the built-in reward events whose count is a number of moves (kbs.rules.REWARD_EVENTS' values)
DISTANCE_EVENTS = ("distance", "blocking_distance")


class _FreeCellsAbox(_Abox):
    """The cells next to each prey that each predator could still fill (pu:BlockingCellDistanceEvent), found by HermiT.

    Each prey alive before the step (the one member of a class ``prey_j``) on its cell, that cell's neighbours under
    the game's neighbourhood (``st:hasNeighbour``), the predators on them, each neighbour cell's occupants closed
    (``occupiedBy max n``, the agents pairwise different). Per predator i, a class ``other_i`` that every other
    predator is in and i is not (identity, no game rule: with nominals instead this ABox was 100 times slower).
    HermiT classifies each neighbour cell under ``free_i_j ≡ st:GridCell ⊓ ∃st:hasNeighbour⁻.(∃st:occupiedBy.prey_j)
    ⊓ ¬∃st:occupiedBy.(st:Predator ⊓ other_i)``: on the grid, next to prey j, held by no predator but i.
    """

    def __init__(self, kb, world, k: int, s: State, tag: str = ""):
        import types as pytypes

        import owlready2

        super().__init__(kb, world, f"free-{k}{tag}")
        self.state = s
        H, Wd = s.shape
        offsets = _ontology_offsets(world, self.rules)
        alive = s.prey_alive if s.prey_alive is not None else np.ones(len(s.prey), bool)
        homes = {(int(r), int(c)) for (r, c), a in zip(s.prey, alive) if a}
        near = homes | {(r + dr, c + dc) for r, c in homes for dr, dc in offsets}
        Thing, Not, Inverse = owlready2.Thing, owlready2.Not, owlready2.Inverse
        with self.onto:
            cells, cell = self.grid(k, s)
            preds, prey, occupants = self.place(k, s, cell, keep=lambda rc: rc in near)
            # every predator, wherever it stands: `other_i` must know them all
            for i in range(len(s.predators)):
                if i not in preds:
                    preds[i] = self.c_Pred(f"s{k}_predator_{i}")
            self.nbs: dict[int, list[tuple[int, int]]] = {}
            for j in prey:
                r, c = (int(x) for x in s.prey[j])
                self.nbs[j] = [(r + dr, c + dc) for dr, dc in offsets]
                self.p_nb[cell(r, c)] = [cell(*rc) for rc in self.nbs[j]]
            for rc in sorted(near):
                if 0 <= rc[0] < H and 0 <= rc[1] < Wd:
                    cell(*rc).is_a.append(self.p_occupiedBy.max(len(occupants.get(rc, []))))
            agents = list(preds.values()) + list(prey.values())
            if len(agents) > 1:
                owlready2.AllDifferent(agents)
            others: dict[int, Any] = {i: pytypes.new_class(f"other_{i}", (Thing,)) for i in preds}
            for i, a in preds.items():
                a.is_a.extend(o for i2, o in others.items() if i2 != i)
                a.is_a.append(Not(others[i]))
            self.free: dict[tuple[int, int], str] = {}
            for j, q in prey.items():
                mark: Any = pytypes.new_class(f"prey_{j}", (Thing,))
                q.is_a.append(mark)
                for i in preds:
                    f: Any = pytypes.new_class(f"free_{i}_{j}", (Thing,))
                    # fresh constructs for each use: owlready2 copies a construct already used elsewhere
                    f.equivalent_to = [
                        self.c_GridCell
                        & Inverse(self.p_nb).some(self.p_occupiedBy.some(mark))
                        & Not(self.p_occupiedBy.some(self.c_Pred & others[i]))
                    ]
                    self.free[(i, j)] = f.iri
        self.cells = cells

    def read(self, types: dict[str, set[str]]) -> dict[tuple[int, int], list[tuple[int, int]]]:
        """(predator i, prey j) -> the cells next to prey j HermiT entails predator i could fill."""
        return {
            (i, j): [rc for rc in self.nbs[j] if iri in types.get(self.cells[rc].iri, set())]
            for (i, j), iri in self.free.items()
        }


class _DistanceAbox(_Abox):
    """The fewest moves from each predator to every grid cell, found by HermiT.

    Every grid cell of the state (after the move), with an edge ``oneMoveFrom`` (a property of this ABox)
    to each cell from the grid cells the moves of the action ontology lead from: their rowDelta and colDelta
    as the files state them, not the compiled tables; a move off the grid is no edge (a predator cannot make
    it). Other agents are no obstacle: the events count moves on an empty grid. Per predator i, its cell is
    asserted in ``from_i``, and ``from_i ⊑ reach_i_0``, ``reach_i_(n-1) ⊔ ∃oneMoveFrom.reach_i_(n-1) ⊑ reach_i_n``
    up to n = H W - 1 (every reachable cell): Horn axioms, whose least model is the breadth-first search, so
    HermiT never branches (the same chains as equivalences took 100 times longer). A cell is n moves from
    predator i where n is the least ``reach_i_n`` HermiT entails for it. No TBox of the game is needed.
    """

    def __init__(self, kb, world, k: int, s: State, tag: str = ""):
        import types as pytypes

        import owlready2

        super().__init__(kb, world, f"distance-{k}{tag}")
        W_ = self.world
        self.state = s
        H, Wd = s.shape
        moves = [d for d in _ontology_deltas(W_, self.rules).values() if d != (0, 0)]
        with self.onto:
            self.cells = cell = {(r, c): owlready2.Thing(_cell_name(k, r, c)) for r in range(H) for c in range(Wd)}
            one_move_from: Any = pytypes.new_class("oneMoveFrom", (owlready2.ObjectProperty,))
            for (r, c), ind in cell.items():
                one_move_from[ind] = [cell[t] for t in sorted({(r - dr, c - dc) for dr, dc in moves}) if t in cell]
            self.reach: dict[int, list[str]] = {}
            for i, (r, c) in enumerate(s.predators):
                start: Any = pytypes.new_class(f"from_{i}", (owlready2.Thing,))
                cell[(int(r), int(c))].is_a.append(start)
                chain, prev = [], start
                for n in range(max(1, H * Wd)):
                    c_n: Any = pytypes.new_class(f"reach_{i}_{n}", (owlready2.Thing,))
                    prev.is_a.append(c_n)
                    if n:
                        owlready2.GeneralClassAxiom(one_move_from.some(prev)).is_a.append(c_n)
                    chain.append(c_n.iri)
                    prev = c_n
                self.reach[i] = chain

    def read(self, types: dict[str, set[str]]) -> list[dict[tuple[int, int], int]]:
        """Per predator: {grid cell: the fewest moves to it} for the cells HermiT entails it reaches."""
        out = []
        for chain in self.reach.values():
            d = {}
            for rc, ind in self.cells.items():
                t = types.get(ind.iri, set())
                n = next((n for n, iri in enumerate(chain) if iri in t), None)
                if n is not None:
                    d[rc] = n
            out.append(d)
        return out


def _distances(moves: list[dict], free: dict, s: State, captured: np.ndarray) -> list[tuple[int | None, int | None]]:
    """Per predator: (moves to the nearest live prey's cell, moves to the nearest cell it could fill), None where
    no such cell is within reach; from HermiT's moves (`_DistanceAbox.read`), its free cells
    (`_FreeCellsAbox.read`) and the prey the step captured (`captured` (Q,), left out)."""
    alive = s.prey_alive if s.prey_alive is not None else np.ones(len(s.prey), bool)
    live = [j for j in range(len(s.prey)) if alive[j] and not captured[j]]

    def nearest(d: dict, cells) -> int | None:
        vals = [d[rc] for rc in cells if rc in d]
        return min(vals) if vals else None

    return [
        (
            nearest(d, [(int(s.prey[j][0]), int(s.prey[j][1])) for j in live]),
            nearest(d, [rc for j in live for rc in free.get((i, j), [])]),
        )
        for i, d in enumerate(moves)
    ]


def expected_distance_count(event: str, d: tuple[int | None, int | None], any_prey: bool) -> int | None:
    """The count of a distance event (kbs.rules.REWARD_EVENTS' "distance" or "blocking_distance") for a predator
    whose HermiT distances are ``d`` (`_DistanceAbox.read`), as pu:DistanceEvent's and pu:BlockingCellDistanceEvent's
    comments define it: the moves to the nearest live prey, at least one; the moves to the nearest cell the predator
    could still fill, else (every such cell held by others) the moves to the nearest live prey, at least one; 0 when
    no prey is left. None: HermiT gave no distance where one is needed."""
    to_prey, to_free = d
    if not any_prey:
        return 0
    if event == "blocking_distance" and to_free is not None:
        return to_free
    return None if to_prey is None else max(1, to_prey)


def _is_option_class(cls, Option) -> bool:
    """Whether the ontologies state `cls` below pu:Option (a superclass, or a conjunct of a definition)."""
    import owlready2

    todo, seen = [cls], set()
    while todo:
        c = todo.pop()
        if c is Option:
            return True
        if c in seen or not isinstance(c, owlready2.ThingClass):
            continue
        seen.add(c)
        todo.extend(p for p in c.is_a if isinstance(p, owlready2.ThingClass))
        for eq in c.equivalent_to:
            if isinstance(eq, owlready2.Or) and eq.Classes and all(_is_option_class(m, Option) for m in eq.Classes):
                return True  # a union of option classes (pu:IllegalOption, the union of the legality rules)
            todo.extend(eq.Classes if isinstance(eq, owlready2.And) else [eq])
    return False


def option_occurrence_classes(world) -> list[str]:
    """The IRIs of the classes of options some reward event occurs as (pu:occursAs), e.g. pu:ChosenOption."""
    Option = world[PU + "Option"]
    prop = world[PU + "occursAs"]
    out: list[str] = []
    if prop is None:
        return out
    for _ev, cls in prop.get_relations():
        if hasattr(cls, "iri") and _is_option_class(cls, Option) and cls.iri not in out:
            out.append(cls.iri)
    return out


class _StepAbox(_Abox):
    """State k's step under a joint action: one pu:ChosenOption per predator and the cells they concern.

    The cells are the predators' own and the options' targets, each closed as the moves ABox closes
    them (who occupies it) and also by who moves there: ``targetOf max n ChosenOption`` with the n
    chosen options targeting it (other, unchosen options may lead there too), the options pairwise
    different (so n of them count as n). Each option is in the
    game individual's game (pu:inGame), whose pu:resolvesConflictsBy decides a contested cell. For the
    classes whose complement is read (pu:ExecutedOption, pu:CancelledOption, pu:ContenderOption and the
    reward events' option classes) the ABox defines a class equivalent to "a pu:ChosenOption outside
    it", so HermiT says "outside" as it says "inside" and leaves the rest undecided.
    """

    def __init__(self, kb, world, k: int, s: State, actions, legality: list | None = None):
        import types as pytypes

        import owlready2

        super().__init__(kb, world, f"step-{k}")
        W_ = world
        rules = self.rules
        c_Chosen = W_[PU + "ChosenOption"]
        p_ofAgent, p_ofAction = W_[PU + "ofAgent"], W_[PU + "ofAction"]
        p_from, p_target = W_[PU + "fromCell"], W_[PU + "targetCell"]
        p_inGame, p_targetOf = W_[PU + "inGame"], W_[PU + "targetOf"]
        games = list(W_[PU + "Game"].instances(world=W_))
        acts = [W_[iri] for iri in rules.action_iris]
        self.state = s
        self.actions_asked = np.asarray(actions, dtype=np.int64).reshape(-1)
        P = len(s.predators)
        targets = np.zeros((P, 2), dtype=np.int64)
        deltas = _ontology_deltas(W_, rules)
        for i, a in enumerate(self.actions_asked):
            targets[i] = s.predators[i] + deltas[int(a)]
        self.targets = targets
        wanted = {(int(r), int(c)) for r, c in s.predators} | {(int(r), int(c)) for r, c in targets}
        H, Wd = s.shape
        with self.onto:
            cells, cell = self.grid(k, s)
            nbhood, _self = _legality_reads(rules)
            aims = {(int(r), int(c)) for r, c in targets}
            wanted |= self.neighbours_of(aims) if nbhood else set()  # a legality class counts neighbours
            preds, _prey, occupants = self.place(k, s, cell, keep=lambda rc: rc in wanted)
            for rc in sorted(wanted):
                cell(*rc)
            self.options = []
            into: dict[tuple[int, int], int] = {}
            for i in range(P):
                o = c_Chosen(f"s{k}_chosen_{i}")
                p_ofAgent[o] = [preds[i]]
                p_ofAction[o] = [acts[int(self.actions_asked[i])]]
                p_from[o] = [cell(int(s.predators[i][0]), int(s.predators[i][1]))]
                t = (int(targets[i][0]), int(targets[i][1]))
                p_target[o] = [cell(*t)]
                into[t] = into.get(t, 0) + 1
                if len(games) == 1:
                    p_inGame[o] = [games[0]]
                if legality is not None and legality[i] is not None:  # HermiT's own answer, asked per predator
                    o.is_a.append(W_[PU + ("LegalOption" if legality[i] else "IllegalOption")])
                self.options.append(o)
            if nbhood:
                self.close_neighbours(cell, aims)
            if len(self.options) > 1:
                owlready2.AllDifferent(self.options)
            for rc, ind in cells.items():
                if 0 <= rc[0] < H and 0 <= rc[1] < Wd:
                    ind.is_a.append(p_targetOf.max(into.get(rc, 0), c_Chosen))
            self.close(s, cells, occupants, preds.values())
            asked = [PU + "ExecutedOption", PU + "CancelledOption", PU + "ContenderOption"]
            asked += [c for c in option_occurrence_classes(W_) if c not in asked]
            self.complements = {}
            for n, iri in enumerate(asked):
                cls = W_[iri]
                if cls is None:
                    continue
                comp: Any = pytypes.new_class(f"not_{n}_{cls.name}", (owlready2.Thing,))
                # a chosen option outside the class: the conjunct keeps HermiT from testing every
                # cell and agent against a bare complement (47 s instead of 2.5 s for one state)
                comp.equivalent_to = [c_Chosen & owlready2.Not(cls)]
                self.complements[comp.iri] = iri
            if rules.conflict_favours is not None:
                self._favours_axioms(W_, games)
            # where two or more chosen options lead: how many are carried out (0 .. all of them)
            self.contested = {rc: cells[rc] for rc, n in into.items() if n > 1 and 0 <= rc[0] < H and 0 <= rc[1] < Wd}
            self.winner_classes: dict[int, str] = {}
            if self.contested:
                c_Grid, c_Exec = W_[ST + "GridCell"], W_[PU + "ExecutedOption"]
                for n in range(max(into[rc] for rc in self.contested) + 1):
                    w: Any = pytypes.new_class(f"executed_into_{n}", (owlready2.Thing,))
                    w.equivalent_to = [c_Grid & p_targetOf.exactly(n, c_Exec)]
                    self.winner_classes[n] = w.iri

    def _favours_axioms(self, W_, games) -> None:
        """A new conflict resolution R (pu:favours F) as axioms, as pu:AllStayContender and pu:RandomWinnerCell
        state the built-in ones (pursuit.owl's comment on pu:favours): with n the cell's capacity,

        - ``ContenderOption ⊓ ∃inGame.∃resolvesConflictsBy.{R} ⊓ ¬F ⊑ CancelledOption``: the unfavoured stay;
        - ``ContestedCell ⊓ ≥k targetOf.(ContenderOption ⊓ F ⊓ ∃inGame…{R}) ⊑ ≥k targetOf.ExecutedOption``,
          k = 1 .. n: as many favoured contenders move as there are, up to n;
        - ``ContestedCell ⊓ ∃targetOf.(ContenderOption ⊓ ∃inGame…{R}) ⊑ ≤n targetOf.ExecutedOption``.
        """
        import owlready2

        prop = W_[PU + "favours"]
        resolutions = {g2 for g in games for g2 in W_[PU + "resolvesConflictsBy"][g]}
        for res in resolutions:
            favoured = [c for c in (prop[res] if prop is not None else []) if isinstance(c, owlready2.ThingClass)]
            if len(favoured) != 1:
                continue  # a built-in resolution (its axioms are pursuit.owl's), or one the compiler refuses
            F = favoured[0]
            contender, cancelled = W_[PU + "ContenderOption"], W_[PU + "CancelledOption"]
            executed, contested = W_[PU + "ExecutedOption"], W_[PU + "ContestedCell"]
            in_game, resolves, target_of = W_[PU + "inGame"], W_[PU + "resolvesConflictsBy"], W_[PU + "targetOf"]

            def under():  # a fresh construct each time (owlready2 copies one already used elsewhere)
                return in_game.some(resolves.value(res))

            owlready2.GeneralClassAxiom(contender & under() & owlready2.Not(F)).is_a.append(cancelled)
            n = int(self.rules.max_predators_per_cell)
            for k in range(1, n + 1):
                owlready2.GeneralClassAxiom(contested & target_of.min(k, contender & F & under())).is_a.append(
                    target_of.min(k, executed)
                )
            owlready2.GeneralClassAxiom(contested & target_of.some(contender & under())).is_a.append(
                target_of.max(n, executed)
            )

    def read_winners(self, types: dict[str, set[str]]) -> dict[tuple[int, int], int | None]:
        out: dict[tuple[int, int], int | None] = {}
        for rc, ind in self.contested.items():
            t = types.get(ind.iri, set())
            ns = [n for n, iri in self.winner_classes.items() if iri in t]
            out[rc] = ns[0] if len(ns) == 1 else None
        return out

    def read(self, types: dict[str, set[str]]) -> list[set[str]]:
        out = []
        for o in self.options:
            t = types.get(o.iri, set())
            out.append(
                {x for x in t if x not in self.complements}
                | {NOT + self.complements[x] for x in t if x in self.complements}
            )
        return out


# ---------------------------------------------------------------------------- HermiT vs the compiled game
#: What `compare` checks, in the order it reports them (the last two need an engine of the game's step).
ASPECTS = (
    ("legal actions", "each predator's legal actions: kbs.inquiry.legal_action_mask"),
    ("blocking rules", "the legality rule(s) that block each illegal action: kbs.inquiry.illegality_reasons"),
    ("conflict-free cells", "the cells each predator may stand on: kbs.inquiry.conflict_free_cells"),
    ("captures", "which live prey are captured: kbs.inquiry.capture_mask"),
)

#: draws of an engine's random choices per step (a random conflict resolution): the outcomes seen over
#: them must be the ones HermiT leaves possible
DRAWS = 32


@dataclass
class StepAnswer:
    """What an engine of the compiled game did in one state's step, in each of D draws of its random choices."""

    cells: np.ndarray  #: (D, P, 2) the predators' cells after the move
    conflict: np.ndarray  #: (D, P) bool: a conflict cancelled the predator's move
    illegal: np.ndarray  #: (D, P) bool: the chosen action was illegal (carried out as a stay)
    captured: np.ndarray  #: (D, Q) bool: prey captured in the step
    parts: dict[str, np.ndarray] = field(default_factory=dict)  #: reward component name -> (D, P) reward


@dataclass(frozen=True)
class Engine:
    """An implementation of the compiled game that `compare` holds against HermiT (a higher layer's).

    ``answers(rules, state) -> ((action mask (P, A), captured (Q,)), None)`` or ``(None, why)``;
    ``transition(rules, state, actions (P,)) -> (StepAnswer, None)`` or ``(None, why)``.
    """

    name: str
    answers: Callable | None = None
    transition: Callable | None = None


#: the entry-point group where packages above kbs register their `Engine` (rl: the game core)
ENGINE_GROUP = "kbs.verify_engines"


def registered_engines() -> dict[str, Engine]:
    """The engines registered under the entry-point group `ENGINE_GROUP`, by name (imports their packages)."""
    from importlib.metadata import entry_points

    out: dict[str, Engine] = {}
    for ep in entry_points(group=ENGINE_GROUP):
        e = ep.load()
        if not isinstance(e, Engine):
            raise TypeError(f"entry point {ENGINE_GROUP}:{ep.name} = {ep.value} is not a kbs.verify.Engine")
        out[e.name] = e
    return out


def joint_actions(rules, s: State, seed: int = 0) -> np.ndarray:
    """A joint action (P,) for state `s`: where more predators than a cell holds have a legal move into
    one cell they all make it (a conflict), the others act at random (legal or not)."""
    from . import inquiry

    rng = np.random.default_rng(seed)
    P, A = len(s.predators), rules.n_actions
    legal = inquiry.legal_action_mask(rules, s.shape, s.predators, s.prey, s.prey_alive)[0]
    acts = rng.integers(A, size=P)
    reach: dict[tuple[int, int], dict[int, int]] = {}
    for i in range(P):
        for a in range(A):
            if legal[i, a] and not rules.is_stay[a]:
                t = (
                    int(s.predators[i][0] + rules.action_delta[a][0]),
                    int(s.predators[i][1] + rules.action_delta[a][1]),
                )
                reach.setdefault(t, {}).setdefault(i, a)
    contested = [t for t in sorted(reach) if len(reach[t]) > rules.max_predators_per_cell]
    if contested:
        for i, a in reach[contested[int(rng.integers(len(contested)))]].items():
            acts[i] = a
    return acts


def _reward_spec(world) -> list[tuple[str, float, str, str | None, bool]]:
    """The ontology's reward components: (name, rewardValue, event, the event's pu:occursAs IRI or None,
    whether that class is a class of options), as the files state them."""
    Option = world[PU + "Option"]
    occurs = world[PU + "occursAs"]
    out = []
    for game in world[PU + "Game"].instances(world=world):
        for rc in world[PU + "hasRewardComponent"][game]:
            vals, evs = world[PU + "rewardValue"][rc], world[PU + "paidOn"][rc]
            if len(vals) != 1 or len(evs) != 1:
                continue  # the compiler refuses it with file and line
            occ = [c for c in (occurs[evs[0]] if occurs is not None else []) if hasattr(c, "iri")]
            cls = occ[0] if len(occ) == 1 else None
            is_opt = cls is not None and _is_option_class(cls, Option)
            out.append((rc.name, float(vals[0]), evs[0].name, cls.iri if cls is not None else None, is_opt))
    return sorted(out)


def _local(iri: str) -> str:
    return iri.rsplit("#", 1)[-1]


_HERMIT_OUTCOME = {
    "illegal": "illegal (pu:IllegalOption: no move)",
    "cancelled": "cancelled (pu:CancelledOption: the predator stays)",
    "executed": "executed (pu:ExecutedOption: the predator ends on the target)",
    "either": "either (pu:ContenderOption, neither cancelled nor executed entailed: the resolution draws)",
    "undecided": "undecided (no outcome entailed)",
}


def _compiled_outcomes(ans: StepAnswer, s: State, targets: np.ndarray, i: int) -> list[str]:
    out = []
    own = (int(s.predators[i][0]), int(s.predators[i][1]))
    tgt = (int(targets[i][0]), int(targets[i][1]))
    for d in range(ans.cells.shape[0]):
        cell = (int(ans.cells[d, i, 0]), int(ans.cells[d, i, 1]))
        if ans.illegal[d, i]:
            out.append("illegal" if cell == own else f"illegal but ended on {cell}")
        elif ans.conflict[d, i]:
            out.append("cancelled" if cell == own else f"cancelled but ended on {cell}")
        elif cell == tgt:
            out.append("executed")
        else:
            out.append(f"ended on {cell}, not its target {tgt}")
    return out


def _compare_step(
    where: str, rules, s: State, step: StepVerdict, engine: str, ans: StepAnswer, spec, bad: list[str]
) -> None:
    """Conflict outcomes and reward components of one state's step: HermiT vs one engine's answer."""
    from collections import Counter

    names = list(rules.action_names)
    acts = [int(a) for a in step.actions]
    here = f"{where}, joint action [{', '.join(names[a] if 0 <= a < len(names) else str(a) for a in acts)}]"
    P, D = len(s.predators), ans.cells.shape[0]
    for i in range(P):
        h = step.outcome(i)
        seen = Counter(_compiled_outcomes(ans, s, step.targets, i))
        ok = set(seen) == ({"executed", "cancelled"} if h == "either" else {h})
        if not ok:
            got = ", ".join(f"{o} in {n} of {D} draws" for o, n in sorted(seen.items()))
            tgt = tuple(int(x) for x in step.targets[i])
            bad.append(
                f"{here}: predator {i}, conflict outcome of {names[acts[i]]!r} ({acts[i]}) towards {tgt}: "
                f"HermiT: {_HERMIT_OUTCOME[h]}; {engine}: {got}"
            )
    for cell, n in sorted(step.winners.items()):
        movers = [i for i in range(P) if tuple(int(x) for x in step.targets[i]) == cell]
        per_draw = Counter(
            sum((int(ans.cells[d, i, 0]), int(ans.cells[d, i, 1])) == cell for i in movers) for d in range(D)
        )
        if n is None or set(per_draw) != {n}:
            said = "undecided (no number of pu:ExecutedOption targeting it entailed)" if n is None else str(n)
            got = ", ".join(f"{m} in {c} of {D} draws" for m, c in sorted(per_draw.items()))
            bad.append(
                f"{here}: cell {cell}, predators carried into it of the {len(movers)} choosing it "
                f"(predators {movers}): HermiT: {said}; {engine}: {got}"
            )
    for cname, value, event, occ, is_opt in spec:
        if occ is None:
            if REWARD_EVENTS.get(event) in DISTANCE_EVENTS and cname in ans.parts:
                _compare_distance(here, s, step, engine, ans, cname, value, event, bad)
            continue
        c: int | None
        if cname not in ans.parts:
            bad.append(
                f"{here}: reward component {cname!r} (paid on {event}): HermiT: paid on {_local(occ)}; "
                f"{engine}: no such component"
            )
            continue
        for i in range(P):
            for d in range(D):
                value_got = float(ans.parts[cname][d, i])
                if is_opt:
                    c = step.count(i, occ)
                    expect = [0.0, value] if c is None else [c * value]
                    said = (
                        f"0 or 1 occurrence ({_local(occ)} neither entailed nor excluded) x {value:g}"
                        if c is None
                        else f"{c} occurrence ({'' if c else 'not '}{_local(occ)}) x {value:g} = {c * value + 0.0:+g}"
                    )
                else:
                    key = tuple((int(r), int(cc)) for r, cc in ans.cells[d])
                    prey_types = step.after.get(key)
                    if prey_types is None:
                        continue  # that state after the move was not asked about (verdicts given)
                    c = sum(occ in t for t in prey_types)
                    expect = [c * value]
                    said = f"{c} occurrence(s) ({_local(occ)} after the move to {list(key)}) x {value:g} = {c * value + 0.0:+g}"
                if not any(abs(value_got - e) <= 1e-5 * max(1.0, abs(e)) for e in expect):
                    bad.append(
                        f"{here}: predator {i}, reward component {cname!r} (paid on {event})"
                        + (f", draw {d} of {D}" if D > 1 else "")
                        + f": HermiT: {said}; {engine}: {value_got + 0.0:+g}"
                    )
                    break
    known = {c[0] for c in spec}
    for cname in sorted(set(ans.parts) - known):
        bad.append(f"{here}: reward component {cname!r}: HermiT: no such component in the ontologies; {engine}: paid")


def _compare_distance(here, s: State, step: StepVerdict, engine: str, ans: StepAnswer, cname, value, event, bad):
    """A distance reward component of one step: HermiT's moves (`_DistanceAbox`) x rewardValue vs the engine's."""
    kind = REWARD_EVENTS[event]
    alive = np.asarray(s.prey_alive, dtype=bool)
    for i in range(len(s.predators)):
        for d in range(ans.cells.shape[0]):
            key = tuple((int(r), int(cc)) for r, cc in ans.cells[d])
            dist = step.distances.get(key)
            if dist is None:
                continue  # that state after the move was not asked about
            prey_types = step.after.get(key, [set()] * len(alive))  # HermiT's captures in that state
            any_prey = any(a and PU + "CapturedPrey" not in t for a, t in zip(alive, prey_types))
            n = expected_distance_count(kind, dist[i], any_prey)
            got = float(ans.parts[cname][d, i])
            to_prey, to_free = dist[i]
            if not any_prey:
                how = "no live prey after the step"
            else:
                how = "no live prey within reach" if to_prey is None else f"{to_prey} moves to the nearest live prey"
                if kind == "blocking_distance":
                    how += (
                        ", no cell it could fill"
                        if to_free is None
                        else f", {to_free} to the nearest cell it could fill"
                    )
            if n is None or abs(got - n * value) > 1e-5 * max(1.0, abs(n * value)):
                said = "no count (no distance entailed)" if n is None else f"{n} x {value:g} = {n * value + 0.0:+g}"
                bad.append(
                    f"{here}: predator {i} at {key[i]} after the move, reward component {cname!r} (paid on {event})"
                    + (f", draw {d} of {ans.cells.shape[0]}" if ans.cells.shape[0] > 1 else "")
                    + f": HermiT: {how}: {said}; {engine}: {got + 0.0:+g}"
                )
                break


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
    import; `registered_engines` finds them): each an `Engine`, or a bare ``answers`` function
    (``{"the game core": rl.core.verify_answers}``) mapping ``(rules, state)`` to ``((action mask
    (P, A), captured (Q,)), None)`` or ``(None, why it cannot answer)``. An engine with a
    ``transition`` is also asked about each state's step under a joint action (``state.actions``, or
    `joint_actions`), and so is HermiT: the conflict outcome of each predator's chosen option and each
    reward component paid to it. A disagreement names the state, the predator and action (or cell,
    or prey, or reward component), the measure and both answers.
    """
    from . import inquiry

    rules = kb.rules if rules is None else rules
    engs = {n: (e if isinstance(e, Engine) else Engine(name=n, answers=e)) for n, e in (engines or {}).items()}
    answer_engines = {n: e.answers for n, e in engs.items() if e.answers is not None}
    step_engines = {n: e.transition for n, e in engs.items() if e.transition is not None}
    joint = [s.actions if s.actions is not None else joint_actions(rules, s, seed=k) for k, s in enumerate(states)]
    if verdicts is not None:  # the joint actions HermiT was asked about
        joint = [v.step.actions if v.step is not None else a for v, a in zip(verdicts, joint)]
    step_answers: dict[str, list] = {
        n: [fn(rules, s, a) for s, a in zip(states, joint)] for n, fn in step_engines.items()
    }
    if verdicts is None:
        steps = None
        if step_engines:
            steps = []
            for k in range(len(states)):
                afters = [
                    ans.cells[d]
                    for answers in step_answers.values()
                    for ans, _why in [answers[k]]
                    if ans is not None
                    for d in range(ans.cells.shape[0])
                ]
                steps.append((joint[k], afters))
        verdicts = verify_states(kb, states, steps=steps)
    spec = _reward_spec(load_world(kb.files)) if step_engines else []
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
        for name, engine in answer_engines.items():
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
                outside = v.conflict[r, c] if v.not_conflict_free is None else v.not_conflict_free[r, c]
                if v.conflict_free[r, c] == outside:
                    bad.append(
                        f"{where}: cell ({r}, {c}): HermiT: "
                        + ("both st:ConflictFreeCell and outside it" if outside else "undecided")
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
        # the step: conflict outcomes and reward components
        for name, answers in step_answers.items():
            ans, why = answers[k]
            if why:
                whys.add(f"{name}: {why}")
            elif v.step is None:
                whys.add(f"{name}: HermiT was not asked about the steps (verdicts given without them)")
            else:
                _compare_step(where, rules, s, v.step, name, ans, spec, bad)
        if len(bad) > n_before:
            bad_states.add(k)
    checked = [f"{name}: {what}" for name, what in ASPECTS]
    if answer_engines:
        checked.append(f"legal actions and captures also as {', '.join(answer_engines)} computes them")
    not_checked = []
    if step_engines:
        who = ", ".join(step_engines)
        asked_steps = [v.step for v in verdicts if v.step is not None]
        n_steps, n_contested = len(asked_steps), sum(bool(st.winners) for st in asked_steps)
        checked.append(
            "conflict outcomes: each predator's chosen option in the step under a joint action (contending "
            "moves where two predators can reach one cell): executed, cancelled or illegal, or either under a "
            f"random resolution (pu:ExecutedOption, pu:CancelledOption, pu:ContenderOption; {rules.conflict_resolution}), "
            f"and how many of those choosing one cell are carried into it, as {who} carries it out over {DRAWS} draws "
            f"({n_contested} of {n_steps} steps asked had two or more predators choosing one cell)"
        )
        paid = [f"{c[0]} ({c[2]}: {_local(c[3])})" for c in spec if c[3] is not None]
        checked.append(
            "reward components: each predator's reward per component for that step, HermiT's occurrences of "
            "the event (pu:occursAs; prey classes in the state after the move) x the ontology's rewardValue, "
            f"as {who} pays it: {', '.join(paid) or 'none'}"
        )
        moved = [f"{c[0]} ({c[2]})" for c in spec if c[3] is None and REWARD_EVENTS.get(c[2]) in DISTANCE_EVENTS]
        if moved:
            checked.append(
                f"distance rewards: {', '.join(moved)} for that step, HermiT's fewest moves (over the action "
                "ontology's rowDelta and colDelta, between grid cells) from each predator to the live prey's cells "
                "or the cells it could still fill, x the ontology's rewardValue, as " + who + " pays it"
            )
        unpaid = [f"{c[0]} ({c[2]})" for c in spec if c[3] is None and REWARD_EVENTS.get(c[2]) not in DISTANCE_EVENTS]
        if unpaid:
            not_checked.append(
                f"reward components {', '.join(unpaid)}: the event has no pu:occursAs class and is no distance event"
            )
    else:
        not_checked.append(
            "conflict outcomes and reward components: no engine of the game's step to compare HermiT with "
            f"(none registered under the entry-point group {ENGINE_GROUP}: rl registers the game core there; "
            "if it is missing, reinstall kbs: pip install -e .)"
        )
    if whys:
        not_checked.append("other engines' answers (" + "; ".join(sorted(whys)) + ")")
    return Report(
        states=list(states),
        verdicts=list(verdicts),
        checked=checked,
        not_checked=not_checked,
        disagreements=bad,
        disagreeing_states=bad_states,
    )
