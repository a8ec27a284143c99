"""What each ontology edit a knowledge engineer makes does to kbs, measured: `python scripts/edit_matrix.py`.

    python scripts/edit_matrix.py                      # every edit, then benchmarks/bench_verify.py
    python scripts/edit_matrix.py --only herd-cell     # one row (repeat --only for several)
    python scripts/edit_matrix.py --json out.json --workdir /tmp/em   # keep the edited files and runs

Each edit is made the way Protégé saves one (tests/kbs/conftest.py's ``protege_edit``: every file
loaded with owlready2, changed, saved as RDF/XML) by the edit function its test checks (imported from
tests/, not copied), and then five things are measured, one after the other, on this machine:

  check    `kbs ontology check DIR`: exit code; HermiT's load + reason + compile time (a cold cache)
  env      gymnasium.make("kbs/Pursuit-v0", rules=...) passes gymnasium's check_env and the
           PettingZoo parallel env pettingzoo.test.parallel_api_test (warnings are failures, as in
           tests/rl), then one full episode of random legal actions on the 10x10 grid
  train    `kbs train --ontologies DIR` on a tiny budget (recording on): exit code, wall seconds, ASR
  explain  `kbs explain --episode 1` of that run: exit code, how many decisions it printed
  verify   `kbs ontology check DIR --verify 8`: exit code, its "N agree" line, verify and wall time

It prints one markdown table row per edit and writes the measurements as JSON; a failure shows its
first error line. Exit 0 when every row came out as expected (the actionIndex gap is expected to be
refused at check, every other edit to pass all five), else 1.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import importlib.util
import io
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from tests.kbs import (  # noqa: E402
    test_edit_errors,
    test_edits,
    test_edits_cells,
    test_edits_conflicts,
    test_edits_events,
    test_edits_more,
    test_edits_neighbours,
)
from tests.kbs.conftest import protege_edit  # noqa: E402


def _bench_verify():
    """benchmarks/bench_verify.py as a module (benchmarks/ is no package), as tests/kbs/test_verify.py loads it."""
    spec = importlib.util.spec_from_file_location("bench_verify", REPO / "benchmarks" / "bench_verify.py")
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


BENCH = _bench_verify()

# ------------------------------------------------------------------------------------------- the edits


@dataclass(frozen=True)
class Edit:
    name: str
    what: str
    make: Callable[[Path], Path]  # writes the edited ontologies under the given directory, returns theirs
    prey_mode: str = "R"  # the prey mode env and train play
    refused: str = ""  # the error `kbs ontology check` is expected to give (empty: none)


def protege(edit: Callable) -> Callable[[Path], Path]:
    """An `edit(world, ns)` of the tests, made as Protégé saves it."""
    return lambda dest: protege_edit(dest, edit)


def shipped(dest: Path) -> Path:
    return REPO / "ontologies"


EDITS = [
    Edit("shipped", "the shipped ontologies (no edit: the baseline)", shipped),
    Edit("moore8", "diagonal moves + `moore8` neighbourhood (9 actions)", BENCH.moore8_copy),
    Edit("no-stay", "delete `stay` (4 actions)", protege(test_edits.edit_no_stay)),
    Edit("jump-move", "new move class JumpMove, `jump-down` 2 cells", protege(test_edits_more.edit_jump_move)),
    Edit(
        "guarded-prey-cell",
        "legality rule over a new cell class GuardedPreyCell",
        protege(test_edits_cells.edit_guarded_prey_cell),
    ),
    Edit("random-winner", "conflicts resolved by `RandomWinner`", protege(test_edits_more.edit_random_winner)),
    Edit(
        "right-of-way",
        "new conflict resolution VerticalRightOfWay (pu:favours ContenderOption and ofAction some VerticalMove)",
        protege(test_edits_conflicts.edit_vertical_right_of_way),
    ),
    Edit("step-cost", "reward value: step_cost -1 -> -2.5", protege(test_edits.edit_step_cost)),
    Edit("idle-cost", "new reward component idle_cost -0.5 a step", protege(test_edits_more.edit_idle_cost)),
    Edit(
        "restless-prey",
        "new prey mode M (escapes, may not stay); played in M",
        protege(test_edits_more.edit_restless_prey),
        prey_mode="M",
    ),
    Edit("capacity-2", "cell capacity 2 predators", protege(test_edits_more.edit_capacity_two)),
    Edit(
        "full-cell",
        "capacity 2 + conflict rule over a count class FullCell (>= 2)",
        protege(test_edits_cells.edit_full_cell),
    ),
    Edit(
        "capacity-2-alone",
        "cell capacity 2 without restating it in ConflictFreeCell and ContestedCell",
        protege(lambda world, ns: test_edits_more.set_capacity(world, 2, restate=False)),
        refused="ConflictFreeCell",
    ),
    Edit("herd-cell", "capture rule over a new cell class HerdCell", protege(test_edits_cells.edit_herd_cell)),
    Edit(
        "beside-prey",
        "legality rule over a neighbourhood class BesidePreyCell (no move next to a prey)",
        protege(test_edits_neighbours.edit_beside_prey),
    ),
    Edit(
        "other-predator",
        "conflict rule over OtherPredatorCell (a predator other than the asking one) + a rule over CrowdedCell "
        "(>= 2 predator neighbours)",
        protege(test_edits_neighbours.edit_other_predator),
    ),
    Edit(
        "hemmed-cell",
        "capture rule over a neighbourhood class HemmedCell (>= 2 neighbours held or off the grid)",
        protege(test_edits_neighbours.edit_surrounded),
    ),
    Edit(
        "reward-events",
        "new reward events from option classes: idle (ExecutedOption and ofAction some Stay), bump "
        "(IllegalOption), stepping onto a prey",
        protege(test_edits_events.edit_reward_events),
    ),
    Edit(
        "index-gap",
        "delete `down`: actionIndex 0, 2, 3, 4 (a gap)",
        protege(test_edit_errors.edit_delete_down),
        refused="no gap",
    ),
]

# -------------------------------------------------------------------------------------- the measurements

TRAIN_ARGS = ["--epochs", "1", "--episodes-per-epoch", "4", "--train-episodes", "2", "--grid-size", "5"]
TRAIN_ARGS += ["--max-steps", "25", "--seed", "0", "--no-tensorboard", "--no-progress", "--record"]
VERIFY_STATES = 8


@dataclass
class Cell:
    ok: bool
    text: str  # what the table shows
    seconds: float = 0.0
    exit: int | None = None
    data: dict = field(default_factory=dict)


def kbs_cli(args: list[str], cache: Path) -> tuple[int, str, str, float]:
    """(exit code, stdout, stderr, wall seconds) of `python -m kbs ARGS` with its own compile cache."""
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1", KBS_CACHE_DIR=str(cache))
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "kbs", *args], capture_output=True, text=True, env=env, cwd=REPO)
    return p.returncode, p.stdout, p.stderr, time.perf_counter() - t0


def first_error(text: str, hide: Path | None = None) -> str:
    """The first line of an error output (of a traceback, its last), the work directory written DIR."""
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    if not lines:
        return "(no output)"
    line = lines[0]
    if re.fullmatch(r"[A-Z]+:", line) and len(lines) > 1:  # a heading (PROBLEMS:): its first item
        line = lines[1].removeprefix("- ")
    if line.startswith("Traceback"):
        line = next((ln for ln in reversed(lines) if re.match(r"[\w.]*(Error|Exception)\b", ln)), lines[-1])
    return line.replace(str(hide), "DIR") if hide else line


def fail(code: int | None, msg: str, seconds: float = 0.0, **data) -> Cell:
    return Cell(False, f"fail (exit {code}): {msg}" if code is not None else f"fail: {msg}", seconds, code, data)


def measure_check(d: Path, cache: Path, work: Path) -> Cell:
    code, out, err, secs = kbs_cli(["ontology", "check", str(d)], cache)
    if code != 0:
        return fail(code, first_error(err or out, work), secs)
    m = re.search(r"reasoner: (.*?) \(load \+ reason \+ compile ([0-9.]+) s\)", out)
    n_actions = len(re.findall(r"^  \d+ ", out, flags=re.M))
    compile_s = float(m.group(2)) if m else float("nan")
    return Cell(True, f"ok: {n_actions} actions, compile {compile_s:.1f} s", secs, code, {"compile_s": compile_s})


def random_episode(rules, prey_mode: str, seed: int = 0) -> dict:
    """One full episode of the PettingZoo env, each predator playing a random legal action."""
    import numpy as np

    from rl import pursuit

    env = pursuit.parallel_env(rules=rules, prey_mode=prey_mode)
    rng = np.random.default_rng(seed)
    _, infos = env.reset(seed=seed)
    steps, boxed_in, score, captured = 0, 0, 0.0, False
    while env.agents:
        actions = {}
        for a in env.agents:
            legal = np.flatnonzero(infos[a]["action_mask"])
            boxed_in += legal.size == 0  # no legal action (no stay): any action, carried out as a hold
            actions[a] = int(rng.choice(legal if legal.size else env.action_space(a).n))
        _, rew, term, _, infos = env.step(actions)
        steps, score, captured = steps + 1, score + sum(rew.values()), any(term.values())
    return {"steps": steps, "captured": captured, "score": round(score, 2), "boxed_in": boxed_in}


def measure_env(d: Path, prey_mode: str, work: Path) -> Cell:
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env
    from pettingzoo.test import parallel_api_test

    import kbs
    import rl
    from rl import pursuit

    t0 = time.perf_counter()
    stage = "kbs.load"
    try:
        rules = kbs.load(d).rules
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # the checkers report problems as warnings (as tests/rl does)
            stage = "check_env"
            check_env(gym.make(rl.ENV_ID, rules=rules, prey_mode=prey_mode).unwrapped)
            stage = "parallel_api_test"
            warnings.filterwarnings("ignore", message=".*ignores unknown options.*")  # as tests/rl does
            with contextlib.redirect_stdout(io.StringIO()):  # it prints "Passed Parallel API test"
                parallel_api_test(pursuit.parallel_env(rules=rules, prey_mode=prey_mode), num_cycles=1000)
        stage = "episode"
        ep = random_episode(rules, prey_mode)
    except Exception as e:  # noqa: BLE001  (a row reports any failure and the next row runs)
        msg = str(e).splitlines()[0] if str(e) else ""
        return fail(None, f"{stage}: {type(e).__name__}: {msg}".replace(str(work), "DIR"), time.perf_counter() - t0)
    secs = time.perf_counter() - t0
    end = "captured" if ep["captured"] else "step limit"
    text = f"ok: both checkers pass; episode {ep['steps']} steps ({end}), {secs:.1f} s"
    if ep["boxed_in"]:
        text += f"; {ep['boxed_in']} boxed-in decisions"
    return Cell(True, text, secs, None, ep)


def measure_train(d: Path, prey_mode: str, runs: Path, name: str, cache: Path, work: Path) -> Cell:
    args = ["train", *TRAIN_ARGS, "--prey-mode", prey_mode, "--ontologies", str(d)]
    code, out, err, secs = kbs_cli([*args, "--runs-dir", str(runs), "--name", name], cache)
    if code != 0:
        return fail(code, first_error(err or out, work), secs)
    m = re.search(r"^\s+all\s+(\S+)\s+(\S+)\s+(\S+).*$", out, flags=re.M)  # all: ASR ASST ASE steps
    if m is None:
        return fail(code, "no final `all` line", secs)
    text = f"ok: {secs:.1f} s, ASR {m.group(1)}, ASE {m.group(3)}"
    return Cell(True, text, secs, code, {"asr": m.group(1), "ase": m.group(3), "final_line": m.group(0).strip()})


def measure_explain(runs: Path, name: str, cache: Path, work: Path) -> Cell:
    if not (runs / name).is_dir():
        return Cell(False, "skipped (no run)")
    code, out, err, secs = kbs_cli(["explain", "--episode", "1", "--runs-dir", str(runs), "--run", name], cache)
    if code != 0:
        return fail(code, first_error(err or out, work), secs)
    decisions = len(re.findall(r"^\s+chose ", out, flags=re.M))
    steps = len(re.findall(r"^step \d+", out, flags=re.M))
    ok = decisions > 0
    text = f"{'ok' if ok else 'fail'}: {decisions} decisions over {steps} steps"
    return Cell(ok, text, secs, code, {"decisions": decisions, "steps": steps})


def measure_verify(d: Path, cache: Path, work: Path) -> Cell:
    code, out, err, secs = kbs_cli(["ontology", "check", str(d), "--verify", str(VERIFY_STATES)], cache)
    m = BENCH._VERIFY.search(out)
    if m is None:
        return fail(code, first_error(err or out, work), secs)
    agree = f"{m.group(3)}/{m.group(1)} agree"
    data = {"verify_s": float(m.group(2)), "agree": agree}
    if code != 0:
        problems = len(re.findall(r"^  - ", err, flags=re.M))
        return fail(code, f"{agree}, {problems} disagreements; first: {first_error(err or out, work)}", secs, **data)
    return Cell(True, f"ok: {agree}, verify {float(m.group(2)):.1f} s (wall {secs:.1f} s)", secs, code, data)


def measure(edit: Edit, work: Path) -> dict[str, Cell]:
    """The five measurements of one edit, in order, each in a fresh compile cache of its own row."""
    row = work / edit.name
    cache, runs = row / "cache", row / "runs"
    d = edit.make(row / "ontologies")
    cells = {"check": measure_check(d, cache, work)}
    cells["env"] = measure_env(d, edit.prey_mode, work)
    cells["train"] = measure_train(d, edit.prey_mode, runs, edit.name, cache, work)
    cells["explain"] = measure_explain(runs, edit.name, cache, work)
    cells["verify"] = measure_verify(d, cache, work)
    return cells


def as_expected(edit: Edit, cells: dict[str, Cell]) -> bool:
    if edit.refused:
        return not cells["check"].ok and edit.refused in cells["check"].text
    return all(c.ok for c in cells.values())


# ------------------------------------------------------------------------------------------- the table

COLUMNS = ("check", "env", "train", "explain", "verify")


def table_head() -> str:
    head = ["edit", "what changes", *COLUMNS]
    return "| " + " | ".join(head) + " |\n|" + "|".join("---" for _ in head) + "|"


def table_row(edit: Edit, cells: dict[str, Cell]) -> str:
    def md(s: str) -> str:
        return s.replace("|", "\\|")

    texts = [cells[c].text for c in COLUMNS]
    if not cells["check"].ok:  # the later cells mostly repeat the check's error: shortened (the JSON has all)
        texts[1:] = [t if len(t) <= 100 else t[:99] + "…" for t in texts[1:]]
    if edit.refused and as_expected(edit, cells):
        texts[0] = "refused as expected: " + texts[0]
    return "| " + " | ".join(md(x) for x in [f"`{edit.name}`", edit.what, *texts]) + " |"


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    return f"{os.cpu_count()} vCPU {cpu}, Python {platform.python_version()}"


def run_bench() -> tuple[int, str]:
    """benchmarks/bench_verify.py's table: --verify 8 of vonNeumann4 (shipped) vs moore8 (9 actions)."""
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = BENCH.main(["--states", str(VERIFY_STATES)])
    return code, buf.getvalue()


def main(argv=None) -> int:
    names = [e.name for e in EDITS]
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], epilog="edits: " + ", ".join(names), allow_abbrev=False
    )
    ap.add_argument("--only", action="append", metavar="NAME", choices=names, help="run only this edit's row")
    ap.add_argument("--json", default="edit_matrix.json", help="where to write the measurements")
    ap.add_argument("--workdir", help="an empty directory to keep the edited files, caches and runs in (default: temp)")
    ap.add_argument(
        "--bench",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="also run benchmarks/bench_verify.py (default: yes, unless --only)",
    )
    args = ap.parse_args(argv)
    os.environ["OMP_NUM_THREADS"] = "1"
    edits = [e for e in EDITS if not args.only or e.name in args.only]
    bench = args.bench if args.bench is not None else not args.only
    with contextlib.ExitStack() as stack:
        if args.workdir:
            work = Path(args.workdir).resolve()
            if work.exists() and any(work.iterdir()):
                ap.error(f"--workdir {work} is not empty")
            work.mkdir(parents=True, exist_ok=True)
        else:
            work = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="kbs-edit-matrix-")))
        started = datetime.datetime.now().astimezone()
        load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
        print(f"{started:%Y-%m-%d %H:%M %Z} on {machine()}, load average {load}")
        print(f"train: kbs train {' '.join(TRAIN_ARGS)}\n")
        print(table_head(), flush=True)
        results: list[dict] = []
        all_expected = True
        for edit in edits:
            cells = measure(edit, work)
            expected = as_expected(edit, cells)
            all_expected &= expected
            print(table_row(edit, cells), flush=True)
            results.append({"name": edit.name, "what": edit.what, "as_expected": expected, "load": os.getloadavg()})
            results[-1] |= {c: asdict(cell) for c, cell in cells.items()}
        bench_out = ""
        if bench:
            code, bench_out = run_bench()
            print("\n" + bench_out, end="")
            all_expected &= code == 0
    report = {
        "date": started.isoformat(timespec="seconds"),
        "machine": machine(),
        "train_args": TRAIN_ARGS,
        "verify_states": VERIFY_STATES,
        "rows": results,
        "bench_verify": bench_out,
    }
    Path(args.json).write_text(json.dumps(report, indent=1) + "\n")
    print(f"\n{sum(r['as_expected'] for r in results)}/{len(results)} rows as expected; measurements in {args.json}")
    return 0 if all_expected else 1


if __name__ == "__main__":
    raise SystemExit(main())
