"""The inquiry interface: what agents ask the knowledge base, answered from compiled tables.

Every function here is batched over many grids at once and never calls the reasoner;
`kbs.verify` asks HermiT the same questions about concrete states, and the tests prove the
answers agree.

State arrays (all numpy, batch first):
- ``predators``: (B, P, 2) int, each predator's (row, col)
- ``prey``: (B, Q, 2) int, each prey's (row, col)
- ``prey_alive``: (B, Q) bool, False once captured (a captured prey no longer occupies a cell)
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence

import numpy as np

from .grid import cell_class_at, grid_tables, occupancy_counts
from .rules import CELL_CONFLICT_FREE, Rules


def _as_state(predators, prey=None, prey_alive=None):
    predators = np.asarray(predators, dtype=np.int64)
    if predators.ndim == 2:  # one grid
        predators = predators[None]
    B = predators.shape[0]
    if prey is None:
        prey = np.zeros((B, 0, 2), dtype=np.int64)
    prey = np.asarray(prey, dtype=np.int64)
    if prey.ndim == 2:
        prey = prey[None]
    if prey_alive is None:
        prey_alive = np.ones(prey.shape[:2], dtype=bool)
    prey_alive = np.asarray(prey_alive, dtype=bool)
    if prey_alive.ndim == 1:
        prey_alive = prey_alive[None]
    return predators, prey, prey_alive


def occupancy(shape: tuple[int, int], predators, prey=None, prey_alive=None):
    """Counts of predators and of live prey per cell: two (B, H, W) int8 arrays."""
    predators, prey, prey_alive = _as_state(predators, prey, prey_alive)
    H, W = shape
    B, P, _ = predators.shape
    pred_count = np.zeros((B, H * W), dtype=np.int8)
    flat = predators[..., 0] * W + predators[..., 1]
    np.add.at(pred_count, (np.repeat(np.arange(B), P), flat.ravel()), 1)
    prey_count = np.zeros((B, H * W), dtype=np.int8)
    if prey.shape[1]:
        Q = prey.shape[1]
        flatq = prey[..., 0] * W + prey[..., 1]
        np.add.at(prey_count, (np.repeat(np.arange(B), Q), flatq.ravel()), prey_alive.ravel().astype(np.int8))
    return pred_count.reshape(B, H, W), prey_count.reshape(B, H, W)


def _flat(shape, cells) -> np.ndarray:
    """Flat cell indices ``r * W + c`` of (..., 2) cells, ``H * W`` (kbs.grid's OFF) where off the grid."""
    H, W = shape
    r, c = cells[..., 0], cells[..., 1]
    off = (r < 0) | (r >= H) | (c < 0) | (c >= W)
    return np.where(off, H * W, r * W + c).astype(np.int64)


def _counts(rules: Rules, shape, predators, prey, prey_alive, names):
    """The grid tables (kbs.grid) and the (B, H*W + 1) predator and live-prey occupancy per flat cell that the
    cell classes `names` need (counts only where one tells one occupant from two)."""
    tables = grid_tables(rules, shape[0], shape[1])
    classes = [rules.cell_class(n) for n in names]
    need_prey = any(c.needs_prey for c in classes)
    pc, qc = occupancy_counts(
        tables,
        _flat(shape, predators),
        _flat(shape, prey) if need_prey else None,
        prey_alive,
        counts=any(c.needs_counts for c in classes),
        need_prey=need_prey,
    )
    return tables, pc, qc


def cell_predicates(
    rules: Rules, shape: tuple[int, int], pred_count: np.ndarray, prey_count: np.ndarray, rows, cols, asking=None
):
    """Evaluate every compiled cell class (``rules.cell_classes``) at cells (rows, cols) (any shape,
    batch-first, may be off grid) from the (B, H, W) counts of :func:`occupancy`; ``asking`` (..., 2)
    broadcast to `rows`: the cell of the predator whose option is asked about (st:AskingPredator; None:
    nobody asks). Returns a dict class-name -> bool array of the shape of `rows`.
    """
    H, W = shape
    tables = grid_tables(rules, H, W)
    B = pred_count.shape[0]
    pc = np.zeros((B, H * W + 1), dtype=np.int64)
    qc = np.zeros((B, H * W + 1), dtype=np.int64)
    pc[:, : H * W] = pred_count.reshape(B, -1)
    qc[:, : H * W] = prey_count.reshape(B, -1)
    cells = _flat(shape, np.stack(np.broadcast_arrays(rows, cols), axis=-1))
    me = None if asking is None else _flat(shape, np.asarray(asking))
    # one meaning: each class's compiled table, evaluated on the grid by kbs.grid
    return {name: cell_class_at(cls, tables, cells, pc, qc, me) for name, cls in rules.cell_classes.items()}


def legal_action_mask(rules: Rules, shape: tuple[int, int], predators, prey=None, prey_alive=None) -> np.ndarray:
    """Legal actions of every predator in every grid: (B, P, A) bool.

    An action is illegal when any illegality rule of the ontology applies to it and its target
    cell belongs to that rule's blocking class (off the grid; a ConflictCell, i.e. occupied by
    a predator; any class compiled from its expression, which may look at the target's neighbours
    and at the asking predator: the one whose action it is).
    """
    predators, prey, prey_alive = _as_state(predators, prey, prey_alive)
    tables, pc, qc = _counts(rules, shape, predators, prey, prey_alive, [r.cell for r in rules.illegality_rules])
    own = _flat(shape, predators)  # (B, P)
    target = tables.act_target[own]  # (B, P, A): kbs.grid's one action-target table
    legal = np.ones(target.shape, dtype=bool)
    for rule in rules.illegality_rules:
        cls = rules.cell_class(rule.cell)
        legal &= ~(cell_class_at(cls, tables, target, pc, qc, own[:, :, None]) & rule.applies_to)
    return legal


def illegality_reasons(rules: Rules, shape, predators, prey=None, prey_alive=None) -> np.ndarray:
    """(B, P, A, R) bool: which illegality rule (in `rules.illegality_rules` order) blocks each action."""
    predators, prey, prey_alive = _as_state(predators, prey, prey_alive)
    tables, pc, qc = _counts(rules, shape, predators, prey, prey_alive, [r.cell for r in rules.illegality_rules])
    own = _flat(shape, predators)
    target = tables.act_target[own]
    hits = [
        cell_class_at(rules.cell_class(r.cell), tables, target, pc, qc, own[:, :, None]) & r.applies_to
        for r in rules.illegality_rules
    ]
    return np.stack(hits, axis=-1) if hits else np.zeros(target.shape + (0,), dtype=bool)


def conflict_free_cells(rules: Rules, shape, predators, prey=None, prey_alive=None) -> np.ndarray:
    """Cells each predator may stand on without conflict: (B, P, H, W) bool.

    A cell is conflict-free for predator p when it is a st:ConflictFreeCell (compiled from its class
    expression: by default a grid cell no predator occupies) counting its occupants other than p, so
    p's own cell is free for p. The compiler checks that the class agrees with st:GridCell's capacity
    (kbs.compile: at most that many predators, and a live prey only where a prey may share a cell).
    """
    predators, prey, prey_alive = _as_state(predators, prey, prey_alive)
    pred_count, prey_count = occupancy(shape, predators, prey, prey_alive)
    B, P, _ = predators.shape
    others = pred_count[:, None, :, :].repeat(P, axis=1).astype(np.int16)  # (B, P, H, W)
    bi = np.arange(B)[:, None]
    pi = np.arange(P)[None, :]
    others[bi, pi, predators[..., 0], predators[..., 1]] -= 1
    free = rules.cell_class(CELL_CONFLICT_FREE, "kbs.inquiry.conflict_free_cells")
    return free.holds(np.zeros(others.shape, dtype=bool), others, prey_count[:, None])


def shortest_path(
    rules: Rules,
    shape,
    predators,
    prey,
    agent: int,
    target: tuple[int, int],
    prey_alive=None,
    blocked_extra: Sequence[tuple[int, int]] = (),
) -> list[tuple[int, int]] | None:
    """Shortest conflict-free path of one predator to `target` in one grid, by breadth-first search.

    Uses the action ontology's displacements as the moves, and the cells that are conflict-free
    for `agent` now (other predators are obstacles). Returns the list of cells from the agent's
    cell to `target` (both included), or None if the target cannot be reached.
    """
    predators, prey, prey_alive = _as_state(predators, prey, prey_alive)
    if predators.shape[0] != 1:
        raise ValueError("shortest_path answers for one grid; pass (P, 2) predators")
    H, W = shape
    free = conflict_free_cells(rules, shape, predators, prey, prey_alive)[0, agent].copy()
    for r, c in blocked_extra:
        free[r, c] = False
    start = (int(predators[0, agent, 0]), int(predators[0, agent, 1]))
    target = (int(target[0]), int(target[1]))
    if not (0 <= target[0] < H and 0 <= target[1] < W) or not free[target]:
        return None
    moves = [tuple(int(x) for x in d) for d, s in zip(rules.action_delta, rules.is_stay) if not s]
    parent: dict[tuple[int, int], tuple[int, int] | None] = {start: None}
    queue = deque([start])
    while queue:
        cell = queue.popleft()
        if cell == target:
            path = []
            step: tuple[int, int] | None = cell
            while step is not None:
                path.append(step)
                step = parent[step]
            return path[::-1]
        for dr, dc in moves:
            nxt = (cell[0] + dr, cell[1] + dc)
            if 0 <= nxt[0] < H and 0 <= nxt[1] < W and nxt not in parent and free[nxt]:
                parent[nxt] = cell
                queue.append(nxt)
    return None


def distance_map(rules: Rules, shape, free: np.ndarray, target: tuple[int, int]) -> np.ndarray:
    """Breadth-first move distances from every cell to `target` over `free` cells (H, W) int; -1 = unreachable."""
    H, W = shape
    dist = np.full((H, W), -1, dtype=np.int64)
    if not free[target]:
        return dist
    moves = [tuple(int(x) for x in d) for d, s in zip(rules.action_delta, rules.is_stay) if not s]
    dist[target] = 0
    queue = deque([target])
    while queue:
        r, c = queue.popleft()
        for dr, dc in moves:
            # reverse move: which cells reach (r, c) with this move
            pr, pc = r - dr, c - dc
            if 0 <= pr < H and 0 <= pc < W and dist[pr, pc] < 0 and free[pr, pc]:
                dist[pr, pc] = dist[r, c] + 1
                queue.append((pr, pc))
    return dist


def class_path(rules: Rules, term: str) -> list[str]:
    """The class path of a term up to its root: ``right ⊑ HorizontalMove ⊑ Move ⊑ Action``.

    `term` is an action label (``right``), a local name of an individual or of a class.
    Follows the first named superclass at each level (the ontologies keep single inheritance
    for these hierarchies).
    """
    if term in rules.action_names:
        return [term, *rules.action_classes[rules.action_names.index(term)]]
    if term not in rules.class_parents:
        raise KeyError(f"{term!r} is not an action, individual or class of the ontologies")
    path = [term]
    seen = {term}
    while rules.class_parents.get(path[-1]):
        parent = rules.class_parents[path[-1]][0]
        if parent in seen:
            break
        seen.add(parent)
        path.append(parent)
    return path


def capture_mask(rules: Rules, shape, predators, prey, prey_alive=None) -> np.ndarray:
    """(B, Q) bool: live prey with no empty neighbouring cell (pu:CapturedPrey).

    Every neighbour under the ontology's neighbourhood must be a capture-blocking cell
    (by default: off the grid, or occupied by a predator). A predator on the prey's own cell
    does not matter. Nobody is the asking predator here.
    """
    predators, prey, prey_alive = _as_state(predators, prey, prey_alive)
    tables, pc, qc = _counts(rules, shape, predators, prey, prey_alive, rules.capture_blocking)
    nb = tables.nb[_flat(shape, prey)]  # (B, Q, K): kbs.grid's one neighbour table
    blocked = np.zeros(nb.shape, dtype=bool)
    for name in rules.capture_blocking:
        blocked |= cell_class_at(rules.cell_class(name), tables, nb, pc, qc)
    return blocked.all(axis=-1) & prey_alive
