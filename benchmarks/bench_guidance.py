"""What the guidance page costs when no one is connected (issue 11: at most 5% slower).

A fair baseline does the same training: ``--guidance web`` takes the guided code path (steered
exploration, guided flags, the guidance log) whatever the page does, so ``--guidance none`` is a
different run with other trajectories and episode lengths. The baseline here is the same guided
run without the page: ``--guidance replay:LOG`` of the guidance log a ``web`` run with no page
open wrote (no marks). Replays are exact, so both arms play the same episodes step for step (the
script checks that their metrics are equal) and the difference is the page's server, snapshots
and queue. Both arms run alternately, --repeats times each, once with the other core idle and
once with it busy (a spinning process beside the trainer); ``none`` is timed too, for reference.

    .venv/bin/python benchmarks/bench_guidance.py                 # 3 epochs, 3 repeats, idle and busy
    .venv/bin/python benchmarks/bench_guidance.py --epochs 10 --repeats 5
    .venv/bin/python benchmarks/bench_guidance.py --repeats 0 --epochs 10   # only the direct measurement

The whole-run ratios are differences of two noisy totals (±10% run to run on a loaded machine). The
script therefore also measures the page's cost directly, in CPU time where it is spent: the guidance
source's calls on the training thread and the page server's own thread, against the training thread's
CPU, for a web run with no one connected and for the replay of its log.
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


def one(cfg, guidance: str):
    """((wall s, CPU s of this process, all threads) of the training, its summary metrics, the run directory).
    CPU time counts the page's server thread too, and is far less disturbed by other processes."""
    from rl.train import Trainer

    name = guidance.split(":")[0]
    c = dataclasses.replace(cfg, guidance=guidance, name=f"{name}-{time.monotonic_ns()}")
    tr = Trainer(c, log=lambda *a: None)
    t0, c0 = time.perf_counter(), time.process_time()
    run = tr.run()
    dt = (time.perf_counter() - t0, time.process_time() - c0)
    same = {
        k: v for k, v in run.summary.items() if k not in ("run", "seconds")
    }  # name and time differ; not the training
    return dt, same, run.dir


def direct(cfg, guidance: str) -> dict:
    """CPU seconds of one run's pieces, each measured where it runs (so the other core's load inflates
    them all alike, and no difference of two noisy totals is taken): the training thread's CPU, the
    part of it spent in the guidance source (``salient`` and the loop's ``hook``), and the page
    server's own thread (``pthread_getcpuclockid``), read just before the server stops."""
    from rl.train import Trainer

    name = guidance.split(":")[0]
    c = dataclasses.replace(cfg, guidance=guidance, name=f"direct-{name}-{time.monotonic_ns()}")
    tr = Trainer(c, log=lambda *a: None)
    src = tr.guidance
    spent = {"source": 0.0, "server": 0.0, "guided": 0.0}

    def timed(fn, key):
        def wrapper(*a, **kw):
            t0 = time.thread_time()
            try:
                return fn(*a, **kw)
            finally:
                spent[key] += time.thread_time() - t0

        return wrapper

    src.salient = timed(src.salient, "source")
    if tr._guide_hook is not None:
        tr._guide_hook = timed(tr._guide_hook, "source")
    # the guided training path's own work (what --guidance none does not do): asking the source and
    # logging its cells (source time counted apart), steering, the guided flags and shaping
    ask = tr._ask

    def ask_minus_source(*a, **kw):
        before = spent["source"]
        t0 = time.thread_time()
        try:
            return ask(*a, **kw)
        finally:
            spent["guided"] += time.thread_time() - t0 - (spent["source"] - before)

    tr._ask = ask_minus_source
    tr._steer = timed(tr._steer, "guided")
    for m in ("targets", "closer", "potential"):
        setattr(tr.steering, m, timed(getattr(tr.steering, m), "guided"))
    server = getattr(src, "server", None)
    close = getattr(src, "close", None)
    if server is not None and close is not None:

        def close_and_count():
            thread = server._thread
            if thread is not None and thread.ident is not None:
                spent["server"] = time.clock_gettime(time.pthread_getcpuclockid(thread.ident))
            close()

        src.close = close_and_count
    t0 = time.thread_time()
    tr.run()
    spent["trainer"] = time.thread_time() - t0
    return spent


def measure(cfg, repeats: int) -> dict[str, list[float]]:
    _, web_metrics, web_dir = one(cfg, "web")  # its guidance.jsonl (no marks) is the baseline's log
    log = web_dir / "guidance.jsonl"
    if not log.exists():  # no one marked anything, so the run logged nothing: replay an empty log
        log.write_text("")
    times: dict[str, list] = {"none": [], "web": [], "replay": []}
    for i in range(repeats):
        order = ("replay", "web") if i % 2 == 0 else ("web", "replay")
        for g in order:
            dt, metrics, _ = one(cfg, "web" if g == "web" else f"replay:{log}")
            if metrics != web_metrics:
                raise SystemExit(f"the {g} arm trained differently from the first web run: not a fair comparison")
            times[g].append(dt)
    times["none"].append(one(cfg, "none")[0])  # (wall, cpu)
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
            _, _, log_dir = one(cfg, "web")
            t["direct_web"] = direct(cfg, "web")
            (log_dir / "guidance.jsonl").touch()
            t["direct_replay"] = direct(cfg, f"replay:{log_dir / 'guidance.jsonl'}")
        finally:
            if spin is not None:
                spin.terminate()
                spin.wait()
        if args.repeats:
            med = {g: [statistics.median(x[k] for x in t[g]) for k in (0, 1)] for g in ("replay", "web")}
            rows.append((load, med["replay"], med["web"], med["web"][1] / med["replay"][1], t))
        else:
            rows.append((load, None, None, None, t))
    print(
        f"paper preset, {args.epochs} epochs x {cfg.episodes_per_epoch} episodes, aPER, record={args.record}; "
        f"median of {args.repeats} alternating runs each; both arms train the same episodes (metrics checked equal)"
    )
    print()
    print(
        "| other core | guided, no page: wall / CPU | --guidance web, no one connected: wall / CPU "
        "| ratio, wall | ratio, CPU | budget |"
    )
    print("|---|---:|---:|---:|---:|---:|")
    for load, rep, web, ratio, _ in rows:
        if rep is None:
            continue
        print(
            f"| {load} | {rep[0]:.2f} s / {rep[1]:.2f} s | {web[0]:.2f} s / {web[1]:.2f} s "
            f"| {web[0] / rep[0]:.3f} | {ratio:.3f} | 1.05 |"
        )
    print()
    print(
        "The page's own cost, measured where it runs (CPU s of one run each; 'source' is the guidance "
        "source's calls on the training thread, 'server' the page server's thread):"
    )
    print()
    print(
        "| other core | source | training thread | in the source | server thread | guided path | "
        "page's cost / training | page + guided path / training |"
    )
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for load, _, _, _, t in rows:
        for name in ("direct_web", "direct_replay"):
            d = t[name]
            page = d["source"] + d["server"]
            print(
                f"| {load} | {name.split('_')[1]} | {d['trainer']:.2f} | {d['source']:.3f} | {d['server']:.3f} "
                f"| {d['guided']:.3f} | {page / d['trainer']:.2%} | {(page + d['guided']) / d['trainer']:.2%} |"
            )
        w, r = t["direct_web"], t["direct_replay"]
        extra = (w["source"] + w["server"]) - r["source"]
        print(f"| {load} | web minus replay | | | | | {extra / r['trainer']:+.2%} | |")
    print()
    print(
        "'guided path' is what a guided run does beside an unguided one (--guidance none) for the same "
        "steps: ask the source and log, steer, flag guided transitions, shape; the last column is thus "
        "an upper bound of what --guidance web with no one connected costs over --guidance none, per step."
    )
    print()
    for load, _, _, _, t in rows if args.repeats else []:
        fmt = lambda xs: [f"{w:.1f}/{c:.1f}" for w, c in xs]  # noqa: E731
        print(
            f"{load} (wall/CPU s): replay {fmt(t['replay'])}; web {fmt(t['web'])}; "
            f"for reference, --guidance none, a different run: {fmt(t['none'])}"
        )
    direct_ok = all(
        (t["direct_web"]["source"] + t["direct_web"]["server"] - t["direct_replay"]["source"])
        <= 0.05 * t["direct_replay"]["trainer"]
        for *_, t in rows
    )
    return 0 if direct_ok and all(r[3] is None or r[3] <= 1.05 for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
