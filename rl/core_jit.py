"""Compiled (numba) twins of per-step computations of :class:`rl.core.PursuitCore`.

Each step the core computes, for every predator and every neighbour cell of every prey, whether
the cell already blocks the capture and how many moves away the nearest cell the predator could
still fill is: the ``prey_neighbours`` observation fields and the ``blocking_distance`` reward.
In numpy that is some forty array operations on arrays of a dozen entries (``(n, P, Q, K)``), whose
per-call cost is most of a small batch's step; here it is one loop. So are the step's other loops
over a few cells: the legal-action mask (``legal_mask``), the capture check (``captured_prey``) and
the prey's moves (``move_prey``, from the random keys the core drew, in the same order), each for the
rules whose cell classes are all local (one cell's predator and prey counts: every shipped rule;
``kbs.rules.CellClass.local``); other classes keep the numpy path.

The meaning stays in ``rl/core.py``: these kernels take the core's own tables (neighbour cells,
the move-distance table, which cell predicates block a capture) and do the same integer lookups
and the same float64 divisions and float32 casts as ``PursuitCore._prey_blocked``,
``_free_cells``, ``_prey_neighbour_fields``, ``_compute_mask``, the capture of ``step`` and
``_move_prey`` and ``_observe``, in the same order (first neighbour on ties), so
the results are the same bit for bit (``tests/rl/test_rl_core.py`` runs both paths on random
states of odd shapes). ``rl.core.USE_JIT = False`` keeps the numpy path.
"""

from __future__ import annotations

import numba
import numpy as np

_jit = numba.njit(cache=True, nogil=True)
# (module-level functions: numba's disk cache finds a kernel that calls another only when both are
# module globals; compiled inside a function, every process compiled them again and added a cache file)


@_jit
def nearest_free_cell(pred, prey, alive, nb, off_cell, dist, H, W, b, p, q):  # pragma: no cover
    # the move distance from predator p to the nearest neighbour cell of prey q it could still
    # fill (on the grid, held by no other predator; inf if none or the prey is captured), and that
    # cell's neighbour index (-1 when none): PursuitCore._free_cells + argmin over k
    K = nb.shape[1]
    best = np.inf
    arg = -1
    if not alive[b, q]:
        return best, arg
    pr, pc = pred[b, p] // W, pred[b, p] % W
    for k in range(K):
        cell = nb[prey[b, q], k]
        if cell == off_cell:
            continue
        held = False
        for j in range(pred.shape[1]):
            if j != p and pred[b, j] == cell:
                held = True
                break
        if held:
            continue
        d = dist[cell // W - pr + H - 1, cell % W - pc + W - 1]
        if d < best:
            best = d
            arg = k
    return best, arg


@_jit
def neighbour_fields(
    pred, prey, alive, nb, off_cell, dist, H, W, off_blocks, grid_blocks, given, out
):  # pragma: no cover
    # out (n, P, Q * (K + 2)) float32: PursuitCore._prey_neighbour_fields. A neighbour blocks the
    # capture when off the grid and off_blocks, or, on the grid, when grid_blocks[p, q] for the
    # predators p and live prey q standing there, counts clipped at the table's last index (the
    # union of the capture rule's compiled cell classes, kbs.rules.CellClass); or, when `given`
    # (n, Q, K) is not empty (a class that looks at neighbours: kbs.grid.cell_class_at), where it says so
    n, P = pred.shape
    Q = prey.shape[1]
    K = nb.shape[1]
    C = grid_blocks.shape[0] - 1
    sr = max(H - 1, 1)
    sc = max(W - 1, 1)
    for b in range(n):
        for q in range(Q):
            a = np.float32(1.0) if alive[b, q] else np.float32(0.0)
            qr, qc = prey[b, q] // W, prey[b, q] % W
            for k in range(K):
                cell = nb[prey[b, q], k]
                blocked = False
                if given.shape[0] > 0:
                    blocked = given[b, q, k] and alive[b, q]
                elif alive[b, q]:
                    if cell == off_cell:
                        blocked = off_blocks
                    else:
                        np_ = 0
                        for j in range(P):
                            if pred[b, j] == cell:
                                np_ += 1
                        nq = 0
                        for r in range(Q):
                            if alive[b, r] and prey[b, r] == cell:
                                nq += 1
                        blocked = grid_blocks[min(np_, C), min(nq, C)]
                v = np.float32(1.0) if blocked else np.float32(0.0)
                for p in range(P):
                    out[b, p, q * (K + 2) + k] = v
            for p in range(P):
                d, k = nearest_free_cell(pred, prey, alive, nb, off_cell, dist, H, W, b, p, q)
                if k >= 0:
                    cell = nb[prey[b, q], k]
                    tr, tc = cell // W, cell % W
                else:
                    tr, tc = qr, qc
                pr, pc = pred[b, p] // W, pred[b, p] % W
                out[b, p, q * (K + 2) + K] = np.float32((tr - pr) / sr) * a
                out[b, p, q * (K + 2) + K + 1] = np.float32((tc - pc) / sc) * a


@_jit
def nearest_free(pred, prey, alive, nb, off_cell, dist, H, W, out):  # pragma: no cover
    # out (n, P) float64: the min over prey and neighbours of PursuitCore._free_cells' distances;
    # returns whether every one is finite
    n, P = pred.shape
    finite = True
    for b in range(n):
        for p in range(P):
            best = np.inf
            for q in range(prey.shape[1]):
                d, _ = nearest_free_cell(pred, prey, alive, nb, off_cell, dist, H, W, b, p, q)
                if d < best:
                    best = d
            out[b, p] = best
            finite = finite and best < np.inf
    return finite


@_jit
def chosen_moves(actions, n_actions, mask, ok, tgt, cur, active, legal, chosen, new):  # pragma: no cover
    # step's (1): -1 if an action is outside [0, n_actions) (nothing written); else legal (n, P) the
    # chosen action's legality (mask), chosen its target cell (tgt), new the cell each predator moves
    # to (the target where ok, and the grid is active (active empty: every grid); else its cell cur),
    # and returns 1 if two predators of a grid end in one cell (a conflict may follow), else 0
    n, P = actions.shape
    for b in range(n):
        for p in range(P):
            if actions[b, p] < 0 or actions[b, p] >= n_actions:
                return -1
    shared = 0
    for b in range(n):
        go_b = active.shape[0] == 0 or active[b]
        for p in range(P):
            a = actions[b, p]
            legal[b, p] = mask[b, p, a]
            chosen[b, p] = tgt[b, p, a]
            new[b, p] = chosen[b, p] if ok[b, p, a] and go_b else cur[b, p]
            for j in range(p):
                if new[b, j] == new[b, p]:
                    shared = 1
    return shared


@_jit
def occupy(occ, cells):  # pragma: no cover
    # occ (n, width) bool: True at each grid's cells (n, m), False elsewhere
    occ[:] = False
    for b in range(cells.shape[0]):
        for i in range(cells.shape[1]):
            occ[b, cells[b, i]] = True


@_jit
def episode_ends(t, active, alive, max_steps, terminated, truncated, ended):  # pragma: no cover
    # step's episode ends: t += 1 in the active grids (active empty: every grid); terminated when no prey
    # is alive, truncated at max_steps (0: no limit) unless terminated; returns whether any grid ended
    any_ended = False
    for b in range(t.shape[0]):
        if active.shape[0] == 0 or active[b]:
            t[b] += 1
        term = True
        for q in range(alive.shape[1]):
            if alive[b, q]:
                term = False
        trunc = max_steps > 0 and t[b] >= max_steps and not term
        terminated[b] = term
        truncated[b] = trunc
        ended[b] = term or trunc
        any_ended = any_ended or term or trunc
    return any_ended


@_jit
def _occupants(pred, prey, alive, b, cell):  # pragma: no cover
    # how many predators and live prey of grid b stand on the flat cell
    n_pred = 0
    for j in range(pred.shape[1]):
        if pred[b, j] == cell:
            n_pred += 1
    n_prey = 0
    for r in range(prey.shape[1]):
        if alive[b, r] and prey[b, r] == cell:
            n_prey += 1
    return n_pred, n_prey


@_jit
def legal_mask(act_target, pred, prey, alive, off_cell, tables, offs, applies, tgt, out):  # pragma: no cover
    # tgt (n, P, A) int64: each action's target cell (act_target at the predator's cell); out (n, P, A)
    # bool: PursuitCore._compute_mask's legal actions. Action a of predator p is illegal when some rule r
    # applies to it (applies[r, a]) and its target cell is of the rule's cell class: off the grid and
    # offs[r], or on the grid and tables[r] at the cell's (predators, live prey) counts, clipped at the
    # table's last index (kbs.rules.CellClass.upto)
    n, P, A = tgt.shape
    R = tables.shape[0]
    C = tables.shape[1] - 1
    for b in range(n):
        for p in range(P):
            for a in range(A):
                cell = act_target[pred[b, p], a]
                tgt[b, p, a] = cell
                ok = True
                if cell == off_cell:
                    for r in range(R):
                        if applies[r, a] and offs[r]:
                            ok = False
                            break
                else:
                    n_pred, n_prey = _occupants(pred, prey, alive, b, cell)
                    for r in range(R):
                        if applies[r, a] and tables[r, min(n_pred, C), min(n_prey, C)]:
                            ok = False
                            break
                out[b, p, a] = ok


@_jit
def captured_prey(pred, prey, alive, nb, off_cell, off_blocks, grid_blocks, out):  # pragma: no cover
    # out (n, Q) bool: the live prey every neighbour cell of which blocks the capture (off the grid and
    # off_blocks, or on the grid and grid_blocks at its counts, as in neighbour_fields): step's capture;
    # returns whether any prey is captured
    n, Q = prey.shape
    K = nb.shape[1]
    C = grid_blocks.shape[0] - 1
    some = False
    for b in range(n):
        for q in range(Q):
            every = bool(alive[b, q])
            for k in range(K):
                if not every:
                    break
                cell = nb[prey[b, q], k]
                if cell == off_cell:
                    every = off_blocks
                else:
                    n_pred, n_prey = _occupants(pred, prey, alive, b, cell)
                    every = grid_blocks[min(n_pred, C), min(n_prey, C)]
            out[b, q] = every
            some = some or every
    return some


@_jit
def move_prey(
    prey, alive, q, nbx, nbx_off, occ_pred, occ_prey, prey_occ, may_stay, keys, active, dump
):  # pragma: no cover
    # PursuitCore._move_prey for prey q of every grid, in place: its K neighbour cells and its own
    # (nbx, last) are blocked by a predator (occ_pred), another live prey (occ_prey, when prey_occ), the
    # grid's edge (nbx_off) or, for its own cell, not may_stay; the unblocked cell of the largest key
    # (first on ties) is taken, if any, by a live prey of an active grid (active empty: every grid)
    n = prey.shape[0]
    K1 = nbx.shape[1]
    for b in range(n):
        cur = prey[b, q]
        best = -np.inf
        arg = 0
        for k in range(K1):
            cell = nbx[cur, k]
            if k == K1 - 1:
                blocked = not may_stay
            else:
                blocked = occ_pred[b, cell] or nbx_off[cur, k] or (prey_occ and occ_prey[b, cell])
            v = -1.0 if blocked else keys[b, k]
            if v > best:
                best = v
                arg = k
        new = cur
        if best >= 0 and alive[b, q] and (active.shape[0] == 0 or active[b]):
            new = nbx[cur, arg]
        if prey_occ:
            live = alive[b, q]
            occ_prey[b, cur if live else dump] = False
            occ_prey[b, new if live else dump] = True
        prey[b, q] = new


@_jit
def observe(pred, prey, alive, rc_norm, out):  # pragma: no cover
    # out (n, P, D) float32, columns up to 2 + 3Q + 2(P-1): PursuitCore._observe's fields before the prey
    # neighbours. The numpy path's product with the 0/+-1 map has at most two nonzero terms per entry, so
    # it is the one float32 subtraction here, bit for bit (the difference of two float32 is rounded once)
    n, P = pred.shape
    Q = prey.shape[1]
    for b in range(n):
        for p in range(P):
            me = pred[b, p]
            out[b, p, 0] = rc_norm[me, 0]
            out[b, p, 1] = rc_norm[me, 1]
            for q in range(Q):
                i = 2 + 3 * q
                if alive[b, q]:
                    out[b, p, i] = rc_norm[prey[b, q], 0] - rc_norm[me, 0]
                    out[b, p, i + 1] = rc_norm[prey[b, q], 1] - rc_norm[me, 1]
                    out[b, p, i + 2] = 1.0
                else:  # a captured prey's fields are 0
                    out[b, p, i] = 0.0
                    out[b, p, i + 1] = 0.0
                    out[b, p, i + 2] = 0.0
            i = 2 + 3 * Q
            for j in range(P):
                if j != p:
                    out[b, p, i] = rc_norm[pred[b, j], 0] - rc_norm[me, 0]
                    out[b, p, i + 1] = rc_norm[pred[b, j], 1] - rc_norm[me, 1]
                    i += 2


@_jit
def prey_within(pred, prey, alive, code, code0, flat, near, out):  # pragma: no cover
    # out (n,) bool: PursuitCore.prey_within: some predator at most `near` moves (flat: the flattened
    # move-distance table, indexed by code[prey] - code[predator] + code0) from a live prey
    n, P = pred.shape
    for b in range(n):
        hit = False
        for q in range(prey.shape[1]):
            if alive[b, q]:
                for p in range(P):
                    if flat[code[prey[b, q]] - code[pred[b, p]] + code0] <= near:
                        hit = True
        out[b] = hit


def kernels() -> dict:
    """The compiled loops by name (compiled on first call, cached on disk by numba)."""
    return {
        "neighbour_fields": neighbour_fields,
        "nearest_free": nearest_free,
        "legal_mask": legal_mask,
        "captured_prey": captured_prey,
        "move_prey": move_prey,
        "observe": observe,
        "chosen_moves": chosen_moves,
        "occupy": occupy,
        "episode_ends": episode_ends,
        "prey_within": prey_within,
    }
