"""kbs.grid: distances in the action ontology's own moves, and the one meaning of the cell classes."""

import dataclasses

import numpy as np
import pytest

from kbs.grid import move_distance, move_distance_table


def _with_moves(rules, moves):
    """The rules with these (drow, dcol) moves and a stay (what an edited action ontology compiles to)."""
    delta = np.array([*moves, (0, 0)], dtype=np.int64)
    return dataclasses.replace(rules, action_delta=delta, is_stay=(delta == 0).all(axis=1))


def test_the_paper_moves_give_the_manhattan_distance_on_a_non_square_grid(rules):
    H, W = 4, 7
    t = move_distance_table(rules, H, W)
    assert t.shape == (2 * H - 1, 2 * W - 1) and not t.flags.writeable
    dr, dc = np.meshgrid(np.arange(-(H - 1), H), np.arange(-(W - 1), W), indexing="ij")
    assert np.array_equal(t, np.abs(dr) + np.abs(dc))
    assert move_distance(rules, (H, W), (0, 0), (3, 6)) == 9


def test_diagonal_moves_give_the_chebyshev_distance(rules):
    king = [(-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1)]
    r = _with_moves(rules, king)
    assert move_distance(r, (10, 10), (2, 3), (8, 7)) == 6  # 6 south, 4 east: 6 moves, not 10
    t = move_distance_table(r, 5, 3)
    dr, dc = np.meshgrid(np.arange(-4, 5), np.arange(-2, 3), indexing="ij")
    assert np.array_equal(t, np.maximum(np.abs(dr), np.abs(dc)))


def test_moves_that_cannot_reach_a_cell_say_so(rules):
    jumps = [(-2, 0), (2, 0), (0, -2), (0, 2)]  # only 2-cell jumps: odd displacements are unreachable
    r = _with_moves(rules, jumps)
    H, W = 6, 5
    assert move_distance(r, (H, W), (0, 0), (4, 2)) == 3
    assert move_distance(r, (H, W), (0, 0), (1, 0)) == H + W
    # the table is cached per moves and shape, and another move set gets its own
    assert move_distance_table(r, H, W) is move_distance_table(r, H, W)
    assert move_distance(rules, (H, W), (0, 0), (1, 0)) == 1


def test_the_shipped_cell_classes_compile_to_their_definitions(rules):
    """The shipped classes' compiled tables mean what state.owl's definitions say: ConflictCell is a grid
    cell some predator occupies, PreyCell one some prey occupies, OccupiedCell either, OffGridCell beyond
    the boundary; and single cells (an explanation's Python ints) agree with arrays (the game's)."""
    import itertools

    from kbs.rules import CELL_PREDICATES

    classes = rules.cell_classes
    assert set(CELL_PREDICATES) <= set(classes)
    want = {
        "OffGridCell": lambda o, p, q: o,
        "ConflictCell": lambda o, p, q: not o and p > 0,
        "PreyCell": lambda o, p, q: not o and q > 0,
        "OccupiedCell": lambda o, p, q: not o and (p > 0 or q > 0),
    }
    combos = [(o, p, q) for o, p, q in itertools.product([False, True], range(3), range(3)) if not (o and (p or q))]
    off, pred, prey = (np.array(col) for col in zip(*combos))
    for name, meaning in want.items():
        arr = classes[name].holds(off, pred, prey)
        assert arr.dtype == bool and arr.shape == off.shape
        for (o, p, q), got in zip(combos, arr):
            assert bool(got) == meaning(o, p, q), (name, o, p, q)
            assert bool(classes[name].holds(o, p, q)) == bool(got)
            assert bool(classes[name].holds(o, p > 0, q > 0)) == bool(got)  # bools are counts of 0 and 1
    assert "st:occupiedBy some st:Predator" in classes["ConflictCell"].definition


def test_an_unknown_cell_class_is_refused_with_the_known_ones(rules):
    with pytest.raises(ValueError, match=r"'FrozenCell'.*known cell classes: OffGridCell, ConflictCell"):
        rules.cell_class("FrozenCell", "the rule pu:FrozenBlockedOption")


def test_one_action_target_and_neighbour_table_for_the_core_and_the_inquiry(rules):
    """kbs.grid.grid_tables: where each action leads and each cell's neighbours on a 5 x 7 grid (a 2-cell jump
    too), built once per (actions, neighbourhood, shape) and the very arrays the game core steps with."""
    from kbs import inquiry
    from kbs.grid import grid_tables
    from rl.core import PursuitCore

    r = _with_moves(rules, [(-1, 0), (1, 0), (0, -1), (2, 0)])  # right replaced by a 2-cell jump down
    H, W = 5, 7
    t = grid_tables(r, H, W)
    assert t.OFF == H * W and t.act_target.shape == (H * W, 5) and t.nb.shape == (H * W, 4)
    for cell in range(H * W):
        row, col = divmod(cell, W)
        for a, (dr, dc) in enumerate(r.action_delta.tolist()):
            rr, cc = row + dr, col + dc
            assert t.act_target[cell, a] == (rr * W + cc if 0 <= rr < H and 0 <= cc < W else H * W)
        for k, (dr, dc) in enumerate(r.neighbour_offsets.tolist()):
            rr, cc = row + dr, col + dc
            assert t.nb[cell, k] == (rr * W + cc if 0 <= rr < H and 0 <= cc < W else H * W)
    assert grid_tables(r, H, W) is t and not t.act_target.flags.writeable
    core = PursuitCore(r, grid_size=(H, W), n_predators=2, n_prey=1, prey_mode="F")
    assert core._act_target is t.act_target and core._nb is t.nb
    # the jump from row 3 leaves the grid: illegal for the core and kbs.inquiry alike
    core.set_state([(3, 2), (0, 0)], [(0, 6)])
    assert not core.action_mask[0, 0, 3] and core.action_mask[0, 1, 3]
    assert np.array_equal(inquiry.legal_action_mask(r, (H, W), core.predators, core.prey), core.action_mask)


KNIGHT = ((-2, -1), (2, 1), (1, -2), (-1, 2))  # four knight moves in place of up, down, left, right


def test_a_move_set_that_needs_detours_along_the_boundary_is_refused_with_a_pair_of_cells(rules):
    from kbs.grid import check_move_distances

    knight = _with_moves(rules, KNIGHT + ((2, -1), (-2, 1), (1, 2), (-1, -2)))
    with pytest.raises(ValueError) as e:
        check_move_distances(knight, 5, 5)
    msg = str(e.value)
    # a corner's diagonal neighbour: 2 knight moves by displacement (through (-1, 2), off the grid), 4 on it
    assert "need detours along the boundary of a 5x5 grid" in msg
    assert "from (0, 0) to (1, 1): 4 moves on the grid, 2 moves by displacement alone" in msg
    assert "add the four unit moves" in msg
    # the shipped moves, diagonals added to them and a 2-cell jump agree with the grid itself, on odd shapes too
    for moves in [(), ((1, 1), (1, -1), (-1, 1), (-1, -1)), ((2, 0),)]:
        plus = _with_moves(rules, tuple(map(tuple, rules.action_delta[~rules.is_stay])) + moves)
        for shape in [(5, 7), (1, 6), (7, 2)]:
            check_move_distances(plus, *shape)


def test_the_game_core_refuses_moves_whose_distances_it_would_count_wrong(rules):
    from rl.core import PursuitCore

    knight = _with_moves(rules, KNIGHT)
    with pytest.raises(ValueError, match=r"2x5 grid: from \(0, 0\) to \(1, 3\): no way on the grid, 2 moves by"):
        PursuitCore(knight, grid_size=(2, 5), n_predators=1, n_prey=1, prey_mode="F")
