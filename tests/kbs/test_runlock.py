"""kbs.records.runlock: one writer a run directory, refused at once, dropped when its process ends."""

import fcntl
import os
import signal
import subprocess
import sys
import threading
import time

import pytest

from kbs.errors import EXIT_BUSY, UsageError, exit_code_of
from kbs.records.runlock import LOCK_FILE, RunBusyError, holder, lock_run


def test_a_second_writer_is_refused_naming_the_first(tmp_path):
    first = lock_run(tmp_path, "training")
    with pytest.raises(RunBusyError) as e:
        lock_run(tmp_path)  # flock: another open of the file conflicts, even in this process
    assert exit_code_of(e.value) == EXIT_BUSY == 9
    assert f"pid {os.getpid()}" in str(e.value) and "training since" in str(e.value)
    assert f"--resume {tmp_path.name}" in str(e.value)
    assert holder(tmp_path)["pid"] == os.getpid()
    first.release()
    assert holder(tmp_path) is None
    with lock_run(tmp_path, "rebuilding") as again:
        assert again.held
        assert holder(tmp_path)["what"] == "rebuilding"
    assert not again.held and holder(tmp_path) is None


def test_a_reader_asking_who_holds_it_does_not_refuse_a_writer(tmp_path):
    """`holder` (kbs runs list) takes the lock shared for a moment; a writer starting then waits it out."""
    (tmp_path / LOCK_FILE).write_text("{}")
    fd = os.open(tmp_path / LOCK_FILE, os.O_RDONLY)
    fcntl.flock(fd, fcntl.LOCK_SH)
    threading.Timer(0.05, os.close, [fd]).start()
    t0 = time.perf_counter()
    with lock_run(tmp_path):
        assert time.perf_counter() - t0 >= 0.04


def test_the_lock_goes_with_its_process_however_it_ends(tmp_path):
    code = (
        f"from kbs.records.runlock import lock_run; l = lock_run({str(tmp_path)!r}); print('held', flush=True); input()"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "held"
        assert holder(tmp_path)["pid"] == proc.pid
        with pytest.raises(RunBusyError, match=f"pid {proc.pid}"):
            lock_run(tmp_path)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert holder(tmp_path) is None
    lock_run(tmp_path).release()


def test_no_run_directory_is_a_usage_error(tmp_path):
    with pytest.raises(UsageError, match="no run directory"):
        lock_run(tmp_path / "nope")
    assert not (tmp_path / "nope").exists()
