"""What the guidance page costs when no one is connected (issue 11: at most 5% slower than none).

The same run (the paper preset, shortened to --epochs epochs; same seed) trains with
``--guidance none`` and with ``--guidance web`` with no page open, alternately, --repeats times
each; the table gives the median wall time of the training of each and the ratio, once with the
machine's other core idle and once with it busy (a spinning process beside the trainer).

    .venv/bin/python benchmarks/bench_guidance.py                 # 3 epochs, 3 repeats, idle and busy
    .venv/bin/python benchmarks/bench_guidance.py --epochs 10 --repeats 5
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def one(cfg, guidance: str) -> float:
    from rl.train import Trainer

    c = dataclasses.replace(cfg, guidance=guidance, name=f"{guidance}-{time.monotonic_ns()}")
    tr = Trainer(c, log=lambda *a: None)
    t0 = time.perf_counter()
    tr.run()
    return time.perf_counter() - t0


def measure(cfg, repeats: int) -> dict[str, list[float]]:
    times: dict[str, list[float]] = {"none": [], "web": []}
    for i in range(repeats):
        order = ("none", "web") if i % 2 == 0 else ("web", "none")
        for g in order:
            times[g].append(one(cfg, g))
    return times


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--epochs", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--record", action="store_true", help="record the runs as RDF too (adds the recorder's noise)")
    ap.add_argument("--no-busy", action="store_true", help="skip the measurement with the other core busy")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    from rl.config import load_toml

    root = Path(tempfile.mkdtemp(prefix="bench-guidance-"))
    cfg = dataclasses.replace(
        load_toml("paper"),
        epochs=args.epochs,
        runs_dir=str(root),
        replay="aper",
        record=args.record,
        progress=False,
        tensorboard=False,
    )
    rows = []
    for load in ("idle", "busy") if not args.no_busy else ("idle",):
        spin = None
        if load == "busy":
            spin = subprocess.Popen([sys.executable, "-c", "while True: pass"])
        try:
            t = measure(cfg, args.repeats)
        finally:
            if spin is not None:
                spin.terminate()
                spin.wait()
        none, web = statistics.median(t["none"]), statistics.median(t["web"])
        rows.append((load, none, web, web / none, t))
    print(
        f"paper preset, {args.epochs} epochs x {cfg.episodes_per_epoch} episodes, aPER, record={args.record}; "
        f"median of {args.repeats} alternating runs each; the page's server running, no one connected"
    )
    print()
    print("| other core | --guidance none | --guidance web (no one connected) | ratio web/none | budget |")
    print("|---|---:|---:|---:|---:|")
    for load, none, web, ratio, _ in rows:
        print(f"| {load} | {none:.2f} s | {web:.2f} s | {ratio:.3f} | 1.05 |")
    print()
    for load, _, _, _, t in rows:
        print(f"{load}: none {[round(x, 2) for x in t['none']]} s; web {[round(x, 2) for x in t['web']]} s")
    return 0 if all(r[3] <= 1.05 for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
