"""Seeds as a batch: S runs trained at once in one process vs the same S runs one after another.

    .venv/bin/python benchmarks/bench_seeds.py                      # S = 1, 4, 10; 1 epoch each; idle and busy
    .venv/bin/python benchmarks/bench_seeds.py --sizes 1 4 10 32 --epochs 2 --no-busy

``rl.train.train_together`` trains S runs (seeds 0..S-1 of the paper preset, the baseline's PER and
the adaptable method's oracle-guided aPER alternating) in this process, their acting, replay sampling
and gradient steps stacked (``rl.agents.q_values_together``, ``rl.replay.ReplayGroup``,
``rl.agents.update_together``). The baseline is what one core did before: the same S runs,
each alone (``Trainer.run``), one after another in this process. Both give the same runs bit for bit
(the script checks every run's metrics), so the ratio of wall times is the ratio of throughputs: the
aggregate training steps/s of the S runs. Sizes above ``--alone-max`` are not also trained alone:
their baseline is the per-run time of the largest size that was (the same kind of runs). One torch
thread. With the other core busy (a spinning process the script starts) as well as idle.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

TIMING = ("seconds", "steps_per_s")


def configs(root: Path, n: int, epochs: int, tag: str):
    from rl.config import load_toml

    base = dataclasses.replace(
        load_toml("paper"), epochs=epochs, runs_dir=str(root), record=False, progress=False, tensorboard=False
    )
    out = []
    for s in range(n):
        guided = dict(guidance="oracle", replay="aper") if s % 2 else {}
        out.append(dataclasses.replace(base, seed=s, name=f"{tag}-s{s}", **guided))
    return out


def metrics(run) -> str:
    return json.dumps([{k: v for k, v in r.items() if k not in TIMING} for r in run.epochs])


def measure(root: Path, n: int, epochs: int, alone: bool, tag: str):
    """(wall s together, training steps, wall s alone or None, runs identical or None)."""
    from rl.train import Trainer, train_together

    quiet = lambda *a: None  # noqa: E731
    t0 = time.perf_counter()
    together = train_together([Trainer(c, log=quiet) for c in configs(root, n, epochs, f"{tag}-t{n}")])
    wall = time.perf_counter() - t0
    steps = sum(r.summary["train_steps"] for r in together)
    if not alone:
        return wall, steps, None, None
    t0 = time.perf_counter()
    solo = [Trainer(c, log=quiet).run() for c in configs(root, n, epochs, f"{tag}-a{n}")]
    wall_alone = time.perf_counter() - t0
    same = all(metrics(a) == metrics(b) for a, b in zip(together, solo))
    return wall, steps, wall_alone, same


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 4, 10])
    ap.add_argument("--epochs", type=int, default=1, help="epochs of each run (the paper preset has 10)")
    ap.add_argument("--alone-max", type=int, default=10, help="the largest S also trained run by run")
    ap.add_argument("--no-busy", action="store_true", help="skip the measurement with the other core busy")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    root = Path(tempfile.mkdtemp(prefix="bench-seeds-"))
    print(
        f"paper preset, {args.epochs} epoch(s) x 50 episodes a run, seeds 0..S-1 (odd seeds oracle-guided aPER), "
        f"one torch thread; 'alone' = the same runs one after another in one process"
    )
    print()
    print(
        "| other core | S | together: wall s | training steps/s, all runs | alone: wall s | together / alone | runs identical |"
    )
    print("|---|---:|---:|---:|---:|---:|---|")
    ok = True
    for load in ("idle", "busy") if not args.no_busy else ("idle",):
        spin = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if load == "busy" else None
        per_run_alone = None
        try:
            for n in sorted(args.sizes):
                alone = n <= args.alone_max
                wall, steps, wall_alone, same = measure(root, n, args.epochs, alone, load)
                if wall_alone is not None:
                    per_run_alone = wall_alone / n
                    ratio, shown, same_s = wall_alone / wall, f"{wall_alone:.1f}", "yes" if same else "NO"
                    ok &= bool(same)
                elif per_run_alone is not None:
                    ratio, shown, same_s = (
                        per_run_alone * n / wall,
                        f"~{per_run_alone * n:.0f} (from S<={args.alone_max})",
                        "-",
                    )
                else:
                    ratio, shown, same_s = float("nan"), "-", "-"
                print(
                    f"| {load} | {n} | {wall:.1f} | {steps / wall:,.0f} | {shown} | {ratio:.2f}x | {same_s} |",
                    flush=True,
                )
        finally:
            if spin is not None:
                spin.terminate()
                spin.wait()
    print()
    print("Targets (issue 12): S = 10 at least 4x the runs one after another; one seed at least 1.5x 161 steps/s.")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
