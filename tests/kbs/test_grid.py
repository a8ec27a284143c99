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
