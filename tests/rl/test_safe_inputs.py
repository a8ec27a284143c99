"""`kbs train` / `kbs experiment` inputs that must not lose data or run code (issue 8).

Refusals go through the real command line in this process (`kbs.cli.main`, the same code the
console script runs); the runs that train go through a subprocess like the other train tests.
"""

import os
import pickle
import shutil
import signal
from pathlib import Path

import pytest
import torch

from kbs.cli import main
from kbs.errors import EXIT_DAMAGED, EXIT_REFUSED, EXIT_RESOURCES, EXIT_USAGE
from tests.rl.test_train import FAST, kbs_train, metrics
from tests.runs_helpers import start_train, wait_for_lines

TINY_NR = FAST + ["--no-record"]


class Payload:
    """Unpickling this writes a marker file: what a malicious model.pt / checkpoint.pt would do."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (exec, (f"open({self.marker!r}, 'w').write('pwned')",))


def live_payload(marker: Path, path: Path, as_zip: bool = True) -> Path:
    """Write a payload file at `path` and prove it is live (an unsafe load writes the marker)."""
    if as_zip:
        torch.save({"agent": Payload(marker), "n_predators": 3, "shape": (5, 5)}, path)
        torch.load(path, weights_only=False)  # what the old code did
    else:
        path.write_bytes(pickle.dumps({"agent": Payload(marker)}))
        pickle.loads(path.read_bytes())
    assert marker.exists()
    marker.unlink()
    return path


def entries(*dirs) -> dict:
    return {d: sorted(p.relative_to(d).as_posix() for p in Path(d).rglob("*")) for d in dirs}


def run_cli(capsys, *argv):
    code = main(list(argv))
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return code, err


@pytest.fixture
def place(tmp_path, monkeypatch):
    """cwd = tmp/work holding a user's config.toml; runs-dir = tmp/work/runs."""
    work = tmp_path / "work"
    (work / "runs").mkdir(parents=True)
    (work / "config.toml").write_text("# the user's own file\n")
    monkeypatch.chdir(work)
    torch.set_num_threads(1)
    return work


# ------------------------------------------------------------------ 1. run names
@pytest.mark.parametrize("name", ["..", ".", "../x", "ABS", "a/b", "a\\b"])
def test_train_refuses_names_outside_runs_dir_and_writes_nothing(place, capsys, tmp_path, name):
    if name == "ABS":  # an absolute path (inside tmp_path: today's code would write there)
        name = str(tmp_path / "abs" / "path")
    before = entries(tmp_path)
    code, err = run_cli(capsys, "train", "--name", name, "--runs-dir", "runs", *TINY_NR)
    assert code == EXIT_REFUSED and f"refused run name {name!r}" in err and err.startswith("error: ")
    assert (place / "config.toml").read_text() == "# the user's own file\n"  # --name .. overwrote it
    assert entries(tmp_path) == before


@pytest.mark.parametrize("name", ["", " a", "a ", "a\x01b", "a\nb"])
def test_train_refuses_names_that_are_not_directory_names(place, capsys, tmp_path, name):
    before = entries(tmp_path)
    code, err = run_cli(capsys, "train", "--name", name, "--runs-dir", "runs", *TINY_NR)
    assert code == EXIT_USAGE and "run name" in err
    assert entries(tmp_path) == before


def test_resume_init_from_and_experiment_names_are_checked_too(place, capsys, tmp_path):
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "config.toml").write_text("seed = 0\n")
    os.symlink(outside, place / "runs" / "link")  # a link in runs-dir that points out of it
    before = entries(tmp_path)
    for argv in (
        ["train", "--resume", "..", "--runs-dir", "runs"],
        ["train", "--resume", str(outside), "--runs-dir", "runs"],
        ["train", "--resume", "link", "--runs-dir", "runs"],
        ["train", "--name", "link", "--runs-dir", "runs", *TINY_NR],
        ["train", "--name", "new", "--init-from", "..", "--runs-dir", "runs", *TINY_NR],
        ["train", "--name", "new", "--init-from", "../x", "--runs-dir", "runs", *TINY_NR],
        ["train", "--name", "new", "--init-from", "link", "--runs-dir", "runs", *TINY_NR],
        ["experiment", "--name", "..", "--runs-dir", "runs", *TINY_NR],
        ["experiment", "--name", str(outside), "--runs-dir", "runs", *TINY_NR],
        ["experiment", "--name", "link", "--runs-dir", "runs", *TINY_NR],
    ):
        code, err = run_cli(capsys, *argv)
        assert code == EXIT_REFUSED, (argv, code, err)
        assert "refused" in err and "name" in err, err
    for argv in (["train", "--resume", " x", "--runs-dir", "runs"], ["experiment", "--name", "", *TINY_NR]):
        code, err = run_cli(capsys, *argv)
        assert code == EXIT_USAGE, (argv, err)
    assert entries(tmp_path) == before


def test_init_from_a_missing_model_file_and_bad_seeds_say_so(place, capsys, tmp_path):
    """A .pt path that is not there is a missing file, not a refused run name; a negative seed, --seed
    beside --seeds, and --seed to kbs experiment (one run a seed) are refused, leaving nothing."""
    before = entries(tmp_path)
    for source in (str(tmp_path / "nonexistent.pt"), "nonexistent.pt", "sub/model.pt"):
        code, err = run_cli(capsys, "train", "--name", "new", "--init-from", source, "--runs-dir", "runs", *TINY_NR)
        assert code == EXIT_USAGE and f"--init-from {source}: no such model file" in err, err
    # a run whose name ends in .pt, with no model yet: the run's name is what is looked up
    (place / "runs" / "best.pt").mkdir()
    code, err = run_cli(capsys, "train", "--name", "new", "--init-from", "best.pt", "--runs-dir", "runs", *TINY_NR)
    assert code == EXIT_USAGE and "no such model file" in err
    shutil.rmtree(place / "runs" / "best.pt")
    for argv, text in (
        (["train", "--seed", "-1"], "seed must be a whole number in 0..2**63-1, got -1"),
        (["train", "--seed", "1", "--seeds", "2", "3"], "not both"),
        (["experiment", "--seed", "1"], "give them as --seeds N"),
    ):
        code, err = run_cli(capsys, *argv, "--name", "new", "--runs-dir", "runs", *TINY_NR)
        assert code == EXIT_USAGE and text in err, (argv, err)
    assert entries(tmp_path) == before


# ------------------------------------------------------------------ 2. --resume NAME --runs-dir DIR
def test_resume_with_runs_dir_continues_the_run_in_that_dir_from_any_cwd(tmp_path):
    start, other = tmp_path / "start", tmp_path / "elsewhere"
    start.mkdir()
    other.mkdir()
    args = [*FAST, "--no-record", "--epochs", "8", "--seed", "5"]
    full = kbs_train("--name", "full", "--runs-dir", "runs", *args, cwd=start)
    assert full.returncode == 0, full.stderr
    proc = start_train(["--name", "cut", "--runs-dir", "runs", *args], start)
    m = start / "runs" / "cut" / "metrics.jsonl"
    wait_for_lines(proc, m, 2)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert 'runs_dir = "runs"' in (start / "runs" / "cut" / "config.toml").read_text()  # saved relative
    res = kbs_train("--resume", "cut", "--runs-dir", str(start / "runs"), cwd=other)
    assert res.returncode == 0, res.stderr
    assert list(other.iterdir()) == []  # nothing made relative to the new cwd
    assert metrics(start / "runs" / "cut") == metrics(start / "runs" / "full")
    # what kbs writes loads weights-only (no pickle of anything but tensors and plain containers)
    for f in ("checkpoint.pt", "model.pt"):
        assert isinstance(torch.load(start / "runs" / "cut" / f, weights_only=True), dict)


# ------------------------------------------------------------------ 3. no pickle from handed files
def test_a_malicious_model_for_init_from_is_refused_and_runs_nothing(place, capsys, tmp_path):
    marker = tmp_path / "marker"
    src = place / "runs" / "src"
    src.mkdir()
    live_payload(marker, src / "model.pt")
    raw = live_payload(marker, tmp_path / "handed.pt", as_zip=False)  # a bare pickle, by path
    before = entries(tmp_path)
    for source in ("src", str(raw)):
        code, err = run_cli(capsys, "train", "--name", "new", "--init-from", source, "--runs-dir", "runs", *TINY_NR)
        assert code == EXIT_REFUSED, err
        assert "model.pt" in err or "handed.pt" in err
        assert "not a weights-only" in err
        assert not marker.exists()
    assert entries(tmp_path) == before  # and no half-made run "new"


def test_a_malicious_or_truncated_checkpoint_is_refused_on_resume(place, capsys, tmp_path):
    from rl.config import TrainConfig, to_toml

    marker = tmp_path / "marker"
    run = place / "runs" / "victim"
    run.mkdir()
    cfg = TrainConfig(name="victim", runs_dir="runs", record=False, tensorboard=False, progress=False, epochs=2)
    (run / "config.toml").write_text(to_toml(cfg))
    live_payload(marker, run / "checkpoint.pt")
    before = entries(tmp_path)
    code, err = run_cli(capsys, "train", "--resume", "victim", "--runs-dir", "runs")
    assert code == EXIT_REFUSED and "checkpoint.pt" in err and not marker.exists()
    assert entries(tmp_path) == before  # nothing opened or rewritten (no store, no metrics)
    torch.save({"epoch": 0, "agent": {"w": torch.zeros(100_000)}}, run / "checkpoint.pt")
    data = (run / "checkpoint.pt").read_bytes()
    (run / "checkpoint.pt").write_bytes(data[: len(data) // 2])
    code, err = run_cli(capsys, "train", "--resume", "victim", "--runs-dir", "runs")
    assert code == EXIT_DAMAGED and "checkpoint.pt" in err and "damaged or truncated" in err
    torch.save({"epoch": 0}, run / "checkpoint.pt")  # weights-only, but not this run's checkpoint
    code, err = run_cli(capsys, "train", "--resume", "victim", "--runs-dir", "runs")
    assert code == EXIT_DAMAGED and "does not fit" in err


# ------------------------------------------------------------------ 5. config bounds
def test_config_bounds_and_bad_config_files_leave_no_run_directory(place, capsys, tmp_path):
    bad = place / "bad.toml"
    cases = [
        (["--replay-size", str(10**9)], EXIT_RESOURCES, "needs"),
        (["--n-step", "1000"], EXIT_USAGE, "n_step must be at most"),
        (["--parallel-envs", "1000000"], EXIT_USAGE, "parallel_envs must be at most"),
        (["--grid-size", "100000"], EXIT_USAGE, "grid_size must be at most"),
        (["--hidden", "100000"], EXIT_USAGE, "hidden must be at most"),
        (["--hidden", "0"], EXIT_USAGE, "hidden must be at most"),
        (["--lr", "inf"], EXIT_USAGE, "lr must be a finite number"),
        (["--lr", "nan"], EXIT_USAGE, "lr must be a finite number"),
        (["--gamma", "nan"], EXIT_USAGE, "gamma must be a finite number"),
        (["--threads", "0"], EXIT_USAGE, "threads must be at least 1"),
        (["--seeds", "-1"], EXIT_USAGE, "--seeds must be whole numbers >= 0, got -1"),
        (["--seeds", "0", "0"], EXIT_USAGE, "--seeds lists a seed twice: 0 0"),
        (
            ["--preset", "strong"],
            EXIT_USAGE,
            "--preset only labels a run; to start from the strong preset use --config strong",
        ),
        (
            ["--runs-dir", "config.toml"],
            EXIT_USAGE,
            "cannot be a directory: config.toml is a file",
        ),
        (["--runs-dir", "config.toml/sub"], EXIT_USAGE, "cannot be a directory: config.toml is a file"),
        (["--config", str(bad)], EXIT_USAGE, "set twice, in [agent] and in [task]"),
        (["--config", str(place / "runs")], EXIT_USAGE, "is a directory"),
        (["--config", "/bin/sh"], EXIT_USAGE, "binary file"),
        (["--config", "/dev/null"], EXIT_USAGE, "not a regular file"),
    ]
    bad.write_text("[agent]\nlr = 0.001\n[task]\nlr = 0.002\n")
    before = entries(tmp_path)
    for argv, want, text in cases:
        for command in ("train", "experiment"):
            code, err = run_cli(capsys, command, "--name", "x", "--runs-dir", "runs", *TINY_NR, *argv)
            assert (code, text in err) == (want, True), (command, argv, err)
            assert err.startswith("error: ")
    assert entries(tmp_path) == before
    for text, what in (
        ("lr = inf\n", "finite"),
        ("lr = 0.1\n[agent]\nlr = 0.2\n", "the top level and in [agent]"),
        ("[tsak]\ngrid_size = 5\n", "unknown table [tsak] (did you mean [task]?)"),
    ):
        bad.write_text(text)
        code, err = run_cli(capsys, "train", "--config", str(bad), "--runs-dir", "runs")
        assert code == EXIT_USAGE and what in err, err
    bad.write_bytes(b"seed = 1\n\x00\x01\x02")
    code, err = run_cli(capsys, "train", "--config", str(bad), "--runs-dir", "runs")
    assert code == EXIT_USAGE and "binary file" in err


def test_memory_message_names_the_key_and_the_machine():
    import dataclasses

    from kbs.errors import ResourceLimitError
    from rl.config import TrainConfig, check_memory, memory_total

    cfg = TrainConfig()
    assert check_memory(cfg) < 2 * 2**30  # the paper's run fits in well under 2 GiB
    with pytest.raises(ResourceLimitError) as e:
        check_memory(dataclasses.replace(cfg, replay_size=10**9))
    msg = str(e.value)
    assert msg.startswith("replay_size 1,000,000,000 needs") and "GiB" in msg
    assert f"this machine has {memory_total() / 2**30:.1f} GiB" in msg
    with pytest.raises(ResourceLimitError, match="hidden"):
        check_memory(dataclasses.replace(cfg, hidden=(16384,) * 16), total=2**30)


# ------------------------------------------------------------------ 6. threads
def test_train_and_experiment_runs_set_torch_threads(tmp_path):
    from rl.config import TrainConfig, load_toml
    from rl.experiment import _run_one
    from rl.train import train

    small = dict(
        grid_size=5,
        epochs=1,
        episodes_per_epoch=3,
        train_episodes=1,
        max_steps=10,
        replay_size=500,
        batch_size=8,
        learning_starts=8,
        record=False,
        tensorboard=False,
        progress=False,
    )
    for n in (2, 1):
        torch.set_num_threads(3)
        run = train(TrainConfig(name=f"t{n}", runs_dir=str(tmp_path), threads=n, **small), log=lambda *a: None)
        assert torch.get_num_threads() == n
        assert load_toml(run.dir / "config.toml").threads == n  # recorded with the run
    torch.set_num_threads(3)
    _run_one(TrainConfig(name="e1", runs_dir=str(tmp_path), threads=1, **small))  # an experiment worker's body
    assert torch.get_num_threads() == 1
    assert TrainConfig().threads == 1


def test_the_resume_hint_names_the_runs_directory():
    """The 'already exists' refusal's command continues the run as typed, from any runs directory."""
    from rl.config import TrainConfig, resume_command

    assert resume_command(TrainConfig(name="a")) == "kbs train --resume a"
    assert resume_command(TrainConfig(name="a", runs_dir="./runs/")) == "kbs train --resume a"
    assert resume_command(TrainConfig(name="a", runs_dir="/tmp/x")) == "kbs train --resume a --runs-dir /tmp/x"


def test_a_run_that_exists_is_refused_before_training_imports(tmp_path):
    """`kbs train` under the name of a run that trained already says how to continue it before it
    imports torch, the kernels and the ontologies (3 s): the refusal is at once."""
    import subprocess
    import sys

    (tmp_path / "runs" / "old").mkdir(parents=True)
    (tmp_path / "runs" / "old" / "metrics.jsonl").write_text("{}\n")
    code = (
        "import sys; from kbs.cli import main; "
        f"rc = main(['train', '--name', 'old', '--runs-dir', {str(tmp_path / 'runs')!r}]); "
        "print(rc, 'torch' in sys.modules, 'rl.train' in sys.modules)"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert p.stdout.split() == [str(EXIT_USAGE), "False", "False"], p.stdout + p.stderr
    assert f"continue it with `kbs train --resume old --runs-dir {tmp_path / 'runs'}`" in p.stderr
