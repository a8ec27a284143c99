"""Compile the reasoned ontologies into `Rules`: the tables everything per-step reads.

The compiler reads the ontologies' own structure: the action individuals and their inferred
classes, the game individual's properties, the cardinality restrictions on grid cells, and the
class definitions of the legality and capture rules (`pu:IllegalOption` is the union of the
rule classes; each rule is ``Option ⊓ [∃ofAction.C] ⊓ ∃targetCell.D``). Anything it cannot
read raises an error naming the file, the line and the term.
"""

from __future__ import annotations

import numpy as np

from .cell_expr import OPTION_BLOCKS, compile_cell_classes, compile_option_class
from .errors import MissingTermError, WrongValueError
from .ontology import ACT, INFERENCES, PU, ST, file_of, line_of
from .rules import (
    CELL_CONFLICT_FREE,
    CELL_PREDICATES,
    CONFLICT_ALL_STAY,
    CONFLICT_RANDOM_WINNER,
    REWARD_EVENTS,
    IllegalityRule,
    PreyMode,
    RewardComponent,
    Rules,
)

#: Bump when the compiled form changes, so stale caches are not reused.
#: 5: CellClass.neighbours and the asking axis (st:hasNeighbour, st:AskingPredator); Rules.conflict_favours
#: 6: a legality rule's `ofAction value a` (was read as a rule over every action: a cache of it is wrong); a
#:    duplicated modeCode, a reward component outside the game and a rule outside IllegalOption's union are refused
#:    (were cached as compiled)
COMPILER_VERSION = "6"

CONFLICT_RESOLUTIONS = {CONFLICT_ALL_STAY, CONFLICT_RANDOM_WINNER}


class _Ctx:
    def __init__(self, world):
        self.world = world

    def term(self, iri: str, what: str, where: str, hint: str | None = None):
        e = self.world[iri]
        if e is None:
            local = iri.split("#")[-1]
            raise MissingTermError(
                f"the ontologies do not define {what} <{iri}>",
                term=local,
                file=self._file_for_ns(iri),
                hint=hint or f"{where} must define {local}; restore it in Protégé",
            )
        return e

    def _file_for_ns(self, iri: str) -> str | None:
        files = getattr(self.world, "_kbs_files", {})
        for onto_iri, path in files.items():
            if iri.startswith(onto_iri + "#"):
                return str(path)
        return None

    def where(self, entity):
        path = file_of(self.world, entity)
        return (str(path) if path else None), (line_of(path, entity.iri) if path else None)

    def values(self, entity, prop_iri: str) -> list:
        prop = self.world[prop_iri]
        if prop is None:
            return []
        return list(prop[entity])

    def one(self, entity, prop_iri: str, kind: type | tuple, what: str, example: str):
        vals = self.values(entity, prop_iri)
        local = prop_iri.split("#")[-1]
        file, line = self.where(entity)
        if not vals:
            raise MissingTermError(
                f"{entity.name} has no {local} ({what})",
                file=file,
                line=line,
                term=f"{entity.name}.{local}",
                hint=f"give {entity.name} a {local} value, e.g. {example}",
            )
        if len(vals) > 1:
            raise WrongValueError(
                f"{entity.name} has {len(vals)} values of {local} ({vals}); it needs exactly one",
                file=file,
                line=line,
                term=f"{entity.name}.{local}",
            )
        v = vals[0]
        if isinstance(v, bool) and bool not in (kind if isinstance(kind, tuple) else (kind,)):
            ok = False
        else:
            ok = isinstance(v, kind)
        if not ok:
            raise WrongValueError(
                f"{entity.name}.{local} is {v!r} ({type(v).__name__}); expected {what}",
                file=file,
                line=line,
                term=f"{entity.name}.{local}",
                hint=f"set it to a typed literal, e.g. {example}",
            )
        return v


def label_of(e) -> str:
    labels = list(e.label)
    en = [str(x) for x in labels if getattr(x, "lang", None) in (None, "", "en")]
    return (en or [str(x) for x in labels] or [e.name])[0]


def comment_of(e) -> str:
    cs = list(e.comment)
    en = [str(x) for x in cs if getattr(x, "lang", None) in (None, "", "en")]
    return (en or [str(x) for x in cs] or [""])[0]


def _named_parents(cls) -> list:
    import owlready2

    return [p for p in cls.is_a if isinstance(p, owlready2.ThingClass) and p is not owlready2.Thing]


def _class_chain(cls, root) -> tuple[str, ...]:
    """cls, parent, ..., root (first named parent that leads to root at each level)."""
    chain = [cls]
    seen = {cls}
    while chain[-1] is not root:
        parents = [p for p in _named_parents(chain[-1]) if root in p.ancestors() and p not in seen]
        if not parents:
            break
        chain.append(parents[0])
        seen.add(parents[0])
    return tuple(c.name for c in chain)


def _most_specific(types, root):
    cands = [t for t in types if hasattr(t, "ancestors") and root in t.ancestors()]
    if not cands:
        return None
    # the one no other candidate is a strict subclass of
    best = [c for c in cands if not any(o is not c and c in o.ancestors() for o in cands)]
    return sorted(best, key=lambda c: c.name)[0]


def compile_world(world, *, ontology_hash: str = "", files: tuple[str, ...] = ()) -> Rules:
    """Compile a reasoned owlready2 world into `Rules`."""
    import owlready2

    ctx = _Ctx(world)
    Action = ctx.term(ACT + "Action", "the class", "action.owl")
    Stay = ctx.term(ACT + "Stay", "the class", "action.owl")
    Move = ctx.term(ACT + "Move", "the class", "action.owl")

    # ---- actions
    actions = list(Action.instances(world=world))
    if not actions:
        raise MissingTermError(
            "the action ontology defines no actions (no individual of act:Action)",
            file=ctx._file_for_ns(ACT),
            term="Action",
            hint="add individuals of act:Move / act:Stay with rowDelta, colDelta and actionIndex",
        )
    rows = []
    for a in actions:
        idx = ctx.one(a, ACT + "actionIndex", int, "an xsd:integer", '"0"^^xsd:integer')
        dr = ctx.one(a, ACT + "rowDelta", int, "an xsd:integer", '"-1"^^xsd:integer')
        dc = ctx.one(a, ACT + "colDelta", int, "an xsd:integer", '"0"^^xsd:integer')
        types = set(a.is_a) | set(getattr(a, "INDIRECT_is_a", []))
        is_stay = Stay in a.INDIRECT_is_a
        is_move = Move in a.INDIRECT_is_a
        file, line = ctx.where(a)
        if is_stay and (dr, dc) != (0, 0):
            raise WrongValueError(
                f"action {a.name} is a Stay but has displacement ({dr}, {dc})",
                file=file,
                line=line,
                term=a.name,
                hint="a Stay has rowDelta 0 and colDelta 0; make it a Move otherwise",
            )
        if is_move and (dr, dc) == (0, 0):
            raise WrongValueError(
                f"action {a.name} is a Move but has displacement (0, 0)",
                file=file,
                line=line,
                term=a.name,
                hint="give the move a non-zero rowDelta or colDelta, or make it a Stay",
            )
        if not (is_stay or is_move):
            raise WrongValueError(
                f"action {a.name} is neither a Move nor a Stay",
                file=file,
                line=line,
                term=a.name,
                hint="assert it as an individual of act:Move (or a subclass) or act:Stay",
            )
        spec = _most_specific(types, Action)
        rows.append((idx, a, dr, dc, is_stay, _class_chain(spec, Action) if spec is not None else ("Action",)))
    rows.sort(key=lambda r: r[0])
    idxs = [r[0] for r in rows]
    if len(set(idxs)) != len(idxs):
        dup = sorted({i for i in idxs if idxs.count(i) > 1})
        shared = [r[1] for r in rows if r[0] in dup]
        names = [a.name for a in shared]
        file, line = ctx.where(shared[-1])  # one of the actions that share it (was: the file only)
        raise WrongValueError(
            f"actions {names} share actionIndex {dup}; indices must be distinct",
            file=file,
            line=line,
            term=f"{names[-1]}.actionIndex",
            hint="give every action its own actionIndex 0, 1, 2, ...",
        )
    if idxs != list(range(len(idxs))):
        # the index a policy outputs: renumbering silently would give a trained policy's outputs other meanings
        missing = sorted(set(range(max(idxs[-1], len(idxs) - 1) + 1)) - set(idxs))
        after = next(r for r in rows if r[0] > missing[0]) if any(r[0] > missing[0] for r in rows) else rows[0]
        file, line = ctx.where(after[1])
        declared = ", ".join(f"{r[1].name} {r[0]}" for r in rows)
        renumber = ", ".join(f"{r[1].name} {i}" for i, r in enumerate(rows) if r[0] != i)
        raise WrongValueError(
            f"actionIndex values must run 0..{len(rows) - 1} with no gap (the index a policy outputs); "
            f"declared: {declared}; missing: {', '.join(str(m) for m in missing)}",
            file=file,
            line=line,
            term=f"{after[1].name}.actionIndex",
            hint=f"in Protégé renumber the actions ({renumber}) or restore the deleted action; "
            "a model trained before the change reads the renumbered indices as other actions",
        )
    action_names = tuple(label_of(r[1]) for r in rows)
    if len(set(action_names)) != len(action_names):
        raise WrongValueError(
            f"two actions share a label: {action_names}",
            file=ctx._file_for_ns(ACT),
            hint="labels name the actions in the action space; keep them distinct",
        )
    action_iris = tuple(r[1].iri for r in rows)
    action_delta = np.array([[r[2], r[3]] for r in rows], dtype=np.int64)
    is_stay_mask = np.array([r[4] for r in rows], dtype=bool)
    action_classes = tuple(r[5] for r in rows)
    action_individuals = [r[1] for r in rows]

    # ---- the game individual
    Game = ctx.term(PU + "Game", "the class", "pursuit.owl")
    games = list(Game.instances(world=world))
    if len(games) != 1:
        raise MissingTermError(
            f"the ontologies must hold exactly one individual of pu:Game, found {len(games)}"
            + (f" ({', '.join(g.name for g in games)})" if games else ""),
            file=ctx._file_for_ns(PU),
            term="Game",
            hint="keep one game individual (pu:paperGame) that names the rules of the game",
        )
    game = games[0]
    gfile, gline = ctx.where(game)

    # ---- neighbourhood
    nbh = ctx.values(game, PU + "usesNeighbourhood")
    if len(nbh) != 1:
        raise MissingTermError(
            f"{game.name} must name one neighbourhood (pu:usesNeighbourhood), found {len(nbh)}",
            file=gfile,
            line=gline,
            term="usesNeighbourhood",
            hint="point pu:usesNeighbourhood at st:vonNeumann4 or st:moore8",
        )
    nbh = nbh[0]
    offsets = []
    for o in ctx.values(nbh, ST + "hasOffset"):
        offsets.append(
            (
                ctx.one(o, ST + "rowOffset", int, "an xsd:integer", '"-1"^^xsd:integer'),
                ctx.one(o, ST + "colOffset", int, "an xsd:integer", '"0"^^xsd:integer'),
            )
        )
    if not offsets:
        f, l = ctx.where(nbh)
        raise MissingTermError(f"neighbourhood {nbh.name} has no offsets (st:hasOffset)", file=f, line=l, term=nbh.name)
    offsets = sorted(set(offsets))
    if (0, 0) in offsets:
        f, l = ctx.where(nbh)
        raise WrongValueError(
            f"neighbourhood {nbh.name} lists the offset (0, 0): a cell is not its own neighbour",
            file=f,
            line=l,
            term=nbh.name,
        )

    # ---- who may share a cell: max-cardinality restrictions on st:GridCell
    GridCell = ctx.term(ST + "GridCell", "the class", "state.owl")
    Predator = ctx.term(ST + "Predator", "the class", "state.owl")
    Prey = ctx.term(ST + "Prey", "the class", "state.owl")
    Agent = ctx.term(ST + "Agent", "the class", "state.owl")
    occupiedBy = ctx.term(ST + "occupiedBy", "the property", "state.owl")
    caps: dict[object, int] = {}
    for r in GridCell.is_a:
        if isinstance(r, owlready2.Restriction) and r.property is occupiedBy and r.type == owlready2.MAX:
            caps[r.value] = min(r.cardinality, caps.get(r.value, 10**9))
    if Predator not in caps:
        f, l = ctx.where(GridCell)
        raise MissingTermError(
            "st:GridCell states no maximum number of predators per cell (a superclass 'occupiedBy max 1 Predator')",
            file=f,
            line=l,
            term="GridCell",
            hint="add the superclass `occupiedBy max 1 Predator` to GridCell in Protégé",
        )
    max_pred = caps[Predator]
    max_prey = caps.get(Prey, caps.get(Agent, 10**9))
    prey_share = caps.get(Agent, 2) >= 2
    if max_pred < 1:
        raise WrongValueError("st:GridCell allows no predator at all (occupiedBy max 0 Predator)", term="GridCell")

    # ---- legality rules: IllegalOption ≡ R1 ⊔ R2 ⊔ ...
    Option = ctx.term(PU + "Option", "the class", "pursuit.owl")
    IllegalOption = ctx.term(PU + "IllegalOption", "the class", "pursuit.owl")
    ofAction = ctx.term(PU + "ofAction", "the property", "pursuit.owl")
    targetCell = ctx.term(PU + "targetCell", "the property", "pursuit.owl")
    rule_classes = []
    for eq in IllegalOption.equivalent_to:
        if isinstance(eq, owlready2.Or):
            rule_classes.extend(eq.Classes)
        elif isinstance(eq, owlready2.ThingClass):
            rule_classes.append(eq)
    if not rule_classes:
        f, l = ctx.where(IllegalOption)
        raise MissingTermError(
            "pu:IllegalOption is not defined as the union of the legality rules",
            file=f,
            line=l,
            term="IllegalOption",
            hint="make IllegalOption equivalent to BoundaryBlockedOption or ConflictBlockedOption (or your rules)",
        )
    rules = []
    cell_names: list[str] = list(CELL_PREDICATES)  # the cell classes to compile: these, and those rules name
    for rc in rule_classes:
        f, l = ctx.where(rc) if isinstance(rc, owlready2.ThingClass) else (None, None)
        if not isinstance(rc, owlready2.ThingClass):
            raise WrongValueError(
                f"the union defining IllegalOption holds an anonymous class {rc}; name each rule", term="IllegalOption"
            )
        parts: list = []
        for eq in rc.equivalent_to:
            parts.extend(eq.Classes if isinstance(eq, owlready2.And) else [eq])
        # every part is read or refused: a part passed over would silently change the rule (`ofAction value
        # up` read as no ofAction part made the rule block every action, stay included)
        applies = np.ones(len(action_individuals), dtype=bool)
        cell_cls = None
        for p in parts:
            on = p.property if isinstance(p, owlready2.Restriction) else None
            if p is Option:
                continue
            if on is ofAction and p.type == owlready2.SOME and isinstance(p.value, owlready2.ThingClass):
                applies &= [p.value in a.INDIRECT_is_a for a in action_individuals]
            elif on is ofAction and p.type == owlready2.VALUE and any(p.value is a for a in action_individuals):
                applies &= [p.value is a for a in action_individuals]
            elif on is targetCell and p.type == owlready2.SOME and cell_cls is None:
                cell_cls = p.value
            else:
                raise WrongValueError(
                    f"legality rule {rc.name} has the part {p}, which a rule cannot hold: a rule is "
                    "Option and [ofAction some <an action class> or ofAction value <an action>] and "
                    "targetCell some <one cell class>",
                    file=f,
                    line=l,
                    term=rc.name,
                    hint="rewrite the rule in that shape in Protégé; for a combination of cell classes define one "
                    "named cell class in state.owl equivalent to it, for other options make another rule",
                )
        if Option not in parts or cell_cls is None:
            raise WrongValueError(
                f"legality rule {rc.name} is not of the form Option and [ofAction some C] and targetCell some D",
                file=f,
                line=l,
                term=rc.name,
                hint="define the rule as an equivalent class of that shape in Protégé",
            )
        if not isinstance(cell_cls, owlready2.ThingClass):
            raise WrongValueError(
                f"legality rule {rc.name} blocks target cells of the anonymous class {cell_cls}; name it",
                file=f,
                line=l,
                term=rc.name,
                hint="define a cell class in state.owl (equivalent to that expression) and use its name",
            )
        cell_name = cell_cls.name
        cell_names.append(cell_name)
        rules.append(IllegalityRule(name=rc.name, iri=rc.iri, label=label_of(rc), cell=cell_name, applies_to=applies))

    _check_rules_in_union(ctx, world, IllegalOption, rule_classes, "the game would not apply it")

    # ---- conflicts
    res = ctx.values(game, PU + "resolvesConflictsBy")
    if len(res) != 1:
        raise MissingTermError(
            f"{game.name} must name one conflict resolution (pu:resolvesConflictsBy), one of "
            f"{sorted(CONFLICT_RESOLUTIONS)} or a new pu:ConflictResolution with pu:favours; "
            f"found {[r.name for r in res]}",
            file=gfile,
            line=gline,
            term="resolvesConflictsBy",
        )
    conflict = res[0].name
    favours = None if conflict in CONFLICT_RESOLUTIONS else _favoured(ctx, world, res[0], action_individuals)

    # ---- capture: CaptureBlockingCell ≡ D1 ⊔ D2 ...
    CBC = ctx.term(PU + "CaptureBlockingCell", "the class", "pursuit.owl")
    ctx.term(PU + "CapturedPrey", "the class", "pursuit.owl")
    blocking: list = []
    for eq in CBC.equivalent_to:
        blocking.extend(eq.Classes if isinstance(eq, owlready2.Or) else [eq])
    blocking_names = tuple(getattr(b, "name", str(b)) for b in blocking)
    f, l = ctx.where(CBC)
    if not blocking_names:
        raise MissingTermError(
            "pu:CaptureBlockingCell has no definition",
            file=f,
            line=l,
            term="CaptureBlockingCell",
            hint="define it as OffGridCell or ConflictCell (the paper's capture rule)",
        )
    for b, member in zip(blocking_names, blocking):
        if not isinstance(member, owlready2.ThingClass):
            raise WrongValueError(
                f"CaptureBlockingCell includes the anonymous class {b}; name it",
                file=f,
                line=l,
                term="CaptureBlockingCell",
                hint="define a cell class in state.owl (equivalent to that expression) and use its name",
            )
    _check_rules_in_union(ctx, world, CBC, blocking, "the capture rule would not read it")
    cell_names.extend(blocking_names)
    # a union is a set: the compiler's own order, not the RDF list's (the OWL API's serializer, and so
    # Protégé's File > Save, may write the members in another order; tests/kbs/test_owlapi.py)
    blocking_names = tuple(
        [c for c in CELL_PREDICATES if c in blocking_names] + sorted(set(blocking_names) - set(CELL_PREDICATES))
    )
    # what each cell class means, from its class expression (kbs.cell_expr): the one meaning the game,
    # kbs.inquiry, the policies and explanations evaluate
    cell_classes = compile_cell_classes(world, ctx.where, dict.fromkeys(cell_names + [CELL_CONFLICT_FREE]))
    _check_capacity(ctx, world, cell_classes[CELL_CONFLICT_FREE], int(max_pred), bool(prey_share))

    # ---- episode
    step_limit = ctx.one(game, PU + "stepLimit", int, "a positive xsd:integer", '"100"^^xsd:positiveInteger')
    if step_limit <= 0:
        raise WrongValueError(
            f"{game.name}.stepLimit is {step_limit}; it must be positive", file=gfile, line=gline, term="stepLimit"
        )
    modes: dict[str, PreyMode] = {}
    for m in ctx.values(game, PU + "supportsPreyMode"):
        code = ctx.one(m, PU + "modeCode", str, "an xsd:string", '"F"')
        if code in modes:  # one would silently replace the other under the letter a config names
            f, l = ctx.where(m)
            other = world[modes[code].iri].name
            raise WrongValueError(
                f"prey modes {other} and {m.name} share the modeCode {code!r}; a config's prey_mode names one mode",
                file=f,
                line=l,
                term=f"{m.name}.modeCode",
                hint=f"give {m.name} a modeCode of its own (in Protégé: its data property assertion)",
            )
        modes[code] = PreyMode(
            code=code,
            iri=m.iri,
            label=label_of(m),
            escapes=ctx.one(m, PU + "escapes", bool, "an xsd:boolean", '"true"^^xsd:boolean'),
            may_stay=ctx.one(m, PU + "mayStay", bool, "an xsd:boolean", '"true"^^xsd:boolean'),
        )
    if not modes:
        raise MissingTermError(
            f"{game.name} supports no prey mode (pu:supportsPreyMode)", file=gfile, line=gline, term="supportsPreyMode"
        )
    rewards = []
    option_events: dict = {}
    import decimal

    for rc in ctx.values(game, PU + "hasRewardComponent"):
        v = ctx.one(
            rc, PU + "rewardValue", (int, float, decimal.Decimal), "a number (xsd:decimal)", '"-1.0"^^xsd:decimal'
        )
        ev = ctx.values(rc, PU + "paidOn")
        f, l = ctx.where(rc)
        if len(ev) != 1:
            raise MissingTermError(
                f"reward component {rc.name} must be paid on one event (pu:paidOn), one of {sorted(REWARD_EVENTS)} "
                "or a new pu:RewardEvent whose pu:occursAs is an option class",
                file=f,
                line=l,
                term=rc.name,
            )
        event = REWARD_EVENTS.get(ev[0].name)
        if event is None:  # a new event: the option class it occurs as, compiled (kbs.cell_expr)
            event = ev[0].name
            option_events[event] = _option_event(ctx, world, ev[0], rc, action_individuals)
        rewards.append(RewardComponent(name=rc.name, iri=rc.iri, label=label_of(rc), value=float(v), event=event))
    rewards.sort(key=lambda r: r.name)
    paid = {r.iri for r in rewards}
    for rc in ctx.term(PU + "RewardComponent", "the class", "pursuit.owl").instances(world=world):
        if rc.iri not in paid:  # a component added in Protégé but not to the game: never paid, so refused
            f, l = ctx.where(rc)
            raise MissingTermError(
                f"reward component {rc.name} is not one of {game.name}'s (pu:hasRewardComponent): the game "
                "would never pay it",
                file=f,
                line=l,
                term=rc.name,
                hint=f"add the assertion `hasRewardComponent {rc.name}` to {game.name} (in Protégé: its object "
                f"property assertions), or delete {rc.name} to pay nothing",
            )

    # ---- vocabulary tables for explanations
    class_parents, labels, comments, iris = {}, {}, {}, {}
    ours = (ACT, ST, PU)
    for c in world.classes():
        if c.iri.startswith(ours):
            # by name: the reasoner's order of a defined class's inferred parents (ConflictCell's
            # CaptureBlockingCell and OccupiedCell) varies between runs and with the file's order
            class_parents[c.name] = tuple(sorted(p.name for p in _named_parents(c)))
            labels[c.name], comments[c.name], iris[c.name] = label_of(c), comment_of(c), c.iri
    for i in world.individuals():
        if i.iri.startswith(ours):
            spec = [t for t in i.is_a if isinstance(t, owlready2.ThingClass)]
            class_parents[i.name] = tuple(t.name for t in spec)
            labels[i.name], comments[i.name], iris[i.name] = label_of(i), comment_of(i), i.iri
    for p in world.properties():
        if p.iri.startswith(ours):
            labels[p.name], comments[p.name], iris[p.name] = label_of(p), comment_of(p), p.iri

    return Rules(
        action_names=action_names,
        action_iris=action_iris,
        action_delta=action_delta,
        action_classes=action_classes,
        is_stay=is_stay_mask,
        neighbourhood=nbh.name,
        neighbour_offsets=np.array(offsets, dtype=np.int64),
        max_predators_per_cell=int(max_pred),
        max_prey_per_cell=int(min(max_prey, 10**6)),
        prey_may_share_with_predator=bool(prey_share),
        illegality_rules=tuple(rules),
        conflict_resolution=conflict,
        conflict_favours=favours,
        capture_blocking=blocking_names,
        step_limit=int(step_limit),
        prey_modes=modes,
        rewards=tuple(rewards),
        ontology_hash=ontology_hash,
        ontology_files=files,
        class_parents=class_parents,
        labels=labels,
        comments=comments,
        iris=iris,
        cell_classes=cell_classes,
        option_events=option_events,
    )


def _check_rules_in_union(ctx, world, union, members, what: str) -> None:
    """A class written as a new member, `X SubClassOf IllegalOption` (or CaptureBlockingCell) in the files, but left
    out of the union that defines it is refused: the compiler reads the union's members only (HermiT then files X
    under one of them, and `--verify` finds a state where only X holds inconsistent). A class defined from the union
    or a member (a reward event's `IllegalOption and ...`) is not a new member; nor is one HermiT alone puts below."""
    import owlready2

    told = [o for o in world.ontologies.values() if o.base_iri != INFERENCES]
    for c in world.classes():
        if c is union or c in members:
            continue
        if not any(o._has_obj_triple_spo(c.storid, owlready2.rdfs_subclassof, union.storid) for o in told):
            continue
        parts = [p for eq in c.equivalent_to for p in (eq.Classes if isinstance(eq, owlready2.And) else [eq])]
        if any(p is union or p in members for p in parts):  # (a class HermiT found equal to a member is one)
            continue
        f, l = ctx.where(c)
        raise WrongValueError(
            f"{c.name} is a subclass of pu:{union.name} but not one of the members of its union "
            f"({', '.join(m.name for m in members)}): {what}",
            file=f,
            line=l,
            term=c.name,
            hint=f"add {c.name} to {union.name}'s definition (in Protégé: its equivalent class, "
            f"`{' or '.join(m.name for m in members)} or {c.name}`), or remove its superclass {union.name}",
        )


def _check_capacity(ctx, world, free, max_pred: int, prey_share: bool) -> None:
    """The classes that restate st:GridCell's capacity agree with it: st:ConflictFreeCell (a grid cell with
    room for one more predator) and pu:ContestedCell (more predators move into it than it holds). The game
    counts conflicts from the capacity; HermiT reads these classes: an edit of one without the others
    would make them disagree, so it is refused here, naming the class and what it should say."""
    import owlready2

    C = free.table.shape[0] - 1
    p, q = np.meshgrid(np.arange(C + 1), np.arange(C + 1), indexing="ij")
    want = (p < max_pred) & (prey_share | (q == 0))
    # the table clips counts at C: it can only say 'max_pred or more' when C >= max_pred
    if free.off_grid or C < max_pred or not np.array_equal(free.table, want):
        f, l = ctx.where(world[ST + CELL_CONFLICT_FREE])
        raise WrongValueError(
            f"st:ConflictFreeCell is defined as {free.definition!r}, which does not match st:GridCell's capacity "
            f"of {max_pred} predator(s) per cell" + ("" if prey_share else " with no prey sharing a predator's cell"),
            file=f,
            line=l,
            term=CELL_CONFLICT_FREE,
            hint=f"define it as `GridCell and (occupiedBy max {max_pred - 1} Predator)`"
            + ("" if prey_share else " and not (occupiedBy some Prey)")
            + " (the cells with room for one more predator); change it together with GridCell's capacity",
        )
    contested = world[PU + "ContestedCell"]
    if contested is None:
        return
    for eq in contested.equivalent_to:
        for part in eq.Classes if isinstance(eq, owlready2.And) else [eq]:
            if (
                isinstance(part, owlready2.Restriction)
                and part.type == owlready2.MIN
                and part.cardinality != max_pred + 1
            ):
                f, l = ctx.where(contested)
                raise WrongValueError(
                    f"pu:ContestedCell counts {part.cardinality} chosen moves into a cell as a conflict, but "
                    f"st:GridCell holds {max_pred} predator(s): a conflict starts at {max_pred + 1}",
                    file=f,
                    line=l,
                    term="ContestedCell",
                    hint=f"change its `targetOf min {part.cardinality}` to `min {max_pred + 1}`, together with "
                    "GridCell's capacity",
                )


def _named_classes(world, prop_iri: str, individual) -> list:
    """The named classes `individual` names by the annotation property `prop_iri` (pu:occursAs, pu:favours)."""
    import owlready2

    prop = world[prop_iri]
    return [c for c in (prop[individual] if prop is not None else []) if isinstance(c, owlready2.ThingClass)]


def _favoured(ctx, world, resolution, actions):
    """The compiled option class a new conflict resolution favours (its one pu:favours): the contenders it lets
    move, at random when more of them choose one cell than it holds; the other contenders stay."""

    from .rules import OUTCOMES

    classes, (f, l) = _named_classes(world, PU + "favours", resolution), ctx.where(resolution)
    if len(classes) != 1:
        raise MissingTermError(
            f"the game resolves conflicts by {resolution.name}, which is neither of the built-in resolutions "
            f"({', '.join(sorted(CONFLICT_RESOLUTIONS))}) and names {len(classes)} option classes by pu:favours; "
            "a new resolution needs exactly one: the contenders it lets move (at random when more of them choose "
            "one cell than it holds); the others stay",
            file=f,
            line=l,
            term=resolution.name,
            hint="give the resolution one pu:favours: an option class built from " + OPTION_BLOCKS,
        )
    favoured = compile_option_class(world, ctx.where, classes[0], actions)
    cancelled, executed = OUTCOMES.index("cancelled_contender"), OUTCOMES.index("executed_contender")
    if not np.array_equal(favoured.table[cancelled], favoured.table[executed]):
        f, l = ctx.where(classes[0])
        raise WrongValueError(
            f"{resolution.name} favours {classes[0].name} ({favoured.definition}), which depends on whether the "
            "contender's move is cancelled or executed: that is what the resolution decides",
            file=f,
            line=l,
            term=classes[0].name,
            hint="build the favoured class from what is known before the resolution: pu:ContenderOption, "
            "pu:ofAction, pu:targetCell (not pu:CancelledOption or pu:ExecutedOption)",
        )
    return favoured


def _option_event(ctx, world, event, component, actions):
    """The compiled option class a new reward event occurs as (its one pu:occursAs)."""

    classes, (f, l) = _named_classes(world, PU + "occursAs", event), ctx.where(event)
    if len(classes) != 1:
        raise MissingTermError(
            f"reward component {component.name} is paid on {event.name}, which is not one of the built-in events "
            f"({', '.join(sorted(REWARD_EVENTS))}) and names {len(classes)} option classes by pu:occursAs; "
            "a new event needs exactly one",
            file=f,
            line=l,
            term=event.name,
            hint="give the event one pu:occursAs: an option class built from " + OPTION_BLOCKS,
        )
    return compile_option_class(world, ctx.where, classes[0], actions)
