"""kbs.grid: distances in the action ontology's own moves."""

import dataclasses

import numpy as np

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
