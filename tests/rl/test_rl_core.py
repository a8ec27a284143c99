"""The batched pursuit core: rules from the knowledge base, checked against kbs.inquiry."""

import dataclasses

import numpy as np
import pytest

from kbs import inquiry
from kbs.rules import CELL_OCCUPIED, CONFLICT_RANDOM_WINNER, IllegalityRule
from rl.core import PursuitCore

ODD_SHAPES = [(5, 8), (3, 7), (8, 5), (1, 6)]


def core(rules, shape=(5, 8), P=3, Q=1, mode="F", B=1, **kw):
    return PursuitCore(rules, grid_size=shape, n_predators=P, n_prey=Q, prey_mode=mode, batch_size=B, **kw)


def act(rules, name):
    return rules.action_index(name)


def stay_all(c):
    return np.full((c.B, c.P), act(c.rules, "stay"))


def random_run(c, steps, seed):
    """Random actions (legal or not); yields (before, actions, after-step results)."""
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        before = c.positions()
        a = rng.integers(0, c.A, (c.B, c.P))
        out = c.step(a)
        yield before, a, out


# ---------------------------------------------------------------- legality
@pytest.mark.parametrize("shape", ODD_SHAPES)
def test_mask_equals_inquiry_on_random_states(rules, shape):
    c = core(rules, shape, P=3, Q=2, mode="R", B=32, seed=3, auto_reset=True)
    obs, info = c.reset(seed=5)
    assert np.array_equal(
        info["action_mask"], inquiry.legal_action_mask(rules, shape, c.predators, c.prey, c.prey_alive)
    )
    for _, _, (_obs, _rew, _term, _trunc, info) in random_run(c, 150, seed=1):
        expected = inquiry.legal_action_mask(rules, shape, c.predators, c.prey, c.prey_alive)
        assert info["action_mask"].shape == (32, 3, rules.n_actions)
        assert np.array_equal(info["action_mask"], expected)


def test_mask_equals_inquiry_with_an_extra_rule(rules):
    """An ontology that also forbids moving onto any occupied cell (prey included)."""
    moves = ~np.asarray(rules.is_stay)
    extra = IllegalityRule("OccupiedBlockedOption", "urn:test#OccupiedBlockedOption", "occupied", CELL_OCCUPIED, moves)
    r2 = dataclasses.replace(rules, illegality_rules=rules.illegality_rules + (extra,))
    c = core(r2, (6, 4), P=4, Q=3, mode="R", B=32, seed=0, auto_reset=True)
    c.reset(seed=0)
    for _, _, (_, _, _, _, info) in random_run(c, 100, seed=2):
        assert np.array_equal(
            info["action_mask"], inquiry.legal_action_mask(r2, c.shape, c.predators, c.prey, c.prey_alive)
        )


def test_illegal_action_is_stay_and_flagged(rules):
    c = core(rules, (5, 8), P=2, Q=1)
    c.set_state(predators=[(0, 0), (0, 1)], prey=[(4, 7)])
    a = np.array([[act(rules, "up"), act(rules, "left")]])  # off grid; into predator_0's cell
    obs, rew, term, trunc, info = c.step(a)
    assert np.array_equal(c.predators[0], [(0, 0), (0, 1)])
    assert info["illegal"].tolist() == [[True, True]]
    assert not info["conflict"].any()
    a = np.array([[act(rules, "down"), act(rules, "right")]])
    _, _, _, _, info = c.step(a)
    assert np.array_equal(c.predators[0], [(1, 0), (0, 2)])
    assert not info["illegal"].any()


def test_up_decreases_row_and_left_decreases_col(rules):
    c = core(rules, (5, 8), P=1, Q=1)
    c.set_state(predators=[(2, 3)], prey=[(4, 7)])
    c.step([[act(rules, "up")]])
    assert c.predators[0, 0].tolist() == [1, 3]
    c.step([[act(rules, "right")]])
    assert c.predators[0, 0].tolist() == [1, 4]
    c.step([[act(rules, "down")]])
    c.step([[act(rules, "left")]])
    assert c.predators[0, 0].tolist() == [2, 3]


# ---------------------------------------------------------------- invariants
@pytest.mark.parametrize("shape", ODD_SHAPES)
@pytest.mark.parametrize("mode", ["F", "R"])
def test_no_two_predators_and_no_two_prey_share(rules, shape, mode):
    P, Q = (3, 2) if shape != (1, 6) else (2, 2)
    c = core(rules, shape, P=P, Q=Q, mode=mode, B=64, seed=11, auto_reset=True)
    c.reset(seed=11)
    H, W = shape
    for _, _, _ in random_run(c, 200, seed=4):
        pred, prey, alive = c.predators, c.prey, c.prey_alive
        assert (pred[..., 0] >= 0).all() and (pred[..., 0] < H).all()
        assert (pred[..., 1] >= 0).all() and (pred[..., 1] < W).all()
        same = (pred[:, :, None] == pred[:, None, :]).all(-1) & ~np.eye(P, dtype=bool)
        assert not same.any()
        both = alive[:, :, None] & alive[:, None, :] & ~np.eye(Q, dtype=bool)
        assert not ((prey[:, :, None] == prey[:, None, :]).all(-1) & both).any()
        # a live prey shares its cell with at most one predator
        share = (prey[:, :, None] == pred[:, None, :]).all(-1).sum(-1)
        assert (share[alive] <= 1).all()


@pytest.mark.parametrize("shape", [(5, 8), (7, 3)])
def test_prey_in_mode_r_moves_only_to_empty_neighbours(rules, shape):
    c = core(rules, shape, P=3, Q=2, mode="R", B=64, seed=7)
    c.reset(seed=7)
    offsets = {tuple(o) for o in np.asarray(rules.neighbour_offsets).tolist()}
    moved = 0
    for before, _a, (_, _, _, _, _info) in random_run(c, 60, seed=9):
        pred_after = c.predators  # prey move after the predators: these were in place
        prey_after = c.prey
        for b in range(c.B):
            for q in range(c.Q):
                if not c.prey_alive[b, q]:
                    continue
                old, new = tuple(before["prey"][b, q]), tuple(prey_after[b, q])
                if old == new:
                    continue
                moved += 1
                assert (new[0] - old[0], new[1] - old[1]) in offsets
                assert 0 <= new[0] < shape[0] and 0 <= new[1] < shape[1]
                assert not any(tuple(p) == new for p in pred_after[b])
                for q2 in range(c.Q):
                    if q2 != q and c.prey_alive[b, q2]:
                        assert tuple(prey_after[b, q2]) != new
                        if q2 > q:  # prey move in index order: a later prey had not left its cell yet
                            assert tuple(before["prey"][b, q2]) != new, "moved onto another prey"
        if c.done.all():
            break
    assert moved > 50


def test_prey_in_mode_f_never_moves(rules):
    c = core(rules, (5, 8), P=3, Q=2, mode="F", B=32, seed=1)
    c.reset(seed=1)
    start = c.prey
    for _ in random_run(c, 50, seed=1):
        pass
    assert np.array_equal(c.prey, start)


# ---------------------------------------------------------------- capture
def captured_after_staying(rules, shape, predators, prey, P=None):
    c = core(rules, shape, P=len(predators), Q=len(prey), mode="F")
    c.set_state(predators=predators, prey=prey)
    obs, rew, term, trunc, info = c.step(stay_all(c))
    return c, rew, term, info


def test_corner_prey_captured_by_two(rules):
    c, rew, term, info = captured_after_staying(rules, (5, 8), [(0, 1), (1, 0), (3, 3)], [(0, 0)])
    assert info["captured"].tolist() == [[True]]
    assert term.tolist() == [True] and not c.prey_alive.any()
    expected = rules.reward_value("step") + rules.reward_value("capture")
    assert rew.tolist() == [[expected] * 3]
    assert sum(info["reward_parts"].values()).tolist() == rew.tolist()


def test_edge_prey_captured_by_three(rules):
    c, rew, term, info = captured_after_staying(rules, (5, 8), [(0, 2), (0, 4), (1, 3)], [(0, 3)])
    assert info["captured"].tolist() == [[True]] and term[0]
    c, rew, term, info = captured_after_staying(rules, (5, 8), [(2, 6), (4, 7), (1, 7)], [(2, 7)])
    assert not info["captured"].any() and not term[0]  # (3, 7) is still free
    c, rew, term, info = captured_after_staying(rules, (5, 8), [(2, 6), (3, 7), (1, 7)], [(2, 7)])
    assert info["captured"].tolist() == [[True]]


def test_interior_prey_needs_four(rules):
    c, rew, term, info = captured_after_staying(rules, (5, 8), [(1, 3), (3, 3), (2, 2)], [(2, 3)])
    assert not info["captured"].any() and not term[0]
    c, rew, term, info = captured_after_staying(rules, (5, 8), [(1, 3), (3, 3), (2, 2), (2, 4)], [(2, 3)])
    assert info["captured"].tolist() == [[True]]


def test_three_predators_never_capture_in_the_interior(rules):
    c = core(rules, (6, 7), P=3, Q=1, mode="R", B=128, seed=2, auto_reset=True)
    c.reset(seed=2)
    n = 0
    for before, _, (_, _, _term, _, info) in random_run(c, 300, seed=3):
        for b in np.flatnonzero(info["captured"][:, 0]):
            r, col = before["prey"][b, 0]
            assert r in (0, 5) or col in (0, 6), "captured away from the boundary with 3 predators"
            n += 1
    assert n > 0


def test_predator_on_prey_cell_does_not_prevent_capture(rules):
    c, rew, term, info = captured_after_staying(rules, (5, 8), [(0, 0), (0, 1), (1, 0)], [(0, 0)])
    assert info["captured"].tolist() == [[True]]


def test_capture_equals_inquiry_capture_mask(rules):
    c = core(rules, (4, 6), P=3, Q=2, mode="F", B=256, seed=5)
    c.reset(seed=5)
    rng = np.random.default_rng(5)
    total = 0
    for _ in range(100):
        prey, alive, done = c.prey, c.prey_alive.copy(), c.done.copy()
        _, _, _, _, info = c.step(rng.integers(0, c.A, (c.B, c.P)))
        # mode F: prey do not move, so the capture check saw the predators' new cells and these prey
        expected = inquiry.capture_mask(rules, c.shape, c.predators, prey, alive) & ~done[:, None]
        assert np.array_equal(info["captured"], expected)
        total += info["captured"].sum()
    assert total > 30


def test_captured_prey_frees_its_cell(rules):
    c = core(rules, (5, 8), P=3, Q=2, mode="F")
    c.set_state(predators=[(0, 1), (1, 0), (3, 3)], prey=[(0, 0), (4, 7)])
    _, _, term, _, info = c.step(stay_all(c))
    assert info["captured"].tolist() == [[True, False]] and not term[0]
    down = act(rules, "down")
    up = act(rules, "up")
    left = act(rules, "left")
    c.step([[left, down, up]])  # predator_0 may enter the freed corner
    assert c.predators[0, 0].tolist() == [0, 0]


# ---------------------------------------------------------------- conflicts
def test_two_predators_into_one_cell_both_stay(rules):
    c = core(rules, (5, 8), P=3, Q=1, mode="F")
    c.set_state(predators=[(2, 2), (2, 4), (0, 0)], prey=[(4, 7)])
    a = [[act(rules, "right"), act(rules, "left"), act(rules, "stay")]]
    obs, rew, term, trunc, info = c.step(a)
    assert c.predators[0].tolist() == [[2, 2], [2, 4], [0, 0]]
    assert info["conflict"].tolist() == [[True, True, False]]
    assert not info["illegal"].any()
    conflict_parts = [comp.name for comp in rules.rewards if comp.event == "conflict"]
    assert conflict_parts
    for name in conflict_parts:
        value = next(comp.value for comp in rules.rewards if comp.name == name)
        assert info["reward_parts"][name].tolist() == [[value, value, 0.0]]
    step = rules.reward_value("step")
    conf = rules.reward_value("conflict")
    # per move to the nearest free neighbour cell, (3, 7) or (4, 6), of the prey at (4, 7): 6, 4 and 10 moves
    dist = rules.reward_value("blocking_distance")
    np.testing.assert_allclose(rew, [[step + conf + 6 * dist, step + conf + 4 * dist, step + 10 * dist]], rtol=1e-6)
    np.testing.assert_allclose(rew, sum(info["reward_parts"].values()), rtol=1e-6)


def test_random_winner_moves_exactly_one(rules):
    r2 = dataclasses.replace(rules, conflict_resolution=CONFLICT_RANDOM_WINNER)
    c = core(r2, (5, 8), P=3, Q=1, mode="F", B=200, seed=0)
    c.set_state(predators=[(2, 2), (2, 4), (1, 3)], prey=[(4, 7)])
    a = np.tile([act(r2, "right"), act(r2, "left"), act(r2, "down")], (200, 1))
    c.step(a)
    at = (c.predators == np.array([2, 3])).all(-1)
    assert (at.sum(1) == 1).all()
    winners = at.argmax(1)
    assert set(np.unique(winners)) == {0, 1, 2}  # seeded but not always the same one


# ---------------------------------------------------------------- placement, seeds, layout
def test_exact_placement_via_options(rules):
    c = core(rules, (5, 8), P=3, Q=2, mode="R", B=4)
    obs, info = c.reset(seed=0, options={"predators": [(0, 0), (4, 7), (2, 3)], "prey": [(1, 1), (2, 3)]})
    assert (c.predators == np.array([(0, 0), (4, 7), (2, 3)])).all()
    assert (c.prey == np.array([(1, 1), (2, 3)])).all()  # one prey may share with one predator
    assert np.array_equal(
        info["action_mask"], inquiry.legal_action_mask(rules, c.shape, c.predators, c.prey, c.prey_alive)
    )
    c.reset(seed=1, options={"predators": [(0, 0), (4, 7), (2, 3)]})
    assert (c.predators == np.array([(0, 0), (4, 7), (2, 3)])).all()
    flat = c.prey[..., 0] * 8 + c.prey[..., 1]
    assert not np.isin(flat, [0, 39, 19]).any()


@pytest.mark.parametrize(
    "options, message",
    [
        ({"predators": [(0, 0), (0, 0), (1, 1)]}, "more than 1 predators"),
        ({"predators": [(0, 0), (5, 0), (1, 1)]}, "outside the 5x8 grid"),
        ({"predators": [(0, 0), (0, -1), (1, 1)]}, "outside"),
        ({"predators": [(0, 0), (1, 1)]}, "expected 3 predator"),
        ({"prey": [(1, 1), (1, 1)]}, "more than 1 prey"),
    ],
)
def test_bad_placement_is_a_clear_error(rules, options, message):
    c = core(rules, (5, 8), P=3, Q=2)
    with pytest.raises(ValueError, match=message):
        c.reset(seed=0, options=options)


def test_random_placement_is_on_distinct_cells(rules):
    c = core(rules, (3, 3), P=5, Q=4, mode="R", B=500)
    c.reset(seed=0)
    cells = np.concatenate([c.predators, c.prey], axis=1)
    flat = cells[..., 0] * 3 + cells[..., 1]
    assert (np.sort(flat, axis=1) == np.arange(9)).all()  # 9 agents fill the 9 cells
    # and the placement is random: predator_0 starts on every cell sometime
    assert len(np.unique(flat[:, 0])) == 9


def test_determinism_under_a_seed(rules):
    def trajectory(seed):
        c = core(rules, (5, 8), P=3, Q=2, mode="R", B=16, auto_reset=True)
        obs, _ = c.reset(seed=seed)
        out = [obs]
        rng = np.random.default_rng(0)
        for _ in range(80):
            o, r, te, tr, info = c.step(rng.integers(0, c.A, (16, 3)))
            out += [o, r, te, tr, c.predators, c.prey]
        return out

    a, b, other = trajectory(4), trajectory(4), trajectory(5)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not all(np.array_equal(x, y) for x, y in zip(a, other))


def test_observation_layout_non_square(rules):
    c = core(rules, (5, 8), P=3, Q=2)
    obs, _ = c.set_state(predators=[(1, 2), (4, 7), (0, 0)], prey=[(2, 5), (3, 1)], prey_alive=[True, False])
    assert obs.dtype == np.float32 and obs.shape == (1, 3, c.obs_dim) and c.obs_dim == 2 + 3 * 2 + 2 * 2
    names = [name for name, _ in c.obs_layout]
    assert names[:5] == ["self.row", "self.col", "prey[0].drow", "prey[0].dcol", "prey[0].alive"]
    o = obs[0, 0]
    np.testing.assert_allclose(o, [1 / 4, 2 / 7, 1 / 4, 3 / 7, 1, 0, 0, 0, 3 / 4, 5 / 7, -1 / 4, -2 / 7], rtol=1e-6)
    o = obs[0, 2]  # predator_2: others are predator_0 then predator_1
    np.testing.assert_allclose(o, [0, 0, 2 / 4, 5 / 7, 1, 0, 0, 0, 1 / 4, 2 / 7, 1, 1], rtol=1e-6)


def test_prey_neighbour_fields_non_square(rules):
    c = core(rules, (5, 8), P=3, Q=2, prey_neighbours=True)
    K = len(rules.neighbour_offsets)
    assert c.obs_dim == 2 + 3 * 2 + 2 * 2 + (K + 2) * 2
    names = [name for name, _ in c.obs_layout]
    assert names[12 : 12 + K + 2] == [f"prey[0].nb{k}" for k in range(K)] + ["prey[0].free_drow", "prey[0].free_dcol"]
    # prey 0 at (4, 7) (bottom-right corner); its neighbours by offset: (3, 7) holds predator_1, (4, 6) free,
    # (4, 8) and (5, 7) off the grid; prey 1 is captured
    obs, _ = c.set_state(predators=[(1, 2), (3, 7), (4, 5)], prey=[(4, 7), (3, 1)], prey_alive=[True, False])
    offs = [tuple(o) for o in np.asarray(rules.neighbour_offsets).tolist()]
    expect_blocked = [
        1.0 if (4 + dr, 7 + dc) == (3, 7) or not (0 <= 4 + dr < 5 and 0 <= 7 + dc < 8) else 0.0 for dr, dc in offs
    ]
    assert sum(expect_blocked) == K - 1
    for p in range(3):
        np.testing.assert_array_equal(obs[0, p, 12 : 12 + K], expect_blocked)
        np.testing.assert_array_equal(obs[0, p, 12 + K + 2 :], 0.0)  # captured prey 1: all 0
    # nearest cell each predator could still fill: (4, 6) for predators 0 and 2, its own cell for predator_1
    np.testing.assert_allclose(obs[0, 0, 12 + K : 12 + K + 2], [3 / 4, 4 / 7], rtol=1e-6)
    np.testing.assert_allclose(obs[0, 1, 12 + K : 12 + K + 2], [0, 0])
    np.testing.assert_allclose(obs[0, 2, 12 + K : 12 + K + 2], [0, 1 / 7], rtol=1e-6)
    low, high = c.observation_bounds()
    assert ((obs[0] >= low) & (obs[0] <= high)).all()
    # the fields are those of the state after a step, and the same in a batch with auto-reset's final_obs
    c2 = core(rules, (5, 8), P=3, Q=1, B=64, prey_neighbours=True, auto_reset=True, seed=1)
    obs, _ = c2.reset()
    low2, high2 = c2.observation_bounds()
    rng = np.random.default_rng(0)
    captures = 0
    for _ in range(40):
        obs, _, term, trunc, info = c2.step(rng.integers(0, c2.A, (64, 3)))
        fresh = PursuitCore(rules, grid_size=(5, 8), n_prey=1, batch_size=64, prey_neighbours=True)
        expect, _ = fresh.set_state(c2.predators, c2.prey)
        np.testing.assert_array_equal(obs, expect)
        assert ((obs >= low2) & (obs <= high2)).all()
        if term.any():  # the last observation of a capture: the captured prey's fields are all 0
            captures += 1
            np.testing.assert_array_equal(info["final_obs"][term][..., 2 + 3 + 4 :], 0.0)
    assert captures
    # without the option the observation is the plain one
    assert core(rules, (5, 8), P=3, Q=2).obs_dim == 2 + 3 * 2 + 2 * 2


def test_blocking_distance_reward_counts_moves_to_a_free_neighbour_cell(rules):
    comp = [r for r in rules.rewards if r.event == "blocking_distance"]
    assert comp, "the game's distance cost is paid on pu:BlockingCellDistanceEvent"
    per_move = rules.reward_value("blocking_distance")
    c = core(rules, (5, 8), P=3, Q=1)
    # prey at (2, 7) on the right edge: cells to block (1, 7), (3, 7), (2, 6). predator_0 stands on the prey's
    # cell (one move from any), predator_1 holds (1, 7), predator_2 at (0, 0) is 8 moves from (2, 6)
    c.set_state(predators=[(2, 7), (1, 7), (0, 0)], prey=[(2, 7)])
    _, _, term, _, info = c.step(stay_all(c))
    np.testing.assert_allclose(info["reward_parts"][comp[0].name], [[per_move, 0.0, 8 * per_move]], rtol=1e-6)
    # predator_2 cannot count the cell predator_1 holds: from (1, 6) it is 1 move to (2, 6), not 0 to (1, 7)
    c.set_state(predators=[(3, 7), (1, 7), (1, 6)], prey=[(2, 7)])
    _, _, term, _, info = c.step(stay_all(c))
    assert not term.any()
    np.testing.assert_allclose(info["reward_parts"][comp[0].name], [[0.0, 0.0, per_move]], rtol=1e-6)
    # the capturing step pays nothing: no live prey is left
    c.set_state(predators=[(3, 7), (1, 7), (2, 5)], prey=[(2, 7)])
    _, _, term, _, info = c.step([[act(rules, "stay"), act(rules, "stay"), act(rules, "right")]])
    assert term.all() and (info["reward_parts"][comp[0].name] == 0).all()


# ---------------------------------------------------------------- episodes
def test_truncation_at_step_limit_and_no_limit(rules):
    c = core(rules, (5, 8), P=1, Q=1, mode="F", B=2)
    c.set_state(predators=[(0, 0)], prey=[(4, 7)])
    for i in range(rules.step_limit):
        _, _, term, trunc, _ = c.step(stay_all(c))
        assert trunc.all() == (i == rules.step_limit - 1) and not term.any()
    _, rew, _, trunc, _ = c.step(stay_all(c))  # frozen once ended
    assert trunc.all() and (rew == 0).all() and (c.t == rules.step_limit).all()
    for max_steps in (None, 0):
        c = core(rules, (5, 8), P=1, Q=1, mode="F", max_steps=max_steps)
        c.set_state(predators=[(0, 0)], prey=[(4, 7)])
        for _ in range(rules.step_limit * 3):
            _, _, term, trunc, _ = c.step(stay_all(c))
            assert not trunc.any() and not term.any()
    c = core(rules, (5, 8), P=1, Q=1, mode="F", max_steps=7)
    c.set_state(predators=[(0, 0)], prey=[(4, 7)])
    assert [bool(c.step(stay_all(c))[3][0]) for _ in range(7)] == [False] * 6 + [True]


def test_auto_reset_same_step_convention(rules):
    c = core(rules, (5, 8), P=3, Q=1, mode="F", B=3, auto_reset=True, max_steps=5)
    c.reset(seed=0)
    c.set_state(
        predators=[[(0, 1), (1, 0), (3, 3)], [(0, 2), (1, 0), (3, 3)], [(0, 2), (1, 0), (3, 3)]],
        prey=[(0, 0)],
        t=[0, 2, 4],
    )
    # grid 0 captures now, grid 2 reaches the step limit now, grid 1 goes on
    ended_obs = c.observe()
    obs, rew, term, trunc, info = c.step(stay_all(c))
    assert term.tolist() == [True, False, False] and trunc.tolist() == [False, False, True]
    assert info["_final_obs"].tolist() == [True, False, True]
    assert info["captured"][:, 0].tolist() == [True, False, False]
    np.testing.assert_array_equal(info["final_obs"][2], ended_obs[2])  # nothing moved in grid 2
    assert info["final_obs"][0][0, 4] == 0.0  # grid 0's prey: captured
    assert info["final_info"]["t"].tolist() == [1, 0, 5]
    assert c.t.tolist() == [0, 3, 0] and c.prey_alive.all()
    # the reset grids restarted from the last reset's (random) placement rule, the returned obs is theirs
    np.testing.assert_array_equal(obs, c.observe())
    assert np.array_equal(
        info["action_mask"], inquiry.legal_action_mask(rules, c.shape, c.predators, c.prey, c.prey_alive)
    )
    assert rew[0].tolist() == [rules.reward_value("step") + rules.reward_value("capture")] * 3


def test_auto_reset_reuses_fixed_placement(rules):
    c = core(rules, (5, 8), P=3, Q=1, mode="F", B=2, auto_reset=True)
    opts = {"predators": [(0, 1), (1, 0), (3, 3)], "prey": [(0, 0)]}
    c.reset(seed=0, options=opts)
    _, _, term, _, info = c.step(stay_all(c))
    assert term.all() and info["_final_obs"].all()
    assert c.predators[0].tolist() == [[0, 1], [1, 0], [3, 3]] and c.prey[1].tolist() == [[0, 0]]


def test_rewards_are_the_sum_of_parts(rules):
    c = core(rules, (5, 8), P=3, Q=2, mode="R", B=64, seed=0, auto_reset=True)
    c.reset(seed=0)
    names = {comp.name for comp in rules.rewards}
    for _, _, (_, rew, _, _, info) in random_run(c, 100, seed=0):
        assert set(info["reward_parts"]) == names
        assert rew.dtype == np.float32 and rew.shape == (64, 3)
        np.testing.assert_allclose(rew, sum(info["reward_parts"].values()))


def test_bad_construction_arguments(rules):
    with pytest.raises(ValueError, match="prey mode"):
        core(rules, mode="X")
    with pytest.raises(ValueError, match="do not fit"):
        core(rules, (2, 2), P=3, Q=2)
    with pytest.raises(ValueError, match="grid_size"):
        PursuitCore(rules, grid_size="big")
    c = core(rules)
    c.reset(seed=0)
    with pytest.raises(ValueError, match="actions must"):
        c.step([[0, 1, 99]])
    with pytest.raises(ValueError, match="shape"):
        c.step([[0, 1]])


def test_step_before_reset_is_an_error(rules):
    c = core(rules)
    with pytest.raises(RuntimeError, match="reset"):
        c.step(stay_all(c))


@pytest.mark.parametrize("shape", ODD_SHAPES)
@pytest.mark.parametrize("blocking", ["shipped", "occupied", "prey_too"])
def test_compiled_neighbour_fields_and_blocking_distance_equal_numpy_bit_for_bit(rules, shape, blocking, monkeypatch):
    """rl.core_jit against the numpy path: the same observations and rewards, bit for bit, along random
    games (mode F, auto-reset, 64 grids, 4 predators and 2 prey, so prey die, cells are shared and held), for the
    shipped capture rule and for others a knowledge engineer could write."""
    import rl.core as core_module
    from kbs.rules import CELL_CONFLICT, CELL_OFF_GRID, CELL_PREY

    r = {
        "shipped": rules,
        "occupied": dataclasses.replace(rules, capture_blocking=(CELL_OCCUPIED, CELL_OFF_GRID)),
        "prey_too": dataclasses.replace(rules, capture_blocking=(CELL_PREY, CELL_CONFLICT, CELL_OFF_GRID)),
    }[blocking]
    twins = [core(r, shape, P=4, Q=2, mode="F", B=64, seed=5, prey_neighbours=True, auto_reset=True) for _ in "ab"]
    outs = []
    for flag, c in zip((True, False), twins):
        monkeypatch.setattr(core_module, "USE_JIT", flag)
        obs, _ = c.reset()
        outs.append([obs])
    rng = np.random.default_rng(7)
    captures = 0
    for _ in range(60):
        a = rng.integers(0, twins[0].A, (64, 4))
        got = []
        for flag, c in zip((True, False), twins):
            monkeypatch.setattr(core_module, "USE_JIT", flag)
            obs, rew, term, trunc, info = c.step(a)
            got.append((obs, rew, c._blocking_distance_counts(None) if r.rewards else None))
        (o1, r1, d1), (o2, r2, d2) = got
        assert o1.tobytes() == o2.tobytes() and r1.tobytes() == r2.tobytes()
        assert d1 is None or d1.tobytes() == d2.tobytes()
        captures += int(info["captured"].sum())
    assert captures  # some prey were captured on the way (their fields are zeros)


@pytest.mark.parametrize("shape", ODD_SHAPES)
@pytest.mark.parametrize("variant", ["shipped", "occupied", "prey_too", "no_stay", "random_winner", "frozen"])
def test_compiled_step_equals_numpy(rules, shape, variant, monkeypatch):
    """rl.core_jit's loops of a step (the chosen moves, the occupancy, the legal mask, the capture, the prey's
    moves, the episode ends) against the numpy path along random games (mode R, 64 grids, 4 predators and 3
    prey, so prey block prey and die): the same results, cells, counters and random draws, for the shipped
    rules and for others (a rule against occupied cells, prey that block a capture, prey that may not stay,
    RandomWinner conflicts), with auto-reset and without it ("frozen": ended grids stay, a step limit of 9)."""
    import rl.core as core_module
    from kbs.rules import CELL_CONFLICT, CELL_OFF_GRID, CELL_PREY

    moves = ~np.asarray(rules.is_stay)
    occupied = IllegalityRule("OccupiedBlockedOption", "urn:test#Occupied", "occupied", CELL_OCCUPIED, moves)
    r = {
        "shipped": rules,
        "occupied": dataclasses.replace(
            rules,
            illegality_rules=rules.illegality_rules + (occupied,),
            capture_blocking=(CELL_OCCUPIED, CELL_OFF_GRID),
        ),
        "prey_too": dataclasses.replace(rules, capture_blocking=(CELL_PREY, CELL_CONFLICT, CELL_OFF_GRID)),
        "no_stay": rules,
        "random_winner": dataclasses.replace(rules, conflict_resolution=CONFLICT_RANDOM_WINNER),
        "frozen": rules,
    }[variant]
    mode = "R"
    if variant == "no_stay":
        r = dataclasses.replace(
            r, prey_modes={**r.prey_modes, "R": dataclasses.replace(r.prey_modes["R"], may_stay=False)}
        )
    P, Q = (4, 3) if shape[0] * shape[1] > 8 else (2, 2)
    kw = dict(auto_reset=False, max_steps=9) if variant == "frozen" else dict(auto_reset=True)
    twins = [core(r, shape, P=P, Q=Q, mode=mode, B=64, seed=5, **kw) for _ in "ab"]
    masks = []
    for flag, c in zip((True, False), twins):
        monkeypatch.setattr(core_module, "USE_JIT", flag)
        masks.append(c.reset()[1]["action_mask"])
        if variant == "frozen":  # the grids reach the step limit one after another
            c.set_state(c.predators, c.prey, c.prey_alive, t=np.arange(64) % 9)
    assert np.array_equal(*masks)
    rng = np.random.default_rng(7)
    captures = moved = conflicts = 0
    for _ in range(60):
        a = rng.integers(0, twins[0].A, (64, P))
        got = []
        for flag, c in zip((True, False), twins):
            monkeypatch.setattr(core_module, "USE_JIT", flag)
            before = c.prey
            obs, rew, term, trunc, info = c.step(a)
            parts = [info["reward_parts"][k] for k in sorted(info["reward_parts"])]
            got.append(
                [obs, rew, term, trunc, info["action_mask"], info["captured"], info["illegal"], info["conflict"]]
                + parts
                + [c.predators, c.prey, c.prey_alive, c.t, c.done, c._occ_pred, np.float64(c.rng.random())]
            )
        for x, y in zip(*got):
            assert x.dtype == y.dtype and x.tobytes() == y.tobytes()
        captures += int(info["captured"].sum())
        moved += int((before != c.prey).any(-1).sum())
        conflicts += int(info["conflict"].sum())
    assert moved and conflicts  # prey moved and predators met on the way
    assert captures or variant == "frozen"  # and prey were captured (in 9 steps, perhaps not)
    if variant == "frozen":
        assert twins[0].done.all()  # every grid ended (at the step limit at the latest) and stayed
    for flag, c in zip((True, False), twins):  # an action out of range is refused by both, before anything moves
        monkeypatch.setattr(core_module, "USE_JIT", flag)
        cells = c.predators
        for bad in (c.A, -1):
            with pytest.raises(ValueError, match=rf"actions must be in \[0, {c.A}\)"):
                c.step(np.full((64, P), bad))
        assert np.array_equal(cells, c.predators)


def _with_diagonals(rules):
    """The shipped rules with the four diagonal moves added (each illegal where the unit moves are)."""
    king = np.array([(-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1), (0, 0)], dtype=np.int64)
    old = list(rules.action_names)
    names = tuple(old[:4]) + ("up_left", "up_right", "down_left", "down_right") + tuple(old[4:])
    like = list(range(4)) + [0, 0, 0, 0] + list(range(4, len(old)))  # each new action is ruled like "up"

    def per_action(seq):
        return tuple(seq[i] for i in like)

    illegal = tuple(dataclasses.replace(x, applies_to=np.asarray(x.applies_to)[like]) for x in rules.illegality_rules)
    return dataclasses.replace(
        rules,
        action_names=names,
        action_iris=tuple(f"urn:test#{n}" for n in names),
        action_classes=per_action(rules.action_classes),
        action_delta=king,
        is_stay=(king == 0).all(axis=1),
        illegality_rules=illegal,
    )


def _with_jump(rules):
    """The shipped rules with a move two cells down (ruled like "down"): a move set that is not symmetric
    (two cells down is one move, two cells up two)."""
    old = list(rules.action_names)
    names = tuple(old[:4]) + ("jump_down",) + tuple(old[4:])
    like = list(range(4)) + [1] + list(range(4, len(old)))
    delta = np.concatenate([rules.action_delta[:4], [(2, 0)], rules.action_delta[4:]]).astype(np.int64)
    illegal = tuple(dataclasses.replace(x, applies_to=np.asarray(x.applies_to)[like]) for x in rules.illegality_rules)
    return dataclasses.replace(
        rules,
        action_names=names,
        action_iris=tuple(f"urn:test#{n}" for n in names),
        action_classes=tuple(rules.action_classes[i] for i in like),
        action_delta=delta,
        is_stay=(delta == 0).all(axis=1),
        illegality_rules=illegal,
    )


@pytest.mark.parametrize("jit", [True, False])
@pytest.mark.parametrize("moves", ["shipped", "diagonals", "jump"])
def test_prey_within_counts_the_predators_moves_to_the_prey(rules, moves, jit, monkeypatch):
    """PursuitCore.prey_within (what the trainer counts as train_prey_near; compiled and numpy) against the
    move-distance table (kbs.grid.move_distances) of each predator's displacement to each live prey, along
    random games, with the shipped moves, diagonal ones (a diagonal prey is one move away) and a jump two
    cells down (not symmetric: the predator's moves to the prey count, as in the shaping and the distance
    rewards), then with one prey captured (it is not near)."""
    import rl.core as core_module
    from kbs.grid import move_distances

    monkeypatch.setattr(core_module, "USE_JIT", jit)
    r = {"shipped": lambda x: x, "diagonals": _with_diagonals, "jump": _with_jump}[moves](rules)
    c = core(r, (5, 8), P=3, Q=2, mode="R", B=32, seed=2, auto_reset=True)
    c.reset()
    seen = set()
    for i, _ in enumerate(random_run(c, 40, seed=4)):
        if i == 20:
            c.set_state(c.predators, c.prey, prey_alive=[True, False])
        d = move_distances(r, c.shape, c.prey[:, None, :, :] - c.predators[:, :, None, :])  # (B, P, Q)
        for near in (1, 2):
            got = c.prey_within(near)
            assert got.tolist() == ((d <= near) & c.prey_alive[:, None, :]).any(axis=(1, 2)).tolist()
            seen.update(got.tolist())
    assert seen == {True, False}
    if moves == "jump":  # a predator two cells above the prey is one jump away; two cells below, two moves
        one = core(r, (5, 8), P=1, Q=1, B=2)
        one.set_state(predators=[[(0, 3)], [(4, 3)]], prey=[[(2, 3)], [(2, 3)]])
        assert one.prey_within(1).tolist() == [True, False]


@pytest.mark.parametrize("value", [10.0, -1.0, np.inf])
def test_a_reward_whose_event_happened_nowhere_is_its_value_times_zero(rules, value):
    """The step skips the product for an event that happened nowhere (no capture, no conflict): the component is
    then +0.0 everywhere, as the product plus 0.0 is; with an infinite value it is the product's nan."""
    comps = tuple(dataclasses.replace(c, value=value) for c in rules.rewards)
    c = core(dataclasses.replace(rules, rewards=comps), (5, 8), P=2, Q=1, B=3)
    c.set_state(predators=[(0, 0), (4, 0)], prey=[(2, 5)])
    with np.errstate(invalid="ignore"):  # 0 * inf
        _, _, _, _, info = c.step(np.array([[act(rules, "right"), act(rules, "right")]] * 3))
        want = np.multiply(np.zeros((3, 2), np.float32), np.float32(value), dtype=np.float32) + np.float32(0.0)
    for comp in ("capture_reward", "conflict_penalty"):
        got = info["reward_parts"][comp]
        assert got.shape == (3, 2) and got.dtype == np.float32 and got.tobytes() == want.tobytes()
