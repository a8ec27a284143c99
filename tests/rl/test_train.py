"""`kbs train`: tiny budgets through the real command line, determinism, resume after kill -9, bad input."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import ONTOLOGIES
from tests.runs_helpers import start_train, wait_for_lines

TINY = [
    "--grid-size",
    "5",
    "--epochs",
    "3",
    "--episodes-per-epoch",
    "6",
    "--train-episodes",
    "2",
    "--max-steps",
    "25",
    "--no-progress",
    "--replay-size",
    "5000",
    "--batch-size",
    "16",
    "--learning-starts",
    "16",
    "--target-update",
    "50",
]
FAST = TINY + ["--no-tensorboard"]
TIMING_KEYS = {"steps_per_s", "seconds"}


def kbs_train(*args, cwd, timeout=300, **kw):
    return subprocess.run(
        [sys.executable, "-m", "kbs", "train", *args], cwd=cwd, capture_output=True, text=True, timeout=timeout, **kw
    )


def metrics(run_dir: Path) -> list[dict]:
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in r.items() if k not in TIMING_KEYS} for r in rows]


def test_train_smoke_writes_the_run(tmp_path):
    out = kbs_train("--name", "smoke", "--runs-dir", str(tmp_path), *TINY, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    d = tmp_path / "smoke"
    for f in (
        "config.toml",
        "metrics.csv",
        "metrics.jsonl",
        "episodes.jsonl",
        "checkpoint.pt",
        "model.pt",
        "summary.json",
        "ontology.json",
    ):
        assert (d / f).exists(), f
    assert list((d / "tb").glob("events.out.tfevents.*"))
    # the run keeps its own copy of the ontologies it was trained on
    assert (d / "ontologies" / "pursuit.owl").read_bytes() == (ONTOLOGIES / "pursuit.owl").read_bytes()
    rows = metrics(d)
    assert [r["epoch"] for r in rows] == [1, 2, 3]
    for line in (d / "metrics.jsonl").read_text().splitlines():  # strict JSON: no NaN literal
        row = json.loads(line, parse_constant=lambda c: pytest.fail(f"{c} in metrics.jsonl"))
        assert (row["ASST"] is None) == (row["ASR"] == 0), row  # nothing to measure: null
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
    args = [
        "--seed",
        "3",
        "--grid-size",
        "5",
        "--epochs",
        "5",
        "--episodes-per-epoch",
        "6",
        "--train-episodes",
        "3",
        "--max-steps",
        "40",
        "--no-progress",
        "--no-tensorboard",
        "--replay-size",
        "5000",
        "--batch-size",
        "16",
        "--learning-starts",
        "16",
        "--target-update",
        "50",
        "--prey-neighbours",
        "--loss",
        "mse",
    ]
    full = kbs_train("--name", "full", "--runs-dir", str(tmp_path), *args, cwd=tmp_path)
    assert full.returncode == 0, full.stderr
    proc = start_train(["--name", "killed", "--runs-dir", str(tmp_path), *args], tmp_path)
    m = tmp_path / "killed" / "metrics.jsonl"
    wait_for_lines(proc, m, 2)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done_before = len(m.read_text().splitlines())
    assert 2 <= done_before < 5
    res = kbs_train("--resume", "killed", "--runs-dir", str(tmp_path), cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert metrics(tmp_path / "killed") == metrics(tmp_path / "full")


def test_a_run_being_trained_has_one_writer(tmp_path):
    """While a `kbs train` trains a run, a `--resume` of it, a rebuild and a push are refused (exit 9),
    naming the process, and write nothing: before the run lock, the second trainer appended its own
    epochs to the first one's metrics.jsonl (epochs 1 2 3 2 3). `kbs runs list` shows the run as training;
    once the trainer is killed (-9) the kernel has dropped the lock."""
    from kbs.records.cli import runs_main
    from kbs.records.runlock import holder, lock_run

    args = ["--name", "busy", "--runs-dir", str(tmp_path), *FAST, "--epochs", "5000", "--record"]  # killed below
    proc = start_train(args, tmp_path)
    try:
        m = tmp_path / "busy" / "metrics.jsonl"
        wait_for_lines(proc, m, 1)
        res = kbs_train("--resume", "busy", "--runs-dir", str(tmp_path), "--no-progress", cwd=tmp_path)
        assert res.returncode == 9, res.stderr
        assert "being written by another process" in res.stderr and f"pid {proc.pid}" in res.stderr
        assert "Traceback" not in res.stderr and "resuming" not in res.stdout
        for sub in ("rebuild", "push"):
            assert runs_main([sub, "busy", "--runs-dir", str(tmp_path)]) == 9 and proc.poll() is None
        listed = subprocess.run(
            [sys.executable, "-m", "kbs", "runs", "list", "--runs-dir", str(tmp_path)],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert listed.returncode == 0 and "training" in listed.stdout, listed.stdout
        assert proc.poll() is None  # the first trainer went on undisturbed
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    epochs = [r["epoch"] for r in metrics(tmp_path / "busy")]
    assert epochs == list(range(1, len(epochs) + 1))  # one writer: no epoch twice
    assert holder(tmp_path / "busy") is None  # the kernel dropped it with the process (a resume after kill -9:
    with lock_run(tmp_path / "busy"):  # test_resume_after_kill_matches_an_uninterrupted_run)
        pass


def test_resume_without_a_checkpoint_logs_each_guidance_mark_once(tmp_path):
    """A guided run killed before its first checkpoint is played again from its first step on resume: the
    guidance it had logged is dropped, so guidance.jsonl is the uninterrupted run's (rl.report counts
    its marks; before, the killed start's lines stayed and were counted twice)."""
    args = ["--runs-dir", str(tmp_path), "--guidance", "oracle", "--replay", "aper", "--no-record", *FAST]
    full = kbs_train("--name", "full", *args, cwd=tmp_path)
    assert full.returncode == 0, full.stderr
    want = (tmp_path / "full" / "guidance.jsonl").read_bytes()
    assert want.count(b"\n") > 1
    d = tmp_path / "killed"
    shutil.copytree(tmp_path / "full", d)  # what a run killed just before its first checkpoint leaves,
    (d / "checkpoint.pt").unlink()  # with its config and the guidance it logged
    for f in ("metrics.jsonl", "episodes.jsonl", "model.pt", "summary.json"):
        (d / f).unlink()
    res = kbs_train("--resume", "killed", "--runs-dir", str(tmp_path), cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert "no checkpoint yet" in res.stdout + res.stderr
    assert (d / "guidance.jsonl").read_bytes() == want


def test_killing_trainer_and_recorder_together_loses_no_finished_episode(tmp_path):
    """kill -9 of the whole process group (the trainer and its recorder process): the store then
    opens with every episode the trainer had finished (each is in the journal before the metrics
    name it), and `--resume` ends with each episode recorded once."""
    from kbs.records.stores import open_store

    args = [
        "--seed",
        "4",
        "--grid-size",
        "5",
        "--epochs",
        "6",
        "--episodes-per-epoch",
        "6",
        "--train-episodes",
        "2",
        "--max-steps",
        "40",
        "--no-progress",
        "--no-tensorboard",
        "--replay-size",
        "5000",
        "--batch-size",
        "16",
        "--learning-starts",
        "16",
        "--target-update",
        "50",
        "--replay",
        "aper",
        "--guidance",
        "oracle",
    ]
    proc = start_train(["--name", "both", "--runs-dir", str(tmp_path), *args], tmp_path, start_new_session=True)
    m = tmp_path / "both" / "episodes.jsonl"
    wait_for_lines(proc, m, 12)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    time.sleep(0.5)  # the recorder process is gone too (same group)
    finished = [json.loads(x) for x in m.read_text().splitlines()]
    st = open_store(tmp_path / "both")  # read-write: commits what the journal still holds
    got = st.episode_numbers("both")
    steps = dict(
        st.query("SELECT ?n (COUNT(?s) AS ?k) { ?e run:episodeNumber ?n . ?s run:inEpisode ?e } GROUP BY ?n").values()
    )
    st.close()
    assert got[: len(finished)] == list(range(1, len(finished) + 1))
    assert all(steps[i + 1] == e["steps"] for i, e in enumerate(finished))
    res = kbs_train("--resume", "both", "--runs-dir", str(tmp_path), cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    st = open_store(tmp_path / "both")
    assert st.episode_numbers("both") == list(range(1, 6 * 6 + 1))
    per = st.query("SELECT ?n (COUNT(?s) AS ?k) { ?e run:episodeNumber ?n . ?s run:inEpisode ?e } GROUP BY ?n")
    final = [json.loads(x) for x in m.read_text().splitlines()]
    assert dict(per.values()) == {i + 1: e["steps"] for i, e in enumerate(final)}
    # the guidance log holds each guided step once (the replayed steps' lines were dropped), and the
    # store has the same salient cells
    log = [json.loads(x) for x in (tmp_path / "both" / "guidance.jsonl").read_text().splitlines()]
    keys = [(r["episode"], r["t"]) for r in log]
    assert len(keys) == len(set(keys)) and {e for e, _ in keys} == {
        n for n, e in enumerate(final, 1) if e["kind"] == "train"
    }
    ((n_cells,),) = st.query("SELECT (COUNT(*) AS ?n) { ?s run:salientCell ?c }").values()
    assert n_cells == sum(len(r["cells"]) for r in log)
    st.close()


def test_bad_config_is_refused_before_any_work(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[agent]\nlearning_rate = 0.1\n")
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
    out = kbs_train("--agent", "joint", "--network", "attention", "--runs-dir", str(tmp_path), cwd=tmp_path)
    assert out.returncode == 2 and "joint-policy baseline uses the MLP" in out.stderr
    out = kbs_train("--loss", "l1", "--runs-dir", str(tmp_path), cwd=tmp_path)
    assert out.returncode == 2 and "loss" in out.stderr
    assert not any(p.is_dir() for p in tmp_path.iterdir())  # no run directory was created


def test_ontology_without_actions_is_refused(tmp_path):
    import owlready2

    from tests.kbs.conftest import protege_edit

    def edit(world, ns):
        for a in list(world[ns["act"].base_iri + "Action"].instances(world=world)):
            owlready2.destroy_entity(a)

    d = protege_edit(tmp_path / "o", edit)
    out = kbs_train("--ontologies", str(d), "--runs-dir", str(tmp_path / "runs"), cwd=tmp_path)
    assert out.returncode == 4 and "no actions" in out.stderr and "Traceback" not in out.stderr  # EXIT_ONTOLOGY
    assert not (tmp_path / "runs").exists()


def test_each_episode_is_handed_to_the_recorder_the_step_it_ends(tmp_path):
    """Test grids end at different steps; each is recorded at once, not when the batch ends
    (a kill in between would lose it), with the episode number of its grid."""
    from rl.config import TrainConfig
    from rl.train import Trainer

    cfg = TrainConfig(
        name="order",
        runs_dir=str(tmp_path),
        grid_size=5,
        epochs=1,
        episodes_per_epoch=12,
        train_episodes=2,
        max_steps=40,
        prey_mode="F",
        record=False,
        progress=False,
        tensorboard=False,
        replay_size=2000,
        batch_size=16,
        learning_starts=16,
        test_epsilon=0.3,
    )
    tr = Trainer(cfg, log=lambda *a: None)

    class Collect:  # the recorder's interface; what it writes is tested in tests/kbs
        def __init__(self):
            self.calls = []

        def record_episode(self, ep):
            self.calls.append((int(tr.test_env.t.max()), ep))

    from rl.policies import greedy_chase

    # the scripted chase captures at varied steps (an untrained network rarely captures at all)
    tr.agent.act = lambda obs, mask, eps, rng, draws=False: (
        (
            greedy_chase(tr.test_env, rng),
            np.zeros(mask.shape, np.float32),
            None,
        )
        + ((np.zeros(mask.shape[:2], bool),) if draws else ())
    )
    tr.recorder = rec = Collect()
    rows = tr.test_episodes()
    got = {ep["episode"]: (t, ep) for t, ep in rec.calls}
    assert sorted(got) == list(range(1, 11))
    for b, row in enumerate(rows):
        t, ep = got[b + 1]
        assert ep["steps_taken"] == row["steps"] == len(ep["steps"]["t"]) and ep["success"] == row["success"]
        assert t == row["steps"]  # handed over in the step it ended, not at the batch's end
    assert len({r["steps"] for r in rows}) > 1


def _tiny_config(tmp_path, **kw):
    from rl.config import TrainConfig

    base = dict(
        grid_size=5, epochs=3, episodes_per_epoch=6, train_episodes=2, max_steps=25, progress=False,
        tensorboard=False, record=False, replay_size=5000, batch_size=16, learning_starts=16, target_update=50,
        runs_dir=str(tmp_path),
    )  # fmt: skip
    return TrainConfig(**{**base, **kw})


def test_runs_trained_together_are_bit_identical_to_each_trained_alone(tmp_path):
    """Seeds as a batch (rl.train.train_together): a run's metrics, episodes and weights do not depend on
    which other runs share its gradient steps, nor on whether it has company at all. The group mixes
    guided and unguided runs, PER and aPER, the MLP and the attention network (stacked by kind)."""
    import torch

    from rl.train import Trainer, train_together

    kinds = [
        dict(seed=0),
        dict(seed=1, guidance="oracle", replay="aper"),
        dict(seed=2, network="attention"),
        dict(seed=3, guidance="oracle", replay="aper", shaping=True),
        dict(seed=4),
    ]
    alone = [
        Trainer(_tiny_config(tmp_path / "alone", name=f"r{i}", **k), log=lambda *a: None).run()
        for i, k in enumerate(kinds)
    ]
    pair = train_together(
        [Trainer(_tiny_config(tmp_path / "pair", name=f"r{i}", **kinds[i]), log=lambda *a: None) for i in (0, 4)]
    )
    group = train_together(
        [Trainer(_tiny_config(tmp_path / "group", name=f"r{i}", **k), log=lambda *a: None) for i, k in enumerate(kinds)]
    )
    for together, ids in ((group, range(5)), (pair, (0, 4))):
        for run, i in zip(together, ids):
            assert metrics(run.dir) == metrics(alone[i].dir), i
            assert (run.dir / "episodes.jsonl").read_text() == (alone[i].dir / "episodes.jsonl").read_text()
            a = torch.load(run.dir / "model.pt", weights_only=True)["agent"]["online"]
            b = torch.load(alone[i].dir / "model.pt", weights_only=True)["agent"]["online"]
            assert all(torch.equal(a[k], b[k]) for k in b), i
    assert metrics(group[0].dir) != metrics(group[4].dir)  # different seeds did train differently


def test_kbs_train_seeds_writes_one_run_per_seed_each_as_trained_alone(tmp_path):
    out = kbs_train("--name", "t", "--runs-dir", str(tmp_path), "--seeds", "3", "4", *FAST, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert out.stdout.count("paper (Table III") == 2
    solo = kbs_train("--name", "solo", "--runs-dir", str(tmp_path), "--seed", "4", *FAST, cwd=tmp_path)
    assert solo.returncode == 0, solo.stderr
    assert metrics(tmp_path / "t-s4") == metrics(tmp_path / "solo") != metrics(tmp_path / "t-s3")
    again = kbs_train("--name", "t", "--runs-dir", str(tmp_path), "--seeds", "5", "4", *FAST, cwd=tmp_path)
    assert again.returncode == 2 and "'t-s4' already exists" in again.stderr
    assert not (tmp_path / "t-s5").exists()  # checked before any run is made
    twice = kbs_train("--name", "u", "--runs-dir", str(tmp_path), "--seeds", "1", "1", *FAST, cwd=tmp_path)
    assert twice.returncode == 2 and "lists a seed twice" in twice.stderr


def test_a_full_disk_stops_the_run_with_its_last_checkpoint_intact(tmp_path, monkeypatch):
    """The disk fills during epoch 2 (the margin kept free raised past what this filesystem really has
    free): the run stops with DiskFullError (exit 7) naming the checkpoint it had no room for, epoch 1's
    checkpoint intact and no half-written temporary beside it (before: torch's 'unexpected pos 2124800
    vs 2124729' traceback, checkpoint.pt.tmp left behind); once there is room it resumes and ends as
    one never stopped, every episode recorded."""
    from kbs import diskspace
    from kbs.diskspace import DiskFullError, free_bytes
    from kbs.records.runs import check_run
    from rl.train import Trainer, resume_config

    cfg = _tiny_config(tmp_path, name="full", record=True)
    real_checkpoint = Trainer._checkpoint

    def checkpoint(self, epoch):
        if epoch == 1:
            monkeypatch.setattr(diskspace, "MARGIN", free_bytes(tmp_path) + 2**30)
        return real_checkpoint(self, epoch)

    monkeypatch.setattr(Trainer, "_checkpoint", checkpoint)
    with pytest.raises(DiskFullError) as e:
        Trainer(cfg, log=lambda *a: None).run()
    monkeypatch.undo()
    msg = str(e.value)
    assert e.value.exit_code == 7
    assert "not enough for the checkpoint of epoch 2" in msg and "epoch 1's checkpoint is intact" in msg
    assert f"kbs train --resume full --runs-dir {tmp_path}" in msg
    d = tmp_path / "full"
    assert not list(d.glob("*.tmp"))
    Trainer(resume_config("full", str(tmp_path)), resume=True, log=lambda *a: None).run()
    alone = Trainer(_tiny_config(tmp_path, name="alone"), log=lambda *a: None).run()
    assert metrics(d) == metrics(alone.dir)
    assert check_run(d)["code"] == 0


def test_a_checkpoint_the_disk_cannot_hold_leaves_no_temporary(tmp_path, monkeypatch):
    """A save that fails for want of space (a real ENOSPC: the temporary is /dev/full) leaves the last
    checkpoint as it was and nothing beside it; any other failure is raised as it is."""
    from kbs import diskspace
    from kbs.diskspace import DiskFullError, free_bytes
    from rl.train import _atomic_save

    ck = tmp_path / "checkpoint.pt"
    _atomic_save({"epoch": 1}, ck)
    before = ck.read_bytes()
    tmp = tmp_path / "checkpoint.pt.tmp"
    tmp.symlink_to("/dev/full")
    with pytest.raises(RuntimeError):  # torch's zip writer: no errno to tell, and this disk has room
        _atomic_save({"epoch": 2}, ck)
    assert not tmp.exists() and not tmp.is_symlink() and ck.read_bytes() == before
    tmp.symlink_to("/dev/full")
    monkeypatch.setattr(diskspace, "MARGIN", free_bytes(tmp_path) + 2**30)
    with pytest.raises(DiskFullError, match="the checkpoint of epoch 2 could not be written; epoch 1's"):
        _atomic_save({"epoch": 2}, ck, "the checkpoint of epoch 2", "epoch 1's checkpoint is intact")
    assert not tmp.is_symlink() and ck.read_bytes() == before


def test_a_run_the_disk_has_no_room_for_is_refused_before_it_starts(tmp_path, monkeypatch):
    from kbs import diskspace
    from kbs.diskspace import DiskFullError, free_bytes
    from rl.train import preflight

    monkeypatch.setattr(diskspace, "MARGIN", free_bytes(tmp_path) + 2**30)
    with pytest.raises(
        DiskFullError,
        match=r"this run's checkpoints \(two side by side, replay_size 5,000\) \(about .* MiB, .*\); nothing was",
    ):
        preflight(_tiny_config(tmp_path, name="none"))
    assert not (tmp_path / "none").exists()


def test_trainers_that_never_run_let_go_of_their_runs(tmp_path):
    """A trainer built and dropped (a group whose next run failed to start, a Python user's) or one that
    failed to start lets go of the run's lock and recorder: the run can be trained again at once in the
    same process, not only once the garbage collector has run."""
    import gc

    from kbs.records.runlock import RunBusyError, holder
    from rl.train import Trainer, train_together

    gc.disable()  # (what would otherwise release a dropped trainer's lock sooner or later)
    try:
        a = Trainer(_tiny_config(tmp_path, name="a", record=True), log=lambda *x: None)
        with pytest.raises(RunBusyError):  # a second trainer of the run, refused: it holds nothing after
            Trainer(_tiny_config(tmp_path, name="a"), resume=True, log=lambda *x: None)
        assert holder(tmp_path / "a")["pid"] == os.getpid()
        a.close()
        assert holder(tmp_path / "a") is None and a.recorder._proc is None
        # a group: the second trainer's first step fails; the first, never started, lets go too
        b = Trainer(_tiny_config(tmp_path, name="b"), log=lambda *x: None)
        c = Trainer(_tiny_config(tmp_path, name="c"), log=lambda *x: None)
        c.train_env = None  # its first episode fails at once
        with pytest.raises(AttributeError):
            train_together([c, b])
        assert holder(tmp_path / "b") is None and holder(tmp_path / "c") is None
    finally:
        gc.enable()


def test_ctrl_c_says_how_to_go_on(tmp_path):
    """Ctrl-C ends `kbs train` with 130 and the command that continues the run (it exited silently)."""
    proc = start_train(
        ["--name", "int", "--runs-dir", str(tmp_path), *FAST, "--epochs", "5000"], tmp_path, stderr=subprocess.PIPE
    )
    wait_for_lines(proc, tmp_path / "int" / "metrics.jsonl", 1)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert f"interrupted: continue with `kbs train --resume int --runs-dir {tmp_path}`" in err.decode()
    assert b"Traceback" not in err
