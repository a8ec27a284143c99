"""Environment speed: our batched core and PettingZoo facade against PettingZoo's own pursuit.

The peer is the newest ``pettingzoo.sisl.pursuit_vN`` the installed PettingZoo ships (pursuit_v6
in PettingZoo 1.28, the locked version); the table names the module and PettingZoo's version.
Without ``pettingzoo[sisl]`` (pygame, pymunk) the comparisons are skipped with the reason.

    python benchmarks/bench_env.py [--seconds 3]

Everything runs on one core (BLAS threads 1, CPU affinity pinned where the OS allows), each
measurement in the same process and run, with random actions. Prints two markdown tables:
comparisons (ours, baseline, ratio) and timings. Only measured numbers are printed.

To add a measurement, append a function to COMPARISONS (returning a Comparison) or TIMINGS
(returning a Timing); `main()` runs them in order.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import importlib  # noqa: E402
import pkgutil  # noqa: E402
import re  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import kbs  # noqa: E402
from kbs import inquiry  # noqa: E402
from rl import pursuit  # noqa: E402
from rl.core import PursuitCore  # noqa: E402

TASK = dict(grid_size=10, n_predators=3, n_prey=1, prey_mode="R")


@dataclass
class Comparison:
    what: str
    ours: float
    baseline_name: str
    baseline: float
    unit: str


@dataclass
class Timing:
    what: str
    value: float
    unit: str


def _pin_one_core():
    if hasattr(os, "sched_setaffinity"):
        try:
            cpus = sorted(os.sched_getaffinity(0))
            os.sched_setaffinity(0, {cpus[0]})
            return cpus[0]
        except OSError:
            return None
    return None


def _timed(loop, seconds):
    """Run `loop(n)` with growing n until it lasts `seconds`; returns (n, elapsed)."""
    loop(20)  # warm up
    n = 50
    while True:
        t0 = time.perf_counter()
        loop(n)
        dt = time.perf_counter() - t0
        if dt >= seconds:
            return n, dt
        n = int(n * max(2.0, 1.2 * seconds / max(dt, 1e-6)))


def _parallel_steps_per_s(env, seconds, seed=0):
    """Steps per second of a PettingZoo ParallelEnv with random actions, resetting when done."""
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    n_act = {a: env.action_space(a).n for a in env.possible_agents}
    pool = rng.integers(0, 1 << 30, size=1 << 16).tolist()

    def loop(n):
        k = 0
        for _ in range(n):
            if not env.agents:
                env.reset()
            env.step({a: pool[(k := k + 1) & 0xFFFF] % n_act[a] for a in env.agents})

    n, dt = _timed(loop, seconds)
    return n / dt


class PeerMissing(Exception):
    """The optional peer (PettingZoo's sisl pursuit) is not installed: its comparisons are skipped."""


def pursuit_peer():
    """(module name, module) of the newest pursuit_vN in the installed pettingzoo.sisl."""
    try:
        import pettingzoo
        import pettingzoo.sisl as sisl
    except ImportError as e:  # pettingzoo[sisl] needs pygame and pymunk
        raise PeerMissing(f"pettingzoo[sisl] is not installed ({e}); pip install -e '.[bench]'") from e
    found = [m.name for m in pkgutil.iter_modules(sisl.__path__)]  # sisl's modules load lazily
    names = sorted((n for n in found if re.fullmatch(r"pursuit_v\d+", n)), key=lambda n: int(n.rsplit("v", 1)[1]))
    if not names:
        raise PeerMissing(f"PettingZoo {pettingzoo.__version__} ships no pettingzoo.sisl.pursuit_vN")
    try:
        module = importlib.import_module(f"pettingzoo.sisl.{names[-1]}")
    except ImportError as e:
        raise PeerMissing(f"pettingzoo.sisl.{names[-1]} does not import ({e}); pip install -e '.[bench]'") from e
    return f"{names[-1]} (PettingZoo {pettingzoo.__version__})", module


def _pursuit_peer(seconds, cache):
    if "pz" not in cache:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            name, mod = pursuit_peer()
            env = mod.parallel_env(x_size=10, y_size=10, n_pursuers=3, n_evaders=1, max_cycles=100)
            cache["pz"] = (f"{name} parallel env", _parallel_steps_per_s(env, seconds))
    return cache["pz"]


def bench_core_vs_pursuit(rules, seconds, cache):
    B = 256
    core = PursuitCore(rules, batch_size=B, auto_reset=True, seed=0, **TASK)
    core.reset(seed=0)
    acts = np.random.default_rng(0).integers(0, core.A, size=(64, B, core.P))

    def loop(n):
        for i in range(n):
            core.step(acts[i & 63])  # masks and observations are computed every step

    n, dt = _timed(loop, seconds)
    peer, peer_rate = _pursuit_peer(seconds, cache)
    return Comparison(
        f"batched core, B={B}, 10x10, 3 predators, 1 prey R (masks + obs)",
        n * B / dt,
        peer,
        peer_rate,
        "env-steps/s",
    )


def bench_facade_vs_pursuit(rules, seconds, cache):
    env = pursuit.parallel_env(rules=rules, max_steps=100, **TASK)
    ours = _parallel_steps_per_s(env, seconds)
    peer, peer_rate = _pursuit_peer(seconds, cache)
    return Comparison("PettingZoo facade rl.pursuit, one grid", ours, peer, peer_rate, "steps/s")


def bench_legality(rules, seconds, cache, n_grids=1024, repeats=200):
    core = PursuitCore(rules, batch_size=n_grids, seed=1, **TASK)
    core.reset(seed=1)
    pred, prey, alive = core.predators, core.prey, core.prey_alive
    shape = core.shape
    inquiry.legal_action_mask(rules, shape, pred, prey, alive)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        inquiry.legal_action_mask(rules, shape, pred, prey, alive)
        times.append(time.perf_counter() - t0)
    cache["legality_states"] = (shape, pred, prey, alive)
    cache["legality_ms"] = statistics.median(times) * 1e3
    return Timing(
        f"compiled legality kbs.inquiry.legal_action_mask, {n_grids} grids x 3 predators (median of {repeats})",
        statistics.median(times) * 1e3,
        "ms",
    )


def bench_reasoner_verify(rules, seconds, cache, repeats=3):
    """One HermiT call deciding the same question for one of those grids (the slow path we compile away)."""
    from kbs.verify import State, verify_states

    kb = kbs.load()
    shape, pred, prey, alive = cache["legality_states"]
    state = State(shape, pred[0], prey[0], alive[0])
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        verdict = verify_states(kb, [state])[0]
        times.append(time.perf_counter() - t0)
    compiled = inquiry.legal_action_mask(rules, shape, pred[:1], prey[:1], alive[:1])[0]
    assert (verdict.legal == compiled).all(), "HermiT and the compiled tables disagree"
    per_grid_compiled = cache["legality_ms"] / pred.shape[0]
    ms = statistics.median(times) * 1e3
    return Timing(
        f"one HermiT verify call, 1 grid x 3 predators (median of {repeats}; "
        f"{ms / per_grid_compiled:,.0f}x the compiled time per grid)",
        ms,
        "ms",
    )


COMPARISONS = [bench_core_vs_pursuit, bench_facade_vs_pursuit]
TIMINGS = [bench_legality, bench_reasoner_verify]


def _fmt(x):
    return f"{x:,.0f}" if x >= 100 else f"{x:,.3g}"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3.0, help="measuring time per loop")
    args = ap.parse_args(argv)
    cpu = _pin_one_core()
    rules = kbs.load().rules
    cache = {}
    try:
        comparisons = [f(rules, args.seconds, cache) for f in COMPARISONS]
    except PeerMissing as e:
        print(f"comparisons skipped: {e}")
        comparisons = []
    timings = [f(rules, args.seconds, cache) for f in TIMINGS]
    print(
        f"# bench_env (one core{'' if cpu is None else f': cpu {cpu}'}; numpy {np.__version__}; "
        f"python {sys.version.split()[0]})\n"
    )
    print("| measurement | ours | baseline | baseline value | ratio |")
    print("|---|---:|---|---:|---:|")
    for c in comparisons:
        print(
            f"| {c.what} | {_fmt(c.ours)} {c.unit} | {c.baseline_name} | {_fmt(c.baseline)} {c.unit} "
            f"| {c.ours / c.baseline:.1f}x |"
        )
    print()
    print("| timing | value |")
    print("|---|---:|")
    for t in timings:
        print(f"| {t.what} | {t.value:.3f} {t.unit} |")
    return comparisons, timings


if __name__ == "__main__":
    main()
