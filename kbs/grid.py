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

import numpy as np

from .rules import Rules

__all__ = ["move_distance", "move_distance_table", "move_distances", "moves_distance_table", "moves_of"]


_TABLES: dict[tuple, np.ndarray] = {}
_INT_TABLES: dict[tuple, np.ndarray] = {}


def move_distance_table(rules: Rules, H: int, W: int) -> np.ndarray:
    """(2H-1, 2W-1) float64, read-only: the fewest moves for each displacement (drow, dcol), at
    ``[H - 1 + drow, W - 1 + dcol]``, on an empty H x W grid; ``H + W`` where no sequence of the
    ontology's moves reaches it. Cached per (moves, H, W)."""
    return moves_distance_table(moves_of(rules), H, W)


def moves_of(rules: Rules) -> tuple[tuple[int, int], ...]:
    """The (drow, dcol) displacements of the action ontology's non-stay actions."""
    delta = np.asarray(rules.action_delta).reshape(-1, 2)[~np.asarray(rules.is_stay, dtype=bool)]
    return tuple((a, b) for a, b in delta.tolist())


def moves_distance_table(moves, H: int, W: int) -> np.ndarray:
    """:func:`move_distance_table` for these (drow, dcol) moves (a record's vocabulary keeps them, not the rules)."""
    H, W = int(H), int(W)
    moves = tuple((int(a), int(b)) for a, b in moves if (int(a), int(b)) != (0, 0))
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


def move_distances(rules: Rules | None, shape, d) -> np.ndarray:
    """int64 array: the fewest of the ontology's moves for each displacement ``d`` (..., 2) (drow, dcol)
    on an empty grid of ``shape``; the Manhattan distance (the paper's four moves) when ``rules`` is None
    (a record whose rules are not known). Displacements beyond the grid's size are clipped to its edge."""
    d = np.asarray(d, dtype=np.int64)
    if rules is None:
        return np.abs(d).sum(-1)
    H, W = int(shape[0]), int(shape[1])
    key = (moves_of(rules), H, W)
    table = _INT_TABLES.get(key)
    if table is None:  # the int64 copy once per (moves, shape): this runs on every training step
        table = _INT_TABLES[key] = moves_distance_table(key[0], H, W).astype(np.int64)
    return table[np.clip(H - 1 + d[..., 0], 0, 2 * H - 2), np.clip(W - 1 + d[..., 1], 0, 2 * W - 2)]
