"""scripts/edit_matrix.py: its edits are the tests' own, and a failure cell shows one error line."""

import importlib.util
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def matrix():
    spec = importlib.util.spec_from_file_location("edit_matrix", REPO / "scripts" / "edit_matrix.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["edit_matrix"] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def test_every_edit_has_its_own_name_and_the_expected_refusals(matrix):
    names = [e.name for e in matrix.EDITS]
    assert len(set(names)) == len(names) and names[0] == "shipped"
    assert [e.name for e in matrix.EDITS if e.refused] == ["capacity-2-alone", "index-gap"]
    with pytest.raises(SystemExit) as e:
        matrix.main(["--only", "no-such-edit"])
    assert e.value.code == 2


def test_first_error_is_one_line_without_a_traceback(matrix, tmp_path):
    assert matrix.first_error(f"PROBLEM: {tmp_path}/action.owl:9: gap\n  what to do: renumber", tmp_path) == (
        "PROBLEM: DIR/action.owl:9: gap"
    )
    assert (
        matrix.first_error("PROBLEMS:\n  - HermiT disagrees in state 0\n  - another") == "HermiT disagrees in state 0"
    )
    tb = 'Traceback (most recent call last):\n  File "x.py", line 1\n    f()\nValueError: bad\n'
    assert matrix.first_error(tb) == "ValueError: bad"
    row = matrix.table_row(matrix.EDITS[0], {c: matrix.Cell(True, "a | b") for c in matrix.COLUMNS})
    assert row.count(" | ") == 6 and "a \\| b" in row
