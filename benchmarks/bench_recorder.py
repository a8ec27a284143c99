"""The recorder's CPU without a training run: a recorded run's journal replayed, formatting and loading timed apart.

    python benchmarks/bench_recorder.py runs/NAME [--batch-mb 48 96] [--repeats 2]

`kbs train` keeps every committed episode in ``runs/NAME/journal/done/``; this reads them back
(`kbs.records.journal.read`), formats them with this checkout's `RunRecorder` (CPU time of this
process, the collector as the recorder process sets it: `kbs.records.recorder._quiet_collector`),
then bulk-loads the N-Triples into a new on-disk store in batches of ``--batch-mb`` (as
`kbs.records.committer` does), timing the process's CPU (Oxigraph's threads and RocksDB's
compactions included: a few seconds' wait after the last load lets them finish). CPU times are
far less sensitive to a loaded machine than wall times, and no trainer runs beside: compare
figures of one invocation with each other, and with the recorder's CPU in `bench_train.py`.
"""

from __future__ import annotations

import argparse
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _cpu() -> float:
    u = resource.getrusage(resource.RUSAGE_SELF)  # every thread of this process
    return u.ru_utime + u.ru_stime


def _format(run_dir: Path) -> tuple[list[bytes], float, float, int, int]:
    from kbs.records.journal import committed, ended_at, load_vocabulary, read, stack_steps
    from kbs.records.quads import RunRecorder
    from kbs.records.recorder import _quiet_collector

    class NoStore:
        def has_run(self, run):
            return False

        def add_run_quads(self, run, data):
            pass

    files = committed(run_dir)
    if not files:
        raise SystemExit(f"{run_dir / 'journal' / 'done'} holds no committed episode")
    rec = RunRecorder(NoStore(), run_dir.name, load_vocabulary(run_dir), {}, [], "", background=False)
    rec.start()
    _quiet_collector()
    c0 = _cpu()
    eps = []
    for p in files:
        ep = read(p)
        ep["ended_at"] = ended_at(ep, p)
        eps.append(ep)
    c1 = _cpu()
    datas = [rec.format_episode(ep) for ep in eps]
    c2 = _cpu()
    decisions = 0
    for ep in eps:
        st = stack_steps(ep["steps"])
        decisions += int(np.asarray(st["action"]).size)  # (T, P): one decision a predator and step
    return datas, c1 - c0, c2 - c1, len(files), decisions


def _load(datas: list[bytes], batch: int, settle: float) -> tuple[float, int, int, float]:
    import pyoxigraph as ox

    d = tempfile.mkdtemp(prefix="kbs-bench-recorder-")
    try:
        st = ox.Store(d)
        c0 = _cpu()
        pending: list[bytes] = []
        size = loads = 0
        for data in datas:
            pending.append(data)
            size += len(data)
            if size >= batch:
                st.bulk_load(b"".join(pending), format=ox.RdfFormat.N_TRIPLES, lenient=True)
                pending, size, loads = [], 0, loads + 1
        if pending:
            st.bulk_load(b"".join(pending), format=ox.RdfFormat.N_TRIPLES, lenient=True)
            loads += 1
        st.flush()
        time.sleep(settle)  # RocksDB's compactions, on its own threads
        cpu = _cpu() - c0
        n = len(st)
        del st
        mb = sum(f.stat().st_size for f in Path(d).rglob("*") if f.is_file()) / 1e6
        return cpu, loads, n, mb
    finally:
        shutil.rmtree(d, ignore_errors=True)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", type=Path, help="a recorded run (runs/NAME) whose journal/done/ holds its episodes")
    ap.add_argument("--batch-mb", type=float, nargs="+", default=[48.0], help="bulk-load batch sizes to compare")
    ap.add_argument("--repeats", type=int, default=1, help="loads of each batch size, alternating")
    ap.add_argument("--settle", type=float, default=5.0, help="seconds left to compactions after the last load")
    ap.add_argument(
        "--trainer-cpu",
        type=float,
        help="the training process's CPU seconds for this run (bench_train.py prints it): adds the 10%% budget's rows",
    )
    args = ap.parse_args(argv)
    import os

    datas, read_s, fmt_s, n_eps, decisions = _format(args.run_dir)
    mb = sum(map(len, datas)) / 1e6
    rows = []
    for _ in range(max(1, args.repeats)):
        for b in args.batch_mb:
            rows.append((b, *_load(datas, int(b * (1 << 20)), args.settle)))
    load = os.getloadavg()[0]
    print(f"# bench_recorder: {args.run_dir}, {n_eps} episodes, {mb:,.1f} MB of N-Triples; load average {load:.1f}\n")
    print("| measurement | CPU |")
    print("|---|---:|")
    print(f"| reading the journal files | {read_s:.2f} s |")
    print(f"| formatting them (this checkout's RunRecorder) | {fmt_s:.2f} s |")
    for b, cpu, loads, n, store_mb in rows:
        print(
            f"| Oxigraph bulk loads, batches of {b:g} MB ({loads} loads, {n:,} quads, {store_mb:,.0f} MB store) | {cpu:.2f} s |"
        )
    load_s = min(r[1] for r in rows)
    n_quads = rows[0][3]
    per_quad = load_s / max(1, n_quads)
    print(f"| Oxigraph's CPU a quad (the cheapest batch size above) | {per_quad * 1e6:.2f} us |")
    print(f"| decisions; quads a decision | {decisions:,}; {n_quads / max(1, decisions):.1f} |")
    if args.trainer_cpu:
        # the budget: the recorder's CPU at most a tenth of the trainer's. Formatting and loading
        # scale with the quads written (reading the journal does not): what is left of the budget after
        # reading, at their cost a quad, is how many quads a decision could take
        budget = 0.1 * args.trainer_cpu
        spent = read_s + fmt_s + load_s
        fits = max(0.0, budget - read_s) / ((fmt_s + load_s) / max(1, n_quads)) / max(1, decisions)
        print(f"| 10% of the trainer's {args.trainer_cpu:.1f} s | {budget:.2f} s |")
        print(f"| reading + formatting + loading, against it | {spent:.2f} s = {spent / budget:.0%} of it |")
        print(f"| quads a decision that would fit it (formatting and loading as many fewer) | {fits:.1f} |")


if __name__ == "__main__":
    main()
