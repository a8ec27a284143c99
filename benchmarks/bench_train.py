"""A full paper-preset run: wall time, training steps/s, and what recording every step costs.

    python benchmarks/bench_train.py [--mode R] [--sb3-steps 20000]

Measured in one process, one thread, in this order:
1. `kbs train --config examples/paper.toml` (10 x 50 episodes, 3 predators) without recording;
2. the same run recording every episode to its RDF store (the default);
3. Stable-Baselines3 DQN on CartPole-v1 with the same MLP (64, 64), train_freq=1 and the preset's
   gradient steps per environment step (4), batch 64: the peer for training steps/s.
Prints a markdown table; the budget is 2 minutes for the run and 10% for recording.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _paper_run(mode: str, record: bool, runs_dir: str):
    from rl.config import load_toml
    from rl.train import train

    cfg = load_toml("paper")
    cfg.prey_mode, cfg.runs_dir, cfg.record = mode, runs_dir, record
    cfg.name = f"bench-{mode}-{'rec' if record else 'norec'}"
    cfg.progress, cfg.tensorboard = False, False
    t0 = time.perf_counter()
    run = train(cfg, log=lambda *a: None)
    wall = time.perf_counter() - t0
    steps = run.summary["train_steps"]
    train_time = sum(r["train_steps"] / r["steps_per_s"] for r in run.epochs)
    rec = dict(run.summary.get("recording") or {})
    if record:
        from kbs.records.local import LocalRunStore

        st = LocalRunStore(Path(runs_dir) / cfg.name, read_only=True)
        rec["quads"] = st.count()
        rec["decisions"] = st.query("SELECT (COUNT(*) AS ?n) { ?d a run:Decision }").values()[0][0]
        st.close()
        rec["disk_mb"] = (
            sum(f.stat().st_size for f in (Path(runs_dir) / cfg.name / "store").rglob("*") if f.is_file()) / 1e6
        )
    return wall, steps, steps / train_time, run.summary["ASR"], rec


def _sb3_cartpole(steps: int, gradient_steps: int = 1):
    import gymnasium as gym
    from stable_baselines3 import DQN

    env = gym.make("CartPole-v1")
    model = DQN(
        "MlpPolicy",
        env,
        policy_kwargs={"net_arch": [64, 64]},
        train_freq=1,
        gradient_steps=gradient_steps,
        batch_size=64,
        learning_starts=64,
        buffer_size=100_000,
        learning_rate=6.25e-5,
        gamma=0.95,
        target_update_interval=1000,
        exploration_fraction=0.01,
        seed=0,
        device="cpu",
        verbose=0,
    )
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps)
    return steps / (time.perf_counter() - t0)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mode", default="R")
    ap.add_argument("--sb3-steps", type=int, default=20_000)
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    runs = tempfile.mkdtemp(prefix="kbs-bench-train-")
    wall0, steps0, sps0, asr0, _ = _paper_run(args.mode, False, runs)
    wall1, steps1, sps1, asr1, rec = _paper_run(args.mode, True, runs)
    from rl.config import load_toml

    gsteps = load_toml("paper").gradient_steps
    try:
        sb3 = _sb3_cartpole(args.sb3_steps, gsteps)
    except ImportError:
        sb3 = None
    import shutil

    shutil.rmtree(runs, ignore_errors=True)  # a full recorded run's store takes ~800 MB
    overhead = (wall1 - wall0) / wall0
    print(f"# bench_train: paper preset, mode {args.mode}, 10 epochs x 50 episodes, 3 predators, one thread\n")
    print("| measurement | value | budget / peer |")
    print("|---|---:|---|")
    print(f"| full run wall time, no recording | {wall0:.1f} s | under 120 s |")
    print(f"| full run wall time, recording every step as RDF | {wall1:.1f} s | |")
    print(f"| recording overhead | {overhead:+.1%} | at most +10% |")
    print(f"| - in the training loop: journal files + pipe | {rec.get('send_s', 0):.2f} s | |")
    print(f"| - at the end: waiting for the recorder's last commits | {rec.get('wait_at_close_s', 0):.2f} s | |")
    print(
        f"| - in the recorder process (other core, nice 10): formatting / Oxigraph bulk loads (wall) / CPU "
        f"of all its threads | {rec.get('format_s', 0):.1f} s / {rec.get('commit_s', 0):.1f} s / "
        f"{rec.get('cpu_s', 0):.1f} s | |"
    )
    print(
        f"| recorded: decisions, quads, quads per decision, store on disk | {rec.get('decisions', 0):,}, "
        f"{rec.get('quads', 0):,}, {rec.get('quads', 0) / max(1, rec.get('decisions', 1)):.1f}, "
        f"{rec.get('disk_mb', 0):,.0f} MB | |"
    )
    print(
        f"| training steps/s (act + store + 3 predators' gradient steps) | {sps0:,.0f} | "
        + (
            f"SB3 DQN CartPole-v1, MLP (64, 64), train_freq=1, gradient_steps={gsteps}: {sb3:,.0f} steps/s |"
            if sb3
            else "SB3 not installed (pip install -e .[bench]) |"
        )
    )
    print(f"| gradient steps per environment step (both) | {gsteps} | |")
    print(f"| training steps in the run | {steps0:,} | |")
    print(f"| test ASR of the run (no recording / recording; same seed) | {asr0:.1%} / {asr1:.1%} | |")


if __name__ == "__main__":
    main()
