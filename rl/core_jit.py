"""Compiled (numba) twins of two per-step computations of :class:`rl.core.PursuitCore`.

Each step the core computes, for every predator and every neighbour cell of every prey, whether
the cell already blocks the capture and how many moves away the nearest cell the predator could
still fill is: the ``prey_neighbours`` observation fields and the ``blocking_distance`` reward.
In numpy that is some forty array operations on arrays of a dozen entries (``(n, P, Q, K)``), whose
per-call cost is most of a small batch's step; here it is one loop.

The meaning stays in ``rl/core.py``: these kernels take the core's own tables (neighbour cells,
the move-distance table, which cell predicates block a capture) and do the same integer lookups
and the same float64 divisions and float32 casts as ``PursuitCore._prey_blocked``,
``_free_cells`` and ``_prey_neighbour_fields``, in the same order (first neighbour on ties), so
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
    # out (n, P) float64: the min over prey and neighbours of PursuitCore._free_cells' distances
    n, P = pred.shape
    for b in range(n):
        for p in range(P):
            best = np.inf
            for q in range(prey.shape[1]):
                d, _ = nearest_free_cell(pred, prey, alive, nb, off_cell, dist, H, W, b, p, q)
                if d < best:
                    best = d
            out[b, p] = best


def kernels() -> dict:
    """``neighbour_fields`` and ``nearest_free`` (compiled on first call, cached on disk by numba)."""
    return {"neighbour_fields": neighbour_fields, "nearest_free": nearest_free}
