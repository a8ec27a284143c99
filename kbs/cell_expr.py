"""Cell classes and option classes compiled from their OWL class expressions: what a knowledge engineer
defines in Protégé is what the game evaluates, with no code per class. (Option classes, the pu:occursAs
of a new reward event, are at the end of this module.)

A cell class of the state ontology (``st:ConflictCell ≡ st:GridCell and (st:occupiedBy some st:Predator)``)
is read from its equivalent-class expression and turned into a :class:`kbs.rules.CellClass`: a truth table
over what a cell holds. The building blocks the compiler can evaluate on a grid state:

- the named classes ``st:Cell`` and ``owl:Thing`` (every cell), ``st:GridCell`` (the cells of the grid),
  ``st:OffGridCell`` (the cells beyond its boundary, which hold no agent), and any other named class that
  is itself defined by an equivalent class built from these blocks;
- ``st:occupiedBy some K``, ``st:occupiedBy min n K``, ``max n K``, ``exactly n K``, with ``K`` one of
  ``st:Predator``, ``st:Prey`` or ``st:Agent`` (either; an unqualified count counts agents);
- ``and``, ``or`` and ``not`` of these (``not`` within the cells: ``not OffGridCell`` is the grid).

The game closes the world: a cell holds exactly the agents the state puts on it, so ``max`` and
``not`` mean what a reader of the state expects (``kbs.verify`` closes the world the same way when it
asks HermiT). Anything else (a property other than ``occupiedBy``, ``only``, ``value``, a class of
agents other than those three, a primitive class with no definition) is refused with the file, the
line and the building blocks above.
"""

from __future__ import annotations

import numpy as np

from .errors import WrongValueError
from .ontology import ACT, PU, ST
from .rules import OUTCOMES, CellClass, OptionClass

__all__ = ["BUILDING_BLOCKS", "OPTION_BLOCKS", "compile_cell_classes", "compile_option_class"]

#: What a cell class may be built from, for error messages.
BUILDING_BLOCKS = (
    "st:Cell, st:GridCell, st:OffGridCell, another cell class defined from these; "
    "st:occupiedBy some / min n / max n / exactly n of st:Predator, st:Prey or st:Agent; "
    "and, or, not of these"
)

_KINDS = {ST + "Predator": "predator", ST + "Prey": "prey", ST + "Agent": "agent"}


class _Refused(Exception):
    """A part of an expression the compiler cannot evaluate: the message says which part."""


def _local(iri: str) -> str:
    return iri.rsplit("#", 1)[-1]


class _Compiler:
    """Compiles named cell classes of one reasoned world, each once (a definition may name others)."""

    def __init__(self, world, where):
        import owlready2

        self.o = owlready2
        self.world = world
        self.where = where  # entity -> (file, line)
        self.occupied_by = world[ST + "occupiedBy"]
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

    # ---------------------------------------------------------------- evaluation on (off, predators, prey)
    def _eval(self, e, C: int):
        """(off-grid value, (C+1, C+1) grid table, Manchester text) of expression ``e``."""
        o = self.o
        p, q = np.meshgrid(np.arange(C + 1), np.arange(C + 1), indexing="ij")
        if isinstance(e, o.ThingClass) or e is o.Thing:
            iri = getattr(e, "iri", "")
            if e is o.Thing or iri == "http://www.w3.org/2002/07/owl#Thing" or e is self.cell:
                return True, np.ones_like(p, dtype=bool), f"st:{_local(iri)}" if e is self.cell else "owl:Thing"
            if e is self.grid:
                return False, np.ones_like(p, dtype=bool), "st:GridCell"
            if e is self.off:
                return True, np.zeros_like(p, dtype=bool), "st:OffGridCell"
            sub = self._named(e)  # its own counts never exceed C: _max_count reads the classes it names
            return sub.off_grid, _widen(sub, C).table, f"st:{e.name}" if iri.startswith(ST) else e.name
        if isinstance(e, o.And) or isinstance(e, o.Or):
            parts = [self._eval(c, C) for c in e.Classes]
            conj = isinstance(e, o.And)
            off = all(x[0] for x in parts) if conj else any(x[0] for x in parts)
            tabs = [x[1] for x in parts]
            tab = np.logical_and.reduce(tabs) if conj else np.logical_or.reduce(tabs)
            word = " and " if conj else " or "
            return off, tab, "(" + word.join(x[2] for x in parts) + ")"
        if isinstance(e, o.Not):
            off, tab, text = self._eval(e.Class, C)
            return (not off), ~tab, f"not ({text})" if " " in text and not text.startswith("(") else f"not {text}"
        if isinstance(e, o.Restriction):
            if e.property is not self.occupied_by:
                prop = getattr(e.property, "name", str(e.property))
                raise _Refused(f"a restriction on {prop} (only st:occupiedBy can be evaluated on a cell)")
            value = e.value
            kind: str | None = "agent" if value is None or value is o.Thing else _KINDS.get(getattr(value, "iri", ""))
            if kind is None:
                raise _Refused(f"occupiedBy of {getattr(value, 'name', value)} (the kinds are Predator, Prey, Agent)")
            count = {"predator": p, "prey": q, "agent": p + q}[kind]
            kname = "st:" + {"predator": "Predator", "prey": "Prey", "agent": "Agent"}[kind]
            if e.type == o.SOME:
                tab, text = count >= 1, f"st:occupiedBy some {kname}"
            elif e.type in (o.MIN, o.MAX, o.EXACTLY):
                n = int(e.cardinality)
                op = {o.MIN: np.greater_equal, o.MAX: np.less_equal, o.EXACTLY: np.equal}[e.type]
                word = {o.MIN: "min", o.MAX: "max", o.EXACTLY: "exactly"}[e.type]
                tab, text = op(count, n), f"st:occupiedBy {word} {n} {kname}"
            else:
                word = {o.ONLY: "only", o.VALUE: "value", o.HAS_SELF: "Self"}.get(e.type, str(e.type))
                raise _Refused(f"occupiedBy {word} ... (the compiler counts occupants: some, min, max, exactly)")
            # an off-grid cell holds no agent: it has 0 of each kind
            return bool(tab[0, 0]), tab, text
        raise _Refused(f"the expression {e}")

    def _named(self, cls) -> CellClass:
        """The compiled class (its smallest exact table), each class once."""
        name = cls.name
        if name in self.done:
            return self.done[name]
        if cls is self.grid or cls is self.off or cls is self.cell:  # the building blocks themselves
            off, tab, text = self._eval(cls, 1)
            self.done[name] = CellClass(name=name, off_grid=off, table=tab, definition=text)
            return self.done[name]

        def evaluate(d):
            # counts up to one more than the largest number the definition (and those it names) mentions
            return self._eval(d, max(1, self._max_count(d, {cls.iri})) + 1)

        off, tab, text = _compile_named(
            cls, "cell", BUILDING_BLOCKS, self._open, self.where, self._definition, evaluate
        )
        text = text[1:-1] if text.startswith("(") and text.endswith(")") else text
        out = _narrow(CellClass(name=name, off_grid=bool(off), table=tab, definition=text))
        self.done[name] = out
        return out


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
    behaves like all larger ones): what the game stores."""
    t = c.table
    C = t.shape[0] - 1
    while C > 1 and (t[C] == t[C - 1]).all() and (t[:, C] == t[:, C - 1]).all():
        C -= 1
        t = t[: C + 1, : C + 1]
    return CellClass(name=c.name, off_grid=c.off_grid, table=np.ascontiguousarray(t), definition=c.definition)


def _widen(c: CellClass, C: int) -> CellClass:
    """The same class's table over counts up to ``C`` (the last row and column repeat: clipped counts)."""
    return CellClass(name=c.name, off_grid=c.off_grid, table=c.upto(C), definition=c.definition)


def compile_cell_classes(world, where, names) -> dict[str, CellClass]:
    """The :class:`CellClass` of each state-ontology class named in ``names`` (local names; those a
    definition names are compiled too, and returned as well), from the reasoned ``world``. ``where``
    maps an entity to its (file, line). Raises WrongValueError (file, line, term, the building blocks)
    for a class it cannot evaluate."""
    comp = _Compiler(world, where)
    for name in names:
        cls = world[ST + name]
        if cls is None:
            raise WrongValueError(
                f"a rule names the cell class st:{name}, which the state ontology does not define",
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
                    cc = self.cells._named(d)
                    off_value, grid, text = cc.off_grid, cc.table, _prefixed(d)
                else:
                    C = max(1, self.cells._max_count(d, set())) + 1
                    off_value, grid, text = self.cells._eval(d, C)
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
