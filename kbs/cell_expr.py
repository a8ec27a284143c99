"""Cell classes and option classes compiled from their OWL class expressions: what a knowledge engineer
defines in Protégé is what the game evaluates, with no code per class. (Option classes, the pu:occursAs
of a new reward event, are at the end of this module.)

A cell class of the state ontology (``st:ConflictCell ≡ st:GridCell and (st:occupiedBy some st:Predator)``)
is read from its equivalent-class expression and turned into a :class:`kbs.rules.CellClass`: a truth table
over what a cell holds and what its neighbours are. The building blocks the compiler can evaluate on a
grid state:

- the named classes ``st:Cell`` and ``owl:Thing`` (every cell), ``st:GridCell`` (the cells of the grid),
  ``st:OffGridCell`` (the cells beyond its boundary, which hold no agent), and any other named class that
  is itself defined by an equivalent class built from these blocks;
- ``st:occupiedBy some K``, ``st:occupiedBy min n K``, ``max n K``, ``exactly n K``, with ``K``
  ``st:Predator``, ``st:Prey``, ``st:Agent`` (either), ``st:AskingPredator`` (the predator whose option
  is asked about: "me") or ``and`` / ``or`` / ``not`` of these (``st:Predator and not st:AskingPredator``:
  another predator); an unqualified count counts agents;
- ``st:hasNeighbour some D``, ``min n D``, ``max n D``, ``exactly n D``, ``only D``, with ``D`` a cell
  class built from the blocks above (not itself looking at neighbours): the cell's neighbours are those of
  the game's neighbourhood (``pu:usesNeighbourhood``: ``st:vonNeumann4``, ``st:moore8``), an off-grid one
  an ``st:OffGridCell``; a cell outside the grid has no neighbours;
- ``and``, ``or`` and ``not`` of these (``not`` within the cells: ``not OffGridCell`` is the grid).

``st:AskingPredator`` (state.owl) is a subclass of ``st:Predator`` whose one member in a state is the
predator whose option a legality rule is asked about; where nobody asks (the capture rule) it has none,
so ``st:Predator and not st:AskingPredator`` is every predator there.

The game closes the world: a cell holds exactly the agents the state puts on it and has exactly the
neighbours of its neighbourhood, so ``max``, ``only`` and ``not`` mean what a reader of the state expects
(``kbs.verify`` closes the world the same way when it asks HermiT). Anything else (a property other than
``occupiedBy`` and ``hasNeighbour``, ``occupiedBy only``, ``value``, a class of agents other than those, a
neighbourhood inside a neighbourhood, a primitive class with no definition) is refused with the file, the
line and the building blocks above.
"""

from __future__ import annotations

import numpy as np

from . import vocab
from .errors import WrongValueError
from .ontology import ACT, PU, ST, file_of
from .rules import CELL_CONFLICT_FREE, CELL_PREDICATES, OUTCOMES, CellClass, OptionClass

__all__ = ["BUILDING_BLOCKS", "OPTION_BLOCKS", "compile_cell_classes", "compile_option_class"]

#: What a cell class may be built from, for error messages.
BUILDING_BLOCKS = (
    "st:Cell, st:GridCell, st:OffGridCell, another cell class defined from these; "
    "st:occupiedBy some / min n / max n / exactly n of st:Predator, st:Prey, st:Agent, st:AskingPredator "
    "(the predator whose option is asked about) or and / or / not of these; "
    "st:hasNeighbour some / min n / max n / exactly n / only of a cell class built from these blocks "
    "(one level: not itself about neighbours); and, or, not of these"
)

#: the kinds of occupant a count can tell apart: the asking predator, the other predators, the prey
_TYPES = frozenset({"self", "other", "prey"})
_KINDS = {
    ST + "Predator": frozenset({"self", "other"}),
    ST + "Prey": frozenset({"prey"}),
    ST + "Agent": _TYPES,
    ST + "AskingPredator": frozenset({"self"}),
}


class _Refused(Exception):
    """A part of an expression the compiler cannot evaluate: the message says which part."""


class _NeedAxis(Exception):
    """The evaluation context lacks an axis the expression reads: the asking predator, or a neighbour count."""

    def __init__(self, what, n: int = 0):
        super().__init__(what)
        self.what, self.n = what, n


def _local(iri: str) -> str:
    return iri.rsplit("#", 1)[-1]


class _Ctx:
    """The finite domain an expression is evaluated on: a grid cell's predator and prey counts (clipped at
    C), whether the asking predator stands on it (when read) and, per neighbour term, how many of its
    neighbours are of that term's class (clipped at N_j). Arrays of that shape, ``ij`` indexing."""

    def __init__(self, C: int, asking: bool, terms: list, local: bool):
        self.C, self.asking, self.terms, self.local = C, asking, terms, local  # terms: [(key, CellClass, N)]
        sizes = [C + 1, C + 1] + ([2] if asking else []) + [n + 1 for _k, _d, n in terms]
        grids = np.meshgrid(*[np.arange(n) for n in sizes], indexing="ij")
        self.p, self.q = grids[0], grids[1]
        self.s = grids[2] if asking else np.zeros_like(self.p)
        self.n = grids[2 + int(asking) :]
        self.shape = tuple(sizes)

    def term(self, key) -> int | None:
        for j, (k, _d, _n) in enumerate(self.terms):
            if k == key:
                return j
        return None


class _Compiler:
    """Compiles named cell classes of one reasoned world, each once (a definition may name others)."""

    def __init__(self, world, where):
        import owlready2

        self.o = owlready2
        self.world = world
        self.where = where  # entity -> (file, line)
        self.occupied_by = world[ST + "occupiedBy"]
        self.has_neighbour = world[ST + "hasNeighbour"]
        self.cell = world[ST + "Cell"]
        self.grid = world[ST + "GridCell"]
        self.off = world[ST + "OffGridCell"]
        self.done: dict[str, CellClass] = {}
        self._open: list[str] = []  # the classes being compiled: a definition that reaches one is a cycle

    # ---------------------------------------------------------------- the largest count an expression names
    def _max_count(self, e, seen) -> int:
        o = self.o
        if isinstance(e, (o.And, o.Or)):
            return max([0] + [self._max_count(c, seen) for c in e.Classes])
        if isinstance(e, o.Not):
            return self._max_count(e.Class, seen)
        if isinstance(e, o.Restriction):
            return int(e.cardinality or 0) if e.type in (o.MIN, o.MAX, o.EXACTLY) else 0
        if isinstance(e, o.ThingClass) and e.iri not in seen and e.iri.startswith(ST):
            seen.add(e.iri)
            d = self._definition(e)
            return self._max_count(d, seen) if d is not None else 0
        return 0

    def _definition(self, cls):
        """The class expression ``cls`` is equivalent to (its first anonymous one; a named one otherwise)."""
        eqs = [e for e in cls.equivalent_to if e is not cls]
        anon = [e for e in eqs if not isinstance(e, self.o.ThingClass)]
        return anon[0] if anon else (eqs[0] if eqs else None)

    # ---------------------------------------------------------------- the kinds of occupant a class names
    def _kinds(self, value) -> frozenset:
        o = self.o
        if value is None or value is o.Thing or getattr(value, "iri", "") == vocab.OWL_IRI + "Thing":
            return _TYPES
        if isinstance(value, o.ThingClass):
            if value.iri in _KINDS:
                return _KINDS[value.iri]
            raise _Refused(
                f"occupiedBy of {value.name} (the kinds are Predator, Prey, Agent, AskingPredator and "
                "and / or / not of these)"
            )
        if isinstance(value, (o.And, o.Or)):
            parts = [self._kinds(c) for c in value.Classes]
            out = parts[0]
            for x in parts[1:]:
                out = out & x if isinstance(value, o.And) else out | x
            return out
        if isinstance(value, o.Not):
            return _TYPES - self._kinds(value.Class)
        raise _Refused(f"occupiedBy of {value} (the kinds are Predator, Prey, Agent, AskingPredator)")

    @staticmethod
    def _kind_text(kinds: frozenset) -> str:
        names = {
            _TYPES: "st:Agent",
            frozenset({"self", "other"}): "st:Predator",
            frozenset({"prey"}): "st:Prey",
            frozenset({"self"}): "st:AskingPredator",
            frozenset({"other"}): "(st:Predator and not st:AskingPredator)",
            frozenset({"self", "prey"}): "(st:AskingPredator or st:Prey)",
            frozenset({"other", "prey"}): "(st:Agent and not st:AskingPredator)",
            frozenset(): "owl:Nothing",
        }
        return names[kinds]

    # ---------------------------------------------------------------- evaluation on a context
    def _eval(self, e, ctx: _Ctx):
        """(off-grid value, grid table over ``ctx.shape``, Manchester text) of expression ``e``."""
        o = self.o
        ones = np.ones(ctx.shape, dtype=bool)
        if isinstance(e, o.ThingClass) or e is o.Thing:
            iri = getattr(e, "iri", "")
            if e is o.Thing or iri == vocab.OWL_IRI + "Thing" or e is self.cell:
                return True, ones, f"st:{_local(iri)}" if e is self.cell else "owl:Thing"
            if e is self.grid:
                return False, ones, "st:GridCell"
            if e is self.off:
                return True, ~ones, "st:OffGridCell"
            self._named(e)  # compiled on its own too (refused there if it cannot be), then read here
            off, tab, _text = self._eval(self._definition(e), ctx)
            return off, tab, f"st:{e.name}" if iri.startswith(ST) else e.name
        if isinstance(e, o.And) or isinstance(e, o.Or):
            parts = [self._eval(c, ctx) for c in e.Classes]
            conj = isinstance(e, o.And)
            off = all(x[0] for x in parts) if conj else any(x[0] for x in parts)
            tabs = [x[1] for x in parts]
            tab = np.logical_and.reduce(tabs) if conj else np.logical_or.reduce(tabs)
            word = " and " if conj else " or "
            return off, tab, "(" + word.join(x[2] for x in parts) + ")"
        if isinstance(e, o.Not):
            off, tab, text = self._eval(e.Class, ctx)
            return (not off), ~tab, f"not ({text})" if " " in text and not text.startswith("(") else f"not {text}"
        if isinstance(e, o.Restriction):
            if e.property is self.occupied_by:
                return self._occupied_by(e, ctx)
            if e.property is self.has_neighbour and self.has_neighbour is not None:
                return self._neighbours(e, ctx)
            prop = getattr(e.property, "name", str(e.property))
            raise _Refused(
                f"a restriction on {prop} (only st:occupiedBy and st:hasNeighbour can be evaluated on a cell)"
            )
        raise _Refused(f"the expression {e}")

    def _count_op(self, e, count, what: str):
        o = self.o
        if e.type == o.SOME:
            return count >= 1, f"some {what}", 1
        if e.type in (o.MIN, o.MAX, o.EXACTLY):
            n = int(e.cardinality)
            op = {o.MIN: np.greater_equal, o.MAX: np.less_equal, o.EXACTLY: np.equal}[e.type]
            word = {o.MIN: "min", o.MAX: "max", o.EXACTLY: "exactly"}[e.type]
            return op(count, n), f"{word} {n} {what}", n
        return None

    def _occupied_by(self, e, ctx: _Ctx):
        o = self.o
        if e.type not in (o.SOME, o.MIN, o.MAX, o.EXACTLY):
            word = {o.ONLY: "only", o.VALUE: "value", o.HAS_SELF: "Self"}.get(e.type, str(e.type))
            raise _Refused(f"occupiedBy {word} ... (the compiler counts occupants: some, min, max, exactly)")
        kinds = self._kinds(e.value)
        if ("self" in kinds) != ("other" in kinds) and not ctx.asking:
            raise _NeedAxis("asking")  # it tells the asking predator from the others
        count = np.zeros(ctx.shape, dtype=np.int64)
        if "self" in kinds and "other" in kinds:
            count = count + ctx.p
        elif "self" in kinds:
            count = count + ctx.s
        elif "other" in kinds:
            count = count + np.maximum(ctx.p - ctx.s, 0)  # the asking predator is one of those counted
        if "prey" in kinds:
            count = count + ctx.q
        tab, text, n = self._count_op(e, count, self._kind_text(kinds))
        # an off-grid cell holds no agent: it has 0 of each kind
        return bool(self._count_op(e, np.zeros((), dtype=np.int64), "")[0]), tab, f"st:occupiedBy {text}"

    def _neighbours(self, e, ctx: _Ctx):
        o = self.o
        if ctx.local:
            raise _Refused(
                "hasNeighbour inside a class of a neighbour (a neighbourhood is looked at one level deep: "
                "the class of the neighbours is built from occupiedBy, GridCell, OffGridCell)"
            )
        d = e.value if e.value is not None else o.Thing
        if e.type == o.ONLY:  # every neighbour is a D: none is a not-D (a closed neighbourhood)
            cls, text = self._term_class(d, negate=True)
            key, n, word = self._key(cls), 0, "only"
        elif e.type in (o.SOME, o.MIN, o.MAX, o.EXACTLY):
            cls, text = self._term_class(d, negate=False)
            key, n, word = self._key(cls), (1 if e.type == o.SOME else int(e.cardinality)), None
        else:
            word = {o.VALUE: "value", o.HAS_SELF: "Self"}.get(e.type, str(e.type))
            raise _Refused(f"hasNeighbour {word} ... (the compiler counts neighbours: some, min, max, exactly, only)")
        j = ctx.term(key)
        if j is None or ctx.terms[j][2] < n + 1:
            raise _NeedAxis((key, cls), n + 1)
        count = ctx.n[j]
        if word == "only":
            return True, count == 0, f"st:hasNeighbour only {text}"
        tab, what, _n = self._count_op(e, count, text)
        off_val = bool(self._count_op(e, np.zeros((), dtype=np.int64), "")[0])  # no neighbours off the grid
        return off_val, tab, f"st:hasNeighbour {what}"

    def _term_class(self, d, negate: bool) -> tuple[CellClass, str]:
        """The local class of the neighbours a hasNeighbour restriction counts (its complement for ``only``)."""
        o = self.o
        cls = self._local_class(o.Not(d) if negate else d)
        text = f"st:{d.name}" if isinstance(d, o.ThingClass) and d.iri.startswith(ST) else None
        if text is None:
            text = self._local_class(d).definition
            text = f"({text})" if " " in text else text
        return cls, text

    @staticmethod
    def _key(cls: CellClass):
        return (cls.off_grid, cls.table.shape, cls.table.tobytes())

    def _local_class(self, d) -> CellClass:
        """A class of one cell (no neighbours), compiled from expression ``d``, its smallest table."""
        (off, tab, text), ctx = self._evaluate(d, set(), local=True)
        text = text[1:-1] if text.startswith("(") and text.endswith(")") else text
        return _make(text, bool(off), tab, text, ctx)

    def _evaluate(self, d, seen, local: bool):
        """(off value, table, text) of ``d`` on the smallest context it reads: the asking predator's axis and
        the neighbour counts are added as the expression asks for them."""
        C = max(1, self._max_count(d, set(seen))) + 2
        asking = False
        terms: list = []
        while True:
            ctx = _Ctx(C, asking, terms, local)
            try:
                return self._eval(d, ctx), ctx
            except _NeedAxis as need:
                if need.what == "asking":
                    asking = True
                    continue
                key, cls = need.what
                j = ctx.term(self._key(cls))
                if j is None:
                    terms = terms + [(self._key(cls), cls, need.n)]
                else:
                    terms = [(k, c, max(n, need.n) if i == j else n) for i, (k, c, n) in enumerate(terms)]

    def _named(self, cls) -> CellClass:
        """The compiled class (its smallest exact table), each class once."""
        name = cls.name
        if name in self.done:
            return self.done[name]
        if cls is self.grid or cls is self.off or cls is self.cell:  # the building blocks themselves
            (off, tab, text), ctx = self._evaluate(cls, set(), local=False)
            self.done[name] = _make(name, off, tab, text, ctx)
            return self.done[name]

        def evaluate(d):
            return self._evaluate(d, {cls.iri}, local=False)

        (off, tab, text), ctx = _compile_named(
            cls, "cell", BUILDING_BLOCKS, self._open, self.where, self._definition, evaluate
        )
        text = text[1:-1] if text.startswith("(") and text.endswith(")") else text
        out = _make(name, bool(off), tab, text, ctx)
        self.done[name] = out
        return out


def _make(name: str, off: bool, tab: np.ndarray, text: str, ctx: _Ctx) -> CellClass:
    """The CellClass of a table over ``ctx``: local (C+1, C+1) when it reads neither the asking predator nor
    neighbours, else (C+1, C+1, 2, N_1+1, ...)."""
    if not ctx.asking and not ctx.terms:
        return _narrow(CellClass(name=name, off_grid=off, table=tab, definition=text))
    if not ctx.asking:
        tab = np.repeat(tab[:, :, None], 2, axis=2)
    return _narrow(
        CellClass(name=name, off_grid=off, table=tab, definition=text, neighbours=tuple(d for _k, d, _n in ctx.terms))
    )


def _compile_named(cls, kind: str, blocks: str, open_names: list, where, definition, evaluate):
    """What compiling a named class of either kind ("cell": evaluated on a grid; "option": on a step) shares:
    a class defined in terms of itself or with no definition is refused, and a part ``evaluate`` cannot
    evaluate (``_Refused``) becomes an error with the file, the line and the building blocks. Returns
    ``evaluate(definition)``."""
    name = cls.name
    on = "a grid" if kind == "cell" else "a step"
    file, line = where(cls)
    if name in open_names:
        raise WrongValueError(
            f"the {kind} class {name} is defined in terms of itself ({' -> '.join(open_names + [name])})",
            file=file,
            line=line,
            term=name,
            hint="give it a definition from the building blocks: " + blocks,
        )
    d = definition(cls)
    if d is None:
        raise WrongValueError(
            f"the {kind} class {name} has no definition the compiler can evaluate on {on} (it is a primitive "
            f"class: nothing says which {kind}s are one)",
            file=file,
            line=line,
            term=name,
            hint="make it equivalent to a class expression built from " + blocks,
        )
    open_names.append(name)
    try:
        return evaluate(d)
    except _Refused as why:
        raise WrongValueError(
            f"the {kind} class {name} is defined with {why}, which the compiler cannot evaluate on {on}",
            file=file,
            line=line,
            term=name,
            hint="build it from " + blocks,
        ) from None
    finally:
        open_names.pop()


def _narrow(c: CellClass) -> CellClass:
    """The same class with the smallest table that means the same (counts clipped at the first that
    behaves like all larger ones): what the game stores. A class that reads the asking predator only
    where nobody can tell (the same table either way) and no neighbours is stored as a local one."""
    t = c.table
    C = t.shape[0] - 1
    while C > 1 and (t[C] == t[C - 1]).all() and (t[:, C] == t[:, C - 1]).all():
        C -= 1
        t = t[: C + 1, : C + 1]
    for ax in range(3, t.ndim):  # each neighbour count, on its own
        while t.shape[ax] > 2 and (t.take([-1], ax) == t.take([-2], ax)).all():
            t = t.take(range(t.shape[ax] - 1), ax)
    if t.ndim == 3 and (t[:, :, 0] == t[:, :, 1]).all():
        t = t[:, :, 0]
    return CellClass(
        name=c.name,
        off_grid=c.off_grid,
        table=np.ascontiguousarray(t),
        definition=c.definition,
        neighbours=c.neighbours if t.ndim > 2 else (),
    )


def compile_cell_classes(world, where, names) -> dict[str, CellClass]:
    """The :class:`CellClass` of each state-ontology class named in ``names`` (local names; those a
    definition names are compiled too, and returned as well), from the reasoned ``world``. ``where``
    maps an entity to its (file, line). Raises WrongValueError (file, line, term, the building blocks)
    for a class it cannot evaluate."""
    comp = _Compiler(world, where)
    for name in names:
        cls = world[ST + name]
        if cls is None:
            found = file_of(world, ST + name)
            state = str(found) if found is not None else None
            if name in CELL_PREDICATES or name == CELL_CONFLICT_FREE:  # not a rule's: the game's own (a rename)
                raise WrongValueError(
                    f"the state ontology does not define st:{name}, which the game reads by its name (as it does "
                    f"{', '.join('st:' + n for n in (*CELL_PREDICATES, CELL_CONFLICT_FREE) if n != name)})",
                    file=state,
                    term=name,
                    hint=f"restore st:{name} in state.owl (renamed? its label may change, not its IRI)",
                )
            raise WrongValueError(
                f"a rule names the cell class st:{name}, which the state ontology does not define",
                file=state,
                term=name,
                hint="define it in state.owl from " + BUILDING_BLOCKS,
            )
        comp._named(cls)
    return dict(comp.done)


# -------------------------------------------------------------------------------------------- option classes
#: What an option class (the pu:occursAs of a new reward event) may be built from, for error messages.
OPTION_BLOCKS = (
    "pu:Option, pu:ChosenOption, pu:LegalOption, pu:IllegalOption, pu:ContenderOption, pu:CancelledOption, "
    "pu:ExecutedOption, a legality rule's class or another option class defined from these; "
    "pu:ofAction some <an action class> or pu:ofAction value <an action>; "
    "pu:targetCell some <a cell class or cell expression built from " + BUILDING_BLOCKS + ">; and, or, not of these"
)


def _outcomes(*names: str) -> np.ndarray:
    return np.array([o in names for o in OUTCOMES], dtype=bool)


class _OptionCompiler:
    """Compiles option classes (pursuit.owl) to ``OptionClass`` truth tables, each named class once."""

    def __init__(self, cells: _Compiler, world, where, actions):
        self.cells, self.world, self.where, self.o = cells, world, where, cells.o
        self.actions = list(actions)  # the action individuals, in index order
        A = len(self.actions)
        self.A = A
        self.of_action, self.target = world[PU + "ofAction"], world[PU + "targetCell"]
        self.blocks = {
            PU + "Option": _outcomes(*OUTCOMES),
            PU + "ChosenOption": _outcomes(*OUTCOMES),
            PU + "LegalOption": _outcomes(*OUTCOMES[1:]),
            PU + "IllegalOption": _outcomes("illegal"),
            PU + "ContenderOption": _outcomes("cancelled_contender", "executed_contender"),
            PU + "CancelledOption": _outcomes("cancelled_contender", "cancelled_cascade"),
            PU + "ExecutedOption": _outcomes("executed_contender", "executed"),
        }
        self.done: dict[str, OptionClass] = {}
        self._open: list[str] = []

    def _table(self, outcome=None, action=None, cell=None) -> np.ndarray:
        """A (len(OUTCOMES), A, 2, C+1, C+1) table from a mask over one axis group (the others all True)."""
        n = len(OUTCOMES)
        if cell is None:
            cell = np.ones((2, 2, 2), dtype=bool)
        t = np.ones((n, self.A) + cell.shape, dtype=bool)
        if outcome is not None:
            t &= outcome[:, None, None, None, None]
        if action is not None:
            t &= action[None, :, None, None, None]
        return t & cell[None, None]

    def _eval(self, e):
        o = self.o
        if isinstance(e, o.ThingClass):
            iri = e.iri
            if iri in self.blocks:
                return self._table(outcome=self.blocks[iri]), f"pu:{e.name}"
            return self._named(e).table, f"pu:{e.name}" if iri.startswith(PU) else e.name
        if isinstance(e, (o.And, o.Or)):
            parts = [self._eval(c) for c in e.Classes]
            C = max(t.shape[-1] for t, _ in parts) - 1
            tabs = [_widen_option(t, C) for t, _ in parts]
            conj = isinstance(e, o.And)
            tab = np.logical_and.reduce(tabs) if conj else np.logical_or.reduce(tabs)
            return tab, "(" + (" and " if conj else " or ").join(x for _, x in parts) + ")"
        if isinstance(e, o.Not):
            tab, text = self._eval(e.Class)
            return ~tab, f"not ({text})" if " " in text and not text.startswith("(") else f"not {text}"
        if isinstance(e, o.Restriction):
            if e.property is self.of_action:
                if e.type == o.SOME and isinstance(e.value, o.ThingClass):
                    mask = np.array([e.value in a.INDIRECT_is_a for a in self.actions], dtype=bool)
                    return self._table(action=mask), f"pu:ofAction some {_prefixed(e.value)}"
                if e.type == o.VALUE:
                    mask = np.array([a is e.value for a in self.actions], dtype=bool)
                    return self._table(action=mask), f"pu:ofAction value {_prefixed(e.value)}"
                raise _Refused("an ofAction restriction other than `some <action class>` or `value <action>`")
            if e.property is self.target:
                if e.type != o.SOME:
                    raise _Refused("a targetCell restriction other than `some <cell class>`")
                d = e.value
                if isinstance(d, o.ThingClass):
                    cc, text = self.cells._named(d), _prefixed(d)
                else:
                    (off_value, grid, text), ctx = self.cells._evaluate(d, set(), local=False)
                    cc = _make(text, bool(off_value), grid, text, ctx)
                if not cc.local:
                    raise _Refused(
                        f"targetCell some {text}, a cell class that looks at the cell's neighbours or at the asking "
                        "predator (an option class reads only the target cell's own occupants)"
                    )
                off_value, grid = cc.off_grid, cc.table
                cell = np.empty((2,) + grid.shape, dtype=bool)
                cell[0], cell[1] = grid, off_value
                return self._table(cell=cell), f"pu:targetCell some {text}"
            prop = getattr(e.property, "name", str(e.property))
            raise _Refused(f"a restriction on {prop}")
        raise _Refused(f"the expression {e}")

    def _named(self, cls) -> OptionClass:
        name = cls.name
        if name in self.done:
            return self.done[name]
        if cls.iri in self.blocks:
            out = OptionClass(name=name, table=self._table(outcome=self.blocks[cls.iri]), definition=f"pu:{name}")
            self.done[name] = out
            return out
        tab, text = _compile_named(
            cls, "option", OPTION_BLOCKS, self._open, self.where, self.cells._definition, self._eval
        )
        text = text[1:-1] if text.startswith("(") and text.endswith(")") else text
        out = OptionClass(name=name, table=np.ascontiguousarray(tab), definition=text)
        self.done[name] = out
        return out


def _prefixed(e) -> str:
    iri = getattr(e, "iri", "")
    for ns, pre in ((ST, "st"), (PU, "pu"), (ACT, "act")):
        if iri.startswith(ns):
            return f"{pre}:{e.name}"
    return getattr(e, "name", str(e))


def _widen_option(t: np.ndarray, C: int) -> np.ndarray:
    """An option table's last two axes (predator and prey counts) over counts up to ``C`` (clipped counts)."""
    idx = np.minimum(np.arange(C + 1), t.shape[-1] - 1)
    return t[..., idx, :][..., idx]


def compile_option_class(world, where, cls, actions) -> OptionClass:
    """The :class:`OptionClass` of the option class ``cls`` (an owlready2 class of the reasoned ``world``),
    for the ``actions`` (individuals, in index order). Raises WrongValueError (file, line, term, the
    building blocks) for a class it cannot evaluate."""
    return _OptionCompiler(_Compiler(world, where), world, where, actions)._named(cls)
