"""The grid's compiled tables, one builder for every user: where each action leads and which cells are
each cell's neighbours (:func:`grid_tables`, used by the game core and ``kbs.inquiry``), any compiled
cell class evaluated on grid states through them (:func:`cell_class_at`: a class that looks at its
neighbours or at the asking predator, as ``kbs.cell_expr`` compiles it), and distances in the action
ontology's own moves (used by the game core, guidance, the scripted policies and explanations).

Cells are flat indices ``r * W + c``; ``OFF = H * W`` stands for every cell outside the grid (a
boundary cannot be crossed, and an off-grid cell has no neighbours the game looks at).

A predator moves by the displacements of the action ontology's non-stay actions (``Rules.action_delta``):
with the paper's four moves the fewest moves between two cells is the Manhattan distance, with the
four diagonal moves added it is the Chebyshev distance, and with a 2-cell jump it is fewer still. The
table answers that for every displacement on an H x W grid, found by breadth-first search over the
moves, so no caller assumes a metric. It is the distance on the *empty* grid: other pieces are not
obstacles (they move), and a path may leave the grid's bounding box of the two cells but not the
grid's own size (displacements beyond ``(H-1, W-1)`` do not exist on it). That is exact when a shortest path
never has to step outside the grid, as with the shipped moves, diagonals or jumps added to them; a move set
without the unit moves (knight moves alone, say) can need a detour near the boundary that this table does not
see: :func:`check_move_distances` finds that by a search on the grid itself, and the game core refuses such
moves with a pair of cells that shows it. ``kbs.verify`` counts moves on the grid itself too (HermiT's
breadth-first search over the cells), so ``--verify`` holds the distance rewards against the true count.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .rules import CellClass, Rules

__all__ = [
    "CHECKED_CELLS",
    "GridTables",
    "cell_class_at",
    "check_move_distances",
    "grid_tables",
    "move_distance",
    "move_distance_table",
    "move_distances",
    "moves_distance_table",
    "moves_of",
    "occupancy_counts",
]


@dataclass(frozen=True)
class GridTables:
    """The flat-cell tables of one H x W grid under one game's actions and neighbourhood (read-only arrays)."""

    H: int
    W: int
    OFF: int  #: H * W: the index of "off the grid"
    act_target: np.ndarray  #: (H*W, A) int64: the cell each action leads to from each cell (OFF beyond the grid)
    nb: np.ndarray  #: (H*W, K) int64: each cell's neighbours in Rules.neighbour_offsets order (OFF beyond it)
    nb_ext: np.ndarray  #: (H*W + 1, K) int64: ``nb`` and a row of OFF for the off-grid cell (masked: no neighbours)


_GRID_TABLES: dict[tuple, GridTables] = {}


def _targets(H: int, W: int, deltas: np.ndarray) -> np.ndarray:
    HW = H * W
    rows, cols = np.divmod(np.arange(HW), W)
    r = rows[:, None] + deltas[None, :, 0]
    c = cols[:, None] + deltas[None, :, 1]
    off = (r < 0) | (r >= H) | (c < 0) | (c >= W)
    return np.where(off, HW, r * W + c).astype(np.int64)


def grid_tables(rules: Rules, H: int, W: int) -> GridTables:
    """The action-target and neighbour tables of an H x W grid under ``rules`` (cached per actions,
    neighbourhood and shape)."""
    H, W = int(H), int(W)
    delta = np.asarray(rules.action_delta, dtype=np.int64).reshape(-1, 2)
    offs = np.asarray(rules.neighbour_offsets, dtype=np.int64).reshape(-1, 2)
    key = (delta.tobytes(), offs.tobytes(), H, W)
    t = _GRID_TABLES.get(key)
    if t is None:
        act, nb = _targets(H, W, delta), _targets(H, W, offs)
        nb_ext = np.concatenate([nb, np.full((1, nb.shape[1]), H * W, dtype=np.int64)])
        for a in (act, nb, nb_ext):
            a.setflags(write=False)
        t = _GRID_TABLES[key] = GridTables(H=H, W=W, OFF=H * W, act_target=act, nb=nb, nb_ext=nb_ext)
    return t


def occupancy_counts(
    tables: GridTables,
    pred,
    prey=None,
    alive=None,
    width: int | None = None,
    counts: bool = True,
    need_prey: bool = True,
):
    """(B, width) predator and live-prey counts per flat cell (slot OFF and above stay 0) from flat cells
    ``pred`` (B, P) and ``prey`` (B, Q) with ``alive`` (B, Q) bool; ``width`` >= H*W + 1. With ``counts``
    False, bools (whether any stands there: enough for a class that does not count, and cheaper); with
    ``need_prey`` False the prey's are all 0."""
    pred = np.asarray(pred, dtype=np.int64)
    B = pred.shape[0]
    n = int(width or tables.OFF + 1)
    base = (np.arange(B, dtype=np.int64) * n)[:, None]
    if counts:
        pc = np.bincount((base + pred).ravel(), minlength=B * n).reshape(B, n)
    else:
        pc = np.zeros((B, n), dtype=bool)
        pc.reshape(-1)[(base + pred).ravel()] = True
    qc = np.zeros((B, n), dtype=np.int64 if counts else bool)
    if need_prey and prey is not None and np.shape(prey)[1]:
        prey = np.asarray(prey, dtype=np.int64)
        live = (base + prey)[np.asarray(alive, dtype=bool)] if alive is not None else (base + prey).ravel()
        if counts:
            qc = np.bincount(live, minlength=B * n).reshape(B, n)
        else:
            qc.reshape(-1)[live] = True
    return pc, qc


def cell_class_at(cls: CellClass, tables: GridTables, cells, pred_count, prey_count, asking=None) -> np.ndarray:
    """Whether flat ``cells`` (B, ...) int (``tables.OFF``: off the grid) of B grids are of the compiled cell
    class ``cls``: ``pred_count`` / ``prey_count`` (B, >= H*W + 1) how many predators and live prey stand
    on each cell (0 at OFF, :func:`occupancy_counts`); ``asking`` (broadcast to ``cells``) the flat cell of
    the predator whose option is asked about (st:AskingPredator), None when nobody asks. A class that looks
    at its neighbours counts them through ``tables.nb`` (an off-grid cell has none). Bool, ``cells``' shape."""
    cells = np.asarray(cells, dtype=np.int64)
    B, n = cells.shape[0], pred_count.shape[1]
    at = cells + (np.arange(B, dtype=np.int64) * n).reshape((B,) + (1,) * (cells.ndim - 1))  # one flat gather
    off = cells == tables.OFF
    pred = pred_count.reshape(-1)[at] if cls.needs_predators else None
    prey = prey_count.reshape(-1)[at] if cls.needs_prey else None
    if cls.local:
        return cls.holds(off, pred, prey)
    me = None if asking is None else np.broadcast_to(np.asarray(asking, dtype=np.int64), cells.shape)
    on = None if me is None else (cells == me)
    counts = []
    if cls.neighbours:
        nbc = tables.nb_ext[cells]  # (..., K)
        me_nb = None if me is None else me[..., None]
        for d in cls.neighbours:
            n = cell_class_at(d, tables, nbc, pred_count, prey_count, me_nb).sum(-1)
            counts.append(np.where(off, 0, n))  # an off-grid cell has no neighbours
    return cls.holds(off, pred, prey, on, counts)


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


#: the largest grid (cells) whose distance table `check_move_distances` holds against a search on the grid itself
CHECKED_CELLS = 400
_CHECKED: dict[tuple, str | None] = {}


def check_move_distances(rules: Rules, H: int, W: int) -> None:
    """Raise ValueError if the displacement table of :func:`move_distance_table` is not the fewest moves on the
    H x W grid itself for some pair of cells (a move set that needs a detour along the boundary, e.g. knight moves
    alone): the game's distance rewards, guidance and explanations would then count wrong. A breadth-first
    search from every cell at once on the grid (grids up to :data:`CHECKED_CELLS` cells; cached per moves and
    shape: 0.1 s for 20 x 20); the four unit moves, diagonals and jumps added to them all pass."""
    H, W = int(H), int(W)
    moves = moves_of(rules)
    key = (moves, H, W)
    if key not in _CHECKED:
        _CHECKED[key] = _distance_mismatch(moves, H, W) if H * W <= CHECKED_CELLS else None
    why = _CHECKED[key]
    if why:
        raise ValueError(why)


def _distance_mismatch(moves, H: int, W: int) -> str | None:
    HW = H * W
    table = moves_distance_table(moves, H, W)
    tgt = _targets(H, W, np.asarray(moves, dtype=np.int64).reshape(-1, 2))  # (HW, M), HW = off the grid
    dist = np.full((HW, HW), -1, dtype=np.int64)  # [source, cell]
    frontier = np.eye(HW, dtype=bool)
    dist[frontier] = 0
    step = 0
    while frontier.any():
        step += 1
        nxt = np.zeros((HW, HW + 1), dtype=bool)
        for m in range(tgt.shape[1]):
            nxt[:, tgt[:, m]] |= frontier  # each source's frontier cells moved by move m
        nxt = nxt[:, :HW] & (dist < 0)
        dist[nxt] = step
        frontier = nxt
    r, c = np.divmod(np.arange(HW), W)
    want = table[(H - 1 + r[None, :] - r[:, None]), (W - 1 + c[None, :] - c[:, None])]  # [source, cell]
    got = np.where(dist < 0, H + W, dist)
    bad = np.argwhere(want != got)
    if not len(bad):
        return None
    a, b = (int(x) for x in bad[0])
    a_rc, b_rc = divmod(a, W), divmod(b, W)
    on_grid = "no way" if dist[a, b] < 0 else f"{int(dist[a, b])} moves"
    by_table = "no way" if want[a, b] >= H + W else f"{int(want[a, b])} moves"
    return (
        f"the action ontology's moves {list(moves)} need detours along the boundary of a {H}x{W} grid: from "
        f"{a_rc} to {b_rc}: {on_grid} on the grid, {by_table} by displacement alone ({len(bad)} pairs of "
        "cells differ), so distances (the distance rewards, guidance, explanations) would be wrong; add the four "
        "unit moves (up, down, left, right) to the action ontology, or use a grid on which these moves agree"
    )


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
