"""The compiled game rules: plain numpy tables, no reasoner, no owlready2.

`kbs.compile` turns the reasoned ontologies into one `Rules` object; everything that runs
per step (the environment, the inquiry interface, the agents) reads only these tables.
`Rules` pickles, which is what the content-hash cache stores.

Conventions (shared with `rl`):
- A cell is ``(row, col)``; row 0 is the top row, so the action ``up`` has ``delta = (-1, 0)``.
- Actions are indexed in the order of their ``pursuit:actionIndex`` value in the action
  ontology; ``action_names[i]`` is the ``rdfs:label`` of action ``i``.

Step order (also stated in pursuit.owl and the README): predators move, conflicts
resolve, capture is checked, prey move.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: Cell predicates a legality or capture rule may refer to. Each names a state-ontology class
#: the compiler knows how to evaluate on a grid state.
CELL_OFF_GRID = "OffGridCell"  # outside the grid (a boundary cannot be crossed)
CELL_CONFLICT = "ConflictCell"  # in the grid and occupied by a predator
CELL_OCCUPIED = "OccupiedCell"  # in the grid and occupied by any agent
CELL_PREY = "PreyCell"  # in the grid and occupied by a prey
CELL_PREDICATES = (CELL_OFF_GRID, CELL_CONFLICT, CELL_OCCUPIED, CELL_PREY)

#: What happens when two or more predators choose the same free cell in one step.
CONFLICT_ALL_STAY = "AllContendersStay"
CONFLICT_RANDOM_WINNER = "RandomWinner"


@dataclass(frozen=True)
class IllegalityRule:
    """One rule that makes an action illegal: `applies_to[a]` and target cell is `cell`."""

    name: str  #: local name of the rule class in pursuit.owl, e.g. "ConflictBlockedOption"
    iri: str  #: full IRI of the rule class
    label: str  #: rdfs:label, for explanations
    cell: str  #: one of CELL_PREDICATES: the target cell's class that blocks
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
    #: cell of a live prey that no other predator holds; 0 on one)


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
    conflict_resolution: str  #: CONFLICT_ALL_STAY or CONFLICT_RANDOM_WINNER
    # --- capture ---
    capture_blocking: tuple[str, ...]  #: cell predicates that block a prey's neighbour (OffGridCell, ConflictCell)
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

    @property
    def n_actions(self) -> int:
        return len(self.action_names)

    def action_index(self, name: str) -> int:
        try:
            return self.action_names.index(name)
        except ValueError:
            raise KeyError(f"unknown action {name!r}; the action ontology defines {list(self.action_names)}") from None

    def reward_value(self, event: str) -> float:
        """Sum of the values of all reward components triggered by `event`."""
        return float(sum(r.value for r in self.rewards if r.event == event))
