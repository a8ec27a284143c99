"""Compiled (numba) twins of prioritized replay's hot calls: sampling, priority updates and adds.

A training step of a run samples 3 predators x 64 transitions, then writes their 192 priorities
back; a run adds one transition per environment step. In numpy each of these is a few dozen calls
on arrays of a few hundred entries (and :class:`rl.replay.ReplayGroup` repeats them per run), so
the per-call cost is most of the work. Here each is one loop, over every run of a group at once.

The meaning stays in ``rl/replay.py`` and ``rl/segtree.py``: the descent is
:meth:`rl.segtree.SumTree._find`'s walk (and its safe redo), the tree writes are ``stacked_max``
and ``stacked_write`` (leaves in row-major order, then each path up to the spine node, then the
spine), and the priorities, weight ratios, boosts and casts are the same float64 operations in the
same order as :meth:`rl.replay.MultiAgentReplay._priorities`, ``_boosted``, ``sample`` and
``_store``; the random numbers are still drawn by numpy, by the same calls. So the results are the
same bit for bit (``tests/rl/test_replay.py`` runs both paths; ``rl.replay.USE_JIT = False`` keeps
the numpy one).

Storage is addressed as ``(rings, slots, ...)``: predator ``p``'s transition ``slot`` in run ``s``
is at ``[s * P + prow[p], slot]`` (``prow[p] = p``, or 0 for a shared pool: one run's arrays, or a
group's ``(runs, P, ...)`` arrays viewed as ``(runs * P, ...)``), and ``trees[s]`` is run ``s``'s
flat sum-tree array (:mod:`rl.segtree`'s layout: tree ``p``'s root is node
``TP + p``, its leaf ``j`` is node ``base + p * L + j``).
"""

from __future__ import annotations

import math

import numba
import numpy as np

_jit = numba.njit(cache=True, nogil=True)
# (module-level functions: numba's disk cache finds a kernel that calls another only when both are
# module globals)


@_jit
def _height(hi, depth):  # pragma: no cover - compiled
    # SumTree._height: levels below the spine node (hi: the highest leaf index ever written)
    n = 0
    x = max(hi, 0)
    while x:
        x >>= 1
        n += 1
    return min(depth, n)


@_jit
def _pow(x, y):  # pragma: no cover - compiled
    # what rl.replay's numpy path computes as ``array ** y`` with y a Python float: the operator's
    # scalar fast path takes y = -1, 0.5 and 2 as a reciprocal, a square root and a square (which can
    # differ from pow in the last bit; np.power(x, 0.5) would not), any other y numpy's power loop,
    # which on this project's CPUs (AVX2) is the C library's pow, the pow numba calls (exactly 1 at
    # x = 1, the weight of a batch's smallest priority, so not called there). On a CPU where numpy
    # dispatches power to another implementation (AVX-512's SVML) the numpy path may differ in the
    # last bit; the compiled path is the one training uses, alone or stacked, so runs still agree.
    # Keep the numpy path's ``**`` with a Python float: tests/rl/test_replay.py holds the two equal.
    if x == 1.0:
        return 1.0
    if y == 0.5:
        return math.sqrt(x)
    if y == 2.0:
        return x * x
    if y == -1.0:
        return 1.0 / x
    return x**y


@_jit
def _descend(flat, start, x, h, check_over):  # pragma: no cover - compiled
    # the compiled walk of one prefix from its tree's start node (SumTree._find's, rl.segtree):
    # right when the prefix reaches the left child's sum, minus it; a walk that ends on a zero leaf
    # (round-off, a prefix >= the total) is redone by the walk that never enters a zero subtree
    # (SumTree._safe_descent). The one walk: rl.segtree's descents are find_prefixes, below (a kernel
    # built inside rl.segtree's function that called this one would miss numba's disk cache and be
    # compiled again in every process, so it lives here, at module level)
    nd = start
    p = x
    over = check_over and p >= flat[nd]
    for _ in range(h):
        nd = nd << 1
        lv = flat[nd]
        if p >= lv:
            p = p - lv
            nd = nd | 1
    v = flat[nd]
    if v <= 0.0 or over:
        nd = start
        p = x
        for _ in range(h):
            nd = nd << 1
            lv = flat[nd]
            if flat[nd + 1] > 0.0 and (p >= lv or lv <= 0.0):
                p = p - lv
                nd = nd + 1
        v = flat[nd]
    return nd, v


@_jit
def find_prefixes(flat, start, pre, levels, check_over, node_out, vals_out):  # pragma: no cover - compiled
    # rl.segtree.SumTree's descents: prefix i walked down from node start[i] (levels levels), its
    # leaf node and value written out
    for i in range(start.shape[0]):
        nd, v = _descend(flat, start[i], pre[i], levels, check_over)
        node_out[i] = nd
        vals_out[i] = v


@_jit
def _write_tree(flat, slots, vals, base, L, TP, depth, h):  # pragma: no cover - compiled
    # rl.segtree's stacked_write: leaf slots[t, j] of tree t set to vals[t, j] in row-major order (the
    # last of duplicates wins), their paths rewritten up to the spine node of height h, then each
    # tree's spine above it. The paths are rewritten a level at a time (all of a level's nodes from
    # the final level below, independent loads whose latencies overlap) where stacked_write walks
    # them one by one: either way every node ends as the sum of its final children, the same tree.
    T, k = vals.shape
    nodes = np.empty(T * k, np.int64)
    for t in range(T):
        off = base + L * t
        for j in range(k):
            flat[off + slots[t, j]] = vals[t, j]
            nodes[t * k + j] = (off + slots[t, j]) >> 1
    for _ in range(h):
        for i in range(T * k):
            nd = nodes[i]
            flat[nd] = flat[2 * nd] + flat[2 * nd + 1]
            nodes[i] = nd >> 1
    if h < depth:
        for t in range(T):
            root = TP + t
            v = flat[root << (depth - h)]
            for j in range(depth - h):
                flat[root << j] = v


@_jit
def first_empty(trees, members, TP, P):  # pragma: no cover - compiled
    # the first r whose run members[r] has a tree of total 0 (all leaves 0), or -1
    for r in range(members.shape[0]):
        for p in range(P):
            if trees[members[r], TP + p] <= 0.0:
                return r
    return -1


@_jit
def sample_rows(
    trees,
    members,
    heights,
    depth,
    TP,
    base,
    L,
    u,
    prow,
    obs,
    action,
    reward,
    next_obs,
    discount,
    next_mask,
    guided,
    o_obs,
    o_action,
    o_reward,
    o_next_obs,
    o_discount,
    o_next_mask,
    o_guided,
    betas,
    index,
    prio,
    weight,
):  # pragma: no cover - compiled
    # u (m, P, b): each member's uniform draws. Member r (run members[r]): predator p's prefixes are
    # u * its tree's total (MultiAgentReplay.sample), each descended to a leaf (index, prio); its
    # importance weights are float32((min over the predator's batch / prio) ** betas[r]) (w_i /
    # max_j w_j); then the transitions are copied to output rows r * P + p
    m, P, b = u.shape
    D = obs.shape[2]
    A = next_mask.shape[2]
    node = np.empty(b, np.int64)
    x = np.empty(b, np.float64)
    for r in range(m):
        s = members[r]
        h = heights[r]
        check_over = h < depth
        flat = trees[s]
        for p in range(P):
            total = flat[TP + p]
            start = (TP + p) << (depth - h)
            # the b walks side by side, a level at a time: their loads are independent, so the
            # memory latency of one walk's next node overlaps the others' (each walk's float64
            # steps are _descend's, in its order)
            for j in range(b):
                node[j] = start
                x[j] = u[r, p, j] * total
            for _ in range(h):
                for j in range(b):
                    # branch-free (the turns are coin flips): x - lv where it goes right, as _descend
                    nd = node[j] << 1
                    lv = flat[nd]
                    xj = x[j]
                    right = xj >= lv
                    x[j] = xj - lv if right else xj
                    node[j] = nd | right
            lo = np.inf
            for j in range(b):
                nd = node[j]
                v = flat[nd]
                if v <= 0.0 or (check_over and u[r, p, j] * total >= flat[start]):
                    nd, v = _descend(flat, start, u[r, p, j] * total, h, check_over)
                leaf = (nd - base) & (L - 1)
                index[r, p, j] = leaf
                prio[r, p, j] = v
                if v < lo:
                    lo = v
            for j in range(b):
                weight[r, p, j] = _pow(lo / prio[r, p, j], betas[r])
    # then the rows, a field at a time: long runs of independent loads (cache misses mostly, the
    # stores being large and the batch random) that overlap better than a row's fields one by one
    for r in range(m):
        for p in range(P):
            row = r * P + p
            q = members[r] * P + prow[p]
            for j in range(b):
                leaf = index[r, p, j]
                for d in range(D):
                    o_obs[row, j, d] = obs[q, leaf, d]
            for j in range(b):
                leaf = index[r, p, j]
                for d in range(D):
                    o_next_obs[row, j, d] = next_obs[q, leaf, d]
            for j in range(b):
                leaf = index[r, p, j]
                for a in range(A):
                    o_next_mask[row, j, a] = next_mask[q, leaf, a]
            for j in range(b):
                leaf = index[r, p, j]
                o_action[row, j] = action[q, leaf]
                o_reward[row, j] = reward[q, leaf]
                o_discount[row, j] = discount[q, leaf]
                o_guided[row, j] = guided[q, leaf]


@_jit
def update_rows(
    trees, members, his, depth, TP, base, L, index, td, settings, guided, prow, max_prio, tree_max, new_hi, scratch
):  # pragma: no cover - compiled
    # MultiAgentReplay.update_priorities of member r (run s = members[r]) for r in order: its
    # priorities (|td| + eps)**omega (eps, omega = settings[:2, s]), all finite or r is returned before anything of it is written; the running maximum;
    # x boost where the transition is guided (aPER: boost = settings[2, s] > 0); then the tree's
    # running max, highest leaf (new_hi[r], from his[r]) and stacked write. -1 when all were written.
    m, P, b = index.shape
    for r in range(m):
        s = members[r]
        e = settings[0, s]
        w = settings[1, s]
        for p in range(P):
            for j in range(b):
                v = _pow(abs(np.float64(td[r, p, j])) + e, w)
                if not v < np.inf:  # NaN or inf
                    return r
                scratch[p, j] = v
        for p in range(P):
            mx = max_prio[s, p]
            for j in range(b):
                if scratch[p, j] > mx:
                    mx = scratch[p, j]
            max_prio[s, p] = mx
        g = settings[2, s]
        if g > 0.0:
            for p in range(P):
                for j in range(b):
                    if guided[s * P + prow[p], index[r, p, j]]:
                        scratch[p, j] = scratch[p, j] * g
        hi = his[r]
        for p in range(P):
            mx = tree_max[s, p]
            for j in range(b):
                if scratch[p, j] > mx:
                    mx = scratch[p, j]
                if index[r, p, j] > hi:
                    hi = index[r, p, j]
            tree_max[s, p] = mx
        new_hi[r] = hi
        _write_tree(trees[s], index[r], scratch, base, L, TP, depth, _height(hi, depth))
    return -1


@_jit
def store_rows(
    ptr,
    obs,
    action,
    reward,
    next_obs,
    discount,
    next_mask,
    guided,
    s_obs,
    s_action,
    s_reward,
    s_next_obs,
    s_discount,
    s_next_mask,
    s_guided,
    flat,
    hi,
    depth,
    TP,
    base,
    L,
    max_prio,
    tree_max,
    boost,
    slots,
    vals,
):  # pragma: no cover - compiled
    # MultiAgentReplay._store without sharing, m <= capacity rows (m, P, ...): row i of predator p goes
    # to slot (ptr + i) % C of its ring (casts as numpy's assignment: float64 -> float32 rounds); with
    # a tree (flat.size > 0) each enters at the predator's running maximum priority (x boost where
    # guided; boost = 0: no boost), written as SumTree.update's stacked path. Returns the highest
    # leaf index ever written.
    m, P = action.shape
    C = s_action.shape[1]
    D = obs.shape[2]
    A = next_mask.shape[2]
    for p in range(P):
        for i in range(m):
            k = (ptr + i) % C
            for d in range(D):
                s_obs[p, k, d] = obs[i, p, d]
                s_next_obs[p, k, d] = next_obs[i, p, d]
            for a in range(A):
                s_next_mask[p, k, a] = next_mask[i, p, a]
            s_action[p, k] = action[i, p]
            s_reward[p, k] = reward[i, p]
            s_discount[p, k] = discount[i, p]
            s_guided[p, k] = guided[i, p]
    if flat.size == 0:
        return hi
    for p in range(P):
        mx = tree_max[p]
        for i in range(m):
            k = (ptr + i) % C
            slots[p, i] = k
            v = max_prio[p]
            if boost > 0.0 and guided[i, p]:
                v = v * boost
            vals[p, i] = v
            if v > mx:
                mx = v
            if k > hi:
                hi = k
        tree_max[p] = mx
    _write_tree(flat, slots, vals, base, L, TP, depth, _height(hi, depth))
    return hi
