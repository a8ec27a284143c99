"""`kbs explain` speed: one episode of a full paper-preset run, from the shell, start-up included.

    python benchmarks/bench_explain.py [--runs-dir DIR --run NAME] [--episode 12] [--repeats 5]

Without --runs-dir it first trains a fresh full run (`kbs train --config examples/paper.toml
--runs-dir <tmp> --name bench --no-progress`: 10 epochs x 50 episodes, all 500 recorded to the
run's store) in a temporary directory, removed afterwards unless --keep. Each measurement runs
the `kbs` command line in a subprocess and takes the wall clock of the whole process (Python
start-up, imports, opening the store, the SPARQL, labelling with the compiled ontologies,
rendering); the table shows the median of --repeats runs (and the slowest) beside the 2 s budget.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
BUDGET_S = 2.0


def kbs_exe() -> list[str]:
    exe = Path(sys.executable).with_name("kbs")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "kbs"]


def run(cmd: list[str], **kw) -> tuple[float, subprocess.CompletedProcess]:
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, **kw)
    return time.perf_counter() - t0, p


def dir_size(p: Path) -> int:
    return sum(f.stat().st_size for f in p.rglob("*") if f.is_file())


def explained_step(runs_dir: Path, run_name: str, episode: int, kbs: list[str]) -> int:
    """The step `--step` explains: 50 (as measured so far), or the episode's last step when it is shorter
    (a capture before step 50, a run with a smaller --max-steps: `kbs explain` refuses a step not in it)."""
    _, p = run(
        [
            *kbs,
            "query",
            "--runs-dir",
            str(runs_dir),
            "--run",
            run_name,
            "--format",
            "csv",
            f"SELECT (MAX(?t) AS ?last) {{ ?e run:episodeNumber {episode} . ?s run:inEpisode ?e ; run:stepIndex ?t }}",
        ]
    )
    lines = p.stdout.strip().splitlines()
    return min(50, int(lines[1])) if len(lines) > 1 and lines[1].strip().isdigit() else 50


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs-dir", help="use the runs in DIR instead of training a fresh run")
    ap.add_argument("--run", default="bench", help="the run's name (default bench)")
    ap.add_argument("--episode", type=int, default=12)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--keep", action="store_true", help="keep the freshly trained run")
    args = ap.parse_args(argv)

    kbs = kbs_exe()
    tmp = None
    if args.runs_dir:
        runs_dir = Path(args.runs_dir)
        train_s = None
    else:
        tmp = Path(tempfile.mkdtemp(prefix="bench-explain-"))
        runs_dir = tmp / "runs"
        print(f"training a full paper-preset run in {runs_dir} ...", file=sys.stderr, flush=True)
        train_s, p = run(
            [
                *kbs,
                "train",
                "--config",
                "examples/paper.toml",
                "--runs-dir",
                str(runs_dir),
                "--name",
                args.run,
                "--no-progress",
            ]
        )
        if p.returncode != 0:
            print(p.stdout[-2000:], p.stderr[-4000:], file=sys.stderr)
            return 1
    try:
        run_dir = runs_dir / args.run
        if not (run_dir / "store").is_dir():
            print(f"no recorded run {args.run!r} in {runs_dir}", file=sys.stderr)
            return 2
        # how big the run is
        _, p = run(
            [
                *kbs,
                "query",
                "--runs-dir",
                str(runs_dir),
                "--run",
                args.run,
                "--format",
                "csv",
                "SELECT (COUNT(DISTINCT ?e) AS ?episodes) (COUNT(?s) AS ?steps) "
                "{ ?e a run:Episode . ?s run:inEpisode ?e }",
            ]
        )
        lines = p.stdout.strip().splitlines()
        episodes, steps = lines[1].split(",") if len(lines) > 1 else ("?", "?")
        step = explained_step(runs_dir, args.run, args.episode, kbs)
        cases = [
            ("kbs explain --episode N (text, every step)", ["--episode", str(args.episode)]),
            ("... --format html", ["--episode", str(args.episode), "--format", "html"]),
            ("... --format json", ["--episode", str(args.episode), "--format", "json"]),
            ("... --summary highlights --k 5", ["--episode", str(args.episode), "--summary", "highlights", "--k", "5"]),
            (
                f"... --step {step} --agent predator_1",
                ["--episode", str(args.episode), "--step", str(step), "--agent", "predator_1"],
            ),
        ]
        rows = []
        for what, extra in cases:
            cmd = [*kbs, "explain", "--runs-dir", str(runs_dir), "--run", args.run, *extra]
            times = []
            out_len = 0
            for _ in range(args.repeats):
                dt, p = run(cmd)
                if p.returncode != 0:
                    print(f"{' '.join(cmd)} failed:\n{p.stderr[-3000:]}", file=sys.stderr)
                    return 1
                times.append(dt)
                out_len = len(p.stdout)
            rows.append((what, times[0], statistics.median(times), max(times), out_len))
        print(
            f"# bench_explain: run {args.run} ({episodes} episodes, {steps} steps recorded; store "
            f"{dir_size(run_dir / 'store') / 1e9:.2f} GB on disk), episode {args.episode}; "
            f"{os.cpu_count()} CPUs; median of {args.repeats}, wall clock from the shell"
            + (f"; training took {train_s:.0f} s" if train_s is not None else "")
        )
        print()
        print("| command | first | median | slowest | budget | median within budget | output |")
        print("|---|---:|---:|---:|---:|---|---:|")
        for what, first, med, worst, n in rows:
            print(
                f"| {what} | {first:.2f} s | {med:.2f} s | {worst:.2f} s | {BUDGET_S:.0f} s | "
                f"{'yes' if med < BUDGET_S else 'NO'} | {n / 1024:.0f} KiB |"
            )
        print()
        print(
            "first: the first of the runs (the episode's triples may not be in the OS page cache yet); "
            "the budget applies to the median."
        )
        return 0 if all(med < BUDGET_S for _, _, med, _, _ in rows) else 3
    finally:
        if tmp is not None and not args.keep:
            shutil.rmtree(tmp, ignore_errors=True)
        elif tmp is not None:
            print(f"kept {runs_dir}", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
