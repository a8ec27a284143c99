"""Prioritized replay speed: our stacked MultiAgentReplay against one cpprb buffer per predator.

    python benchmarks/bench_replay.py [--seconds 2] [--capacity 1000000] [--fill 200000]

The operation timed is one learner step of every predator: sample a batch of 64 for each of the
3 predators and write back new priorities for those 64 transitions. Ours does it with ONE
`sample` and ONE `update_priorities` call on the stacked structure (one vectorized descent over
the three stacked sum trees); the baseline does `sample` + `update_priorities` on each of three
`cpprb.PrioritizedReplayBuffer`s. Both hold the same fields (obs and next_obs of 9 float32,
action, reward, discount, next-state legal-action mask of 5, guided flag), the same capacity, the
same pre-filled transitions, omega 0.5 and beta 0.4. A second row compares against a plain loop
over three single-predator MultiAgentReplay buffers of our own (what stacking buys). If cpprb is
not installed (or fails to import), the output says so and only that second row is printed.

Everything runs on one core (BLAS threads 1, CPU affinity pinned where the OS allows), each
measurement in the same process, alternating rounds of ours and the baseline; the median round
is reported. Prints one markdown table; only measured numbers are printed.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rl.replay import MultiAgentReplay  # noqa: E402

P, D, A, BATCH = 3, 9, 5, 64


@dataclass
class Result:
    what: str
    ours_us: float
    baseline_name: str
    baseline_us: float


def _pin_one_core():
    if hasattr(os, "sched_setaffinity"):
        try:
            cpus = sorted(os.sched_getaffinity(0))
            os.sched_setaffinity(0, {cpus[-1]})
            return cpus[-1]
        except OSError:
            return None
    return None


def _transitions(n, seed=0):
    rng = np.random.default_rng(seed)
    return dict(
        obs=rng.random((n, P, D), dtype=np.float32),
        action=rng.integers(0, A, (n, P)),
        reward=rng.normal(size=(n, P)).astype(np.float32),
        next_obs=rng.random((n, P, D), dtype=np.float32),
        done=rng.random(n) < 0.02,
        next_mask=rng.random((n, P, A)) < 0.8,
        guided=rng.random((n, P)) < 0.1,
    )


def _ours(capacity, data, chunk=10_000):
    rb = MultiAgentReplay(P, capacity, D, A, kind="per", omega=0.5, beta_start=0.4, beta_end=0.4, seed=0)
    n = len(data["obs"])
    for i in range(0, n, chunk):
        rb.add(**{k: v[i : i + chunk] for k, v in data.items()})
    return rb


class _OursPerAgentLoop:
    """Fallback baseline: three independent single-predator buffers of ours, looped over."""

    name = "3 x MultiAgentReplay(n_agents=1), looped (ours unstacked)"

    def __init__(self, capacity, data, chunk=10_000):
        self.bufs = []
        for p in range(P):
            one = {k: (v[:, p : p + 1] if v.ndim >= 2 else v) for k, v in data.items()}
            rb = MultiAgentReplay(1, capacity, D, A, kind="per", omega=0.5, beta_start=0.4, beta_end=0.4, seed=p)
            for i in range(0, len(one["obs"]), chunk):
                rb.add(**{k: v[i : i + chunk] for k, v in one.items()})
            self.bufs.append(rb)

    def step(self, td):
        for p, rb in enumerate(self.bufs):
            s = rb.sample(BATCH)
            rb.update_priorities(s["index"], td[p : p + 1])


class _Cpprb:
    def __init__(self, cpprb, capacity, data):
        self.name = f"3 x cpprb.PrioritizedReplayBuffer (cpprb {_cpprb_version()})"
        env = {
            "obs": {"shape": D, "dtype": np.float32},
            "act": {"dtype": np.int64},
            "rew": {"dtype": np.float32},
            "next_obs": {"shape": D, "dtype": np.float32},
            "discount": {"dtype": np.float32},
            "next_mask": {"shape": A, "dtype": np.bool_},
            "guided": {"dtype": np.bool_},
        }
        disc = (0.95 * (1.0 - data["done"])).astype(np.float32)
        self.bufs = []
        for p in range(P):
            rb = cpprb.PrioritizedReplayBuffer(capacity, env, alpha=0.5, eps=1e-6)
            rb.add(
                obs=data["obs"][:, p],
                act=data["action"][:, p],
                rew=data["reward"][:, p],
                next_obs=data["next_obs"][:, p],
                discount=disc,
                next_mask=data["next_mask"][:, p],
                guided=data["guided"][:, p],
            )
            self.bufs.append(rb)

    def step(self, td):
        for p, rb in enumerate(self.bufs):
            s = rb.sample(BATCH, beta=0.4)
            rb.update_priorities(s["indexes"], td[p])


def _cpprb_version():
    try:
        from importlib.metadata import version

        return version("cpprb")
    except Exception:  # pragma: no cover - metadata missing
        return "unknown version"


def _load_cpprb():
    try:
        import cpprb

        return cpprb, None
    except Exception as e:  # ImportError, or a broken binary wheel
        return None, f"{type(e).__name__}: {e}"


def _rounds(fns, seconds, n_rounds=7):
    """Alternate rounds of every fn; each round runs `loop(n)` for about seconds / n_rounds."""
    per_round = seconds / n_rounds
    n = {}
    for name, loop in fns.items():
        loop(20)  # warm-up
        k = 20
        while True:  # calibrate the count per round
            t0 = time.perf_counter()
            loop(k)
            dt = time.perf_counter() - t0
            if dt >= per_round / 4:
                n[name] = max(1, int(k * per_round / dt))
                break
            k *= 2
    times = {name: [] for name in fns}
    for _ in range(n_rounds):
        for name, loop in fns.items():
            t0 = time.perf_counter()
            loop(n[name])
            times[name].append((time.perf_counter() - t0) / n[name])
    return {name: statistics.median(v) * 1e6 for name, v in times.items()}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=2.0, help="measuring time per method")
    ap.add_argument("--capacity", type=int, default=1_000_000)
    ap.add_argument("--fill", type=int, default=200_000, help="transitions pre-filled per predator")
    ap.add_argument("--no-pin", action="store_true", help="leave the CPU affinity alone")
    args = ap.parse_args(argv)
    cpu = None if args.no_pin else _pin_one_core()
    data = _transitions(args.fill)
    ours = _ours(args.capacity, data)
    cpprb, err = _load_cpprb()
    bases = [_Cpprb(cpprb, args.capacity, data)] if cpprb is not None else []
    bases.append(_OursPerAgentLoop(args.capacity, data))  # stacking vs looping, always shown
    rng = np.random.default_rng(1)
    tds = rng.exponential(size=(64, P, BATCH))

    def loop_ours(n):
        for i in range(n):
            s = ours.sample(BATCH)
            ours.update_priorities(s["index"], tds[i & 63])

    def make_loop(base):
        def loop(n):
            for i in range(n):
                base.step(tds[i & 63])

        return loop

    loops = {"ours": loop_ours}
    loops.update({b.name: make_loop(b) for b in bases})
    t = _rounds(loops, len(loops) * args.seconds)
    what = (
        f"PER sample {BATCH} + priority update, {P} predators, capacity {args.capacity:,}, "
        f"{args.fill:,} stored, obs_dim {D}, {A} actions"
    )
    results = [Result(what, t["ours"], b.name, t[b.name]) for b in bases]
    print(
        f"# bench_replay (one core{'' if cpu is None else f': cpu {cpu}'}; numpy {np.__version__}; "
        f"python {sys.version.split()[0]})\n"
    )
    if err is not None:
        print(f"cpprb could not be imported ({err}); the baseline is our own per-predator loop.\n")
    print(
        "| measurement | ours (MultiAgentReplay, one call each) | baseline | baseline value | "
        "speed-up (baseline / ours) |"
    )
    print("|---|---:|---|---:|---:|")
    for r in results:
        print(
            f"| {r.what} | {r.ours_us:,.1f} µs | {r.baseline_name} | {r.baseline_us:,.1f} µs "
            f"| {r.baseline_us / r.ours_us:.2f}x |"
        )
    return results


if __name__ == "__main__":
    main()
