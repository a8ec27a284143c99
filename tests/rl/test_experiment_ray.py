"""`kbs experiment --ray`: the groups of runs as tasks of a real local Ray, the same results as without.

Ray is an optional extra (`pip install -e '.[ray]'`); CI installs it, and there a missing Ray fails
these tests instead of skipping them.
"""

import importlib.util
import json
import os
import re
import shutil
import subprocess
import sys
import time

import pytest

from tests.rl.test_experiment import kbs_experiment

if importlib.util.find_spec("ray") is None:
    if os.environ.get("CI"):
        raise ImportError("CI installs the ray extra (scripts/setup KBS_EXTRAS): Ray is missing")
    pytest.skip("needs the ray extra: pip install -e '.[ray]'", allow_module_level=True)

TINY = [
    "--grid-size",
    "5",
    "--epochs",
    "1",
    "--episodes-per-epoch",
    "4",
    "--train-episodes",
    "2",
    "--max-steps",
    "25",
    "--no-progress",
    "--no-tensorboard",
    "--no-record",
    "--replay-size",
    "4000",
    "--batch-size",
    "16",
    "--learning-starts",
    "16",
]


def results_without_times(path) -> str:
    """results.json less what depends on the clock (NaN-safe: compared as text)."""
    res = json.loads(path.read_text())
    for run in res["runs"]:
        run.pop("seconds")
        run["summary"].pop("seconds")
    res.pop("timing")
    return json.dumps(res, sort_keys=True)


def test_ray_experiment_equals_the_serial_one_and_continues(tmp_path):
    common = ["--name", "e", "--seeds", "0", "1", "--modes", "R", *TINY]
    serial = kbs_experiment("--runs-dir", "serial", "--workers", "1", *common, cwd=tmp_path)
    assert serial.returncode == 0, serial.stderr
    # 4 runs on 2 Ray CPUs: two tasks of two runs each (the serial run trained all four in one group)
    ray = kbs_experiment("--runs-dir", "ray", "--workers", "2", "--ray", *common, cwd=tmp_path)
    assert ray.returncode == 0, ray.stderr
    assert "2 groups of up to 2 trained together, 2 at once as Ray tasks" in ray.stdout
    root = tmp_path / "ray" / "e"
    assert results_without_times(root / "results.json") == results_without_times(tmp_path / "serial/e/results.json")
    assert (root / "results.md").read_text() in ray.stdout
    # nothing of Ray's is left in the working directory: its files are under /tmp/ray
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ray", "serial"]

    # a run lost (as if the experiment had been killed before it started): only that one is trained again
    kept = {n: (root / n / "summary.json").stat().st_mtime_ns for n in ("baseline-R-s0", "baseline-R-s1")}
    shutil.rmtree(root / "adaptable-R-s1")
    again = kbs_experiment("--runs-dir", "ray", "--workers", "2", "--ray", *common, cwd=tmp_path)
    assert again.returncode == 0, again.stderr
    assert re.search(r"baseline-R-s0: ASR [\d.]+% \(finished before\)", again.stdout), again.stdout
    assert {n: (root / n / "summary.json").stat().st_mtime_ns for n in kept} == kept
    assert (root / "adaptable-R-s1" / "summary.json").exists()
    assert results_without_times(root / "results.json") == results_without_times(tmp_path / "serial/e/results.json")
    res = json.loads((root / "results.json").read_text())
    assert [r["resumed"] for r in res["runs"]] == [False] * 4 and res["timing"]["runs_trained"] == 1


def test_ray_options_refuse_bad_input(tmp_path):
    out = kbs_experiment("--runs-dir", str(tmp_path), "--address", "auto", *TINY, cwd=tmp_path)
    assert out.returncode == 2 and "--address auto joins a Ray cluster: add --ray" in out.stderr
    out = kbs_experiment("--runs-dir", str(tmp_path), "--ray", "--guidance", "web", *TINY, cwd=tmp_path)
    assert out.returncode == 2 and "drop --ray" in out.stderr and "Traceback" not in out.stderr
    # no cluster running here: `auto` finds none (something outside kbs is down: exit code 8)
    out = kbs_experiment("--runs-dir", str(tmp_path), "--ray", "--address", "auto", *TINY, cwd=tmp_path)
    assert out.returncode == 8 and "no Ray cluster reached" in out.stderr and "Traceback" not in out.stderr
    assert not any(tmp_path.iterdir())  # nothing made before the cluster answered
    # an address where nothing listens: refused at once (ray.init would retry it for many minutes)
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        closed = sock.getsockname()[1]
    for address in (f"127.0.0.1:{closed}", f"ray://127.0.0.1:{closed}"):
        t0 = time.monotonic()
        out = kbs_experiment("--runs-dir", str(tmp_path), "--ray", "--address", address, *TINY, cwd=tmp_path)
        assert out.returncode == 8 and f"nothing answers at 127.0.0.1:{closed}" in out.stderr, out.stderr
        assert time.monotonic() - t0 < 60 and "Traceback" not in out.stderr
    assert not any(tmp_path.iterdir())
    out = kbs_experiment("--help", cwd=tmp_path)
    assert "--ray" in out.stdout and "--address ADDR" in out.stdout


def test_ray_missing_is_a_config_error(tmp_path):
    # this interpreter has Ray; a None in sys.modules makes `import ray` fail as it does without the extra
    code = (
        "import runpy, sys; sys.modules['ray'] = None; "
        f"sys.argv = ['kbs', 'experiment', '--ray', '--runs-dir', {str(tmp_path)!r}]; "
        "runpy.run_module('kbs', run_name='__main__')"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, out.stderr
    assert out.stderr.strip() == "error: kbs experiment --ray needs Ray: pip install -e '.[ray]'"
    assert not any(tmp_path.iterdir())  # refused before any work
