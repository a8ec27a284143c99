"""The environment benchmark script runs and prints only what it measures."""

import importlib.util
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_env.py"


@pytest.mark.filterwarnings("ignore")
def test_bench_env_smoke(capsys, monkeypatch):
    spec = importlib.util.spec_from_file_location("bench_env", BENCH)
    mod = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "bench_env", mod)
    spec.loader.exec_module(mod)
    monkeypatch.setattr(mod, "_pin_one_core", lambda: None)  # leave the test process's affinity alone
    try:
        peer, _ = mod.pursuit_peer()
    except mod.PeerMissing as e:
        pytest.skip(f"optional peer missing: {e}")
    comparisons, timings = mod.main(["--seconds", "0.05"])
    out = capsys.readouterr().out
    assert len(comparisons) == 2 and len(timings) == 2
    assert all(c.ours > 0 and c.baseline > 0 for c in comparisons) and timings[0].value > 0
    assert peer in out and "PettingZoo" in peer and "legal_action_mask" in out and "HermiT verify call" in out
    assert "TBD" not in out and "n/a" not in out.lower()


def test_bench_env_names_the_newest_pursuit(monkeypatch):
    """The peer is the newest pursuit_vN PettingZoo ships, whatever N is today."""
    spec = importlib.util.spec_from_file_location("bench_env", BENCH)
    mod = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "bench_env", mod)
    spec.loader.exec_module(mod)
    try:
        name, peer = mod.pursuit_peer()
    except mod.PeerMissing as e:
        pytest.skip(f"optional peer missing: {e}")
    import pkgutil

    import pettingzoo.sisl as sisl

    mods = [m.name for m in pkgutil.iter_modules(sisl.__path__)]
    versions = [int(n[len("pursuit_v") :]) for n in mods if n.startswith("pursuit_v") and n[9:].isdigit()]
    assert versions, mods
    assert (
        name.startswith(f"pursuit_v{max(versions)} ") and peer.__name__ == f"pettingzoo.sisl.pursuit_v{max(versions)}"
    )
    assert hasattr(peer, "parallel_env")


def test_bench_learning_gives_no_spread_for_one_seed(monkeypatch):
    """`--seeds 1` printed 'ASR 11.5% ± 0.0%', as if seeds had agreed; one seed is now '11.5% (n=1)'."""
    path = BENCH.with_name("bench_learning.py")
    spec = importlib.util.spec_from_file_location("bench_learning", path)
    mod = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "bench_learning", mod)
    spec.loader.exec_module(mod)
    assert mod._fmt([0.115], True) == "11.5% (n=1)" and mod._fmt([60.0], False) == "60.0 (n=1)"
    assert mod._fmt([0.1, 0.3], True) == "20.0% ± 10.0%" and mod._fmt([None], True) == "-"
