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


class Parts:
    """Wall time inside the stacked calls of `rl.train.train_together`, by wrapping them for one run:
    the stacked gradient updates (`rl.agents.update_together`: the products and everything around
    them), the replay group's sampling and priority updates, and (the rest) each run's own play:
    its environment steps, replay adds, guidance and bookkeeping, which no stacking shares. The
    wrappers cost well under a microsecond a call (~10k calls an epoch)."""

    def __init__(self):
        self.update_s = self.replay_s = 0.0
        self.updates = 0  # stacked update calls
        self.shapes: tuple | None = None  # (stacked networks, batch, layer sizes) of the largest update

    def __enter__(self):
        from rl import agents, replay

        self._saved = (agents.update_together, replay.ReplayGroup.sample, replay.ReplayGroup.update_priorities)
        update, sample, prio = self._saved

        def timed_update(ags, batches):
            t0 = time.perf_counter()
            out = update(ags, batches)
            self.update_s += time.perf_counter() - t0
            self.updates += 1
            net = ags[0].online
            if hasattr(net, "backward_with") and (self.shapes is None or len(ags) * net.n_agents > self.shapes[0]):
                sizes = (net.in_dim, *net.hidden, net.n_actions)
                self.shapes = (len(ags) * net.n_agents, batches[0]["obs"].shape[1], sizes)
            return out

        def timed(fn):
            def call(*a, **k):
                t0 = time.perf_counter()
                out = fn(*a, **k)
                self.replay_s += time.perf_counter() - t0
                return out

            return call

        agents.update_together = timed_update  # (train_together imports it when it is called)
        replay.ReplayGroup.sample, replay.ReplayGroup.update_priorities = timed(sample), timed(prio)
        return self

    def __exit__(self, *exc):
        from rl import agents, replay

        agents.update_together, replay.ReplayGroup.sample, replay.ReplayGroup.update_priorities = self._saved


def measure(root: Path, n: int, epochs: int, alone: bool, tag: str):
    """(wall s together, training steps, wall s alone or None, runs identical or None, Parts)."""
    from rl.train import Trainer, train_together

    quiet = lambda *a: None  # noqa: E731
    trainers = [Trainer(c, log=quiet) for c in configs(root, n, epochs, f"{tag}-t{n}")]
    with Parts() as parts:
        t0 = time.perf_counter()
        together = train_together(trainers)
        wall = time.perf_counter() - t0
    steps = sum(r.summary["train_steps"] for r in together)
    if not alone:
        return wall, steps, None, None, parts
    t0 = time.perf_counter()
    solo = [Trainer(c, log=quiet).run() for c in configs(root, n, epochs, f"{tag}-a{n}")]
    wall_alone = time.perf_counter() - t0
    same = all(metrics(a) == metrics(b) for a, b in zip(together, solo))
    return wall, steps, wall_alone, same, parts


def product_floor(shapes: tuple, repeats: int = 300) -> tuple[float, float, float]:
    """The matrix products of one stacked gradient step alone, on random data of the run's shapes:
    the target network's forward, the online network's forward and its written-out backward
    (`rl.networks.StackedMLP`, the calls `rl.agents.update_together` makes). Returns (seconds a step,
    measured median; FLOPs a step; this core's float32 matmul peak in FLOP/s, a 1024^3 product's best
    of 5): the arithmetic a stacked step cannot do without, and how fast the core could do it."""
    import torch

    from rl.networks import StackedMLP

    R, b, sizes = shapes
    net = StackedMLP(R, sizes[0], sizes[-1], hidden=sizes[1:-1], seed=0)
    x, g = torch.randn(R, b, sizes[0]), torch.randn(R, b, sizes[-1])
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        net.forward_with(None, x)  # the target's Q of the next states
        _, inputs = net.forward_keep(None, x)
        net.backward_with(None, inputs, g)
        times.append(time.perf_counter() - t0)
    macs = sum(fi * fo for fi, fo in zip(sizes[:-1], sizes[1:]))
    back_inputs = sum(fi * fo for fi, fo in zip(sizes[1:-1], sizes[2:]))  # no input gradient for the first layer
    flops = 2.0 * R * b * (2 * macs + macs + back_inputs)  # two forwards, weight and input gradients
    a = torch.randn(1024, 1024)
    best = min(_timed(lambda: a @ a) for _ in range(5))
    return sorted(times)[len(times) // 2], flops, 2.0 * 1024**3 / best


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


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
    floors: list = []
    for load in ("idle", "busy") if not args.no_busy else ("idle",):
        spin = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if load == "busy" else None
        per_run_alone = None
        try:
            for n in sorted(args.sizes):
                alone = n <= args.alone_max
                wall, steps, wall_alone, same, parts = measure(root, n, args.epochs, alone, load)
                if wall_alone is not None and n > 1:
                    # (timed here: with the other core as busy as it was for the runs)
                    floor = product_floor(parts.shapes) if parts.shapes is not None else None
                    floors.append((load, n, wall, wall_alone, parts, floor))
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
    if floors:
        print_floor(floors)
    return 0 if ok else 1


def print_floor(floors: list) -> None:
    """Where the S runs' time goes together, beside what 4x the runs alone would leave for it."""
    print()
    print(
        "What 4x would need: the S runs together within a quarter of their time alone. Of the time together: "
        "the stacked updates, the replay group's sampling and priorities, and each run's own play (the rest: "
        "environment steps, replay adds, guidance, bookkeeping; not shared by stacking). 'Products' are one "
        "stacked step's matrix products timed alone (`product_floor`) times the stacked updates, and the same "
        "FLOPs at this core's float32 matmul peak."
    )
    print()
    print(
        "| other core | S | together s | 4x budget s | stacked updates s | replay group s | each run's play s "
        "| products alone s | products at peak s | play + products at peak |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---|")
    for load, n, wall, wall_alone, parts, floor in floors:
        budget = wall_alone / 4
        play = wall - parts.update_s - parts.replay_s
        if floor is not None:
            step_s, flops, peak = floor
            prod, at_peak = step_s * parts.updates, flops * parts.updates / peak
            verdict = f"{(play + at_peak) / budget:.0%} of the budget"
            prod_s, peak_s = f"{prod:.1f}", f"{at_peak:.1f} ({peak / 1e9:.0f} GFLOP/s)"
        else:
            prod_s = peak_s = verdict = "-"
        print(
            f"| {load} | {n} | {wall:.1f} | {budget:.1f} | {parts.update_s:.1f} | {parts.replay_s:.1f} | {play:.1f} "
            f"| {prod_s} | {peak_s} | {verdict} |",
            flush=True,
        )


if __name__ == "__main__":
    raise SystemExit(main())
