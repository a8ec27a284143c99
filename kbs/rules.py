"""The compiled game rules: plain numpy tables, no reasoner, no owlready2.

`kbs.compile` turns the reasoned ontologies into one `Rules` object; everything that runs
per step (the environment, the inquiry interface, the agents) reads only these tables.
The content-hash cache stores them with `save_rules` / `load_rules`: one ``.npz`` of the numpy
tables plus a JSON description of everything else, read with ``allow_pickle=False`` (no pickle:
nothing in a cache file can run code on loading).

Conventions (shared with `rl`):
- A cell is ``(row, col)``; row 0 is the top row, so the action ``up`` has ``delta = (-1, 0)``.
- Actions are indexed in the order of their ``pursuit:actionIndex`` value in the action
  ontology; ``action_names[i]`` is the ``rdfs:label`` of action ``i``.

Step order (also stated in pursuit.owl and the README): predators move, conflicts
resolve, capture is checked, prey move.
"""

from __future__ import annotations

import dataclasses
import functools
import io
import json
import os
import zipfile
from dataclasses import dataclass, field

import numpy as np

#: The state ontology's cell classes every game has (kbs.compile requires them). What each means is
#: compiled from its OWL class expression (``Rules.cell_classes``), like any other cell class a rule names.
CELL_OFF_GRID = "OffGridCell"  # outside the grid (a boundary cannot be crossed)
CELL_CONFLICT = "ConflictCell"  # in the grid and occupied by a predator
CELL_OCCUPIED = "OccupiedCell"  # in the grid and occupied by any agent
CELL_PREY = "PreyCell"  # in the grid and occupied by a prey
CELL_PREDICATES = (CELL_OFF_GRID, CELL_CONFLICT, CELL_OCCUPIED, CELL_PREY)
#: The cells a predator may stand on without conflict (kbs.inquiry.conflict_free_cells), its other occupants
#: counted: compiled from its class expression too, and checked against st:GridCell's capacity
CELL_CONFLICT_FREE = "ConflictFreeCell"

#: The built-in reward events (pursuit.owl's pu:RewardEvent individuals) and the kind each is counted as
#: (RewardComponent.event); a new event is counted by its option class (Rules.option_events).
REWARD_EVENTS = {
    "StepEvent": "step",
    "CaptureEvent": "capture",
    "ConflictEvent": "conflict",
    "DistanceEvent": "distance",
    "BlockingCellDistanceEvent": "blocking_distance",
}

#: What happens when two or more predators choose the same free cell in one step.
CONFLICT_ALL_STAY = "AllContendersStay"
CONFLICT_RANDOM_WINNER = "RandomWinner"


@dataclass(frozen=True, eq=False)
class CellClass:
    """What one cell class of the state ontology means on a grid state, compiled from its OWL class
    expression (``kbs.cell_expr``): a truth table over what a cell holds and, for a class that looks at
    its neighbours, over how many of them are of other classes. The one meaning of a cell class that
    every evaluator uses (``kbs.inquiry``, the batched core and its compiled loops, the scripted
    policies, explanations): a class of one cell's occupants each looks the occupancy up its own way and
    asks :meth:`holds`; any class can be evaluated on a grid by :func:`kbs.grid.cell_class_at`.

    A cell outside the grid holds no agent and has no neighbours (the game does not look beyond its
    boundary), so one bool says whether off-grid cells are of the class.

    A *local* class (``table.ndim == 2``, no ``neighbours``: every class of the shipped game): a grid cell
    holding ``p`` predators and ``q`` live prey is of the class iff ``table[min(p, C), min(q, C)]`` with
    ``C = table.shape[0] - 1``: counts above the largest number the expression names (plus one) all
    behave alike, so the table is small and exact.

    Otherwise the table has more axes: ``table[p, q, s, n_1, ..., n_k]`` (each clipped at its last index)
    with ``s`` 1 where the asking predator (st:AskingPredator: the predator whose option is asked about)
    stands on the cell, and ``n_j`` how many of the cell's neighbours (``Rules.neighbour_offsets``; an
    off-grid neighbour is an st:OffGridCell) are of the local class ``neighbours[j]``."""

    name: str  #: the class's local name in the state ontology, e.g. "ConflictCell"
    off_grid: bool  #: whether the cells outside the grid are of this class (st:OffGridCell: yes)
    table: np.ndarray  #: (C + 1, C + 1) bool over (predators, prey) on a grid cell, counts clipped at C;
    #: (C + 1, C + 1, 2, N_1 + 1, ..., N_k + 1) for a class that reads the asking predator or neighbours
    definition: str = ""  #: the class expression it was compiled from, in Manchester syntax
    #: the local classes whose counts among the cell's neighbours the class reads (``table``'s axes 3, 4, ...)
    neighbours: tuple[CellClass, ...] = ()

    def __eq__(self, other) -> bool:  # the table is an array: compare it by value (the same class, the same game)
        if not isinstance(other, CellClass):
            return NotImplemented
        return (
            (self.name, self.off_grid, self.definition) == (other.name, other.off_grid, other.definition)
            and bool(np.array_equal(self.table, other.table))
            and self.neighbours == other.neighbours
        )

    def __hash__(self) -> int:
        return hash((self.name, self.off_grid, self.definition, self.table.tobytes(), self.neighbours))

    # derived from the table once (the game asks them on every step): cached on the instance
    @functools.cached_property
    def local(self) -> bool:
        """Whether the class reads only one cell's predator and prey counts (the (C+1, C+1) table)."""
        return self.table.ndim == 2

    @functools.cached_property
    def reads_self(self) -> bool:
        """Whether the class tells the asking predator (st:AskingPredator) from the other predators."""
        t = self.table
        return bool(t.ndim > 2 and (t != t[:, :, :1]).any()) or any(d.reads_self for d in self.neighbours)

    @functools.cached_property
    def needs_predators(self) -> bool:
        """Whether the class depends on how many predators stand on a grid cell (or on its neighbours)."""
        return bool((self.table != self.table[:1, :]).any()) or any(d.needs_predators for d in self.neighbours)

    @functools.cached_property
    def needs_prey(self) -> bool:
        """Whether the class depends on how many live prey stand on a grid cell (or on its neighbours)."""
        return bool((self.table != self.table[:, :1]).any()) or any(d.needs_prey for d in self.neighbours)

    @functools.cached_property
    def needs_counts(self) -> bool:
        """Whether "some" is not enough: the class tells 1 from 2 or more of a kind (``occupiedBy min 2``)."""
        t = self.table
        own = bool((t[2:, :] != t[1:2, :]).any() or (t[:, 2:] != t[:, 1:2]).any())
        return own or any(d.needs_counts for d in self.neighbours)

    def upto(self, C: int) -> np.ndarray:
        """The table over counts up to ``C`` >= its own (the last row and column repeat: clipped counts)."""
        idx = np.minimum(np.arange(C + 1), self.table.shape[0] - 1)
        return self.table[np.ix_(idx, idx)] if self.local else self.table[idx][:, idx]

    def holds(self, off, predator=None, prey=None, asking=None, counts=None):
        """Whether cells are of this class, from arrays (or scalars) of one shape: ``off`` the cell is outside
        the grid; ``predator`` / ``prey`` how many (live) ones stand on it, as counts or as bools (None where
        this class does not look at them); for a class that is not local also ``asking``, 1 where the asking
        predator stands on it (None: nobody asks), and ``counts``, per class of ``neighbours`` how many of the
        cell's neighbours are of it (:func:`kbs.grid.cell_class_at` computes them). A bool array, or a numpy
        bool for scalars."""
        off = np.asarray(off, dtype=bool)
        C = self.table.shape[0] - 1
        ip = iq = 0
        if self.needs_predators:
            if predator is None:
                raise ValueError(f"{self.name} needs to know where the predators are")
            ip = np.minimum(np.asarray(predator, dtype=np.int64), C)
        if self.needs_prey:
            if prey is None:
                raise ValueError(f"{self.name} needs to know where the prey are")
            iq = np.minimum(np.asarray(prey, dtype=np.int64), C)
        if self.local:
            on_grid = self.table[ip, iq]
        else:
            if len(counts or ()) != len(self.neighbours):
                raise ValueError(f"{self.name} needs the counts of its neighbours' classes")
            idx = [ip, iq, 0 if asking is None else np.minimum(np.asarray(asking, dtype=np.int64), 1)]
            for j, n in enumerate(counts or ()):
                idx.append(np.minimum(np.asarray(n, dtype=np.int64), self.table.shape[3 + j] - 1))
            on_grid = self.table[tuple(idx)]
        if self.off_grid:
            return np.logical_or(off, on_grid)  # the counts passed for an off-grid cell are not looked at
        return np.logical_and(np.logical_not(off), on_grid)


#: What became of a predator's chosen option in a step, the first axis of ``OptionClass.table``: illegal
#: (carried out as a stay); cancelled by a conflict it contended in (pu:CancelledOption, pu:ContenderOption);
#: cancelled by a conflict it was carried into (a predator it moved towards had to stay); executed as a
#: contender (it won its contested cell); executed, uncontested.
OUTCOMES = ("illegal", "cancelled_contender", "cancelled_cascade", "executed_contender", "executed")


@dataclass(frozen=True, eq=False)
class OptionClass:
    """What a class of options (pursuit.owl) means for a predator's chosen option in a step, compiled from
    its OWL class expression (``kbs.cell_expr.compile_option_class``): a truth table over what became of
    the option (:data:`OUTCOMES`), its action, and its target cell in the state it was chosen in (off the
    grid, and how many predators and live prey it holds, clipped at ``C`` as in :class:`CellClass`).
    A reward event whose ``pu:occursAs`` is such a class is paid once per predator per step whose chosen
    option is in it."""

    name: str  #: the class's local name, e.g. "IdleOption"
    table: np.ndarray  #: (len(OUTCOMES), A, 2, C + 1, C + 1) bool: [outcome, action, off, predators, prey]
    definition: str = ""  #: the class expression it was compiled from, in Manchester syntax

    def __eq__(self, other) -> bool:
        if not isinstance(other, OptionClass):
            return NotImplemented
        return (self.name, self.definition) == (other.name, other.definition) and bool(
            np.array_equal(self.table, other.table)
        )

    def __hash__(self) -> int:
        return hash((self.name, self.definition, self.table.tobytes()))

    def holds(self, outcome, action, off, predator, prey):
        """Whether chosen options are in this class, from int arrays of one shape: ``outcome`` an index into
        :data:`OUTCOMES`, ``action`` the action index, ``off`` the target is off the grid, ``predator`` /
        ``prey`` how many stand on the target before the move (ignored off the grid)."""
        C = self.table.shape[-1] - 1
        off = np.asarray(off, dtype=bool)
        ip = np.where(off, 0, np.minimum(np.asarray(predator, dtype=np.int64), C))
        iq = np.where(off, 0, np.minimum(np.asarray(prey, dtype=np.int64), C))
        return self.table[
            np.asarray(outcome, dtype=np.int64), np.asarray(action, dtype=np.int64), off.astype(np.int64), ip, iq
        ]


@dataclass(frozen=True)
class IllegalityRule:
    """One rule that makes an action illegal: `applies_to[a]` and target cell is `cell`."""

    name: str  #: local name of the rule class in pursuit.owl, e.g. "ConflictBlockedOption"
    iri: str  #: full IRI of the rule class
    label: str  #: rdfs:label, for explanations
    cell: str  #: the target cell's class that blocks (a key of ``Rules.cell_classes``)
    applies_to: np.ndarray  #: (A,) bool: actions this rule constrains (e.g. only Moves)


@dataclass(frozen=True)
class PreyMode:
    code: str  #: "F" or "R" (pursuit:modeCode)
    iri: str
    label: str
    escapes: bool  #: moves to a random empty neighbouring cell
    may_stay: bool  #: staying is one of the random choices


@dataclass(frozen=True)
class RewardComponent:
    name: str  #: local name, the key of ``info["reward_parts"]``
    iri: str
    label: str
    value: float  #: reward per occurrence
    event: str  #: "step" (each predator each step), "capture" (each predator per prey
    #: captured), "conflict" (a predator whose move a conflict cancelled),
    #: "distance" (each predator each step, per move to the nearest live prey, >= 1),
    #: "blocking_distance" (each predator each step, per move to the nearest on-grid neighbour
    #: cell of a live prey that no other predator holds; 0 on one), or the local name of a new
    #: pu:RewardEvent whose pu:occursAs is an option class (Rules.option_events: once per predator
    #: per step whose chosen option is in it)


@dataclass(frozen=True)
class Rules:
    """Everything the game and the agents need, compiled from the ontologies."""

    # --- actions (action ontology) ---
    action_names: tuple[str, ...]  #: labels in index order: ("up", "down", "left", "right", "stay")
    action_iris: tuple[str, ...]
    action_delta: np.ndarray  #: (A, 2) int64 (drow, dcol)
    action_classes: tuple[tuple[str, ...], ...]  #: per action, its class path to Action (most specific first)
    is_stay: np.ndarray  #: (A,) bool: delta == (0, 0)
    # --- state ontology / neighbourhood ---
    neighbourhood: str  #: local name of the active neighbourhood individual
    neighbour_offsets: np.ndarray  #: (K, 2) int64
    # --- cell sharing ---
    max_predators_per_cell: int  #: 1: two predators never share a cell
    max_prey_per_cell: int  #: 1
    prey_may_share_with_predator: bool  #: True: one prey and one single predator may share
    # --- legality (the mapping ontology) ---
    illegality_rules: tuple[IllegalityRule, ...]
    conflict_resolution: str  #: CONFLICT_ALL_STAY, CONFLICT_RANDOM_WINNER or a new resolution's local name
    # --- capture ---
    capture_blocking: tuple[str, ...]  #: cell classes that block a prey's neighbour (OffGridCell, ConflictCell)
    # --- episode ---
    step_limit: int  #: 100
    prey_modes: dict[str, PreyMode]  #: by code
    rewards: tuple[RewardComponent, ...]
    # --- provenance ---
    ontology_hash: str = ""  #: sha256 over the ontology files' bytes
    ontology_files: tuple[str, ...] = ()
    class_parents: dict[str, tuple[str, ...]] = field(default_factory=dict)  #: local name -> named superclasses
    labels: dict[str, str] = field(default_factory=dict)  #: local name -> rdfs:label
    comments: dict[str, str] = field(default_factory=dict)  #: local name -> rdfs:comment
    iris: dict[str, str] = field(default_factory=dict)  #: local name -> IRI
    #: local name -> what the cell class means, compiled from its class expression: the four of
    #: CELL_PREDICATES and every class a legality or capture rule names
    cell_classes: dict[str, CellClass] = field(default_factory=dict)
    #: reward event local name -> the option class it occurs as (pu:occursAs), compiled, for every event
    #: a reward component is paid on beyond the five built-in ones (RewardComponent.event is that name)
    option_events: dict[str, OptionClass] = field(default_factory=dict)
    #: a new conflict resolution's favoured contenders (its pu:favours option class, compiled): those it lets
    #: move into a cell more predators choose than it holds, drawn at random when more of them choose it than
    #: it holds; the other contenders stay. None for the two built-in resolutions (all stay: none favoured;
    #: RandomWinner: every contender favoured)
    conflict_favours: OptionClass | None = None

    @property
    def n_actions(self) -> int:
        return len(self.action_names)

    def action_index(self, name: str) -> int:
        try:
            return self.action_names.index(name)
        except ValueError:
            raise KeyError(f"unknown action {name!r}; the action ontology defines {list(self.action_names)}") from None

    def cell_class(self, name: str, what: str = "a rule") -> CellClass:
        """The compiled :class:`CellClass` named ``name``; a ValueError that lists the known ones otherwise."""
        try:
            return self.cell_classes[name]
        except KeyError:
            raise ValueError(
                f"{what} refers to the cell class {name!r}, which these rules do not define; "
                f"known cell classes: {', '.join(self.cell_classes) or '(none)'}"
            ) from None

    def reward_value(self, event: str) -> float:
        """Sum of the values of all reward components triggered by `event`."""
        return float(sum(r.value for r in self.rewards if r.event == event))


# ---------------------------------------------------------------------------- the cache format
#: Version of the cache file layout (a file of another version is recompiled, not read).
CACHE_FORMAT = "kbs-rules-npz/1"
#: The only classes a cache file may name: nothing else is ever constructed from one.
_CACHE_TYPES = {c.__name__: c for c in (CellClass, IllegalityRule, OptionClass, PreyMode, RewardComponent)}


class CacheFormatError(ValueError):
    """A compiled-rules cache file that is not one `save_rules` wrote (damaged, foreign or older)."""


def _encode(v, arrays: dict):
    if isinstance(v, (np.ndarray, np.generic)):
        key = f"a{len(arrays)}"
        arrays[key] = np.asarray(v)
        return {"$array": key} if isinstance(v, np.ndarray) else {"$scalar": key}
    if dataclasses.is_dataclass(v) and type(v).__name__ in _CACHE_TYPES:
        return {
            "$type": type(v).__name__,
            "fields": {f.name: _encode(getattr(v, f.name), arrays) for f in dataclasses.fields(v)},
        }
    if isinstance(v, tuple):
        return {"$tuple": [_encode(x, arrays) for x in v]}
    if isinstance(v, list):
        return [_encode(x, arrays) for x in v]
    if isinstance(v, dict):
        if not all(isinstance(k, str) for k in v):
            raise TypeError("a cached dict has non-string keys")
        return {"$dict": {k: _encode(x, arrays) for k, x in v.items()}}
    if v is None or isinstance(v, (bool, int, float, str)):
        return v
    raise TypeError(f"cannot cache a {type(v).__name__}")


def _decode(v, arrays):
    if isinstance(v, list):
        return [_decode(x, arrays) for x in v]
    if not isinstance(v, dict):
        return v
    if set(v) == {"$array"}:
        return arrays[v["$array"]]
    if set(v) == {"$scalar"}:
        return arrays[v["$scalar"]][()]
    if set(v) == {"$tuple"}:
        return tuple(_decode(x, arrays) for x in v["$tuple"])
    if set(v) == {"$dict"}:
        return {str(k): _decode(x, arrays) for k, x in v["$dict"].items()}
    if set(v) == {"$type", "fields"} and v["$type"] in _CACHE_TYPES:
        return _CACHE_TYPES[v["$type"]](**{k: _decode(x, arrays) for k, x in v["fields"].items()})
    raise CacheFormatError(f"unexpected entry {sorted(v)[:3]}")


def save_rules(rules: Rules, path: str | os.PathLike) -> None:
    """Write `rules` to `path` as a ``.npz``: the arrays, and the rest as JSON (bytes in ``meta``)."""
    arrays: dict = {}
    meta = {
        "format": CACHE_FORMAT,
        "rules": {f.name: _encode(getattr(rules, f.name), arrays) for f in dataclasses.fields(rules)},
    }
    buf = io.BytesIO()
    np.savez(buf, meta=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8), **arrays)
    with open(path, "wb") as f:
        f.write(buf.getvalue())


def load_rules(path: str | os.PathLike) -> Rules:
    """Read a `save_rules` file with ``allow_pickle=False``; CacheFormatError (or OSError) if it is not one."""
    try:
        with np.load(path, allow_pickle=False) as z:
            if not hasattr(z, "files") or "meta" not in z.files:
                raise CacheFormatError("not a compiled-rules archive")
            arrays = {k: z[k] for k in z.files if k != "meta"}
            meta = json.loads(z["meta"].tobytes().decode("utf-8"))
        if not isinstance(meta, dict) or meta.get("format") != CACHE_FORMAT:
            raise CacheFormatError(
                f"format {meta.get('format') if isinstance(meta, dict) else None!r}, not {CACHE_FORMAT}"
            )
        fields = {k: _decode(v, arrays) for k, v in meta["rules"].items()}
        return Rules(**fields)
    except CacheFormatError:
        raise
    except (ValueError, KeyError, TypeError, AttributeError, EOFError, zipfile.BadZipFile) as e:  # incl. JSON errors
        raise CacheFormatError(f"{type(e).__name__}: {e}") from None
