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


def test_cell_classes_mean_the_same_on_single_cells_and_on_arrays():
    """kbs.grid.CELL_CLASSES is the one meaning of the cell classes: an explanation asks it about one cell
    (Python bools), the game and kbs.inquiry about arrays of cells; both must agree, for every combination."""
    import itertools

    from kbs.grid import CELL_CLASSES
    from kbs.rules import CELL_PREDICATES

    assert tuple(CELL_CLASSES) == CELL_PREDICATES
    combos = list(itertools.product([False, True], repeat=3))
    off, pred, prey = (np.array(col) for col in zip(*combos))
    for name, cls in CELL_CLASSES.items():
        arr = cls.holds(off, pred, prey)
        assert arr.dtype == bool and arr.shape == off.shape
        for (o, p, q), want in zip(combos, arr):
            assert bool(cls.holds(o, p, q)) == bool(want), (name, o, p, q)
        assert not arr[off].any() or cls.off_grid  # a grid class never holds off the grid
        assert arr[off].all() or not cls.off_grid


def test_an_unknown_cell_class_is_refused_with_the_known_ones():
    from kbs.grid import cell_class

    with pytest.raises(ValueError, match=r"'FrozenCell'.*known cell classes: OffGridCell, ConflictCell"):
        cell_class("FrozenCell", "the rule pu:FrozenBlockedOption")
