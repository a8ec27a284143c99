"""Scripted policies, the capture upper bound and the evaluation loop."""

import numpy as np
import pytest

from rl.core import PursuitCore
from rl.evaluate import run_policy
from rl.policies import blocking_cells, capture_upper_bound, greedy_chase, random_policy


def test_bound_is_the_boundary_on_10x10_with_3(rules):
    bound, frac = capture_upper_bound(rules, (10, 10), 3)
    assert frac == 36 / 100 and bound.sum() == 36
    assert bound[0].all() and bound[-1].all() and bound[:, 0].all() and bound[:, -1].all()
    assert not bound[1:-1, 1:-1].any()
    assert capture_upper_bound(rules, (10, 10), 2)[1] == 4 / 100  # corners only
    assert capture_upper_bound(rules, (10, 10), 4)[1] == 1.0
    assert capture_upper_bound(rules, (5, 8), 3)[1] == (4 + 2 * 6 + 2 * 3) / 40
    sub, f = capture_upper_bound(rules, (10, 10), 3, prey_cells=[(0, 0), (5, 5)])
    assert f == 0.5 and sub.sum() == 1 and sub[0, 0]
    assert sorted(blocking_cells(rules, (10, 10), (0, 0))) == [(0, 1), (1, 0)]
    with pytest.raises(ValueError, match="outside"):
        capture_upper_bound(rules, (10, 10), 3, prey_cells=[(10, 0)])


def test_random_policy_is_legal_seeded_and_uniform(rules):
    c = PursuitCore(rules, grid_size=(5, 8), n_predators=3, n_prey=1, batch_size=256, seed=0)
    c.reset(seed=0)
    a1 = random_policy(c, np.random.default_rng(1))
    a2 = random_policy(c, np.random.default_rng(1))
    assert np.array_equal(a1, a2) and a1.shape == (256, 3)
    mask = c.action_mask
    assert np.take_along_axis(mask, a1[..., None], -1).all()
    counts = np.zeros(rules.n_actions)
    for s in range(20):
        a = random_policy(c, np.random.default_rng(s))
        full = mask.all(-1)  # predators with every action legal
        counts += np.bincount(a[full], minlength=rules.n_actions)
    assert counts.min() > 0.8 * counts.mean()


def test_greedy_in_mode_f_captures_exactly_the_capturable(rules):
    for shape in [(10, 10), (5, 8)]:
        bound, _ = capture_upper_bound(rules, shape, 3)
        c = PursuitCore(rules, grid_size=shape, n_predators=3, n_prey=1, prey_mode="F", batch_size=300, seed=2)
        c.reset(seed=2)
        start = c.prey[:, 0]
        while not c.done.all():
            _, _, term, _, _ = c.step(greedy_chase(c))
        capturable = bound[start[:, 0], start[:, 1]]
        assert not (term & ~capturable).any(), "captured a prey the bound calls uncapturable"
        assert term[capturable].mean() >= 0.95


def test_greedy_beats_random_in_mode_r(rules):
    kw = dict(rules=rules, prey_mode="R", n_episodes=100, seed=3)
    greedy = run_policy(greedy_chase, **kw)
    rand = run_policy(random_policy, **kw)
    assert greedy["success_rate"] >= 0.95
    assert greedy["mean_steps_to_capture"] < 30
    assert greedy["success_rate"] > rand["success_rate"] + 0.5
    assert greedy["mean_score"] > rand["mean_score"]


def test_run_policy_metrics_and_determinism(rules):
    r1 = run_policy(greedy_chase, 40, seed=5, rules=rules, prey_mode="F", batch_size=16, grid_size=(5, 8))
    r2 = run_policy(greedy_chase, 40, seed=5, rules=rules, prey_mode="F", batch_size=16, grid_size=(5, 8))
    assert r1["episodes"] == 40 and len(r1["steps"]) == 40
    assert all(np.array_equal(r1[k], r2[k]) for k in ("steps", "success", "score"))
    s = r1["success"]
    assert r1["success_rate"] == s.mean()
    assert r1["mean_steps_to_capture"] == pytest.approx(r1["steps"][s].mean())
    # a team's score: every predator's step cost each step, plus the capture reward when captured
    P = 3
    expected = P * (rules.reward_value("step") * r1["steps"] + rules.reward_value("capture") * s)
    conflicts = r1["score"] - expected
    assert (conflicts <= 1e-6).all()  # conflicts can only cost
    assert r1["mean_score"] == pytest.approx(r1["score"].mean())
    # batches draw fresh starts: no two batches repeat each other
    assert not np.array_equal(r1["steps"][:16], r1["steps"][16:32])


def test_convergence_run_without_step_limit_from_a_fixed_start(rules):
    opts = {"predators": [(9, 9), (9, 8), (8, 9)], "prey": [(0, 0)]}
    r = run_policy(greedy_chase, 20, seed=0, rules=rules, prey_mode="R", max_steps=None, options=opts)
    assert r["success_rate"] == 1.0
    # predators are 16 moves from the cells next to the prey, and a step closes at most 2 of them
    assert r["steps"].min() >= 8


def test_greedy_keeps_given_actions_and_avoids_their_cells(rules):
    c = PursuitCore(rules, grid_size=(5, 8), n_predators=2, n_prey=1, prey_mode="F")
    # both predators want (0, 1) next to the corner prey; predator_0 is told to go there
    c.set_state(predators=[(1, 1), (0, 2)], prey=[(0, 0)])
    up = rules.action_index("up")
    given = np.array([[up, -1]])
    a = greedy_chase(c, given=given)
    assert a[0, 0] == up
    assert a[0, 1] != rules.action_index("left")  # would collide with predator_0 in (0, 1)
