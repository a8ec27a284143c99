"""rl.segtree.SumTree on its own: sums, vectorized search, boundaries, zero leaves, drift, stacking."""

import math

import numpy as np
import pytest

from rl import segtree
from rl.segtree import SumTree


@pytest.fixture(autouse=True, params=[True, False], ids=["compiled", "numpy"])
def walk(request, monkeypatch):
    """Every test runs on both walks of the tree: the compiled one (numba) and the numpy one."""
    monkeypatch.setattr(segtree, "USE_JIT", request.param)
    return request.param


def _ref_find(leaves, prefix):
    """Reference search: smallest i with cumsum[i] > prefix."""
    cs = np.cumsum(leaves)
    return np.searchsorted(cs, prefix, side="right")


@pytest.mark.parametrize("capacity", [1, 2, 3, 5, 8, 13, 1000, 1025])
def test_total_and_leaves_any_capacity(capacity):
    rng = np.random.default_rng(capacity)
    t = SumTree(capacity)
    v = rng.random(capacity)
    t.update(np.arange(capacity), v)
    assert t.total == pytest.approx(math.fsum(v), rel=1e-12)
    np.testing.assert_array_equal(t[:], v)
    np.testing.assert_array_equal(t[np.array([0, capacity - 1])], v[[0, capacity - 1]])
    assert t.max == v.max() and t.leaf_max() == v.max() and len(t) == capacity


def test_bad_arguments():
    for cap in (0, -3, 2.5, True):
        with pytest.raises(ValueError):
            SumTree(cap)
    t = SumTree(4)
    with pytest.raises(IndexError):
        t.update(np.array([4]), np.array([1.0]))
    with pytest.raises(IndexError):
        t.update(np.array([-1]), np.array([1.0]))
    for bad in (-1.0, np.nan, np.inf):
        with pytest.raises(ValueError):
            t.update(np.array([0]), np.array([bad]))
    with pytest.raises(ValueError, match="empty"):
        t.find_prefixsum_idx(np.array([0.0]))
    with pytest.raises(TypeError):
        t.update(np.array([0.5]), np.array([1.0]))


def test_find_matches_reference_search():
    rng = np.random.default_rng(1)
    cap = 777
    t = SumTree(cap)
    v = rng.random(cap) * (rng.random(cap) < 0.7)  # ~30% zeros
    t.update(np.arange(cap), v)
    u = rng.random(20_000) * t.total
    got = t.find_prefixsum_idx(u)
    ref = _ref_find(v, u)
    # Both are exact searches up to round-off at bucket borders.
    assert (got == ref).mean() > 0.999
    assert (v[got] > 0).all()


def test_duplicate_indices_last_write_wins():
    t = SumTree(6)
    t.update(np.array([2, 3, 2, 2]), np.array([5.0, 1.0, 7.0, 0.25]))
    assert t[2] == 0.25 and t[3] == 1.0 and t.total == 1.25
    s = SumTree(6, n_trees=2)
    s.update(np.array([[1, 1], [4, 4]]), np.array([[3.0, 2.0], [0.0, 9.0]]))
    np.testing.assert_array_equal(s.total, [2.0, 9.0])


def test_boundary_prefixes_never_hit_zero_or_unfilled():
    # Filled prefix [0, 5) of a capacity-10 tree (16 padded leaves) with zeros inside.
    t = SumTree(10)
    t.update(np.arange(5), np.array([0.0, 0.3, 0.0, 0.1, 0.0]))
    total = t.total
    prefixes = np.array(
        [
            0.0,
            -1.0,
            total,
            np.nextafter(total, 0),
            total * 1.5,
            1e300,
            0.3,
            0.29999999,
            0.4,
            np.nextafter(0.4, 1),
            np.nan,
        ]
    )
    idx = t.find_prefixsum_idx(prefixes)
    assert ((idx == 1) | (idx == 3)).all(), idx
    assert idx[2] == 3 and idx[4] == 3 and idx[1] == 1 and idx[0] == 1


def test_many_zeros_and_tiny_values_round_off():
    """Leaves spanning 40 orders of magnitude and mostly zeros: every draw lands on a non-zero leaf."""
    rng = np.random.default_rng(2)
    cap = 1 << 16
    t = SumTree(cap)
    v = np.zeros(cap)
    nz = rng.choice(cap - 100, size=300, replace=False)
    v[nz] = 10.0 ** rng.uniform(-20, 20, size=nz.size)
    t.update(np.arange(cap), v)
    u = np.concatenate([rng.random(100_000) * t.total, np.full(10, t.total), t.total * (1 - rng.random(1000) * 1e-15)])
    idx, vals = t.find_prefixsum_idx(u, return_values=True)
    assert (vals > 0).all() and (v[idx] > 0).all() and idx.max() < cap - 100
    np.testing.assert_array_equal(vals, v[idx])


def test_sampling_proportional_chi_square():
    rng = np.random.default_rng(3)
    cap = 50
    t = SumTree(cap)
    v = rng.random(cap) ** 2
    v[::7] = 0.0
    t.update(np.arange(cap), v)
    n = 200_000
    idx = t.sample(n, rng)
    counts = np.bincount(idx, minlength=cap)
    assert counts[v == 0].sum() == 0
    nz = v > 0
    expected = n * v[nz] / v.sum()
    chi2 = ((counts[nz] - expected) ** 2 / expected).sum()
    dof = nz.sum() - 1
    # chi-square upper tail: mean dof, sd sqrt(2 dof); 5 sd is p < 1e-6 for honest sampling
    assert chi2 < dof + 5 * math.sqrt(2 * dof), chi2


def test_no_drift_after_millions_of_updates():
    rng = np.random.default_rng(4)
    cap = 100_000
    t = SumTree(cap)
    n_calls, k = 2_000, 1_000  # 2,000,000 random updates
    for _ in range(n_calls):
        idx = rng.integers(0, cap, k)
        scale = 10.0 ** rng.integers(-6, 6)  # wild dynamic range stresses round-off
        t.update(idx, rng.random(k) * scale)
    leaves = t[:].copy()
    exact = math.fsum(leaves)
    assert abs(t.total - exact) <= 1e-9 * exact
    before = t._flat.copy()
    t.rebuild()
    np.testing.assert_array_equal(t._flat, before)  # maintained tree == rebuilt, bit for bit


def test_stacked_trees_independent_and_vectorized():
    rng = np.random.default_rng(5)
    P, cap = 3, 37
    s = SumTree(cap, n_trees=P)
    singles = [SumTree(cap) for _ in range(P)]
    for _ in range(50):
        idx = rng.integers(0, cap, (P, 8))
        val = rng.random((P, 8)) * (rng.random((P, 8)) < 0.8)
        s.update(idx, val)
        for p in range(P):
            singles[p].update(idx[p], val[p])
    np.testing.assert_array_equal(s.total, [x.total for x in singles])
    np.testing.assert_array_equal(s.max, [x.max for x in singles])
    np.testing.assert_array_equal(s.leaves, np.stack([x[:] for x in singles]))
    u = rng.random((P, 500)) * s.total[:, None]
    got = s.find_prefixsum_idx(u)
    for p in range(P):
        np.testing.assert_array_equal(got[p], singles[p].find_prefixsum_idx(u[p]))
    np.testing.assert_array_equal(s[got], np.stack([singles[p][got[p]] for p in range(P)]))
    # broadcast (1, k): same slots of every tree
    s.update(np.array([[0, 1]]), 2.5)
    assert (s.leaves[:, :2] == 2.5).all()
    # ragged writes
    s.update_flat(np.array([0, 2, 2]), np.array([5, 6, 7]), np.array([1.0, 2.0, 3.0]))
    assert s.leaves[0, 5] == 1.0 and s.leaves[2, 6] == 2.0 and s.leaves[2, 7] == 3.0
    with pytest.raises(ValueError):
        s.update(np.arange(4), np.ones(4))
    with pytest.raises(ValueError):
        s.find_prefixsum_idx(np.zeros(4))


def test_running_max_only_increases_and_set_leaves():
    t = SumTree(4)
    t.update(np.array([0]), np.array([3.0]))
    t.update(np.array([0]), np.array([1.0]))
    assert t.max == 3.0 and t.leaf_max() == 1.0
    t.set_leaves(np.array([0.5, 0.25]))
    assert t.total == 0.75 and t.max == 0.5 and t[3] == 0.0
    t.set_leaves(np.array([0.5, 0.25]), max_value=9.0)
    assert t.max == 9.0


def test_unvalidated_fast_path_matches_validated():
    rng = np.random.default_rng(6)
    a, b = SumTree(300, n_trees=3), SumTree(300, n_trees=3)
    c, d = SumTree(300), SumTree(300)
    for _ in range(20):
        idx = rng.integers(0, 300, (3, 16))
        val = rng.random((3, 16))
        a.update(idx, val)
        b.update(idx, val, validate=False)
        c.update(idx[0], val[0])
        d.update(idx[0], val[0], validate=False)
    np.testing.assert_array_equal(a._flat, b._flat)
    np.testing.assert_array_equal(a.max, b.max)
    np.testing.assert_array_equal(c._flat, d._flat)
    assert c.max == d.max


def _full_walk(flat, root, depth, prefix):
    """The descent over every level from the root, one prefix at a time (plain Python floats): the
    fast walk, redone with the walk that never enters a zero subtree when it ends on a zero leaf."""
    node, pre = root, float(prefix)
    for _ in range(depth):
        node <<= 1
        if pre >= flat[node]:
            pre -= flat[node]
            node += 1
    if flat[node] > 0.0:
        return node
    node, pre = root, float(prefix)
    for _ in range(depth):
        node <<= 1
        lv, rv = flat[node], flat[node + 1]
        if rv > 0.0 and (pre >= lv or lv <= 0.0):
            pre -= lv
            node += 1
    return node


@pytest.mark.parametrize("n_trees", [None, 1, 3])
def test_spine_shortcut_equals_the_full_walk_and_a_full_rebuild(n_trees):
    """Descents start below the root and writes stop there while only low leaves are filled: the
    results must be exactly those of walking every level, as the tree fills up."""
    rng = np.random.default_rng(7)
    cap = 5000
    t = SumTree(cap, n_trees=n_trees)
    T = 1 if n_trees is None else n_trees
    heights = set()
    for fill in (1, 2, 3, 7, 60, 61, 700, 2049, 5000):
        k = 40
        idx = rng.integers(0, fill, (T, k))
        idx[:, -1] = fill - 1  # the last write of a slot wins: this one, non-zero
        vals = rng.random((T, k)) * (rng.random((T, k)) < 0.8)
        vals[:, -1] += 0.1
        if n_trees is None:
            t.update(idx[0], vals[0])
        else:
            t.update(idx, vals, validate=bool(fill % 2))
        heights.add(t._height)
        flat = t._flat.copy()
        t.rebuild()  # (it also fills the nodes above the trees' roots, which updates leave alone)
        np.testing.assert_array_equal(t._flat[t._TP :], flat[t._TP :])  # every node = sum of its children
        tot = np.atleast_1d(t.total)
        u = rng.random((T, 64)) * tot[:, None]
        u[:, 0] = tot  # == total
        u[:, 1] = np.nextafter(tot, 0)
        u[:, 2] = -1.0
        u[:, 3] = 2 * tot
        got = t.find_prefixsum_idx(u[0] if n_trees is None else u)
        got = np.atleast_2d(got)
        for p in range(T):
            root = t._TP + p
            for j in range(u.shape[1]):
                want = _full_walk(flat, root, t._depth, u[p, j]) - t._base - p * t._L
                assert got[p, j] == want, (fill, p, j, u[p, j])
    assert len(heights) > 3 and min(heights) < t._depth


@pytest.mark.parametrize("n_trees", [None, 1, 3])
def test_write_prefix_equals_updates_of_those_leaves(n_trees):
    rng = np.random.default_rng(11)
    T = 1 if n_trees is None else n_trees
    for cap in (1, 2, 7, 1000, 4096, 5000):
        a, b = SumTree(cap, n_trees=n_trees), SumTree(cap, n_trees=n_trees)
        for n in sorted({1, cap // 3 + 1, cap}):
            v = rng.random((T, n))
            a.write_prefix(v if n_trees else v[0])
            idx = np.tile(np.arange(n), (T, 1))
            b.update(idx if n_trees else idx[0], v if n_trees else v[0])
            np.testing.assert_array_equal(a._flat[a._TP :], b._flat[b._TP :])
            np.testing.assert_array_equal(np.atleast_1d(a.max), np.atleast_1d(b.max))


def test_the_compiled_walk_equals_the_numpy_walk_bit_for_bit(monkeypatch):
    """The same random mix of stacked writes (duplicates, zeros, growing ranges) and searches
    (boundary prefixes too) on two trees, one walked by each path: the same nodes and answers."""
    rng = np.random.default_rng(7)
    trees = {True: SumTree(5000, n_trees=3), False: SumTree(5000, n_trees=3)}
    for step in range(300):
        hi = min(5000, 20 + 17 * step)
        idx = rng.integers(0, hi, (3, 64))
        idx[:, :4] = idx[:, 4:8]  # duplicates: the last write wins on both
        vals = rng.random((3, 64)) * (rng.random((3, 64)) > 0.1)
        prefixes = rng.random((3, 64))
        got = {}
        for jit, t in trees.items():
            monkeypatch.setattr(segtree, "USE_JIT", jit)
            t.update(idx, vals, validate=False)
            if (t.total <= 0).any():
                continue
            p = prefixes * t.total[:, None]
            p[:, 0] = t.total  # prefix == total: the boundary the safe descent redoes
            got[jit] = t.find_prefixsum_idx(p, return_values=True)
        assert np.array_equal(trees[True]._flat, trees[False]._flat), step
        assert np.array_equal(trees[True]._max, trees[False]._max) and trees[True]._hi == trees[False]._hi
        if got:
            assert np.array_equal(got[True][0], got[False][0]) and np.array_equal(got[True][1], got[False][1])
