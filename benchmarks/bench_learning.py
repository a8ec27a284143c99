"""It must learn: trained IDQN (paper and strong presets) beside random, greedy chase and the bound.

    python benchmarks/bench_learning.py [--seeds 5] [--modes F R] [--presets paper strong] [--workers 2]

Each (preset, mode, seed) is one full `kbs train` run under the paper's protocol (10 epochs x 50
episodes, episodes 1-10 of each epoch train, 11-50 test without learning, at the preset's
test_epsilon: paper greedily, strong at 0.05); its ASR and steps to capture are over all its 400 test
episodes. The scripted policies are played on the same task for the same
number of test episodes per seed. Prints mean ± standard deviation over seeds.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _one_run(args):
    preset, mode, seed, runs_dir = args
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    from rl.config import load_toml
    from rl.train import train

    cfg = load_toml(preset)
    cfg.prey_mode, cfg.seed, cfg.runs_dir = mode, seed, runs_dir
    cfg.name = f"{preset}-{mode}-s{seed}"
    cfg.progress, cfg.tensorboard, cfg.record = False, False, False  # learning only: bench_train times recording
    t0 = time.perf_counter()
    run = train(cfg, log=lambda *a: None)
    s = run.summary
    last3 = float(np.mean([r["ASR"] for r in run.epochs[-3:]]))
    return preset, mode, seed, s["ASR"], s["steps_to_capture"], time.perf_counter() - t0, s["train_steps"], last3


def _scripted(mode, seeds, episodes, rules):
    from rl.evaluate import run_policy
    from rl.policies import greedy_chase, random_policy

    out = {}
    for name, pol in (("random", random_policy), ("greedy chase", greedy_chase)):
        rows = [
            run_policy(pol, episodes, seed=s, rules=rules, grid_size=10, n_predators=3, prey_mode=mode) for s in seeds
        ]
        out[name] = [(r["success_rate"], r["mean_steps_to_capture"]) for r in rows]
    return out


def _fmt(vals, pct):
    vals = [v for v in vals if v is not None and not (isinstance(v, float) and np.isnan(v))]
    if not vals:
        return "-"
    m, s = float(np.mean(vals)), float(np.std(vals))
    if len(vals) == 1:  # one seed has no spread to give: "± 0.0%" read as seeds that all agreed
        return f"{m:.1%} (n=1)" if pct else f"{m:.1f} (n=1)"
    return f"{m:.1%} ± {s:.1%}" if pct else f"{m:.1f} ± {s:.1f}"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--modes", nargs="+", default=["F", "R"])
    ap.add_argument("--presets", nargs="+", default=["paper", "strong"])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--runs-dir", default="")
    args = ap.parse_args(argv)
    import kbs
    from rl.policies import capture_upper_bound

    rules = kbs.load().rules
    runs_dir = args.runs_dir or tempfile.mkdtemp(prefix="kbs-bench-learning-")
    jobs = [(p, m, s, runs_dir) for p in args.presets for m in args.modes for s in range(args.seeds)]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=args.workers) as ex:
        results = list(ex.map(_one_run, jobs))
    wall = time.perf_counter() - t0
    if not args.runs_dir:
        import shutil

        shutil.rmtree(runs_dir, ignore_errors=True)
    _, bound = capture_upper_bound(rules, (10, 10), 3)
    print(
        f"# bench_learning: 10x10, 3 predators, 1 prey; {args.seeds} seeds; {len(jobs)} runs in {wall:.0f} s "
        f"({args.workers} workers)\n"
    )
    print(
        "| policy | mode | ASR, all 400 test episodes (mean ± sd over seeds) | ASR, epochs 8-10 | steps to capture "
        "| run time / training steps |"
    )
    print("|---|---|---:|---:|---:|---:|")
    test_eps = 400
    for mode in args.modes:
        for preset in args.presets:
            rs = [r for r in results if r[0] == preset and r[1] == mode]
            print(
                f"| IDQN {preset} preset | {mode} | {_fmt([r[3] for r in rs], True)} | "
                f"{_fmt([r[7] for r in rs], True)} | {_fmt([r[4] for r in rs], False)} | "
                f"{np.mean([r[5] for r in rs]):.0f} s / {np.mean([r[6] for r in rs]):,.0f} |"
            )
        for name, rows in _scripted(mode, range(args.seeds), test_eps, rules).items():
            print(f"| {name} | {mode} | {_fmt([r[0] for r in rows], True)} | | {_fmt([r[1] for r in rows], False)} | |")
        if mode == "F":
            print(f"| upper bound (capturable starts) | F | {bound:.1%} | | | |")
    return results


if __name__ == "__main__":
    main()
