"""`kbs experiment` three ways: one process, worker processes, Ray tasks; the same results.

    python benchmarks/bench_experiment.py                       # paper preset, 1 epoch, seeds 0-3, modes F R
    python benchmarks/bench_experiment.py --epochs 10 --seeds 0 1 2 3 4 5 6 7 8 9 --ways workers
    python benchmarks/bench_experiment.py --record               # recording every run (the command's default)

Each way is the same `kbs experiment` command, run as a child process from a fresh runs directory:

- ``serial``: ``--workers 1``, one process training every group of runs in turn;
- ``workers``: ``--workers 2`` (default: one process a core), the groups spread over processes;
- ``ray``: ``--ray --workers 2``, the groups as tasks of a local Ray that the command starts and stops
  (needs the ray extra: ``pip install -e '.[ray]'``).

The table gives each way's wall time (the whole command: with Ray, starting and stopping Ray and its
workers is part of it), its ratio to ``serial``, and whether its ``results.json`` equals the serial
one's (every run's numbers, less the clock's). Wall times: run it on a quiet machine, and say so.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
WAYS = {"serial": ["--workers", "1"], "workers": ["--workers", "2"], "ray": ["--ray", "--workers", "2"]}


def results_without_times(path: Path) -> str:
    """results.json less what depends on the clock, as text (NaN-safe)."""
    res = json.loads(path.read_text())
    for run in res["runs"]:
        run.pop("seconds", None)
        run["summary"].pop("seconds", None)
    res.pop("timing", None)
    return json.dumps(res, sort_keys=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--epochs", type=int, default=1, help="epochs of each run (the paper preset has 10)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3])
    ap.add_argument("--modes", nargs="+", default=["F", "R"])
    ap.add_argument("--ways", nargs="+", choices=list(WAYS), default=list(WAYS))
    ap.add_argument("--record", action="store_true", help="record every run as RDF (default: --no-record)")
    args = ap.parse_args(argv)
    ways = [w for w in args.ways if w != "ray" or importlib.util.find_spec("ray") is not None]
    if len(ways) < len(args.ways):
        print("ray: skipped, Ray is not installed (pip install -e '.[ray]')", file=sys.stderr)
    kbs = [sys.executable, "-m", "kbs", "experiment", "--config", "examples/paper.toml", "--name", "bench"]
    kbs += ["--epochs", str(args.epochs), "--seeds", *map(str, args.seeds), "--modes", *args.modes]
    kbs += ["--no-tensorboard", "--no-progress"] + ([] if args.record else ["--no-record"])
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    n_runs = 2 * len(args.seeds) * len(args.modes)
    rows, first = [], None
    root = Path(tempfile.mkdtemp(prefix="bench-experiment-"))
    try:
        for way in ways:
            runs = root / way
            t0 = time.perf_counter()
            p = subprocess.run(
                [*kbs, "--runs-dir", str(runs), *WAYS[way]], cwd=ROOT, env=env, capture_output=True, text=True
            )
            wall = time.perf_counter() - t0
            if p.returncode != 0:
                print(p.stdout[-2000:], p.stderr[-4000:], sep="\n", file=sys.stderr)
                raise SystemExit(f"{way}: kbs experiment exited {p.returncode}")
            res = results_without_times(runs / "bench" / "results.json")
            first = first or (way, wall, res)
            rows.append((way, wall, wall / first[1], "yes" if res == first[2] else "NO"))
            shutil.rmtree(runs, ignore_errors=True)
    finally:
        shutil.rmtree(root, ignore_errors=True)
    load = os.getloadavg()[0]
    print(
        f"kbs experiment, paper preset, {args.epochs} epoch(s), seeds {' '.join(map(str, args.seeds))}, "
        f"modes {' '.join(args.modes)}: {n_runs} runs, {'recorded' if args.record else 'not recorded'}; "
        f"{os.cpu_count()} cores, load average {load:.1f} after\n"
    )
    print(f"| way | command | wall s | x {first[0]} | results = {first[0]}'s |")
    print("|---|---|---:|---:|---|")
    for way, wall, ratio, same in rows:
        print(f"| {way} | `{' '.join(WAYS[way])}` | {wall:.1f} | {ratio:.2f} | {same} |")
    return 0 if all(r[3] == "yes" for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
