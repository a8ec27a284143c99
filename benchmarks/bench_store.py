"""Recording cost and query speed of the run store (kbs.records).

    python benchmarks/bench_store.py              # 500 episodes x 50 steps x 3 predators (a few minutes)
    python benchmarks/bench_store.py --quick      # 100 episodes, no simulated training loop

(a) Recording: 500 synthetic episodes of 50 steps with 3 predators on a 10x10 grid (the
    fixture generator of tests/kbs/fixtures.py: real rules and legality, a seeded policy) are
    recorded with `RunRecorder` into an on-disk Oxigraph store. Printed beside the budget (10% of
    a ~60 s run = 6 s):
    - what the training loop waits for: writing each episode to the journal and a pipe (a
      `RecorderProcess`, as in `kbs train`: it formats and bulk-loads on the other core);
    - formatting alone, and the recorder's Oxigraph bulk loads;
    - end to end: a stand-in training loop (fixed numpy work of --train-ms per episode, single
      threaded) run with and without recording, wall time of both, including the final drain.
(b) Query: "all steps of episode 12" (examples/queries/episode_steps.rq) on that 500-episode run,
    median of repeated runs, against the 50 ms budget; beside it the same query on rdflib's
    in-memory store (a Dataset loaded with the same quads).

    python benchmarks/bench_store.py --queries runs/q  # every example query on a recorded run

(c) `--queries RUN_DIR`: every example query (examples/queries/*.rq) on a run recorded by
    `kbs train` (e.g. `kbs train --config examples/paper.toml --name q --runs-dir /tmp/qruns`,
    then `--queries /tmp/qruns/q`), as `kbs query` runs it (the run's store opened read-only, the
    best of --repeat runs), against the 2 s budget; the same query with its WHERE body inside
    ``GRAPH ?g { ... }`` (the run as a named graph) against 2x that; and rdflib's in-memory Dataset
    on the same quads (each query in a forked process, given up after --rdflib-timeout s).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import shutil  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))


def du(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def busy(iters: int) -> float:
    """Fixed CPU work standing in for one episode of training (numpy, one thread)."""
    a = np.random.default_rng(0).normal(size=(64, 64)).astype(np.float32)
    x = a
    for _ in range(iters):
        x = np.tanh(x @ a) * 0.5
    return float(x[0, 0])


def calibrate(ms: float) -> int:
    n = 200
    while True:
        t = time.perf_counter()
        busy(n)
        dt = time.perf_counter() - t
        if dt > 0.05:
            return max(1, int(n * ms / 1000 / dt))
        n *= 2


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=500)
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument(
        "--train-ms",
        type=float,
        default=120.0,
        help="stand-in training work per episode (a 60 s, 500-episode run: 120 ms); 0 = skip",
    )
    ap.add_argument("--repeat", type=int, default=20, help="query repetitions")
    ap.add_argument("--no-rdflib", action="store_true", help="skip the rdflib comparison")
    ap.add_argument("--quick", action="store_true", help="100 episodes, no stand-in training loop")
    ap.add_argument("--keep", metavar="DIR", help="record into DIR/bench (kept) instead of a temp dir")
    ap.add_argument("--queries", metavar="RUN_DIR", help="(c): time every example query on this recorded run")
    ap.add_argument("--only", nargs="*", metavar="NAME", help="(c): only these example queries (file stems)")
    ap.add_argument("--rdflib-timeout", type=float, default=60.0, help="(c): seconds per rdflib query")
    args = ap.parse_args(argv)
    if args.queries:
        return bench_queries(Path(args.queries), args)
    if args.quick:
        args.episodes, args.train_ms = min(args.episodes, 100), 0

    import kbs
    from kbs.records.quads import RunRecorder
    from kbs.records.recorder import RecorderProcess
    from kbs.records.stores import open_store
    from tests.kbs.fixtures import generate_episodes

    kb = kbs.load()
    rules = kb.rules
    budget = 0.10 * 60.0
    print(f"generating {args.episodes} episodes x {args.steps} steps x 3 predators (10x10 grid) ...", file=sys.stderr)
    eps = generate_episodes(
        rules,
        n_epochs=10,
        episodes_per_epoch=args.episodes // 10,
        train_per_epoch=10,
        shape=(10, 10),
        max_steps=args.steps,
        fixed_steps=True,
        seed=0,
    )
    n = len(eps)
    root = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="kbs-bench-store-"))
    rows_a = []
    try:
        # --- format only
        fmt = RunRecorder(None, "bench", rules, {}, [], "")
        t = time.perf_counter()
        sizes = [len(fmt.format_episode(e)) for e in eps]
        t_fmt = time.perf_counter() - t
        triples = sum(fmt.format_episode(eps[0]).count(b"\n") for _ in [0])

        # --- the recorder (background commits), the training loop's view
        run_dir = root / "bench"
        shutil.rmtree(run_dir, ignore_errors=True)
        iters = calibrate(args.train_ms) if args.train_ms > 0 else 0

        def run(record: bool):
            # what `kbs train` does: the loop journals each episode, a recorder process commits it
            store = None
            rec = (
                RecorderProcess(
                    run_dir, "bench", rules, {"episodes": n}, kb.files, rules.ontology_hash, run_dir=run_dir
                )
                if record
                else None
            )
            t_rec = 0.0
            t0 = time.perf_counter()
            if rec:
                rec.start()
            for e in eps:
                if iters:
                    busy(iters)
                if rec:
                    t1 = time.perf_counter()
                    rec.record_episode(e)
                    t_rec += time.perf_counter() - t1
            t_loop = time.perf_counter() - t0
            t1 = time.perf_counter()
            commit = 0.0
            if rec:
                rec.close()
                commit = rec.stats.get("commit_s", 0.0)
            t_drain = time.perf_counter() - t1
            wall = time.perf_counter() - t0
            if store:
                store.close()
            return wall, t_loop, t_rec, t_drain, commit

        base = None
        if iters:
            print("stand-in training loop without recording ...", file=sys.stderr)
            base = run(False)[0]
        print("recording ...", file=sys.stderr)
        wall, t_loop, t_rec, t_drain, commit = run(True)
        quads = open_store(run_dir, read_only=True)
        n_quads = quads.count()
        quads.close()

        per = lambda s: f"{s / n * 1000:.1f} ms"  # noqa: E731
        rows_a.append(
            (
                "format N-Triples (no store)",
                f"{t_fmt:.2f} s",
                per(t_fmt),
                f"{budget:.1f} s",
                "ok" if t_fmt <= budget else "OVER",
            )
        )
        rows_a.append(
            (
                "record_episode in the loop (journal file + pipe; the recorder process does the rest)",
                f"{t_rec:.2f} s",
                per(t_rec),
                f"{budget:.1f} s",
                "ok" if t_rec <= budget else "OVER",
            )
        )
        rows_a.append(
            (
                "Oxigraph bulk loads (in the recorder process, on the other core: not the loop's time)",
                f"{commit:.2f} s",
                per(commit),
                "",
                "",
            )
        )
        rows_a.append(("close(): waiting for the last commits", f"{t_drain:.2f} s", "", "", ""))
        if base is not None:
            extra = wall - base
            rows_a.append(
                (f"stand-in run ({args.train_ms:g} ms/episode): without recording", f"{base:.2f} s", per(base), "", "")
            )
            rows_a.append(
                (
                    "stand-in run: with recording (wall, incl. drain)",
                    f"{wall:.2f} s",
                    per(wall),
                    f"+{0.1 * base:.1f} s",
                    f"+{extra:.2f} s = {100 * extra / base:+.0f}% " + ("ok" if extra <= 0.1 * base else "OVER"),
                )
            )

        # --- (b) the query
        from kbs.records.local import LocalRunStore

        q = (REPO / "examples" / "queries" / "episode_steps.rq").read_text()
        st = LocalRunStore(run_dir, read_only=True)
        res = st.query(q)
        times = []
        for _ in range(args.repeat):
            t = time.perf_counter()
            r = st.query(q)
            times.append(time.perf_counter() - t)
        assert len(r) == 3 * args.steps, len(r)
        t_ox = statistics.median(times)
        t0 = time.perf_counter()
        st2 = LocalRunStore(run_dir, read_only=True)
        st2.query(q)
        t_cold = time.perf_counter() - t0
        st2.close()
        dump = st.dump_bytes()
        st.close()
        rows_b = [
            (
                "Oxigraph on disk (pyoxigraph, read-only store)",
                f"{t_ox * 1000:.1f} ms",
                "50 ms",
                "ok" if t_ox < 0.05 else "OVER",
                "1x",
            ),
            ("  same, opening the store first", f"{t_cold * 1000:.1f} ms", "", "", ""),
        ]
        if not args.no_rdflib:
            import rdflib

            from kbs.records.sparql import PREFIXES

            print(f"loading {n_quads} quads into rdflib's in-memory Dataset ...", file=sys.stderr)
            t = time.perf_counter()
            ds = rdflib.Dataset(default_union=True)
            ds.parse(data=dump, format="nquads")
            t_load = time.perf_counter() - t
            pre = "".join(f"PREFIX {p}: <{ns}>\n" for p, ns in PREFIXES.items())
            from rdflib.plugins.sparql import prepareQuery

            rq = prepareQuery(pre + q)
            rt = []
            for _ in range(max(1, min(3, args.repeat))):
                t = time.perf_counter()
                rr = list(ds.query(rq))
                rt.append(time.perf_counter() - t)
            assert len(rr) == len(res), (len(rr), len(res))
            t_rdf = statistics.median(rt)
            rows_b.append(
                (
                    f"rdflib in-memory Dataset, same quads (load {t_load:.0f} s)",
                    f"{t_rdf * 1000:.0f} ms",
                    "",
                    "",
                    f"{t_rdf / t_ox:.0f}x slower",
                )
            )

        print(
            f"\n## bench_store: {n} episodes x {args.steps} steps x 3 predators, {n_quads:,} quads "
            f"({triples} per episode, {statistics.mean(sizes) / 1e6:.2f} MB of N-Triples per episode), "
            f"store {du(run_dir / 'store') / 1e6:.0f} MB on disk; {os.cpu_count()} CPUs\n"
        )
        print(
            "### (a) recording cost (synthetic episodes with attention weights and guidance, ~2x the triples of a "
            "paper-preset decision; the budget on a real run is bench_train.py's)\n"
        )
        print("| what | total | per episode | budget | verdict |")
        print("| --- | ---: | ---: | ---: | --- |")
        for r in rows_a:
            print("| " + " | ".join(r) + " |")
        print(f"\n### (b) all steps of episode 12 (examples/queries/episode_steps.rq), median of {args.repeat}\n")
        print("| store | time | budget | verdict | ratio |")
        print("| --- | ---: | ---: | --- | ---: |")
        for r in rows_b:
            print("| " + " | ".join(r) + " |")
    finally:
        if not args.keep:
            shutil.rmtree(root, ignore_errors=True)
    return 0


def graph_form(q: str) -> str:
    """The query with its WHERE body inside ``GRAPH ?g { ... }`` (and ?g unused elsewhere)."""
    import re

    body = "\n".join(line for line in q.splitlines() if not line.lstrip().startswith("#"))
    m = re.search(r"WHERE\s*\{", body)
    end = body.rindex("}")  # the WHERE's closing brace: solution modifiers hold no braces
    return body[: m.end()] + " GRAPH ?kbsBenchGraph { " + body[m.end() : end] + " } " + body[end:]


def _rdflib_child(conn, ds, text):
    try:
        t = time.perf_counter()
        n = len(list(ds.query(text)))
        conn.send((time.perf_counter() - t, n))
    except BaseException as e:  # noqa: BLE001 - reported by the parent
        conn.send((None, f"{type(e).__name__}: {e}"))


def bench_queries(run_dir: Path, args) -> int:
    """(c): each example query on a recorded run: Oxigraph as `kbs query` runs it, its GRAPH form, rdflib."""
    import multiprocessing as mp

    from kbs.records.local import LocalRunStore
    from kbs.records.sparql import PREFIXES

    names = sorted(p.stem for p in (REPO / "examples" / "queries").glob("*.rq"))
    if args.only:
        names = [n for n in names if n in set(args.only)]
    st = LocalRunStore(run_dir, read_only=True)
    n_quads = st.count()
    rows = []
    for name in names:
        q = (REPO / "examples" / "queries" / f"{name}.rq").read_text()
        best = {}
        for label, text in (("default", q), ("graph", graph_form(q))):
            ts, n = [], None
            for _ in range(max(1, args.repeat)):
                t = time.perf_counter()
                n = len(st.query(text))
                ts.append(time.perf_counter() - t)
            best[label] = (min(ts), n)
            print(f"  {name} ({label}): {min(ts):.2f} s, {n} rows", file=sys.stderr)
        rows.append([name, *best["default"], *best["graph"]])
    dump = None if args.no_rdflib else st.dump_bytes()
    st.close()
    if dump is not None:
        import rdflib

        print(f"loading {n_quads:,} quads into rdflib's in-memory Dataset ...", file=sys.stderr)
        t = time.perf_counter()
        ds = rdflib.Dataset(default_union=True)
        ds.parse(data=dump, format="nquads")
        t_load = time.perf_counter() - t
        del dump
        pre = "".join(f"PREFIX {p}: <{ns}>\n" for p, ns in PREFIXES.items())
        ctx = mp.get_context("fork")  # the loaded Dataset is shared copy-on-write
        for row in rows:
            text = pre + (REPO / "examples" / "queries" / f"{row[0]}.rq").read_text()
            a, b = ctx.Pipe(duplex=False)
            proc = ctx.Process(target=_rdflib_child, args=(b, ds, text))
            proc.start()
            got = a.recv() if a.poll(args.rdflib_timeout) else None
            proc.kill()
            proc.join()
            row.append(got)
            print(f"  {row[0]} (rdflib): {got}", file=sys.stderr)
    print(f"\n## bench_store --queries {run_dir}: {n_quads:,} quads; best of {args.repeat}; {os.cpu_count()} CPUs\n")
    head = "| query | rows | Oxigraph | budget 2 s | GRAPH ?g form | GRAPH / default |"
    sep = "| --- | ---: | ---: | --- | ---: | ---: |"
    if dump is not None:
        head += f" rdflib in memory (load {t_load:.0f} s) |"
        sep += " ---: |"
    print(head)
    print(sep)
    for row in rows:
        name, t_d, n_d, t_g, n_g = row[:5]
        cells = [
            name,
            str(n_d) if n_d == n_g else f"{n_d} / GRAPH {n_g} (DIFFER)",
            f"{t_d:.3f} s",
            "ok" if t_d <= 2.0 else "OVER",
            f"{t_g:.3f} s",
            f"{t_g / max(t_d, 1e-9):.1f}x " + ("ok" if t_g <= 2 * t_d or t_g < 0.05 else "OVER"),
        ]
        if len(row) > 5:
            got = row[5]
            if got is None:
                cells.append(f"> {args.rdflib_timeout:g} s")
            elif got[0] is None:
                cells.append(f"error: {got[1]}")
            else:
                cells.append(f"{got[0]:.2f} s" + ("" if got[1] == n_d else f" ({got[1]} rows: DIFFER)"))
        print("| " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
