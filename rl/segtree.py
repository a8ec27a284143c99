"""A vectorized numpy sum tree (one tree, or several stacked trees updated and searched in one call).

The priority structure of prioritized replay (:mod:`rl.replay`), kept on its own and tested on its
own, after Tianshou's ``data/utils/segtree.py``.

Layout
------
``capacity`` leaves are padded to ``L`` (a power of two). ``n_trees`` trees are padded to ``T'``
(a power of two) and laid out as the subtrees of ONE binary heap in a flat float64 array of
``2 * T' * L`` entries: node ``i`` has children ``2i`` and ``2i + 1``, the root of tree ``p`` is
node ``T' + p`` and its leaf ``j`` is node ``T' * L + p * L + j``. So walking down or up every
tree at once needs no per-tree offsets: every operation is a loop over the tree depth (about
``log2(capacity)`` steps) of numpy calls on all queried indices of all trees together, never a
Python loop per sample or per tree.

Exactness
---------
Every internal node always holds ``left + right`` of its *current* children (an update rewrites
the whole path above each changed leaf from the children, it never adds a delta). The tree is
therefore a deterministic function of its leaves: no floating-point drift however many updates,
``rebuild()`` reproduces the incrementally maintained tree bit for bit, and ``total`` is a
pairwise sum of the leaves (relative error about ``log2(L) * 2**-53``).

Speed: the tree remembers the highest leaf index ever written (``_hi``). Every leaf above it is
0, so each tree's nodes covering ``[0, 2**h)`` (``2**h > _hi``) and their ancestors ("the spine")
all hold the same value, the tree's total. A descent starts at the spine node of height ``h``
instead of the root and an update rewrites paths only up to it (then copies its value up the
spine): ``h`` levels of numpy calls instead of ``log2(L)``, e.g. 14 instead of 20 for 10,000
filled leaves of a 1,000,000-leaf tree. Results are bit for bit those of the full walk (the
skipped levels of a descent all go left, except for a prefix ``>= total``, which the full walk
sends into the zero subtree and then redoes safely, and so does this one).

Guarantee of :meth:`SumTree.find_prefixsum_idx`: it never returns a leaf whose value is 0 (so
never an unfilled slot nor a padding leaf beyond ``capacity``), whatever the prefix (``prefix ==
total``, round-off in the descent, negative or too large prefixes): samples whose fast descent
ends on a zero leaf are redone with a descent that never enters a zero subtree.
"""

from __future__ import annotations

import numpy as np

__all__ = ["SumTree"]

#: Walk the tree's paths with compiled loops (numba) instead of one numpy call per level: a
#: descent or an update of a few hundred leaves is ~15 numpy calls of a few us each, and the
#: compiled walk does the same float64 operations in the same order per path, so every result is
#: the same bit for bit (tests/rl/test_segtree.py runs both). False: the numpy walk only.
USE_JIT = True
_KERNELS: dict = {}


def _kernels() -> dict:
    """The compiled walks, built on first use (numba's on-disk cache keeps later processes fast)."""
    if not _KERNELS:
        import numba

        jit = numba.njit(cache=True, nogil=True)

        @jit
        def refresh(flat, nodes, levels):  # pragma: no cover - compiled
            # each written leaf's path up, every node rewritten from its children; a node on several
            # paths is rewritten last on the walk of the last of its leaves, after all below it
            for i in range(nodes.shape[0]):
                nd = nodes[i] >> 1
                for _ in range(levels):
                    flat[nd] = flat[2 * nd] + flat[2 * nd + 1]
                    nd = nd >> 1

        @jit
        def stacked_max(idx, vals, maxes):  # pragma: no cover - compiled
            # the running maximum of each tree and the highest leaf index written
            hi = -1
            for t in range(idx.shape[0]):
                m = maxes[t]
                for j in range(idx.shape[1]):
                    if vals[t, j] > m:
                        m = vals[t, j]
                    if idx[t, j] > hi:
                        hi = idx[t, j]
                maxes[t] = m
            return hi

        @jit
        def stacked_write(flat, idx, vals, leaf_off, levels, roots, depth):  # pragma: no cover - compiled
            # the leaves (in row-major order: the last of duplicates wins), their paths up to the
            # spine node of height `levels`, then each tree's spine above it (SumTree._write)
            T, k = idx.shape
            for t in range(T):
                for j in range(k):
                    flat[leaf_off[t] + idx[t, j]] = vals[t, j]
            for t in range(T):
                for j in range(k):
                    nd = (leaf_off[t] + idx[t, j]) >> 1
                    for _ in range(levels):
                        flat[nd] = flat[2 * nd] + flat[2 * nd + 1]
                        nd = nd >> 1
            if levels < depth:
                for t in range(T):
                    v = flat[roots[t] << (depth - levels)]
                    for j in range(depth - levels):
                        flat[roots[t] << j] = v

        from .replay_jit import find_prefixes  # the one compiled prefix walk (module level: numba caches it)

        _KERNELS.update(find=find_prefixes, refresh=refresh, stacked_max=stacked_max, stacked_write=stacked_write)
    return _KERNELS


def _next_pow2(n: int) -> int:
    return 1 << max(0, int(n) - 1).bit_length()


class SumTree:
    """Sum tree over ``capacity`` non-negative float64 leaves (all 0 at first).

    ``SumTree(capacity)`` is one tree: indices, values and prefixes are 1-D arrays (or scalars),
    ``total`` and ``max`` are floats.

    ``SumTree(capacity, n_trees=P)`` is ``P`` independent trees stacked: arguments have a leading
    axis of length ``P`` (row ``p`` addresses tree ``p``), ``total`` and ``max`` are ``(P,)``
    arrays. :meth:`update_flat` addresses leaves of arbitrary trees (ragged per-tree counts).

    ``max`` is a running maximum of the values ever written by ``update`` (it only increases; it
    is not lowered when a large leaf is overwritten by a smaller one, nor by ``rebuild``), which is
    what prioritized replay wants for new transitions and costs one reduction per update. Use
    :meth:`leaf_max` for the exact current maximum (a full scan).
    """

    def __init__(self, capacity: int, n_trees: int | None = None):
        if isinstance(capacity, bool) or int(capacity) != capacity or capacity < 1:
            raise ValueError(f"capacity must be a positive int, got {capacity!r}")
        if n_trees is not None and (isinstance(n_trees, bool) or int(n_trees) != n_trees or n_trees < 1):
            raise ValueError(f"n_trees must be a positive int or None, got {n_trees!r}")
        self.capacity = int(capacity)
        self.n_trees = None if n_trees is None else int(n_trees)
        self._T = 1 if n_trees is None else int(n_trees)
        self._L = _next_pow2(self.capacity)
        self._TP = _next_pow2(self._T)
        self._depth = self._L.bit_length() - 1  # levels from a tree's root down to its leaves
        self._base = self._TP * self._L  # flat index of leaf 0 of tree 0
        self._flat = np.zeros(2 * self._base, dtype=np.float64)
        self._pairs = self._flat.reshape(-1, 2)  # row i = children (2i, 2i+1) of node i
        self._roots = np.arange(self._TP, self._TP + self._T, dtype=np.int64)
        self._leaf_off = (self._base + self._L * np.arange(self._T, dtype=np.int64))[:, None]
        self._max = np.zeros(self._T, dtype=np.float64)
        self._hi = -1  # highest leaf index ever written (any tree); every leaf above it is 0
        self._starts: dict = {}  # cached start nodes of descents and spine nodes, by height

    # ------------------------------------------------------------------ views
    @property
    def leaves(self) -> np.ndarray:
        """A read-only view of the leaves: ``(capacity,)`` or ``(n_trees, capacity)``."""
        v = self._flat[self._base : self._base + self._T * self._L].reshape(self._T, self._L)[:, : self.capacity]
        v = v[0] if self.n_trees is None else v
        v = v.view()
        v.flags.writeable = False
        return v

    @property
    def total(self):
        """Sum of the leaves: a float, or a ``(n_trees,)`` array."""
        t = self._flat[self._TP : self._TP + self._T]
        return float(t[0]) if self.n_trees is None else t.copy()

    @property
    def max(self):
        """Running maximum of the values ever written (only increases): a float or ``(n_trees,)``."""
        return float(self._max[0]) if self.n_trees is None else self._max.copy()

    def leaf_max(self):
        """Exact current maximum leaf value (a full scan)."""
        m = self.leaves.max(axis=-1)
        return float(m) if self.n_trees is None else m

    def __len__(self) -> int:
        return self.capacity

    def __getitem__(self, idx):
        """Leaf values. One tree: numpy indexing of the leaves (int, slice, array).

        Stacked trees: ``idx`` broadcastable to ``(n_trees, k)`` (row ``p`` indexes tree ``p``);
        for anything else index :attr:`leaves` directly.
        """
        if self.n_trees is None:
            return self.leaves[idx]
        idx = self._check_idx(np.asarray(idx))
        return self._flat.take(self._leaf_off + idx)

    # ------------------------------------------------------------------ writes
    def _check_idx(self, idx: np.ndarray, grow: bool = False) -> np.ndarray:
        if idx.dtype.kind not in "iu":
            raise TypeError(f"leaf indices must be integers, got dtype {idx.dtype}")
        if idx.size:
            hi = int(idx.max())
            if idx.min() < 0 or hi >= self.capacity:
                raise IndexError(f"leaf index out of range [0, {self.capacity})")
            if grow:  # about to be written (before any value check: _hi only has to bound)
                self._grow(hi)
        return idx.astype(np.int64, copy=False)

    def _grow(self, hi: int) -> None:
        if hi > self._hi:
            self._hi = hi

    @property
    def _height(self) -> int:
        """Levels below the spine node every descent starts at and every update rewrites up to."""
        return min(self._depth, max(self._hi, 0).bit_length())

    def update(self, idx, values, *, validate: bool = True) -> None:
        """Set leaves ``idx`` to ``values`` (broadcast) and refresh their ancestors.

        One tree: ``idx`` 1-D (or scalar). Stacked: ``idx`` of shape ``(n_trees, k)`` (or
        broadcastable to it, e.g. ``(1, k)`` to write the same slots of every tree). Duplicate
        indices in one call: the last write wins (numpy assignment order). Values must be finite
        and >= 0. ``validate=False`` (hot loops whose caller guarantees it) skips the index range
        and value checks; stacked calls then need ``idx`` and ``values`` both ``(n_trees, k)``,
        one tree needs the same shape for ``idx`` and ``values``.
        """
        if not validate:
            vals = np.asarray(values, dtype=np.float64)
            if self.n_trees is None:
                idx = np.asarray(idx, dtype=np.int64).reshape(-1)
                nodes = self._base + idx
                if idx.size:
                    self._grow(int(idx.max()))
                self._write(nodes, np.broadcast_to(vals, nodes.shape).reshape(-1), None, check=False)
            elif USE_JIT:
                idx = np.ascontiguousarray(idx, dtype=np.int64)
                vals = np.ascontiguousarray(vals)
                if idx.size:
                    k = _kernels()
                    self._grow(int(k["stacked_max"](idx, vals, self._max)))
                    k["stacked_write"](
                        self._flat, idx, vals, self._leaf_off[:, 0], self._height, self._roots, self._depth
                    )
            else:
                nodes = (self._leaf_off + idx).reshape(-1)
                if nodes.size:
                    self._grow(int(idx.max()))
                self._write(nodes, vals.reshape(-1), vals.max(axis=1) if vals.shape[1] else None, check=False)
            return
        idx = self._check_idx(np.asarray(idx), grow=True)
        if self.n_trees is None:
            nodes = self._base + idx.reshape(-1)
            vals = np.broadcast_to(np.asarray(values, dtype=np.float64), idx.shape).reshape(-1)
            self._write(nodes, vals, None, check=validate)
        else:
            if idx.ndim != 2:
                raise ValueError(f"stacked update needs 2-D indices (n_trees, k), got shape {idx.shape}")
            shape = np.broadcast_shapes(idx.shape, np.shape(values), (self._T, 1))
            if shape[0] != self._T:
                raise ValueError(f"leading axis must be n_trees={self._T}, got shape {shape}")
            nodes = np.broadcast_to(self._leaf_off + idx, shape).reshape(-1)
            vals = np.broadcast_to(np.asarray(values, dtype=np.float64), shape)
            self._write(nodes, vals.reshape(-1), vals.max(axis=1) if shape[1] else None)

    def update_flat(self, tree, idx, values) -> None:
        """Set leaf ``idx[j]`` of tree ``tree[j]`` to ``values[j]`` (1-D arrays, broadcast)."""
        tree, idx, values = np.broadcast_arrays(np.asarray(tree), np.asarray(idx), np.asarray(values, dtype=np.float64))
        idx = self._check_idx(idx.reshape(-1), grow=True)
        tree = tree.reshape(-1).astype(np.int64, copy=False)
        if tree.size and (tree.min() < 0 or tree.max() >= self._T):
            raise IndexError(f"tree index out of range [0, {self._T})")
        vals = values.reshape(-1)
        self._write(self._base + self._L * tree + idx, vals, None, tree)

    def _write(self, nodes: np.ndarray, vals: np.ndarray, row_max, tree=None, check: bool = True) -> None:
        if not nodes.size:
            return
        if check:
            lo, hi = vals.min(), vals.max()
            if not (lo >= 0.0 and hi < np.inf):  # also false for NaN
                raise ValueError("sum-tree values must be finite and >= 0")
        else:
            hi = None
        flat, pairs = self._flat, self._pairs
        flat[nodes] = vals  # repeated index: the last value stays
        if row_max is not None:
            np.maximum(self._max, row_max, out=self._max)
        elif self._T == 1:
            self._max[0] = max(self._max[0], vals.max() if hi is None else hi)
        else:
            if tree is None:
                tree = (nodes - self._base) // self._L
            np.maximum.at(self._max, tree, vals)
        h = self._height
        if USE_JIT:
            _kernels()["refresh"](flat, np.ascontiguousarray(nodes, dtype=np.int64), h)
        else:
            node = nodes >> 1
            for _ in range(h):  # rewrite each path from the children, up to the spine node
                ch = pairs.take(node, axis=0)
                flat[node] = ch[:, 0] + ch[:, 1]
                node >>= 1
        if h < self._depth:  # above it, every node is its left child + 0.0: the same value
            spine = self._spine(h)
            flat[spine] = np.repeat(flat[self._roots << (self._depth - h)], spine.size // self._T)

    def _spine(self, h: int) -> np.ndarray:
        """Flat indices of each tree's spine nodes above height h (tree-major), cached."""
        key = ("spine", h)
        s = self._starts.get(key)
        if s is None:
            s = (self._roots[:, None] << np.arange(self._depth - h, dtype=np.int64)[None, :]).reshape(-1)
            self._starts[key] = s
        return s

    def write_prefix(self, values) -> None:
        """Set leaves ``[0, n)`` of every tree to ``values`` (``(n,)`` or ``(n_trees, n)``, finite
        and >= 0, unchecked) in O(n): the nodes over ``[0, 2**h)`` are recomputed level by level
        (one strided add per level for all trees), the same sums an update would write. Leaves
        ``>= n`` keep their values; the running max takes the new values' row maxima."""
        v = np.asarray(values, dtype=np.float64).reshape(self._T, -1)
        n = v.shape[1]
        if not n:
            return
        if n > self.capacity:
            raise ValueError(f"{n} leaves for a capacity of {self.capacity}")
        self._grow(n - 1)
        flat, T, TP, depth = self._flat, self._T, self._TP, self._depth
        flat[self._base : self._base + T * self._L].reshape(T, self._L)[:, :n] = v
        np.maximum(self._max, v.max(axis=1), out=self._max)
        h = self._height
        for j in range(1, h + 1):  # level j above the leaves, nodes covering [0, 2**h)
            d = depth - j
            parent = flat[TP << d : (2 * TP) << d].reshape(TP, 1 << d)[:T, : 1 << (h - j)]
            child = flat[TP << (d + 1) : (2 * TP) << (d + 1)].reshape(TP, 2 << d)[:T, : 2 << (h - j)]
            np.add(child[:, 0::2], child[:, 1::2], out=parent)
        if h < depth:
            spine = self._spine(h)
            flat[spine] = np.repeat(flat[self._roots << (depth - h)], spine.size // T)

    def rebuild(self) -> None:
        """Recompute every internal node from the leaves (bit-identical to the maintained tree)."""
        flat = self._flat
        lo = self._base >> 1
        while lo >= 1:
            flat[lo : 2 * lo] = flat[2 * lo : 4 * lo : 2] + flat[2 * lo + 1 : 4 * lo : 2]
            lo >>= 1

    def clear(self) -> None:
        self._flat[:] = 0.0
        self._max[:] = 0.0
        self._hi = -1

    def set_leaves(self, values, max_value=None) -> None:
        """Replace all leaves (``(capacity,)`` or ``(n_trees, capacity)``, zero-padded if shorter
        along the last axis) and rebuild; ``max_value`` sets the running max (default: leaf max)."""
        v = np.asarray(values, dtype=np.float64)
        v = v.reshape(1, -1) if self.n_trees is None else v
        if v.ndim != 2 or v.shape[0] != self._T or v.shape[1] > self.capacity:
            raise ValueError(f"leaves must have shape ({self._T}, <= {self.capacity}), got {v.shape}")
        if v.size and not (v.min() >= 0.0 and v.max() < np.inf):
            raise ValueError("sum-tree values must be finite and >= 0")
        self._flat[:] = 0.0
        leaves = self._flat[self._base : self._base + self._T * self._L].reshape(self._T, self._L)
        leaves[:, : v.shape[1]] = v
        self._hi = v.shape[1] - 1
        self.rebuild()
        if max_value is None:
            self._max[:] = v.max(axis=1) if v.shape[1] else 0.0
        else:
            self._max[:] = np.broadcast_to(np.asarray(max_value, dtype=np.float64), (self._T,))

    # ------------------------------------------------------------------ search
    def find_prefixsum_idx(self, prefix, return_values: bool = False):
        """Leaf index ``i`` with ``sum(leaves[:i]) <= prefix < sum(leaves[:i+1])`` for each prefix.

        One tree: ``prefix`` any shape, result the same shape. Stacked: ``prefix`` of shape
        ``(n_trees, k)``, row ``p`` searched in tree ``p``. Prefixes are meant to lie in
        ``[0, total)``; out-of-range ones (including ``prefix == total``) still return a leaf
        with a non-zero value (the nearest one the descent can reach). Raises ``ValueError`` if a
        searched tree is all zeros. With ``return_values`` returns ``(idx, leaf_values)``.
        """
        pre = np.array(prefix, dtype=np.float64)  # a copy: the descent works in place
        return self._find(pre, return_values)

    def _find(self, pre: np.ndarray, return_values: bool = False):
        """The descent of :meth:`find_prefixsum_idx` on ``pre`` (a float64 array it may overwrite)."""
        shape = pre.shape
        flat = self._flat
        if self.n_trees is None:
            if flat[self._TP] <= 0.0:
                raise ValueError("cannot search an empty sum tree (total is 0)")
            k = pre.size
        else:
            if pre.ndim != 2 or pre.shape[0] != self._T:
                raise ValueError(f"stacked search needs prefixes of shape ({self._T}, k), got {shape}")
            if (flat[self._roots] <= 0.0).any():
                raise ValueError("cannot search an empty sum tree (total is 0)")
            k = shape[1]
        pre = pre.reshape(-1)
        h = self._height
        start = self._start_nodes(h, k)
        node = start.copy()
        if USE_JIT:  # the same walks, compiled (the safe redo included)
            vals = np.empty(node.shape, np.float64)
            _kernels()["find"](flat, start, np.ascontiguousarray(pre), h, h < self._depth, node, vals)
        else:
            orig = pre.copy()
            over = None
            if h < self._depth:  # the full walk's first step: a prefix >= total goes into the zero half
                over = pre >= flat[node]
            for _ in range(h):  # (plain fancy indexing and |= are the fastest numpy spellings here)
                node <<= 1
                lv = flat[node]
                right = pre >= lv
                pre -= lv * right
                node |= right  # the low bit is 0 after the shift: the same as += right
            vals = flat[node]
            bad = vals <= 0.0
            if over is not None:
                bad |= over
            if bad.any():  # round-off or boundary: redo those safely
                b = np.flatnonzero(bad)
                node[b] = self._safe_descent(start[b], orig[b], h)
                vals[b] = flat[node[b]]
        if self.n_trees is None:
            leaf = node - self._base
        else:
            leaf = (node - self._base) & (self._L - 1)  # node = base + p * L + leaf
        leaf = leaf.reshape(shape)
        return (leaf, vals.reshape(shape)) if return_values else leaf

    def _start_nodes(self, h: int, k: int) -> np.ndarray:
        """Each tree's spine node of height h, repeated k times (cached; copy before writing)."""
        key = (h, k)
        s = self._starts.get(key)
        if s is None:
            s = np.repeat(self._roots << (self._depth - h), k)
            self._starts[key] = s
        return s

    def _safe_descent(self, node: np.ndarray, pre: np.ndarray, levels: int) -> np.ndarray:
        """Descent that never enters a zero subtree (the current node stays > 0 all the way)."""
        flat = self._flat
        for _ in range(levels):
            node = node << 1
            lv, rv = flat.take(node), flat.take(node + 1)
            right = (rv > 0.0) & ((pre >= lv) | (lv <= 0.0))
            pre = pre - lv * right
            node += right
        return node

    # ------------------------------------------------------------------ sampling helper
    def sample(self, size, rng: np.random.Generator, return_values: bool = False):
        """Draw leaves with probability proportional to their value (i.i.d., with replacement).

        One tree: ``size`` samples (int or shape). Stacked: ``size`` per tree, result ``(n_trees,
        size)``.
        """
        if self.n_trees is None:
            u = rng.random(size) * self._flat[self._TP]
        else:
            u = rng.random((self._T, int(size))) * self._flat[self._roots][:, None]
        return self._find(np.asarray(u, dtype=np.float64), return_values)

    def __repr__(self) -> str:
        trees = "" if self.n_trees is None else f", n_trees={self.n_trees}"
        return f"SumTree(capacity={self.capacity}{trees})"
