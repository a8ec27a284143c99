"""`kbs.paths`: a run or experiment name is one directory name, and its directory stays inside its parent."""

import os

import pytest

from kbs.errors import EXIT_REFUSED, EXIT_USAGE, exit_code_of
from kbs.paths import BadNameError, PathEscapeError, check_name, child_dir
from kbs.records.iris import check_run_name

ESCAPES = ["..", ".", "../x", "/abs/path", "a/b", "a\\b", "x/..", "../../etc"]
BAD = ["", " a", "a ", "\ta", "a\x00b", "a\x01b", "a\nb", "a\x7fb", "a\u200bb"]


@pytest.mark.parametrize("name", ESCAPES)
def test_names_that_would_leave_the_parent_are_refused(tmp_path, name):
    with pytest.raises(PathEscapeError, match="refused run name") as e:
        child_dir(tmp_path, name)
    assert exit_code_of(e.value) == EXIT_REFUSED and isinstance(e.value, ValueError)
    with pytest.raises(PathEscapeError):
        check_run_name(name)  # the recorder's check is the same one


@pytest.mark.parametrize("name", BAD)
def test_names_that_are_not_directory_names_are_refused(tmp_path, name):
    with pytest.raises(BadNameError) as e:
        child_dir(tmp_path, name, "experiment name")
    assert exit_code_of(e.value) == EXIT_USAGE and "experiment name" in str(e.value)
    with pytest.raises(ValueError):
        check_run_name(name)


def test_plain_names_pass_and_keep_the_given_path(tmp_path):
    for name in ("exp1", "paper-R-mlp-s0", "a.b", "ü-run", "..x", "x..", "a b"):
        assert check_name(name) == name
        assert child_dir(tmp_path, name) == tmp_path / name
    assert child_dir("runs", "exp1") == __import__("pathlib").Path("runs/exp1")


def test_a_symlink_out_of_the_parent_is_refused(tmp_path):
    runs, outside = tmp_path / "runs", tmp_path / "outside"
    runs.mkdir()
    outside.mkdir()
    os.symlink(outside, runs / "link")
    with pytest.raises(PathEscapeError, match="outside"):
        child_dir(runs, "link")
    os.symlink(runs, runs / "self")  # resolves to the parent itself
    with pytest.raises(PathEscapeError):
        child_dir(runs, "self")
    (runs / "real").mkdir()
    os.symlink(runs / "real", runs / "alias")  # a link to a sibling inside runs is fine
    assert child_dir(runs, "alias") == runs / "alias"
