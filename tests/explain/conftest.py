"""Runs to explain: a small real one (`kbs train`, knowledge attention network) and the synthetic
fixture run of tests/kbs (which has guidance, captures, conflicts and exploratory illegal picks,
with its records at hand as ground truth)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
KBS = [sys.executable, "-m", "kbs"]
REAL = "real"


def kbs_cmd(*args, cwd=None, timeout=300):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run([*KBS, *args], cwd=cwd or REPO, env=env, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="session")
def real_run(kb, tmp_path_factory):
    """(runs_dir, run_dir): a real recorded run, trained once per session with a tiny budget."""
    runs_dir = tmp_path_factory.mktemp("explain-runs")
    p = kbs_cmd(
        "train",
        "--runs-dir",
        str(runs_dir),
        "--name",
        REAL,
        "--network",
        "attention",
        "--grid-size",
        "5",
        "--epochs",
        "1",
        "--episodes-per-epoch",
        "3",
        "--train-episodes",
        "1",
        "--max-steps",
        "12",
        "--eps-steps",
        "8",
        "--no-progress",
        "--no-tensorboard",
    )
    assert p.returncode == 0, p.stderr[-3000:]
    return runs_dir, runs_dir / REAL


@pytest.fixture(scope="session")
def synthetic_run(kb, tmp_path_factory):
    """(runs_dir, run_dir, episodes): the tests/kbs fixture run, recorded with kbs.records."""
    from tests.kbs.fixtures import record_fixture

    runs_dir = tmp_path_factory.mktemp("explain-synthetic")
    episodes = record_fixture(
        kb, runs_dir / "synthetic", n_epochs=1, episodes_per_epoch=4, train_per_epoch=2, max_steps=20, seed=5
    )
    return runs_dir, runs_dir / "synthetic", episodes
