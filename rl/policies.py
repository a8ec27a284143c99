"""Scripted predator policies on the batched core, and the capture upper bound of a task.

A policy is a callable ``policy(core, rng) -> actions`` returning a (B, P) int64 array for the
state of a :class:`rl.core.PursuitCore`; ``rng`` is a numpy Generator (policies that need no
randomness ignore it). The answers to "what may I do" and "how do I get there" come from the
inquiry interface (`kbs.inquiry`): the legal-action mask, the conflict-free cells and
breadth-first distance maps over them.

- :func:`random_policy`: uniform over each predator's legal actions.
- :func:`greedy_chase`: each predator goes for a cell that must be blocked to capture its nearest
  live prey (distinct cells for predators chasing the same prey) along a shortest conflict-free
  path, and stays once there.
- :func:`capture_upper_bound`: which prey cells can be captured at all by n predators.
"""

from __future__ import annotations

from itertools import permutations

import numpy as np

from kbs import inquiry
from kbs.rules import Rules

__all__ = ["random_policy", "greedy_chase", "capture_upper_bound", "blocking_cells"]


def random_policy(core, rng: np.random.Generator) -> np.ndarray:
    """Uniformly random legal actions, (B, P) int64.

    A predator with no legal action (boxed in) plays the ontology's stay action, or, when the
    action ontology has none, action 0: every action is illegal then, and the game carries an
    illegal action out as keeping the cell, so either way it keeps its cell.
    """
    mask = core.action_mask
    keys = rng.random(mask.shape)
    keys[~mask] = -1.0
    actions = keys.argmax(-1)  # boxed in (all keys -1): action 0
    stay = _stay_index(core.rules)
    if stay is not None and not mask.any(-1).all():
        actions = np.where(mask.any(-1), actions, stay)
    return actions.astype(np.int64)


def _stay_index(rules: Rules) -> int | None:
    """The first stay action's index, or None when the action ontology defines no stay."""
    stays = np.flatnonzero(rules.is_stay)
    return int(stays[0]) if len(stays) else None


# ------------------------------------------------------------------ geometry helpers
_DIST_CACHE: dict = {}


def _empty_grid_distance(rules: Rules, shape, cell) -> np.ndarray:
    """Move distances to `cell` on the empty grid (kbs.inquiry.distance_map), memoized."""
    key = (rules.action_delta.tobytes(), rules.is_stay.tobytes(), tuple(shape), tuple(cell))
    d = _DIST_CACHE.get(key)
    if d is None:
        if len(_DIST_CACHE) > 200_000:
            _DIST_CACHE.clear()
        d = inquiry.distance_map(rules, tuple(shape), np.ones(shape, dtype=bool), tuple(cell))
        d.setflags(write=False)
        _DIST_CACHE[key] = d
    return d


def blocking_cells(rules: Rules, shape, cell) -> list[tuple[int, int]]:
    """The neighbour cells of a prey at `cell` that predators must block to capture it.

    A neighbour needs a predator unless the grid alone blocks it: every neighbour under
    ``rules.neighbour_offsets`` that is not off the grid, when off-grid cells count as blocking
    (a class in ``rules.capture_blocking`` that holds off-grid cells, as compiled); otherwise every neighbour, and off-grid ones
    can never be blocked.
    """
    H, W = shape
    out = []
    for dr, dc in np.asarray(rules.neighbour_offsets).tolist():
        r, c = cell[0] + dr, cell[1] + dc
        if 0 <= r < H and 0 <= c < W:
            out.append((r, c))
        elif not any(rules.cell_class(b).off_grid for b in rules.capture_blocking):
            out.append((r, c))  # off grid and not blocking: this prey cannot be captured
    return out


def _assign(costs: np.ndarray) -> list[int]:
    """Rows (predators) to distinct columns (cells) minimizing total then maximum cost.

    Exhaustive for small problems (first best in lexicographic order), greedy otherwise.
    Returns the column per row (-1: none left for it).
    """
    n, m = costs.shape
    if n == 0:
        return []
    if m == 0:
        return [-1] * n
    c = costs.tolist()
    if n <= 5 and m <= 8:
        best, best_key = None, None
        if n <= m:  # every row gets a column
            for cols in permutations(range(m), n):
                vals = [c[r][cols[r]] for r in range(n)]
                key = (sum(vals), max(vals))
                if best_key is None or key < best_key:
                    best, best_key = list(cols), key
            return best
        for rows in permutations(range(n), m):  # every column gets a row; the rest get none
            vals = [c[rows[j]][j] for j in range(m)]
            key = (sum(vals), max(vals))
            if best_key is None or key < best_key:
                best, best_key = rows, key
        out = [-1] * n
        for j, r in enumerate(best):
            out[r] = j
        return out
    out = [-1] * n
    used_r, used_c = set(), set()
    for flat in np.argsort(costs, axis=None, kind="stable"):
        r, col = divmod(int(flat), m)
        if r in used_r or col in used_c:
            continue
        out[r] = col
        used_r.add(r)
        used_c.add(col)
        if len(used_r) == min(n, m):
            break
    return out


def _hold(stay, legal_mask, here, free, claimed, delta) -> tuple[int, tuple[int, int]]:
    """(action, cell it enters) of a predator that would stay: the stay action, or, with no stay action, its
    first legal action into a conflict-free cell not claimed (else its first legal action); boxed in, action 0
    (illegal, so carried out as keeping the cell)."""
    if stay is not None:
        return stay, here
    legal = np.flatnonzero(legal_mask)
    if not len(legal):
        return 0, here
    H, W = free.shape
    pick = int(legal[0])
    for a in legal:
        r, c = here[0] + int(delta[a, 0]), here[1] + int(delta[a, 1])
        if 0 <= r < H and 0 <= c < W and free[r, c] and (r, c) not in claimed and (r, c) != here:
            pick = int(a)
            break
    r, c = here[0] + int(delta[pick, 0]), here[1] + int(delta[pick, 1])
    return pick, ((r, c) if 0 <= r < H and 0 <= c < W else here)


def greedy_chase(core, rng: np.random.Generator | None = None, given: np.ndarray | None = None) -> np.ndarray:
    """Each predator heads for a distinct blocking cell of its nearest live prey and stays there.

    Per grid: each predator picks the live prey nearest to it (move distance on the empty grid);
    the predators chasing one prey are assigned distinct cells among the prey's blocking cells
    (:func:`blocking_cells`) by least total distance; predators left without a cell head for the
    prey's own cell. Each predator then takes a legal action (``core.action_mask``) that shortens
    its distance to its cell over the cells conflict-free for it
    (``kbs.inquiry.conflict_free_cells`` + ``kbs.inquiry.distance_map``), never into a cell an
    earlier predator of the same grid is about to enter; it stays when it is there or stuck.

    When the action ontology has no stay action a predator cannot choose to stay: where it would
    stay it takes its first legal action into a conflict-free cell no earlier predator is entering
    (else its first legal action); boxed in (nothing legal) it plays action 0, which the game
    carries out as keeping its cell, as it does every illegal action.

    `given` (B, P) int, optional: actions already chosen for some predators (-1 elsewhere, e.g.
    a learner's); they are kept, and the cells they enter are avoided by the others.
    """
    rules = core.rules
    shape = core.shape
    H, W = shape
    B, P = core.B, core.P
    stay = _stay_index(rules)
    actions = np.full((B, P), 0 if stay is None else stay, dtype=np.int64)
    pred, prey, alive = core.predators, core.prey, core.prey_alive
    mask = core.action_mask
    free_all = inquiry.conflict_free_cells(rules, shape, pred, prey, alive)  # (B, P, H, W)
    delta = np.asarray(rules.action_delta)
    for b in range(B):
        if core.done[b] or not alive[b].any():
            continue
        live = np.flatnonzero(alive[b])
        pcells = [tuple(int(x) for x in pred[b, p]) for p in range(P)]
        # nearest live prey of each predator
        dist_to_prey = {q: _empty_grid_distance(rules, shape, tuple(prey[b, q])) for q in live}

        def d_of(dm, cell):
            v = dm[cell]
            return v if v >= 0 else 10**6

        chosen = {}
        for p in range(P):
            q = min(live, key=lambda q: (d_of(dist_to_prey[q], pcells[p]), q))
            chosen.setdefault(q, []).append(p)
        targets = {}
        for q, group in chosen.items():
            qcell = tuple(int(x) for x in prey[b, q])
            cells = [c for c in blocking_cells(rules, shape, qcell) if 0 <= c[0] < H and 0 <= c[1] < W]
            costs = np.array(
                [[d_of(_empty_grid_distance(rules, shape, c), pcells[p]) for c in cells] for p in group], dtype=np.int64
            ).reshape(len(group), len(cells))
            for p, col in zip(group, _assign(costs)):
                targets[p] = cells[col] if col >= 0 else qcell
        claimed = set()
        planned = range(P)
        if given is not None:
            planned = [p for p in range(P) if given[b, p] < 0]
            for p in range(P):
                if given[b, p] >= 0:
                    a = int(given[b, p])
                    actions[b, p] = a
                    r, c = pcells[p][0] + delta[a, 0], pcells[p][1] + delta[a, 1]
                    moves = mask[b, p, a] and 0 <= r < H and 0 <= c < W
                    claimed.add((int(r), int(c)) if moves else pcells[p])

        for p in planned:
            here, goal = pcells[p], targets[p]
            free = free_all[b, p].copy()
            for c in claimed:
                free[c] = False
            free[here] = True
            if here == goal:
                actions[b, p], cell = _hold(stay, mask[b, p], here, free, claimed, delta)
                claimed.add(cell)
                continue
            best = None
            if free[goal]:
                dist = inquiry.distance_map(rules, shape, free, goal)
                d_here = dist[here]
                if d_here > 0:
                    for a in np.flatnonzero(mask[b, p]):
                        r, c = here[0] + delta[a, 0], here[1] + delta[a, 1]
                        if 0 <= r < H and 0 <= c < W and dist[r, c] == d_here - 1 and (r, c) not in claimed:
                            best = int(a)
                            break
            if best is None:  # goal unreachable now: get closer on the empty grid if a legal move does
                dm = _empty_grid_distance(rules, shape, goal)
                d_here = d_of(dm, here)
                for a in np.flatnonzero(mask[b, p]):
                    r, c = here[0] + delta[a, 0], here[1] + delta[a, 1]
                    if 0 <= r < H and 0 <= c < W and free[r, c] and (r, c) not in claimed and d_of(dm, (r, c)) < d_here:
                        best = int(a)
                        break
            if best is None:
                actions[b, p], cell = _hold(stay, mask[b, p], here, free, claimed, delta)
                claimed.add(cell)
                continue
            actions[b, p] = best
            claimed.add((int(here[0] + delta[best, 0]), int(here[1] + delta[best, 1])))
    return actions


def capture_upper_bound(rules: Rules, shape, n_predators: int, prey_cells=None, max_steps=None):
    """Which fixed-prey cells can be captured at all: returns (capturable (H, W) bool, fraction).

    A prey standing still at a cell is capturable only if every cell that must be blocked
    (:func:`blocking_cells`) is in the grid and they number at most `n_predators`. Reachability
    within the step limit (`max_steps`; default ``rules.step_limit``; 0 = no limit) binds
    only through the first step: capture is checked after the predators' first move, and random
    starts may put predators on the blocking cells already, so any limit of at least one step
    leaves every such cell reachable. Other prey are not counted as blockers.

    `prey_cells` restricts the question to some cells (default: every cell); the fraction is over
    those cells.
    """
    H, W = shape
    if max_steps is None:
        max_steps = rules.step_limit
    cells = (
        [(r, c) for r in range(H) for c in range(W)]
        if prey_cells is None
        else [(int(r), int(c)) for r, c in prey_cells]
    )
    out = np.zeros((H, W), dtype=bool)
    if max_steps is not None and max_steps < 0:
        raise ValueError(f"max_steps must be None or non-negative, got {max_steps}")
    for cell in cells:
        if not (0 <= cell[0] < H and 0 <= cell[1] < W):
            raise ValueError(f"prey cell {cell} is outside the {H}x{W} grid")
        need = blocking_cells(rules, shape, cell)
        in_grid = all(0 <= r < H and 0 <= c < W for r, c in need)
        out[cell] = in_grid and len(need) <= n_predators
    if not cells:
        return out, 0.0
    rows, cols = np.array(cells).T
    return out, float(out[rows, cols].mean())
