"""A full paper-preset run: wall time, training steps/s, and what recording every step costs.

    python benchmarks/bench_train.py [--mode R] [--sb3-steps 20000]
    python benchmarks/bench_train.py --baseline-rev REV [--epochs 2] [--repeats 3] [--busy] [--only-speed]

Measured in one process, one thread, in this order:
1. `kbs train --config examples/paper.toml` (10 x 50 episodes, 3 predators) without recording;
2. the same run recording every episode to its RDF store (the default);
3. Stable-Baselines3 DQN on CartPole-v1 with the same MLP (64, 64), train_freq=1 and the preset's
   gradient steps per environment step (4), batch 64: the peer for training steps/s.
Prints a markdown table; the budget is 2 minutes for the run and 10% for recording.

Recording is judged with the other core busy: 1 and 2 run while a spinning process this script
starts keeps the machine's other core busy (``--no-busy`` leaves it idle), and they run twice each,
alternating (``--record-repeats``), the table giving the median. Two budgets: the wall time
overhead (2 against 1) at most 10%, and the recorder's CPU (its process, every thread: formatting
and Oxigraph's bulk loads) at most 10% of the trainer's CPU in the same run (the training
process's own CPU time, all threads, which includes journaling each episode).

Before/after (``--baseline-rev REV``): the same preset run without recording (``--epochs`` of
it) is timed with this checkout's code and with the code of git revision REV (extracted with
``git archive`` into a temporary directory), each in its own child process, alternating,
``--repeats`` times each; the table gives the median training steps/s of both, their ratio, and
whether the two runs' metrics (every epoch row but its steps/s, every episode row) and final
networks are identical (same seed: they should be, unless REV changed what training computes).
``--busy`` keeps the other core busy with a spinning process meanwhile; ``--only-speed`` skips
the recording and SB3 rows.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
if "--child" not in sys.argv:  # a child times whichever checkout its PYTHONPATH names
    sys.path.insert(0, str(ROOT))


def _paper_run(mode: str, record: bool, runs_dir: str, epochs: int | None = None, name: str | None = None):
    from rl.config import load_toml
    from rl.train import train

    cfg = load_toml("paper")
    cfg.prey_mode, cfg.runs_dir, cfg.record = mode, runs_dir, record
    if epochs:
        cfg.epochs = epochs
    cfg.name = name or f"bench-{mode}-{'rec' if record else 'norec'}"
    cfg.progress, cfg.tensorboard = False, False
    import resource

    t0 = time.perf_counter()
    u0 = resource.getrusage(resource.RUSAGE_SELF)
    run = train(cfg, log=lambda *a: None)
    u1 = resource.getrusage(resource.RUSAGE_SELF)
    wall = time.perf_counter() - t0
    cpu = (u1.ru_utime - u0.ru_utime) + (u1.ru_stime - u0.ru_stime)  # this process: the trainer, not the recorder
    steps = run.summary["train_steps"]
    train_time = sum(r["train_steps"] / r["steps_per_s"] for r in run.epochs)
    rec = dict(run.summary.get("recording") or {})
    rec["trainer_cpu_s"] = cpu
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


def _fingerprint(run_dir: Path) -> str:
    """sha1 of a run's metrics (without the timing field), episodes and final networks."""
    import hashlib

    import torch

    h = hashlib.sha1()
    for f in ("metrics.jsonl", "episodes.jsonl"):
        for line in (run_dir / f).read_text().splitlines():
            row = json.loads(line)
            row.pop("steps_per_s", None)
            row.pop("seconds", None)  # timing fields: the rest must match
            h.update(json.dumps(row, sort_keys=True).encode())
    agent = torch.load(run_dir / "model.pt", map_location="cpu", weights_only=True)["agent"]
    for part in ("online", "target"):
        for k in sorted(agent[part]):
            h.update(k.encode() + agent[part][k].numpy().tobytes())
    return h.hexdigest()


def _child(args) -> None:
    """One timed run without recording with whatever `rl` is on the path; prints one JSON line."""
    import torch

    from rl import train as train_mod

    torch.set_num_threads(1)
    # CPU time too: on a shared machine wall time also counts the time this process waited for a
    # core, CPU time only the work it did (this process, the whole run: its test episodes included;
    # the training loop is a generator driven from several places, so its episodes are not timed alone)
    cpu0 = time.process_time()
    runs = tempfile.mkdtemp(prefix="kbs-bench-train-")
    wall, steps, sps, asr, _ = _paper_run(args.mode, False, runs, epochs=args.epochs, name="speed")
    cpu = time.process_time() - cpu0
    fp = _fingerprint(Path(runs) / "speed")
    import shutil

    shutil.rmtree(runs, ignore_errors=True)
    code = str(Path(train_mod.__file__).resolve().parents[1])
    row = {"wall": wall, "steps": steps, "sps": sps, "cpu_sps": steps / cpu, "ASR": asr, "fingerprint": fp}
    print(json.dumps(dict(row, code=code)))


def _timed_child(tree: Path, args) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree), OMP_NUM_THREADS="1")
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", "--mode", args.mode, "--epochs", str(args.epochs)]
    out = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True, check=True).stdout
    res = json.loads(out.strip().splitlines()[-1])
    if Path(res["code"]) != Path(tree).resolve():
        raise RuntimeError(f"the child ran the code in {res['code']}, not {tree}")
    return res


def _spinner():
    """A process that keeps one core busy (the 'other core busy' condition)."""
    code = "import time\nwhile True:\n    sum(range(10000))"
    return subprocess.Popen([sys.executable, "-c", code])


def _before_after(args) -> None:
    base = Path(tempfile.mkdtemp(prefix="kbs-bench-base-"))
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", args.baseline_rev], capture_output=True, check=True)
    subprocess.run(["tar", "-x", "-C", str(base)], input=archive.stdout, check=True)
    arms = {"before": base, "after": ROOT}
    res: dict[str, list[dict]] = {k: [] for k in arms}
    spin = _spinner() if args.busy else None
    try:
        for i in range(args.repeats):
            for name in list(arms) if i % 2 == 0 else list(arms)[::-1]:
                res[name].append(_timed_child(arms[name], args))
    finally:
        if spin is not None:
            spin.kill()
            spin.wait()
        import shutil

        shutil.rmtree(base, ignore_errors=True)
    med = {k: statistics.median(r["sps"] for r in v) for k, v in res.items()}
    cmed = {k: statistics.median(r["cpu_sps"] for r in v) for k, v in res.items()}
    fps = {k: {r["fingerprint"] for r in v} for k, v in res.items()}
    same = len(fps["before"] | fps["after"]) == 1
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"# bench_train before/after: paper preset, mode {args.mode}, {args.epochs} epoch(s), no recording, "
        f"one thread, {args.repeats} run(s) each, alternating; other core {'busy (spinner)' if args.busy else 'not loaded by us'}; "
        f"load average at the end {load:.1f}\n"
    )
    print("| code | training steps/s, wall (median) | all runs | per CPU second (median) | test ASR |")
    print("|---|---:|---|---:|---:|")
    for k, v in res.items():
        rev = args.baseline_rev if k == "before" else "this checkout"
        every = ", ".join(f"{r['sps']:.1f}" for r in v)
        print(f"| {k} ({rev}) | {med[k]:,.1f} | {every} | {cmed[k]:,.1f} | {v[-1]['ASR']:.1%} |")
    print(
        f"| speed-up (after / before) | {med['after'] / med['before']:.2f}x | | {cmed['after'] / cmed['before']:.2f}x | |"
    )
    print(f"| metrics, episodes and final networks identical (same seed) | {'yes' if same else 'NO'} | | | |\n")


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
    ap.add_argument("--baseline-rev", help="also time the code of this git revision, alternating (before/after)")
    ap.add_argument("--epochs", type=int, default=10, help="epochs of the before/after runs (the preset has 10)")
    ap.add_argument("--repeats", type=int, default=3, help="before/after runs of each arm")
    ap.add_argument("--busy", action="store_true", help="keep the other core busy during the before/after runs")
    ap.add_argument("--only-speed", action="store_true", help="skip the recording and SB3 measurements")
    ap.add_argument("--no-busy", action="store_true", help="leave the other core idle while timing recording")
    ap.add_argument("--record-repeats", type=int, default=2, help="runs with and without recording, alternating")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        return _child(args)
    if args.baseline_rev:
        _before_after(args)
        if args.only_speed:
            return
    import torch

    torch.set_num_threads(1)
    runs = tempfile.mkdtemp(prefix="kbs-bench-train-")
    if args.only_speed:
        wall0, steps0, sps0, asr0, _ = _paper_run(args.mode, False, runs)
        print(f"# bench_train: paper preset, mode {args.mode}, 10 epochs x 50 episodes, 3 predators, one thread\n")
        print(f"training steps/s (act + store + 3 predators' gradient steps): {sps0:,.1f}; wall {wall0:.1f} s")
        return
    spin = None if args.no_busy else _spinner()
    plain, recorded = [], []
    try:
        for i in range(max(1, args.record_repeats)):
            for record in (False, True) if i % 2 == 0 else (True, False):
                r = _paper_run(args.mode, record, runs, name=f"bench-{args.mode}-{'rec' if record else 'norec'}-{i}")
                (recorded if record else plain).append(r)
                if record:
                    shutil.rmtree(Path(runs) / f"bench-{args.mode}-rec-{i}", ignore_errors=True)
    finally:
        if spin is not None:
            spin.kill()
            spin.wait()
    wall0 = statistics.median(r[0] for r in plain)
    wall1 = statistics.median(r[0] for r in recorded)
    _, steps0, sps0, asr0, _ = plain[0]
    _, steps1, sps1, asr1, rec = recorded[0]
    rec_cpu = statistics.median(r[4].get("cpu_s", 0.0) for r in recorded)
    trainer_cpu = statistics.median(r[4]["trainer_cpu_s"] for r in recorded)
    trainer_cpu0 = statistics.median(r[4]["trainer_cpu_s"] for r in plain)
    from rl.config import load_toml

    gsteps = load_toml("paper").gradient_steps
    try:
        sb3 = _sb3_cartpole(args.sb3_steps, gsteps) if args.sb3_steps > 0 else None
    except ImportError:
        sb3 = None
    shutil.rmtree(runs, ignore_errors=True)  # a full recorded run's store takes ~250 MB
    overhead = (wall1 - wall0) / wall0
    busy = "busy (a spinner this script started)" if spin is not None else "not loaded by us"
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"# bench_train: paper preset, mode {args.mode}, 10 epochs x 50 episodes, 3 predators, one thread; "
        f"other core {busy}; median of {len(plain)} run(s) each, alternating; load average at the end {load:.1f}\n"
    )
    print("| measurement | value | budget / peer |")
    print("|---|---:|---|")
    print(f"| full run wall time, no recording | {wall0:.1f} s | under 120 s |")
    print(f"| full run wall time, recording every step as RDF | {wall1:.1f} s | |")
    print(
        f"| all runs' wall times (no recording; recording) | {', '.join(f'{r[0]:.1f}' for r in plain)}; "
        f"{', '.join(f'{r[0]:.1f}' for r in recorded)} s | |"
    )
    print(f"| recording overhead, wall | {overhead:+.1%} | at most +10% |")
    ratio = rec_cpu / trainer_cpu if trainer_cpu else float("nan")
    print(
        f"| trainer CPU (its process, all threads): no recording / recording | {trainer_cpu0:.1f} s / {trainer_cpu:.1f} s | |"
    )
    print(
        f"| recorder CPU (its process, all threads) / trainer CPU | {rec_cpu:.1f} s / {trainer_cpu:.1f} s = {ratio:.1%} | at most 10% |"
    )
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
            else (
                "SB3 skipped (--sb3-steps 0) |"
                if args.sb3_steps <= 0
                else "SB3 not installed (pip install -e .[bench]) |"
            )
        )
    )
    print(f"| gradient steps per environment step (both) | {gsteps} | |")
    print(f"| training steps in the run | {steps0:,} | |")
    print(f"| test ASR of the run (no recording / recording; same seed) | {asr0:.1%} / {asr1:.1%} | |")


if __name__ == "__main__":
    main()
