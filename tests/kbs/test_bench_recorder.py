"""benchmarks/bench_recorder.py replays a run's committed journal: it formats every episode and
loads as many quads as the recorder writes (the benchmark measures what is recorded)."""

import importlib.util
from pathlib import Path

import pyoxigraph as ox

from kbs.records.journal import EpisodeJournal, mark_committed
from kbs.records.quads import RunRecorder, vocabulary
from tests.kbs.fixtures import generate_episodes

BENCH = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_recorder.py"


def _bench():
    spec = importlib.util.spec_from_file_location("bench_recorder", BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_bench_loads_what_the_recorder_formats(kb, tmp_path, capsys):
    run_dir = tmp_path / "r"
    journal = EpisodeJournal(run_dir)
    journal.save_vocabulary(vocabulary(kb.rules))
    eps = generate_episodes(kb.rules, n_epochs=1, episodes_per_epoch=3, seed=4)
    for ep in eps:
        mark_committed(journal.write(ep))

    class NoStore:
        def has_run(self, run):
            return False

        def add_run_quads(self, run, data):
            pass

    rec = RunRecorder(NoStore(), "r", kb.rules, {}, [], "", background=False)
    rec.start()
    mem = ox.Store()
    for ep in eps:
        mem.load(rec.format_episode({**ep, "ended_at": "2024-01-01T00:00:00.000Z"}), format=ox.RdfFormat.N_TRIPLES)
    bench = _bench()
    datas, _, _, n, decisions = bench._format(run_dir)
    assert n == 3 and len(datas) == 3
    assert decisions == sum(len(ep["steps"]) * len(ep["steps"][0]["action"]) for ep in eps)
    cpu, loads, quads, _ = bench._load(datas, batch=len(datas[0]) + 1, settle=0.0)
    assert loads == 2 and quads == len(mem) and cpu >= 0
    bench.main([str(run_dir), "--batch-mb", "1", "--settle", "0", "--trainer-cpu", "10"])
    out = capsys.readouterr().out
    assert "3 episodes" in out and f"| decisions; quads a decision | {decisions:,};" in out
    assert "| 10% of the trainer's 10.0 s | 1.00 s |" in out and "quads a decision that would fit it" in out
