"""`kbs train`: tiny budgets through the real command line, determinism, resume after kill -9, bad input."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.conftest import ONTOLOGIES

TINY = ["--grid-size", "5", "--epochs", "3", "--episodes-per-epoch", "6", "--train-episodes", "2",
        "--max-steps", "25", "--no-progress", "--replay-size", "5000",
        "--batch-size", "16", "--learning-starts", "16", "--target-update", "50"]
FAST = TINY + ["--no-tensorboard"]
TIMING_KEYS = {"steps_per_s"}


def kbs_train(*args, cwd, timeout=300, **kw):
    return subprocess.run([sys.executable, "-m", "kbs", "train", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=timeout, **kw)


def metrics(run_dir: Path) -> list[dict]:
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in r.items() if k not in TIMING_KEYS} for r in rows]


def test_train_smoke_writes_the_run(tmp_path):
    out = kbs_train("--name", "smoke", "--runs-dir", str(tmp_path), *TINY, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    d = tmp_path / "smoke"
    for f in ("config.toml", "metrics.csv", "metrics.jsonl", "episodes.jsonl", "checkpoint.pt", "model.pt",
              "summary.json", "ontology.json"):
        assert (d / f).exists(), f
    assert list((d / "tb").glob("events.out.tfevents.*"))
    # the run keeps its own copy of the ontologies it was trained on
    assert (d / "ontologies" / "pursuit.owl").read_bytes() == (ONTOLOGIES / "pursuit.owl").read_bytes()
    rows = metrics(d)
    assert [r["epoch"] for r in rows] == [1, 2, 3]
    assert all(0.0 <= r["ASR"] <= 1.0 for r in rows)
    assert "part_step_cost" in rows[0] and rows[0]["train_steps"] > 0
    eps = [json.loads(x) for x in (d / "episodes.jsonl").read_text().splitlines()]
    assert len(eps) == 3 * 6 and sum(e["kind"] == "test" for e in eps) == 3 * 4
    assert "ASR" in out.stdout and "paper (Table III" in out.stdout
    # an existing run is not overwritten
    again = kbs_train("--name", "smoke", "--runs-dir", str(tmp_path), *FAST, cwd=tmp_path)
    assert again.returncode == 2 and "already exists" in again.stderr and "--resume smoke" in again.stderr


def test_same_seed_same_metrics_bit_for_bit(tmp_path):
    for name in ("a", "b"):
        out = kbs_train("--name", name, "--runs-dir", str(tmp_path), "--seed", "7", *FAST, cwd=tmp_path)
        assert out.returncode == 0, out.stderr
    assert metrics(tmp_path / "a") == metrics(tmp_path / "b")
    other = kbs_train("--name", "c", "--runs-dir", str(tmp_path), "--seed", "8", *FAST, cwd=tmp_path)
    assert other.returncode == 0
    assert metrics(tmp_path / "c") != metrics(tmp_path / "a")


def test_resume_after_kill_matches_an_uninterrupted_run(tmp_path):
    args = ["--seed", "3", "--grid-size", "5", "--epochs", "5", "--episodes-per-epoch", "6", "--train-episodes",
            "3", "--max-steps", "40", "--no-progress", "--no-tensorboard", "--replay-size", "5000",
            "--batch-size", "16", "--learning-starts", "16", "--target-update", "50", "--prey-neighbours",
            "--loss", "mse"]
    full = kbs_train("--name", "full", "--runs-dir", str(tmp_path), *args, cwd=tmp_path)
    assert full.returncode == 0, full.stderr
    proc = subprocess.Popen([sys.executable, "-m", "kbs", "train", "--name", "killed", "--runs-dir", str(tmp_path),
                             *args], cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    m = tmp_path / "killed" / "metrics.jsonl"
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        if m.exists() and len(m.read_text().splitlines()) >= 2:
            break
        time.sleep(0.02)
    assert proc.poll() is None, "the run finished before it could be killed; give it more epochs"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done_before = len(m.read_text().splitlines())
    assert 2 <= done_before < 5
    res = kbs_train("--resume", "killed", "--runs-dir", str(tmp_path), cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert metrics(tmp_path / "killed") == metrics(tmp_path / "full")


def test_bad_config_is_refused_before_any_work(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[agent]\nlearning_rate = 0.1\n')
    out = kbs_train("--config", str(bad), "--runs-dir", str(tmp_path), cwd=tmp_path)
    assert out.returncode == 2 and "unknown key 'learning_rate'" in out.stderr and "did you mean" in out.stderr
    bad.write_text('batch_size = "big"\n')
    out = kbs_train("--config", str(bad), "--runs-dir", str(tmp_path), cwd=tmp_path)
    assert out.returncode == 2 and "wrong type" in out.stderr
    out = kbs_train("--grid-size", "2", "--n-predators", "4", "--runs-dir", str(tmp_path), cwd=tmp_path)
    assert out.returncode == 2 and "do not fit" in out.stderr
    out = kbs_train("--prey-mode", "Z", "--runs-dir", str(tmp_path), cwd=tmp_path)
    assert out.returncode == 2 and "prey_mode 'Z'" in out.stderr
    out = kbs_train("--resume", "nothing", "--runs-dir", str(tmp_path), cwd=tmp_path)
    assert out.returncode == 2 and "no run 'nothing'" in out.stderr
    out = kbs_train("--prey-neighbours", "--network", "attention", "--runs-dir", str(tmp_path), cwd=tmp_path)
    assert out.returncode == 2 and "prey_neighbours" in out.stderr
    out = kbs_train("--loss", "l1", "--runs-dir", str(tmp_path), cwd=tmp_path)
    assert out.returncode == 2 and "loss" in out.stderr
    assert not any(p.is_dir() for p in tmp_path.iterdir())   # no run directory was created


def test_ontology_without_actions_is_refused(tmp_path):
    import owlready2

    from tests.kbs.conftest import protege_edit

    def edit(world, ns):
        for a in list(world[ns["act"].base_iri + "Action"].instances(world=world)):
            owlready2.destroy_entity(a)
    d = protege_edit(tmp_path / "o", edit)
    out = kbs_train("--ontologies", str(d), "--runs-dir", str(tmp_path / "runs"), cwd=tmp_path)
    assert out.returncode == 2 and "no actions" in out.stderr and "Traceback" not in out.stderr
    assert not (tmp_path / "runs").exists()
