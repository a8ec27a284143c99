"""rl.replay.MultiAgentReplay: uniform / PER / aPER sampling, n-step returns, sharing, checkpoints."""

import math
import pickle

import numpy as np
import pytest

from rl.replay import MultiAgentReplay

P, D, A = 3, 4, 5


def _step(rng, B, *, t=0, done=None, guided=None, episode_end=None):
    """One step of B grids; obs[..., 0] carries a tag (t * 10 + agent) to identify transitions."""
    obs = rng.random((B, P, D)).astype(np.float32)
    obs[..., 0] = t * 10 + np.arange(P)
    nxt = rng.random((B, P, D)).astype(np.float32)
    nxt[..., 0] = (t + 1) * 10 + np.arange(P)
    return dict(
        obs=obs,
        action=rng.integers(0, A, (B, P)),
        reward=rng.normal(size=(B, P)),
        next_obs=nxt,
        done=np.zeros(B, bool) if done is None else done,
        next_mask=rng.random((B, P, A)) < 0.7,
        guided=guided,
        episode_end=episode_end,
    )


def _filled(kind="per", capacity=100, n=None, seed=0, **kw):
    rb = MultiAgentReplay(P, capacity, D, A, kind=kind, seed=seed, **kw)
    rng = np.random.default_rng(seed + 100)
    for t in range(capacity if n is None else n):
        rb.add(**_step(rng, 1, t=t))
    return rb


def _chi2_ok(counts, probs):
    n = counts.sum()
    exp = n * probs
    keep = exp > 0
    assert counts[~keep].sum() == 0
    chi2 = ((counts[keep] - exp[keep]) ** 2 / exp[keep]).sum()
    dof = keep.sum() - 1
    return chi2 < dof + 5 * math.sqrt(2 * dof), chi2


# ---------------------------------------------------------------- basics
def test_shapes_dtypes_and_len():
    rb = _filled("per", capacity=50, n=20)
    assert len(rb) == 20
    s = rb.sample(8)
    shapes = dict(
        obs=(P, 8, D),
        action=(P, 8),
        reward=(P, 8),
        next_obs=(P, 8, D),
        discount=(P, 8),
        next_mask=(P, 8, A),
        guided=(P, 8),
        index=(P, 8),
        weight=(P, 8),
    )
    dtypes = dict(
        obs=np.float32,
        action=np.int64,
        reward=np.float32,
        next_obs=np.float32,
        discount=np.float32,
        next_mask=np.bool_,
        guided=np.bool_,
        index=np.int64,
        weight=np.float32,
    )
    assert set(s) == set(shapes)
    for k in shapes:
        assert s[k].shape == shapes[k] and s[k].dtype == dtypes[k], k
    # each predator's batch comes from its own ring: tag = t * 10 + agent
    tags = s["obs"][..., 0].astype(int)
    assert (tags % 10 == np.arange(P)[:, None]).all()
    assert (tags // 10 == s["index"]).all()
    np.testing.assert_array_equal(s["next_obs"][..., 0], s["obs"][..., 0] + 10)
    np.testing.assert_allclose(s["discount"], 0.95)


def test_bad_input_errors():
    rb = MultiAgentReplay(P, 10, D, A)
    with pytest.raises(ValueError, match="empty"):
        rb.sample(4)
    rng = np.random.default_rng(0)
    good = _step(rng, 2)
    with pytest.raises(ValueError, match="obs"):
        rb.add(**{**good, "obs": good["obs"][:, :2]})
    with pytest.raises(ValueError, match="next_mask"):
        rb.add(**{**good, "next_mask": good["next_mask"][..., :3]})
    with pytest.raises(ValueError, match="action"):
        rb.add(**{**good, "action": np.full((2, P), A)})
    rb.add(**good)
    with pytest.raises(IndexError):
        rb.update_priorities(np.full((P, 1), 2), np.ones((P, 1)))  # slot 2 is not filled
    with pytest.raises(ValueError):
        rb.update_priorities(np.zeros((P, 1), int), np.full((P, 1), np.nan))
    with pytest.raises(ValueError):
        MultiAgentReplay(P, 10, D, A, kind="rank")
    with pytest.raises(ValueError):
        MultiAgentReplay(P, 0, D, A)
    with pytest.raises(ValueError, match="prioritized"):
        _filled("uniform", capacity=5).boost(np.zeros((P, 1), int), 2.0)


def test_uniform_samples_only_filled_part_and_evenly():
    rb = _filled("uniform", capacity=1000, n=37)
    s = rb.sample(100_000)
    assert s["index"].max() < 37 and s["index"].min() == 0
    assert (s["weight"] == 1).all()
    for p in range(P):
        ok, chi2 = _chi2_ok(np.bincount(s["index"][p], minlength=37), np.full(37, 1 / 37))
        assert ok, chi2
    rb.update_priorities(s["index"][:, :5], np.ones((P, 5)))  # accepted, no effect


def test_ring_wraparound_all_agents_advance_together():
    cap = 5
    rb = MultiAgentReplay(P, cap, D, A, kind="per", seed=0)
    rng = np.random.default_rng(1)
    t = 0
    for B in (2, 3, 1, 2, 3):  # 11 rows in chunks of several grids
        step = _step(rng, B, t=t)
        step["obs"][..., 0] = (t + np.arange(B))[:, None] * 10 + np.arange(P)
        rb.add(**step)
        t += B
    assert len(rb) == cap and rb.slots == cap
    got = rb.get(np.tile(np.arange(cap), (P, 1)))["obs"][..., 0].astype(int)
    # slot i holds row r with r % 5 == i among the last 5 rows (6..10)
    expect_rows = np.array([r for r in range(t - cap, t)])
    expect = np.zeros(cap, int)
    expect[expect_rows % cap] = expect_rows
    np.testing.assert_array_equal(got, expect[None, :] * 10 + np.arange(P)[:, None])
    s = rb.sample(5000)
    assert set(np.unique(s["index"])) == set(range(cap))
    # a single add larger than the ring keeps the newest rows
    step = _step(rng, 12, t=0)
    step["obs"][..., 0] = (100 + np.arange(12))[:, None] * 10 + np.arange(P)
    rb.add(**step)
    rows = np.sort(rb.get(np.tile(np.arange(cap), (P, 1)))["obs"][0, :, 0].astype(int) // 10)
    np.testing.assert_array_equal(rows, np.arange(107, 112))


def test_deterministic_under_seed():
    a, b = _filled("per", capacity=64, seed=3), _filled("per", capacity=64, seed=3)
    for _ in range(5):
        sa, sb = a.sample(16), b.sample(16)
        for k in sa:
            np.testing.assert_array_equal(sa[k], sb[k])
        td = np.abs(sa["reward"]).astype(np.float64)
        a.update_priorities(sa["index"], td)
        b.update_priorities(sb["index"], td)


# ---------------------------------------------------------------- PER
def test_per_sampling_proportional_to_priority():
    n = 40
    rb = _filled("per", capacity=128, n=n, omega=0.5)
    rng = np.random.default_rng(7)
    td = rng.exponential(size=(P, n)) * (rng.random((P, n)) < 0.8)  # some exact zeros: prio eps**omega
    rb.update_priorities(np.tile(np.arange(n), (P, 1)), td)
    s = rb.sample(200_000)
    assert s["index"].max() < n
    for p in range(P):
        pr = (td[p] + 1e-6) ** 0.5
        ok, chi2 = _chi2_ok(np.bincount(s["index"][p], minlength=n), pr / pr.sum())
        assert ok, (p, chi2)


def test_per_never_unfilled_after_wraparound_and_tiny_priorities():
    rb = _filled("per", capacity=1025, n=300)  # 2048 leaves, 1748 zero
    rb.update_priorities(
        np.tile(np.arange(300), (P, 1)), np.tile(np.r_[np.zeros(299), 1e12], (P, 1))
    )  # one huge, the rest eps
    s = rb.sample(100_000)
    assert s["index"].max() < 300 and (rb.priorities[np.arange(P)[:, None], s["index"]] > 0).all()
    small = _filled("per", capacity=7, n=10)  # wrapped
    s = small.sample(20_000)
    assert set(np.unique(s["index"])) == set(range(7))


def test_per_weights_match_hand_computation():
    rb = _filled("per", capacity=8, n=4, omega=0.5, eps=0.0 + 1e-6)
    td = np.array([[0.0, 1.0, 3.0, 8.0], [2.0, 2.0, 2.0, 2.0], [0.5, 0.0, 0.0, 4.0]])
    rb.update_priorities(np.tile(np.arange(4), (P, 1)), td)
    beta = 0.6
    s = rb.sample(64, beta=beta)
    for p in range(P):
        pr = (td[p] + 1e-6) ** 0.5
        prob = pr / pr.sum()
        w = (4 * prob[s["index"][p]]) ** (-beta)
        np.testing.assert_allclose(s["weight"][p], w / w.max(), rtol=1e-6)
    np.testing.assert_allclose(s["weight"][1], 1.0)  # equal priorities: all 1
    assert np.isclose(s["weight"].max(axis=1), 1.0).all()


def test_beta_annealing_endpoints_and_progress():
    rb = _filled("per", capacity=16, n=16, beta_start=0.4, beta_end=1.0, beta_steps=10)
    td = np.tile(np.arange(16.0), (P, 1))
    rb.update_priorities(np.tile(np.arange(16), (P, 1)), td)
    pr = (td[0] + 1e-6) ** 0.5
    prob = pr / pr.sum()

    def used_beta(s):  # recover beta from one weight ratio
        i = s["index"][0]
        j, k = np.argmin(prob[i]), np.argmax(prob[i])
        return math.log(s["weight"][0][k] / s["weight"][0][j]) / math.log(prob[i][j] / prob[i][k])

    assert rb.beta == pytest.approx(0.4)
    assert used_beta(rb.sample(256)) == pytest.approx(0.4, rel=1e-4)
    for _ in range(4):
        rb.sample(4)
    assert rb.beta == pytest.approx(0.4 + 0.6 * 5 / 10)
    for _ in range(5):
        rb.sample(4)
    assert rb.beta == pytest.approx(1.0)
    assert used_beta(rb.sample(256)) == pytest.approx(1.0, rel=1e-4)
    assert rb.beta == pytest.approx(1.0)  # stays at the end
    rb.set_progress(0.25)
    assert rb.beta == pytest.approx(0.55)
    rb.set_progress(None)
    assert rb.beta == pytest.approx(1.0)


def test_new_transitions_enter_at_max_priority():
    rb = _filled("per", capacity=32, n=4, omega=0.5)
    np.testing.assert_array_equal(rb.priorities[:, :4], 1.0)  # initial max priority 1
    td = np.array([[3.0, 0.1, 0.1, 0.1], [0.1] * 4, [0.0, 8.0, 0.0, 0.0]])
    rb.update_priorities(np.tile(np.arange(4), (P, 1)), td)
    rb.add(**_step(np.random.default_rng(0), 2, t=4))
    expect = np.maximum(1.0, (td.max(axis=1) + 1e-6) ** 0.5)
    np.testing.assert_allclose(rb.priorities[:, 4:6], np.tile(expect[:, None], (1, 2)))
    # lower priorities later do not lower the running maximum
    rb.update_priorities(np.tile(np.arange(6), (P, 1)), np.zeros((P, 6)))
    rb.add(**_step(np.random.default_rng(1), 1, t=6))
    np.testing.assert_allclose(rb.priorities[:, 6], expect)


# ---------------------------------------------------------------- aPER
def _guided_buffer(kind, boost=3.0):
    rb = MultiAgentReplay(P, 64, D, A, kind=kind, guidance_boost=boost, seed=0)
    rng = np.random.default_rng(0)
    guided = np.zeros((20, P), bool)
    guided[:5] = True  # rows 0-4 guided
    guided[5:, 1] = True  # predator 1: all guided
    for t in range(20):
        rb.add(**_step(rng, 1, t=t, guided=guided[t : t + 1]))
    return rb, guided


def test_aper_guided_transitions_enter_and_update_boosted():
    rb, guided = _guided_buffer("aper", boost=3.0)
    np.testing.assert_allclose(rb.priorities[:, :20], np.where(guided.T, 3.0, 1.0))
    idx = np.tile(np.arange(20), (P, 1))
    rb.update_priorities(idx, np.full((P, 20), 0.25))
    base = (0.25 + 1e-6) ** 0.5
    np.testing.assert_allclose(rb.priorities[:, :20], np.where(guided.T, 3.0 * base, base))
    np.testing.assert_allclose(rb.max_priority, 1.0)  # running max stays unboosted
    s = rb.sample(200_000)
    assert (s["guided"] == guided.T[np.arange(P)[:, None], s["index"]]).all()
    frac = (s["index"][0] < 5).mean()  # 5 guided of 20, weight 3
    assert frac == pytest.approx(15 / 30, abs=0.01)
    frac1 = (s["index"][1] < 5).mean()  # predator 1: all guided, even
    assert frac1 == pytest.approx(5 / 20, abs=0.01)
    # plain PER stores the flag but ignores it for priorities
    per, _ = _guided_buffer("per", boost=3.0)
    np.testing.assert_allclose(per.priorities[:, :20], 1.0)


def _rank_buffer(n=20, capacity=64, rank_every=100, shared=False):
    rb = MultiAgentReplay(P, capacity, D, A, kind="aper", aper_variant="rank", rank_every=rank_every, shared=shared)
    rng = np.random.default_rng(0)
    guided = np.zeros((n, P), bool)
    guided[:5] = True  # rows 0-4 guided
    for t in range(n):
        rb.add(**_step(rng, 1, t=t, guided=guided[t : t + 1]))
    return rb, guided


def test_aper_rank_guided_ranked_ahead_of_unguided_with_equal_td():
    rb, guided = _rank_buffer()
    assert "rank" in repr(rb)
    np.testing.assert_array_equal(rb.priorities[:, :20], 1.0)  # nothing ranked yet: all new, rank 1
    idx = np.tile(np.arange(20), (P, 1))
    rb.update_priorities(idx, np.full((P, 20), 0.5))  # the first update ranks everything
    # equal |delta|: the 5 guided first (ranks 1-5, by slot), then the 15 unguided (6-20)
    np.testing.assert_array_equal(rb.priorities[:, :20], np.tile(np.arange(1.0, 21.0) ** -0.5, (P, 1)))
    s = rb.sample(200_000)
    p = np.arange(1.0, 21.0) ** -0.5
    frac = (s["index"] < 5).mean()
    assert frac == pytest.approx(p[:5].sum() / p.sum(), abs=0.01)
    per_guided = np.bincount(s["index"][0], minlength=20)
    assert per_guided[:5].min() > per_guided[5:].max()  # every guided one more often than any unguided
    # a larger |delta| does not lift an unguided transition above the guided ones ...
    td = np.full((P, 20), 0.5)
    td[:, 19] = 100.0
    td[:, 0] = 0.0
    rb.update_priorities(idx, td)
    rb.rerank()
    r = np.round(rb.priorities[:, :20] ** -2).astype(int)  # back to ranks (omega 0.5)
    np.testing.assert_array_equal(r[:, 0], 5)  # last of the guided
    np.testing.assert_array_equal(r[:, 19], 6)  # first of the unguided
    np.testing.assert_array_equal(np.sort(r, axis=1), np.tile(np.arange(1, 21), (P, 1)))


def test_aper_rank_distribution_matches_inverse_rank():
    n = 300
    rb, _ = _rank_buffer(n=n, capacity=n, rank_every=1)
    rng = np.random.default_rng(3)
    td = rng.exponential(size=(P, n))
    rb.update_priorities(np.tile(np.arange(n), (P, 1)), td)
    g = np.zeros(n, bool)
    g[:5] = True
    for p in range(P):  # rank by (guided first, larger |delta| first)
        order = np.lexsort((-td[p], ~g))
        rank = np.empty(n)
        rank[order] = np.arange(1, n + 1)
        probs = rank**-0.5 / (rank**-0.5).sum()
        np.testing.assert_allclose(rb.priorities[p, :n], rank**-0.5)
        counts = np.bincount(rb.sample(100_000)["index"][p], minlength=n)
        ok, chi2 = _chi2_ok(counts, probs)
        assert ok, chi2


def test_aper_rank_between_reranks_uses_the_snapshot_rank():
    rb, _ = _rank_buffer(rank_every=1000)
    idx = np.tile(np.arange(20), (P, 1))
    rb.update_priorities(idx, np.tile(np.arange(20, 0, -1) / 10.0, (P, 1)))  # ranks = slot + 1
    np.testing.assert_allclose(rb.priorities[:, :20], np.tile(np.arange(1.0, 21.0) ** -0.5, (P, 1)))
    # unguided slot 12 gets the largest |delta|: first of the unguided in the snapshot (rank 6)
    rb.update_priorities(np.array([[12], [12], [12]]), np.full((P, 1), 50.0))
    np.testing.assert_allclose(rb.priorities[:, 12], 6.0**-0.5)
    # a new unguided transition: first of its group too; a new guided one: rank 1
    rng = np.random.default_rng(9)
    rb.add(**_step(rng, 1, t=50, guided=np.array([[True, False, False]])))
    np.testing.assert_allclose(rb.priorities[:, 20], [1.0, 6.0**-0.5, 6.0**-0.5])
    assert np.isinf(rb._key[:, 20]).all()


def test_aper_variant_arguments():
    with pytest.raises(ValueError, match="aper_variant"):
        MultiAgentReplay(P, 10, D, A, kind="aper", aper_variant="heap")
    with pytest.raises(ValueError, match="needs kind='aper'"):
        MultiAgentReplay(P, 10, D, A, kind="per", aper_variant="rank")
    with pytest.raises(ValueError, match="rank_every"):
        MultiAgentReplay(P, 10, D, A, kind="aper", aper_variant="rank", rank_every=0)
    # the default variant is the boost: its config (and so its saved states) did not change
    b = MultiAgentReplay(P, 10, D, A, kind="aper")
    assert b.aper_variant == "boost" and "aper_variant" not in b.state_dict()["config"]
    r = MultiAgentReplay(P, 10, D, A, kind="aper", aper_variant="rank")
    with pytest.raises(ValueError, match="other arguments"):
        r.load_state_dict(b.state_dict())
    with pytest.raises(ValueError, match="rerank needs"):
        b.rerank()


def test_boost_hook_changes_sampling_frequency():
    rb = _filled("per", capacity=64, n=20)
    rb.update_priorities(np.tile(np.arange(20), (P, 1)), np.ones((P, 20)))
    rb.boost(np.array([[0, 1], [2, 3], [4, 4]]), 4.0)  # (P, k); a repeat boosts once
    s = rb.sample(200_000)
    # predator 0: slots 0,1 weight 4 of total 18 + 8 = 26
    assert (s["index"][0] < 2).mean() == pytest.approx(8 / 26, abs=0.01)
    assert np.isin(s["index"][1], [2, 3]).mean() == pytest.approx(8 / 26, abs=0.01)
    assert (s["index"][2] == 4).mean() == pytest.approx(4 / 23, abs=0.01)
    # ragged list form
    rb.boost([np.array([10]), np.array([], int), np.array([11, 12, 13])], 2.0)
    assert rb.priorities[0, 10] == pytest.approx(2 * rb.priorities[0, 9])
    assert rb.priorities[2, 13] == pytest.approx(2 * rb.priorities[2, 9])
    # the multiplier lasts until the next update ...
    rb.update_priorities(np.array([[0], [2], [4]]), np.ones((P, 1)))
    assert rb.priorities[0, 0] == pytest.approx(rb.priorities[0, 9])
    # ... unless mark_guided in aPER, which keeps guidance_boost through updates
    ap, _ = _guided_buffer("aper", boost=2.0)
    ap.boost(np.array([[10], [10], [10]]), 5.0, mark_guided=True)
    ap.update_priorities(np.array([[10], [10], [10]]), np.full((P, 1), 0.0))
    np.testing.assert_allclose(ap.priorities[:, 10], 2.0 * (1e-6) ** 0.5)
    with pytest.raises(IndexError):
        rb.boost(np.array([[30], [0], [0]]), 2.0)  # slot 30 not filled


# ---------------------------------------------------------------- n-step
def _all_stored(rb):
    n = len(rb)
    out = rb.get(np.tile(np.arange(n), (P, 1)))
    return {int(round(out["obs"][0, i, 0])): {k: v[:, i] for k, v in out.items()} for i in range(n)}


def test_nstep_returns_termination_and_truncation_by_hand():
    g, n = 0.5, 3
    rb = MultiAgentReplay(P, 100, D, A, kind="uniform", n_step=n, gamma=g, seed=0)
    T = 6
    # two grids; grid 0 terminates after its step 4 (t=4) and starts anew at t=5;
    # grid 1 is truncated (episode_end, not done) after t=2 and starts anew at t=3.
    r = np.zeros((T, 2, P))
    r[:, 0] = (np.arange(T) + 1)[:, None] * np.array([1.0, 10.0, 100.0])  # grid 0: r_t = (t+1)*[1,10,100]
    r[:, 1] = -(np.arange(T) + 1)[:, None] * np.array([1.0, 10.0, 100.0])
    done = np.zeros((T, 2), bool)
    done[4, 0] = True
    end = np.zeros((T, 2), bool)
    end[2, 1] = True
    for t in range(T):
        obs = np.zeros((2, P, D), np.float32)
        obs[:, :, 0] = np.array([[t * 10 + 0], [t * 10 + 5]])  # tag: t*10 + (0 grid0 | 5 grid1)
        nxt = obs + 1000
        rb.add(obs, np.full((2, P), t % A), r[t], nxt, done[t], np.ones((2, P, A), bool), episode_end=end[t])
    st = _all_stored(rb)

    def ret(grid, t0, t1):  # sum_{k} g^k r_{t0+k}, t0..t1 inclusive
        return sum(g ** (k - t0) * r[k, grid] for k in range(t0, t1 + 1))

    expected = {
        # grid 0: episode t=0..4 (terminated at 4), new episode from t=5 (window still open)
        0: (ret(0, 0, 2), 2, g**3),
        10: (ret(0, 1, 3), 3, g**3),
        20: (ret(0, 2, 4), 4, 0.0),
        30: (ret(0, 3, 4), 4, 0.0),
        40: (ret(0, 4, 4), 4, 0.0),
        # grid 1: episode t=0..2 truncated (bootstraps with g^n_actual), new one t=3..5 (window full at 5)
        5: (ret(1, 0, 2), 2, g**3),
        15: (ret(1, 1, 2), 2, g**2),
        25: (ret(1, 2, 2), 2, g**1),
        35: (ret(1, 3, 5), 5, g**3),
    }
    assert set(st) == set(expected), sorted(st)
    for tag, (R, t_last, disc) in expected.items():
        tr = st[tag]
        np.testing.assert_allclose(tr["reward"], R, rtol=1e-6)
        np.testing.assert_allclose(tr["next_obs"][:, 0], (t_last * 10 + tag % 10) + 1000)
        np.testing.assert_allclose(tr["discount"], disc, rtol=1e-6)
        assert (tr["action"] == (tag // 10) % A).all()


def test_nstep_per_agent_done_and_flush_order():
    g = 0.9
    rb = MultiAgentReplay(P, 50, D, A, kind="per", n_step=2, gamma=g, seed=0)
    rng = np.random.default_rng(0)
    rb.add(**_step(rng, 1, t=0))
    assert len(rb) == 0  # window not full yet
    d = np.array([[True, False, False]])  # only predator 0 terminates
    step = _step(rng, 1, t=1, done=d)
    rb.add(**step)
    assert len(rb) == 2  # flushed: starts t=0 and t=1
    st = _all_stored(rb)
    np.testing.assert_allclose(st[0]["discount"], [0.0, g**2, g**2], rtol=1e-6)
    np.testing.assert_allclose(st[10]["discount"], [0.0, g, g], rtol=1e-6)
    assert (rb.priorities[:, :2] == 1.0).all()


def test_nstep_one_discount_and_truncation_bootstraps():
    rb = MultiAgentReplay(P, 10, D, A, kind="uniform", n_step=1, gamma=0.9, seed=0)
    rng = np.random.default_rng(0)
    rb.add(**_step(rng, 3, t=0, done=np.array([False, True, False]), episode_end=np.array([False, True, True])))
    out = rb.get(np.tile(np.arange(3), (P, 1)))
    np.testing.assert_allclose(out["discount"], np.tile([0.9, 0.0, 0.9], (P, 1)), rtol=1e-6)


def test_nstep_grids_subset_matches_full_batch():
    """Adding grids one at a time (grids=) stores the same n-step transitions as all at once."""
    rng = np.random.default_rng(3)
    T, B = 9, 3
    steps = []
    for t in range(T):
        st = _step(rng, B, t=t, done=np.array([t == 3, False, t == 6]), episode_end=np.array([False, t == 4, False]))
        st["obs"][..., 0] = t * 10 + np.arange(B)[:, None]  # tag t*10 + grid
        steps.append(st)
    full = MultiAgentReplay(P, 200, D, A, kind="uniform", n_step=3, gamma=0.8, seed=0)
    part = MultiAgentReplay(P, 200, D, A, kind="uniform", n_step=3, gamma=0.8, seed=0)
    for st in steps:
        full.add(**st)
        for gid in (2, 0, 1):  # any order, one grid a call
            part.add(**{k: (None if v is None else v[gid : gid + 1]) for k, v in st.items()}, grids=[gid])
    a, b = _all_stored(full), _all_stored(part)
    assert set(a) == set(b) and len(a) == len(full) == len(part)
    for tag in a:
        for k in ("reward", "discount", "next_obs", "action"):
            np.testing.assert_array_equal(a[tag][k], b[tag][k], err_msg=f"{tag} {k}")
    # without grids=, a changing B with open windows is refused
    with pytest.raises(ValueError, match="grids="):
        full.add(**{k: (None if v is None else v[:2]) for k, v in steps[0].items()})
    with pytest.raises(ValueError, match="distinct"):
        part.add(**{k: (None if v is None else v[:2]) for k, v in steps[0].items()}, grids=[1, 1])


def test_nstep_windows_survive_checkpoint():
    rb = MultiAgentReplay(P, 40, D, A, kind="per", n_step=3, seed=1)
    rng = np.random.default_rng(2)
    steps = [
        _step(rng, 2, t=t, done=np.array([t == 4, False]), episode_end=np.array([False, t == 6])) for t in range(10)
    ]
    for s in steps[:5]:
        rb.add(**s)
    clone = MultiAgentReplay(P, 40, D, A, kind="per", n_step=3, seed=99)
    clone.load_state_dict(pickle.loads(pickle.dumps(rb.state_dict())))
    for s in steps[5:]:
        rb.add(**s)
        clone.add(**s)
    for f in ("obs", "reward", "discount", "next_obs"):
        np.testing.assert_array_equal(
            rb.get(np.tile(np.arange(len(rb)), (P, 1)))[f], clone.get(np.tile(np.arange(len(clone)), (P, 1)))[f]
        )


# ---------------------------------------------------------------- sharing
def test_shared_pool_every_agent_samples_everyones_experience():
    cap = 10
    rb = MultiAgentReplay(P, cap, D, A, kind="per", shared=True, seed=0)
    rng = np.random.default_rng(0)
    for t in range(4):
        rb.add(**_step(rng, 2, t=t))
    assert len(rb) == 4 * 2 * P and rb.slots == P * cap
    s = rb.sample(20_000)
    owners = s["obs"][..., 0].astype(int) % 10  # which predator lived it
    for p in range(P):
        assert set(np.unique(owners[p])) == set(range(P))  # everyone's experience
    # each predator has its own priorities over the pool
    idx = np.tile(np.arange(24), (P, 1))
    td = np.zeros((P, 24))
    td[0, 0], td[1, 5], td[2, 23] = 1e6, 1e6, 1e6
    rb.update_priorities(idx, td)
    s = rb.sample(1000)
    assert (s["index"][0] == 0).mean() > 0.9 and (s["index"][1] == 5).mean() > 0.9
    assert (s["index"][2] == 23).mean() > 0.9
    # wraparound of the pool: 30 slots
    for t in range(4, 10):
        rb.add(**_step(rng, 2, t=t))
    assert len(rb) == P * cap
    tags = rb.get(np.tile(np.arange(P * cap), (P, 1)))["obs"][0, :, 0].astype(int)
    assert sorted(tags // 10) == sorted([t for t in range(5, 10) for _ in range(2 * P)])


def test_shared_uniform_and_guided_pool():
    rb = MultiAgentReplay(P, 4, D, A, kind="aper", shared=True, guidance_boost=2.0, seed=0)
    g = np.array([[True, False, False]])
    rb.add(**_step(np.random.default_rng(0), 1, guided=g))
    # pooled rows (agent 0, 1, 2) enter every predator's tree; agent 0's row is guided
    np.testing.assert_allclose(rb.priorities[:, :3], np.tile([2.0, 1.0, 1.0], (P, 1)))
    u = MultiAgentReplay(P, 4, D, A, kind="uniform", shared=True, seed=0)
    u.add(**_step(np.random.default_rng(0), 1))
    assert u.sample(1000)["index"].max() == 2


# ---------------------------------------------------------------- checkpoints
@pytest.mark.parametrize(
    "kind,shared,extra",
    [
        ("per", False, {}),
        ("aper", True, {}),
        ("uniform", False, {}),
        ("aper", False, {"aper_variant": "rank", "rank_every": 4}),
        ("aper", True, {"aper_variant": "rank", "rank_every": 2}),
    ],
)
def test_state_dict_roundtrip_resumes_identically(kind, shared, extra):
    rb = MultiAgentReplay(P, 30, D, A, kind=kind, shared=shared, beta_steps=7, seed=5, **extra)
    rng = np.random.default_rng(0)
    for t in range(45 if not shared else 12):  # wrapped
        rb.add(**_step(rng, 1, t=t, guided=rng.random((1, P)) < 0.3))
    for _ in range(3):
        s = rb.sample(8)
        rb.update_priorities(s["index"], rng.exponential(size=(P, 8)))
    state = pickle.loads(pickle.dumps(rb.state_dict()))
    clone = MultiAgentReplay(P, 30, D, A, kind=kind, shared=shared, beta_steps=7, seed=123, **extra)
    clone.load_state_dict(state)
    assert len(clone) == len(rb) and clone.beta == rb.beta
    for i in range(6):
        a, b = rb.sample(16), clone.sample(16)
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
        td = rng.exponential(size=(P, 16))
        rb.update_priorities(a["index"], td)
        clone.update_priorities(b["index"], td)
        step = _step(rng, 1, t=100 + i)
        rb.add(**step)
        clone.add(**step)
    if rb.priorities is not None:
        np.testing.assert_array_equal(rb.priorities, clone.priorities)


def test_state_dict_of_small_buffer_is_small_and_checks_config():
    rb = MultiAgentReplay(P, 1_000_000, D, A, kind="per", seed=0)
    rng = np.random.default_rng(0)
    for t in range(10):
        rb.add(**_step(rng, 10, t=t))
    blob = pickle.dumps(rb.state_dict())
    assert len(blob) < 60_000, len(blob)
    clone = MultiAgentReplay(P, 1_000_000, D, A, kind="per", seed=1)
    clone.load_state_dict(pickle.loads(blob))
    a, b = rb.sample(32), clone.sample(32)
    np.testing.assert_array_equal(a["index"], b["index"])
    np.testing.assert_array_equal(a["obs"], b["obs"])
    with pytest.raises(ValueError, match="other arguments"):
        MultiAgentReplay(P, 1000, D, A, kind="per").load_state_dict(rb.state_dict())


# ---------------------------------------------------------------- benchmark script
def _load_bench(monkeypatch):
    import importlib.util
    import sys
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_replay.py"
    spec = importlib.util.spec_from_file_location("bench_replay", path)
    mod = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "bench_replay", mod)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("without_cpprb", [False, True])
def test_bench_replay_smoke(capsys, monkeypatch, without_cpprb):
    mod = _load_bench(monkeypatch)
    if without_cpprb:
        monkeypatch.setattr(mod, "_load_cpprb", lambda: (None, "ImportError: simulated"))
    elif mod._load_cpprb()[0] is None:
        pytest.skip("cpprb is not installed")
    res = mod.main(["--seconds", "0.05", "--capacity", "5000", "--fill", "2000", "--no-pin"])
    out = capsys.readouterr().out
    assert len(res) == (1 if without_cpprb else 2)
    assert all(r.ours_us > 0 and r.baseline_us > 0 for r in res)
    assert ("could not be imported" in out) == without_cpprb
    assert ("cpprb.PrioritizedReplayBuffer" in out) != without_cpprb
    assert out.count("| PER sample 64") == len(res) and "looped" in out


def test_aper_rank_training_run_resumes_identically(tmp_path, monkeypatch):
    """A training run whose replay is the rank variant, interrupted after its epoch-2 checkpoint and
    resumed, ends with the metrics of the uninterrupted run (the ranking state is checkpointed)."""
    import functools
    import json

    import torch

    import rl.replay
    from rl import train as T
    from rl.config import TrainConfig

    torch.set_num_threads(1)
    # the config's aper_variant picks the variant; rank_every is lowered so the run re-ranks often
    monkeypatch.setattr(rl.replay, "MultiAgentReplay", functools.partial(MultiAgentReplay, rank_every=7))

    def cfg(name):
        c = TrainConfig(grid_size=5, epochs=3, episodes_per_epoch=4, train_episodes=2, max_steps=25)
        c.replay, c.replay_size, c.batch_size, c.learning_starts, c.target_update = "aper", 5000, 16, 16, 50
        c.aper_variant = "rank"
        c.runs_dir, c.name, c.record, c.progress, c.tensorboard = str(tmp_path), name, False, False, False
        return c

    def metrics(name):
        rows = [json.loads(x) for x in (tmp_path / name / "metrics.jsonl").read_text().splitlines()]
        return [{k: v for k, v in r.items() if k not in ("steps_per_s", "seconds")} for r in rows]

    T.train(cfg("full"), log=lambda *a: None)
    test_episodes = T.Trainer.test_episodes
    calls = {"n": 0}

    def crash_in_epoch_3(self):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt  # after the epoch-2 checkpoint
        return test_episodes(self)

    monkeypatch.setattr(T.Trainer, "test_episodes", crash_in_epoch_3)
    with pytest.raises(KeyboardInterrupt):
        T.train(cfg("cut"), log=lambda *a: None)
    assert len(metrics("cut")) == 2
    monkeypatch.setattr(T.Trainer, "test_episodes", test_episodes)
    state = T.load_safe(tmp_path / "cut" / "checkpoint.pt", "checkpoint")["replay"]
    assert state["config"]["aper_variant"] == "rank" and state["rank"]["snap"] is not None
    T.train(T.resume_config("cut", str(tmp_path)), resume=True, log=lambda *a: None)
    assert metrics("cut") == metrics("full")


@pytest.mark.parametrize("alone_jit", [True, False], ids=["alone-compiled", "alone-numpy"])
def test_replay_group_samples_and_updates_each_member_as_it_would_alone(monkeypatch, alone_jit):
    """rl.replay.ReplayGroup (several runs' replays sampled and updated in one call each, as
    rl.train.train_together does) against the same replays sampling and updating on their own (in the
    compiled loops or in numpy): every batch, priority, tree and random stream the same bit for bit;
    PER and aPER (boosted guided transitions), a ring that wraps around, members that skip rounds, and
    one that starts non-empty."""
    import rl.replay as R
    from rl.replay import ReplayGroup

    P, D, A, C = 3, 5, 4, 40

    def make(kind, seed):
        return MultiAgentReplay(P, C, D, A, kind=kind, beta_steps=50, seed=seed)

    kinds = ["per", "aper", "per", "aper"]
    alone = [make(k, s) for s, k in enumerate(kinds)]
    mine = [make(k, s) for s, k in enumerate(kinds)]
    data = np.random.default_rng(7)

    def add(reps, step):
        monkeypatch.setattr(R, "USE_JIT", alone_jit if reps is alone else True)
        g = np.random.default_rng(step)  # the same transitions for both sets
        for r in reps:
            B = 2
            r.add(
                g.random((B, P, D), dtype=np.float32),
                g.integers(0, A, (B, P)),
                g.normal(size=(B, P)),
                g.random((B, P, D), dtype=np.float32),
                g.random(B) < 0.1,
                g.random((B, P, A)) < 0.8,
                guided=g.random((B, P)) < 0.3,
            )

    for step in range(3):  # the last member joins the group non-empty: its contents are moved in
        add(alone, step)
        add(mine, step)
    group = ReplayGroup(mine)
    for step in range(3, 60):
        add(alone, step)
        add(mine, step)
        members = [i for i in range(len(kinds)) if data.random() < 0.8] or [0]
        monkeypatch.setattr(R, "USE_JIT", True)
        got = group.sample(members, 16)
        monkeypatch.setattr(R, "USE_JIT", alone_jit)
        tds = [data.random((P, 16)).astype(np.float32) * 3 for _ in members]
        for i, b, td in zip(members, got, tds):
            want = alone[i].sample(16)
            assert set(b) == set(want)
            for k in want:
                assert b[k].dtype == want[k].dtype and np.array_equal(b[k], want[k]), (step, i, k)
            alone[i].update_priorities(want["index"], td)
        # the batches' own index arrays, or copies (the group takes its own back without stacking them)
        monkeypatch.setattr(R, "USE_JIT", True)
        group.update_priorities(members, [b["index"] if step % 2 else b["index"].copy() for b in got], tds)
    for a, m in zip(alone, mine):
        assert np.array_equal(a.priorities, m.priorities) and np.array_equal(a.max_priority, m.max_priority)
        assert a._rng.bit_generator.state == m._rng.bit_generator.state and a.beta == m.beta
        sa, sm = a.state_dict(), m.state_dict()
        assert all(np.array_equal(sa["data"][f], sm["data"][f]) for f in sa["data"])


# ---------------------------------------------------------------- compiled paths (rl.replay_jit)
def _same_state(a, b):
    """Two replays hold the same thing bit for bit: storage, trees, maxima, streams, counters."""
    assert (a._ptr, a._size, a._sample_calls) == (b._ptr, b._size, b._sample_calls)
    for x, y in zip(a._arrays(), b._arrays()):
        assert x.dtype == y.dtype and np.array_equal(x, y)
    assert np.array_equal(a._max_prio, b._max_prio)
    assert a._rng.bit_generator.state == b._rng.bit_generator.state
    if a._tree is not None:
        ta, tb = a._tree, b._tree
        assert np.array_equal(ta._flat.view(np.int64), tb._flat.view(np.int64)) and ta._hi == tb._hi
        assert np.array_equal(ta._max, tb._max)


def _same_batch(x, y, where):
    assert set(x) == set(y), where
    for k in y:
        assert x[k].dtype == y[k].dtype and x[k].shape == y[k].shape, (where, k)
        assert np.array_equal(x[k], y[k]), (where, k)


@pytest.mark.parametrize(
    "kind, shared, n_step, capacity, omega",
    [
        ("per", False, 1, 37, 0.5),
        ("aper", False, 1, 37, 0.7),
        ("aper", False, 3, 50, 2.0),
        ("per", True, 1, 13, 1.0),
        ("aper", True, 2, 13, 0.5),
        ("uniform", False, 1, 37, 0.5),
        ("uniform", False, 3, 20, 0.5),
    ],
)
def test_compiled_paths_match_numpy(monkeypatch, kind, shared, n_step, capacity, omega):
    """rl.replay.USE_JIT (adds, samples and priority updates in rl.replay_jit's loops) against the numpy
    path: the same batches, weights, trees, maxima and random streams bit for bit, on a capacity that
    is not a power of two, a buffer filling up then wrapping around (a multi-row add too), batch sizes
    1, 7, 64, fixed betas that numpy computes specially (0.5, 2, -1), the omegas it does (0.5, 2) and
    others, guided transitions, grid subsets and episode ends."""
    import rl.replay as R

    make = lambda: MultiAgentReplay(  # noqa: E731
        P, capacity, D, A, kind=kind, omega=omega, n_step=n_step, shared=shared, beta_steps=30, seed=5
    )
    reps = {True: make(), False: make()}
    data = np.random.default_rng(11)
    for step in range(45):
        B = 5 if step == 20 else int(data.integers(1, 4))
        args = _step(data, B, t=step, done=data.random(B) < 0.1, guided=data.random((B, P)) < 0.3)
        args["episode_end"] = data.random(B) < 0.15
        if n_step > 1:
            args["grids"] = np.sort(data.choice(6, B, replace=False))
        batch = int(data.choice([1, 7, 64]))
        beta = [None, None, 0.5, 2.0, -1.0, 0.65][step % 6]
        td = data.exponential(size=(P, batch)) * (data.random((P, batch)) < 0.9)
        td = td.astype(np.float32) if step % 2 else td  # as the agents give them, or float64
        got = {}
        for jit, rb in reps.items():
            monkeypatch.setattr(R, "USE_JIT", jit)
            rb.add(**args)
            if len(rb):
                got[jit] = rb.sample(batch, beta=beta)
                index = got[jit]["index"]
                rb.update_priorities(index.astype(np.uint32) if step % 3 == 0 else index, td)  # any integers
        if got:
            _same_batch(got[True], got[False], step)
        _same_state(reps[True], reps[False])
    assert reps[True]._size == capacity * (P if shared else 1)  # it filled up and wrapped


def test_compiled_update_rejects_non_finite_td_like_numpy(monkeypatch):
    """A NaN or inf TD error raises before anything of that replay (or group member) is written; the
    members before it in the call are updated, as they are one at a time in numpy."""
    import rl.replay as R

    def make(seed):
        rb = _filled("aper", capacity=30, n=20, seed=seed, guidance_boost=3.0)
        return rb

    for bad in (np.nan, np.inf):
        pairs = {jit: [make(s) for s in range(3)] for jit in (True, False)}
        group = R.ReplayGroup(pairs[True])
        td = [np.full((P, 4), 0.5) for _ in range(3)]
        td[1][2, 3] = bad
        monkeypatch.setattr(R, "USE_JIT", True)
        got = group.sample([0, 1, 2], 4)
        with pytest.raises(ValueError, match="finite"):
            group.update_priorities([0, 1, 2], [b["index"] for b in got], td)
        monkeypatch.setattr(R, "USE_JIT", False)
        for k, rb in enumerate(pairs[False]):
            want = rb.sample(4)
            _same_batch(got[k], want, k)
            if k == 1:
                with pytest.raises(ValueError, match="finite"):
                    rb.update_priorities(want["index"], td[k])
                break
            rb.update_priorities(want["index"], td[k])
        for k in range(2):
            _same_state(pairs[True][k], pairs[False][k])
        assert np.array_equal(pairs[True][2].priorities, pairs[False][2].priorities)
        with pytest.raises(ValueError, match="finite"):
            monkeypatch.setattr(R, "USE_JIT", True)
            pairs[True][0].update_priorities(got[0]["index"], td[1])
        _same_state(pairs[True][0], pairs[False][0])


def test_compiled_power_is_numpys():
    """rl.replay_jit's x ** y (priorities and importance weights) is numpy's ``array ** y`` bit for bit,
    the exponents numpy computes specially (0.5, 2, -1: about one value in a thousand differs from
    pow's) and others."""
    import numba

    from rl.replay_jit import _pow

    @numba.njit
    def power(x, y, out):  # pragma: no cover - compiled
        for i in range(x.size):
            out[i] = _pow(x[i], y)

    x = np.random.default_rng(2).random(200_000) * 5
    x[::7] = 1.0
    for y in (0.5, 2.0, -1.0, 1.0, 0.0, 0.4, 0.7, 1.3, np.nan, np.inf, -np.inf):
        out = np.empty_like(x)
        power(x, y, out)
        assert np.array_equal(out.view(np.int64), (x**y).view(np.int64)), y


def test_replay_group_sample_of_an_empty_member_raises_after_the_draws_before_it():
    """A member that cannot be sampled raises in ReplayGroup.sample as its own sample would; the members
    before it in the call have drawn their batch's numbers (as they do one at a time) but counted no
    call, and the members after it have drawn nothing."""
    from rl.replay import ReplayGroup

    reps = [_filled("per", capacity=20, n=5, seed=s) for s in range(3)]
    empty = MultiAgentReplay(P, 20, D, A, kind="per", seed=9)
    group = ReplayGroup([reps[0], empty, reps[1], reps[2]])
    states = [r._rng.bit_generator.state for r in reps]
    with pytest.raises(ValueError, match="empty replay buffer"):
        group.sample([2, 0, 1, 3], 6)
    ref = np.random.default_rng()
    for r, st, drew in zip(reps, states, (True, True, False)):
        ref.bit_generator.state = st
        if drew:
            ref.random((P, 6))
        assert r._rng.bit_generator.state == ref.bit_generator.state and r._sample_calls == 0


def test_replay_group_refuses_members_and_slots_that_are_not_its_own():
    """The group's compiled loops index with member numbers and slots unchecked, so the group checks them
    first: a member outside the group, indices of another predator count or outside the capacity are
    refused before anything is written; member numbers given as an array work as a list does."""
    from rl.replay import ReplayGroup

    reps = [_filled("per", capacity=20, n=8, seed=s) for s in range(2)]
    group = ReplayGroup(reps)
    with pytest.raises(IndexError, match=r"members must be in \[0, 2\)"):
        group.sample([0, 2], 4)
    batches = group.sample(np.array([1, 0]), 4)
    td = [np.ones((P, 4), np.float32), np.ones((P, 4), np.float32)]
    trees = group._trees.copy()
    with pytest.raises(IndexError):
        group.update_priorities([1, 5], [b["index"] for b in batches], td)
    with pytest.raises(ValueError, match=r"slots in \[0, 20\)"):
        group.update_priorities([1, 0], [b["index"] + 20 for b in batches], td)
    with pytest.raises(ValueError, match="indices must have shape"):
        group.update_priorities([1, 0], [b["index"][:1] for b in batches], [t[:1] for t in td])
    assert np.array_equal(group._trees, trees)  # nothing written
    group.update_priorities(np.array([1, 0]), [b["index"] for b in batches], td)
    assert not np.array_equal(group._trees, trees)


def test_replay_group_refuses_a_member_whose_storage_or_tree_was_replaced():
    """A member's arrays and tree are its rows of the group's (written in place by every method): one
    rebound after joining would have the compiled loops read the group's old rows while the member writes
    its new array, so sampling and priority updates refuse to go on, naming the member."""
    from rl.replay import ReplayGroup

    reps = [_filled("per", capacity=20, n=8, seed=s) for s in range(2)]
    group = ReplayGroup(reps)
    batches = group.sample([0, 1], 4)
    td = [np.ones((P, 4), np.float32), np.ones((P, 4), np.float32)]
    reps[1]._tree._flat = reps[1]._tree._flat.copy()
    with pytest.raises(RuntimeError, match="member 1: its storage or sum tree was replaced"):
        group.sample([0, 1], 4)
    with pytest.raises(RuntimeError, match="member 1"):
        group.update_priorities([0, 1], [b["index"] for b in batches], td)
    group.sample([0], 4)  # the other member goes on
    reps[0]._reward = reps[0]._reward.copy()
    with pytest.raises(RuntimeError, match="member 0"):
        group.sample([0], 4)
