"""The background committer loads episodes in batches (kbs.records.committer): nothing is loaded
before a batch is full, its oldest episode waited long enough, or it is flushed; what is loaded
has its journal file moved to done/, what is not stays pending. A real on-disk Oxigraph store."""

import time

import pytest

from kbs.records.committer import _Committer
from kbs.records.errors import StoreError
from kbs.records.journal import EpisodeJournal, committed, pending
from kbs.records.local import LocalRunStore
from kbs.records.quads import RunRecorder
from tests.kbs.fixtures import generate_episodes


def _setup(kb, tmp_path, n=3):
    run_dir = tmp_path / "batch"
    journal = EpisodeJournal(run_dir)
    st = LocalRunStore(run_dir, create=True)
    rec = RunRecorder(st, "batch", kb.rules, {}, [], "h", background=False)
    rec.start()
    eps = generate_episodes(kb.rules, n_epochs=1, episodes_per_epoch=n, seed=2)
    items = [(int(e["episode"]), rec.format_episode(e), False, journal.write(e)) for e in eps]
    return run_dir, st, items


def _episodes(st) -> int:
    return len(st.episode_numbers("batch"))


def _wait(cond, seconds=10.0) -> bool:
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds:
        if cond():
            return True
        time.sleep(0.05)
    return cond()


def test_episodes_wait_for_a_full_batch_or_a_flush(kb, tmp_path):
    run_dir, st, items = _setup(kb, tmp_path)
    stats = {"commit_s": 0.0}
    c = _Committer(st, "batch", "bulk", stats, batch_bytes=1 << 30, max_delay=3600)
    for it in items[:2]:
        c.submit(*it)
    time.sleep(0.5)
    assert _episodes(st) == 0 and len(pending(run_dir)) == 3  # not due: in the journal only
    c.flush()
    assert _episodes(st) == 2 and len(committed(run_dir)) == 2 and stats["commits"] == 1  # one load for both
    c.submit(*items[2])
    c.close()  # loads what is pending
    assert _episodes(st) == 3 and not pending(run_dir) and stats["commits"] == 2
    st.close()


def test_a_full_batch_or_an_old_one_is_loaded_without_a_flush(kb, tmp_path):
    run_dir, st, items = _setup(kb, tmp_path)
    size = len(items[0][1])
    stats = {"commit_s": 0.0}
    c = _Committer(st, "batch", "bulk", stats, batch_bytes=size + 1, max_delay=3600)
    c.submit(*items[0])
    time.sleep(0.3)
    assert _episodes(st) == 0  # under batch_bytes
    c.submit(*items[1])  # now over it
    assert _wait(lambda: _episodes(st) == 2)
    c.close()
    c = _Committer(st, "batch", "bulk", stats, batch_bytes=1 << 30, max_delay=0.3)
    c.submit(*items[2])
    assert _wait(lambda: _episodes(st) == 3)  # waited max_delay
    assert not pending(run_dir)
    c.close()
    st.close()


def test_a_failed_load_is_raised_and_its_episodes_stay_in_the_journal(kb, tmp_path):
    run_dir, st, items = _setup(kb, tmp_path)

    class Broken:
        def add_episodes(self, *a, **k):
            raise OSError("disk full")

    c = _Committer(Broken(), "batch", "bulk", {"commit_s": 0.0}, batch_bytes=1 << 30, max_delay=3600)
    c.submit(*items[0])
    with pytest.raises(StoreError, match="disk full.*journal"):
        c.flush()
    with pytest.raises(StoreError):
        c.close()
    assert len(pending(run_dir)) == 3
    st.close()
