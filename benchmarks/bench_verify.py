"""Time of `kbs ontology check --verify N` for the shipped game (vonNeumann4, 5 actions) and moore8 with 9 actions.

    python benchmarks/bench_verify.py              # --verify 8, each game run --repeat 1 time
    python benchmarks/bench_verify.py --states 16 --repeat 3

Both games are checked by the same command, `python -m kbs ontology check DIR --verify N`, one
after the other on the same machine in the same run: the shipped ontologies (the baseline row) and a
copy edited as Protégé saves it (every file loaded and saved as RDF/XML by owlready2, as
tests/kbs/conftest.py's ``protege_edit`` does) with ``pu:usesNeighbourhood st:moore8`` and the
four diagonal moves (individuals of act:DiagonalMove, actionIndex 5..8). "seconds" is the verify
time the command prints (the HermiT runs and the comparison; the best of --repeat runs), "total" the
whole command's wall time (loading, the compile from a cold cache, printing); "agree" what it says;
"steps checked" whether it compared the steps (conflict outcomes, rewards) too, which needs rl's
engine registered (entry-point group kbs.verify_engines). The runs of the two games alternate.
The budget (issue 9): moore8 at most 3x the vonNeumann4 time.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

DIAGONALS = [("up_left", "up-left", -1, -1), ("up_right", "up-right", -1, 1)]
DIAGONALS += [("down_left", "down-left", 1, -1), ("down_right", "down-right", 1, 1)]


def moore8_copy(dest: Path) -> Path:
    """The shipped ontologies with moore8 and the four diagonal moves, saved as RDF/XML."""
    from kbs.ontology import ACT, PU, ST, find_files, load_world

    dest.mkdir(parents=True, exist_ok=True)
    for f in find_files(REPO / "ontologies"):
        shutil.copy(f, dest / f.name)
    world = load_world(find_files(dest))
    ns = {"act": world.get_ontology(ACT), "st": world.get_ontology(ST), "pu": world.get_ontology(PU)}
    world[PU + "usesNeighbourhood"][world[PU + "paperGame"]] = [world[ST + "moore8"]]
    for k, (name, label, dr, dc) in enumerate(DIAGONALS):
        with ns["act"]:
            ind = world[ACT + "DiagonalMove"](name)
            ind.label = [label]
            ind.comment = [f"Move one cell {label}."]
        world[ACT + "rowDelta"][ind] = [dr]
        world[ACT + "colDelta"][ind] = [dc]
        world[ACT + "actionIndex"][ind] = [5 + k]
    for key, fname in (("act", "action.owl"), ("st", "state.owl"), ("pu", "pursuit.owl")):
        ns[key].save(file=str(dest / fname), format="rdfxml")
    return dest


_VERIFY = re.compile(r"verify: (\d+) random states asked of HermiT in ([0-9.]+) s: (\d+) agree")


def run(directory: Path, n: int, cache: Path) -> tuple[float, float, str, str]:
    """(verify seconds, total seconds, agree, the command's output) of one check."""
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env["KBS_CACHE_DIR"] = str(cache)
    cmd = [sys.executable, "-m", "kbs", "ontology", "check", str(directory), "--verify", str(n)]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=REPO, check=False)
    total = time.perf_counter() - t0
    out = p.stdout + p.stderr
    m = _VERIFY.search(out)
    if not m:
        raise SystemExit(f"`{' '.join(cmd)}` printed no verify line (exit {p.returncode}):\n{out[-3000:]}")
    agree = f"{m.group(3)}/{m.group(1)}" + ("" if p.returncode == 0 else f" (exit {p.returncode})")
    return float(m.group(2)), total, agree, out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--states", type=int, default=8, help="N of --verify N (default 8)")
    ap.add_argument("--repeat", type=int, default=1, help="runs per game; the best is reported (default 1)")
    ap.add_argument("--show", action="store_true", help="print each command's verify section")
    args = ap.parse_args(argv)
    from kbs import load

    with tempfile.TemporaryDirectory(prefix="kbs-bench-verify-") as tmp:
        games = [
            ("vonNeumann4", REPO / "ontologies"),
            ("moore8", moore8_copy(Path(tmp) / "moore8")),
        ]
        n_actions = {}
        for hood, d in games:
            rules = load(d, cache=False).rules
            assert rules.neighbourhood == hood, (hood, rules.neighbourhood)
            n_actions[hood] = rules.n_actions
        best: dict[str, tuple] = {}
        for i in range(args.repeat):  # interleaved, so a change of the machine's load hits both
            for hood, d in games:
                res = run(d, args.states, Path(tmp) / f"cache-{hood}-{i}")
                if hood not in best or res[0] < best[hood][0]:
                    best[hood] = res
        rows = []
        for hood, _d in games:
            secs, total, agree, out = best[hood]
            step = "yes" if "checked: conflict outcomes: " in out else "no (no engine registered)"
            rows.append((hood, n_actions[hood], args.states, secs, total, agree, step))
            if args.show:
                print(out[out.index("verify:") :])
    cmd = f"python -m kbs ontology check DIR --verify {args.states}"
    print(f"command: {cmd} (best of {args.repeat}; {os.cpu_count()} cores, load {os.getloadavg()[0]:.2f})\n")
    head = ("neighbourhood", "actions", "states", "seconds", "total s", "x baseline", "agree", "steps checked")
    lines = [head] + [
        (h, str(a), str(n), f"{s:.1f}", f"{t:.1f}", f"{s / rows[0][3]:.2f}", ag, st) for h, a, n, s, t, ag, st in rows
    ]
    widths = [max(len(r[i]) for r in lines) for i in range(len(head))]
    for k, r in enumerate(lines):
        print("  ".join(x.ljust(w) for x, w in zip(r, widths)))
        if k == 0:
            print("  ".join("-" * w for w in widths))
    ratio = rows[1][3] / rows[0][3]
    print(f"\nmoore8 / vonNeumann4: {ratio:.2f}x (budget 3x): {'ok' if ratio <= 3 else 'OVER BUDGET'}")
    return 0 if ratio <= 3 else 1


if __name__ == "__main__":
    raise SystemExit(main())
