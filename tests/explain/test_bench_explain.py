"""benchmarks/bench_explain.py on a run given with --runs-dir: every case runs, whatever the episode's length."""

import importlib.util
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
BENCH = REPO / "benchmarks" / "bench_explain.py"


def test_bench_explain_on_a_run_whose_episode_ends_before_step_50(tmp_path, capsys):
    """It asked `kbs explain --step 50` of any run, and stopped (exit 1) at a shorter episode: 'step 50 is
    not in episode 12: it has 25 steps'."""
    tiny = "--grid-size 5 --epochs 3 --episodes-per-epoch 4 --train-episodes 2 --max-steps 25 --no-tensorboard"
    cmd = [sys.executable, "-m", "kbs", "train", "--runs-dir", str(tmp_path), "--name", "r", "--no-progress"]
    subprocess.run([*cmd, *tiny.split()], cwd=REPO, check=True, capture_output=True)
    spec = importlib.util.spec_from_file_location("bench_explain", BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(["--runs-dir", str(tmp_path), "--run", "r", "--repeats", "1"]) == 0
    out = capsys.readouterr().out
    assert "| ... --step 24 --agent predator_1 |" in out  # episode 12 never captures in 25 steps at this budget
