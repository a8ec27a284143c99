"""kbs.diskspace: a full disk is refused before the write, with what is free, needed and intact."""

import errno

import pytest

from kbs import diskspace
from kbs.diskspace import DiskFullError, check_free_space, free_bytes, is_disk_full
from kbs.errors import EXIT_RESOURCES, exit_code_of
from tests.kbs.fixtures import fixture_run  # noqa: F401


@pytest.fixture
def full_disk(monkeypatch, tmp_path):
    """This filesystem as a nearly full one: the free space is real (statvfs), the margin kept free is
    raised past it, so every write that asks first is refused."""
    monkeypatch.setattr(diskspace, "MARGIN", free_bytes(tmp_path) + 2**30)


def test_room_is_checked_against_what_is_really_free(tmp_path):
    assert free_bytes(tmp_path) > 0
    assert free_bytes(tmp_path / "not" / "made" / "yet") == pytest.approx(free_bytes(tmp_path), rel=0.01)
    assert check_free_space(tmp_path, 1, "a byte") > 0


def test_a_write_the_disk_has_no_room_for_is_refused_saying_what(tmp_path, full_disk):
    with pytest.raises(DiskFullError) as e:
        check_free_space(tmp_path, 5 * 2**20, "the checkpoint of epoch 3", "epoch 2's checkpoint is intact")
    msg = str(e.value)
    assert exit_code_of(e.value) == EXIT_RESOURCES == 7
    assert f"the disk holding {tmp_path} is full: " in msg and " free, not enough for" in msg
    assert "not enough for the checkpoint of epoch 3 (about 5.0 MiB" in msg and "epoch 2's checkpoint is intact" in msg


def test_which_failures_are_a_full_disk(tmp_path, monkeypatch):
    assert is_disk_full(OSError(errno.ENOSPC, "No space left on device"), tmp_path)
    assert is_disk_full(OSError(errno.EDQUOT, "Disk quota exceeded"), tmp_path)
    assert not is_disk_full(OSError(errno.EACCES, "Permission denied"), tmp_path)  # this disk has room
    assert not is_disk_full(RuntimeError("unexpected pos 832 vs 726"), tmp_path)
    monkeypatch.setattr(diskspace, "MARGIN", free_bytes(tmp_path) + 2**30)
    assert is_disk_full(RuntimeError("unexpected pos 832 vs 726"), tmp_path)  # torch's, on a full disk
    # an error that says what it is stays that, even on a nearly full disk
    assert not is_disk_full(OSError(errno.EACCES, "Permission denied"), tmp_path)
    assert not is_disk_full(FileNotFoundError(errno.ENOENT, "No such file"), tmp_path)


def test_a_bulk_load_the_store_has_no_room_for_leaves_it_as_it_was(fixture_run, tmp_path, monkeypatch):  # noqa: F811
    import shutil

    from kbs.records.stores import open_store

    runs_dir, _ = fixture_run
    shutil.copytree(runs_dir / "fixture", tmp_path / "fixture")
    st = open_store(tmp_path / "fixture")
    before = st.episode_numbers("fixture")
    quads = f"<https://w3id.org/kbs/run/fixture/e99> <{diskspace.__name__}> <urn:x> .\n".encode()
    monkeypatch.setattr(diskspace, "MARGIN", free_bytes(tmp_path) + 2**30)
    with pytest.raises(DiskFullError, match="committing 1 episode"):
        st.add_episodes_bulk("fixture", [(99, quads, False)])
    monkeypatch.undo()
    assert st.episode_numbers("fixture") == before
    st.close()
