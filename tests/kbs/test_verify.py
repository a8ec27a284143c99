"""The compiled tables give the same answers as HermiT on concrete states."""

import numpy as np
import pytest

from kbs import inquiry
from kbs.verify import State, verify_states


def random_states(n: int, seed: int = 0) -> list[State]:
    """Mixed grid sizes (square and not), agents pushed to boundaries and corners, shared prey cells."""
    rng = np.random.default_rng(seed)
    states = []
    shapes = [(3, 3), (4, 6), (5, 5), (2, 7), (6, 4), (1, 5)]
    for i in range(n):
        H, W = shapes[i % len(shapes)]
        Q = int(rng.integers(1, 3))
        P = int(rng.integers(1, min(4, H * W - Q) + 1))
        cells = [(r, c) for r in range(H) for c in range(W)]
        edge = [x for x in cells if x[0] in (0, H - 1) or x[1] in (0, W - 1)]
        pool = edge if i % 3 == 0 else cells  # a third of the states on the boundary only
        order = rng.permutation(len(pool))
        preds = [pool[k] for k in order[:P]]
        rest = [x for x in cells if x not in preds]
        prey = []
        for j in range(Q):
            if j == 0 and i % 2 == 0:
                prey.append(preds[0])  # share a cell with predator 0
            else:
                cand = [x for x in rest if x not in prey]
                prey.append(cand[int(rng.integers(len(cand)))])
        alive = np.ones(Q, bool)
        if Q == 2 and i % 5 == 4:
            alive[1] = False  # a captured prey no longer occupies its cell
        states.append(State((H, W), preds, prey, alive))
    return states


def captured_state():
    # corner capture with a predator on the prey's own cell too
    return State((3, 4), [(0, 1), (1, 0), (0, 0)], [(0, 0)])


@pytest.fixture(scope="module")
def verdicts(kb):
    states = random_states(60) + [captured_state()]
    return states, verify_states(kb, states)  # one HermiT call for all 61 states


def test_legal_actions_agree_with_hermit(kb, verdicts):
    states, vs = verdicts
    n_illegal = 0
    for s, v in zip(states, vs):
        compiled = inquiry.legal_action_mask(kb.rules, s.shape, s.predators, s.prey, s.prey_alive)[0]
        assert (v.legal | v.illegal).all(), f"HermiT left an option undecided in {s}"
        np.testing.assert_array_equal(compiled, v.legal, err_msg=str(s))
        np.testing.assert_array_equal(~compiled, v.illegal, err_msg=str(s))
        reasons = inquiry.illegality_reasons(kb.rules, s.shape, s.predators, s.prey, s.prey_alive)[0]
        np.testing.assert_array_equal(reasons, v.rule_hits, err_msg=str(s))
        n_illegal += int((~compiled).sum())
    assert n_illegal > 50  # the states exercise both rules, not only legal moves
    assert sum(v.rule_hits[..., 1].sum() for v in vs) > 5


def test_conflict_free_cells_agree_with_hermit(kb, verdicts):
    states, vs = verdicts
    for s, v in zip(states, vs):
        compiled = inquiry.conflict_free_cells(kb.rules, s.shape, s.predators, s.prey, s.prey_alive)[0]
        for p, (r, c) in enumerate(s.predators):
            expected = v.conflict_free.copy()
            expected[r, c] = True  # a predator's own cell is conflict-free for it
            np.testing.assert_array_equal(compiled[p], expected, err_msg=f"{s} predator {p}")
        np.testing.assert_array_equal(v.conflict, ~v.conflict_free)


def test_capture_agrees_with_hermit(kb, verdicts):
    states, vs = verdicts
    for s, v in zip(states, vs):
        compiled = inquiry.capture_mask(kb.rules, s.shape, s.predators, s.prey, s.prey_alive)[0]
        np.testing.assert_array_equal(compiled, v.captured, err_msg=str(s))
    assert vs[-1].captured[0]
