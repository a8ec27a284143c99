"""Distances on the grid in the action ontology's own moves: one table, used by the game core, guidance,
the scripted policies and explanations.

A predator moves by the displacements of the action ontology's non-stay actions (``Rules.action_delta``):
with the paper's four moves the fewest moves between two cells is the Manhattan distance, with the
four diagonal moves added it is the Chebyshev distance, and with a 2-cell jump it is fewer still. The
table answers that for every displacement on an H x W grid, found by breadth-first search over the
moves, so no caller assumes a metric. It is the distance on the *empty* grid: other pieces are not
obstacles (they move), and a path may leave the grid's bounding box of the two cells but not the
grid's own size (displacements beyond ``(H-1, W-1)`` do not exist on it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .rules import CELL_CONFLICT, CELL_OCCUPIED, CELL_OFF_GRID, CELL_PREDICATES, CELL_PREY, Rules

__all__ = ["CELL_CLASSES", "CellClass", "cell_class", "move_distance", "move_distance_table"]


@dataclass(frozen=True)
class CellClass:
    """What one cell class of the state ontology means on a grid state, in the building blocks the
    compiler can evaluate: the cells outside the grid, or the grid cells occupied by at least one
    agent of the given kinds. The one definition every evaluator uses (``kbs.inquiry``, the batched
    core and its compiled loops, explanations); each of them looks up the occupancy its own way and
    asks :meth:`holds`."""

    name: str  #: the class's local name in the state ontology, e.g. "ConflictCell"
    off_grid: bool  #: True: the cells outside the grid (st:OffGridCell); False: grid cells
    occupants: tuple[str, ...] = ()  #: grid cells holding an agent of one of these kinds ("predator", "prey")

    @property
    def needs_predators(self) -> bool:
        return "predator" in self.occupants

    @property
    def needs_prey(self) -> bool:
        return "prey" in self.occupants

    def holds(self, off, predator=None, prey=None):
        """Whether cells are of this class, from bool arrays (or bools) of the same shape: ``off`` the cell
        is outside the grid, ``predator`` / ``prey`` a (live) one stands on it (None where this class does
        not look at it)."""
        if self.off_grid:
            return off
        hit = None
        for kind, there in (("predator", predator), ("prey", prey)):
            if kind in self.occupants:
                if there is None:
                    raise ValueError(f"{self.name} needs to know where the {kind} are")
                hit = there if hit is None else np.logical_or(hit, there)
        if hit is None:  # a grid class with no occupant kind: no cell (not one of CELL_CLASSES)
            return np.zeros_like(off, dtype=bool)
        return np.logical_and(np.logical_not(off), hit)  # arrays, or numpy bools for single cells


#: The cell classes the compiler knows, by local name (kbs.rules.CELL_PREDICATES).
CELL_CLASSES: dict[str, CellClass] = {
    CELL_OFF_GRID: CellClass(CELL_OFF_GRID, off_grid=True),
    CELL_CONFLICT: CellClass(CELL_CONFLICT, off_grid=False, occupants=("predator",)),
    CELL_OCCUPIED: CellClass(CELL_OCCUPIED, off_grid=False, occupants=("predator", "prey")),
    CELL_PREY: CellClass(CELL_PREY, off_grid=False, occupants=("prey",)),
}
assert tuple(CELL_CLASSES) == CELL_PREDICATES


def cell_class(name: str, what: str = "a rule") -> CellClass:
    """The :class:`CellClass` named ``name``; a ValueError that lists the known ones otherwise."""
    try:
        return CELL_CLASSES[name]
    except KeyError:
        raise ValueError(
            f"{what} refers to the cell class {name!r}, which the compiler cannot evaluate; "
            f"known cell classes: {', '.join(CELL_CLASSES)}"
        ) from None


_TABLES: dict[tuple, np.ndarray] = {}


def move_distance_table(rules: Rules, H: int, W: int) -> np.ndarray:
    """(2H-1, 2W-1) float64, read-only: the fewest moves for each displacement (drow, dcol), at
    ``[H - 1 + drow, W - 1 + dcol]``, on an empty H x W grid; ``H + W`` where no sequence of the
    ontology's moves reaches it. Cached per (moves, H, W)."""
    H, W = int(H), int(W)
    moves = tuple((int(d[0]), int(d[1])) for d, st in zip(rules.action_delta, rules.is_stay) if not st)
    key = (moves, H, W)
    table = _TABLES.get(key)
    if table is None:
        dist = np.full((2 * H - 1, 2 * W - 1), -1, dtype=np.int64)
        dist[H - 1, W - 1] = 0
        frontier = [(H - 1, W - 1)]
        while frontier:
            nxt = []
            for r, c in frontier:
                for dr, dc in moves:
                    rr, cc = r + dr, c + dc
                    if 0 <= rr < 2 * H - 1 and 0 <= cc < 2 * W - 1 and dist[rr, cc] < 0:
                        dist[rr, cc] = dist[r, c] + 1
                        nxt.append((rr, cc))
            frontier = nxt
        table = dist.astype(np.float64)
        table[dist < 0] = H + W
        table.setflags(write=False)
        _TABLES[key] = table
    return table


def move_distance(rules: Rules, shape, a, b) -> int:
    """The fewest of the ontology's moves from cell ``a`` to cell ``b`` on an empty grid of ``shape``."""
    H, W = int(shape[0]), int(shape[1])
    table = move_distance_table(rules, H, W)
    return int(table[H - 1 + int(b[0]) - int(a[0]), W - 1 + int(b[1]) - int(a[1])])
