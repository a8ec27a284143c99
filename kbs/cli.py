"""The `kbs` command line.

kbs ontology check [DIR] [--verify N] [--owlapi]   load, reason, compile; print what was loaded
kbs ontology path TERM [DIR]                       the class path of a term
kbs train [--config FILE|PRESET] [--name N] [--seed S] [--KEY VALUE ...]   one training run
kbs train --resume NAME                            continue a killed run where it stopped
kbs query 'SELECT ...' | -f Q.rq [--run NAME ...] [--format table|csv|tsv|json]   SPARQL over recorded runs
kbs explain --episode N [--run NAME] [--step S] [--agent A] [--format F] [--summary highlights]   why, per step
kbs runs list|check NAME|rebuild NAME|push NAME [--runs-dir DIR]   what a run holds; repair a damaged one
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from .errors import KbsError


def _table(rows: list[tuple], header: tuple) -> str:
    rows = [tuple(str(x) for x in r) for r in rows]
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(header)]
    line = lambda r: "  " + "  ".join(x.ljust(w) for x, w in zip(r, widths))  # noqa: E731
    return "\n".join([line(header), line(tuple("-" * w for w in widths))] + [line(r) for r in rows])


def ontology_check(args) -> int:
    from . import kb as kbmod
    from .ontology import default_ontology_dir, find_files

    path = Path(args.dir) if args.dir else default_ontology_dir()
    problems: list[str] = []
    try:
        files = find_files(path)
        print(f"ontologies in {path}:")
        for f in files:
            print(f"  {f.name}  ({f.stat().st_size} bytes)")
        t0 = time.perf_counter()
        kb = kbmod.load(path, cache=False)  # always reason: this is the check
        dt = time.perf_counter() - t0
    except KbsError as e:
        print(f"\nPROBLEM: {e}", file=sys.stderr)
        return 1
    r = kb.rules
    print(
        f"\nreasoner: HermiT found the ontologies consistent, no unsatisfiable class "
        f"(load + reason + compile {dt:.2f} s); content hash {r.ontology_hash[:16]}"
    )
    print("\nactions (index order = the action space):")
    print(
        _table(
            [
                (i, n, tuple(int(x) for x in r.action_delta[i]), " ⊑ ".join((n,) + r.action_classes[i]))
                for i, n in enumerate(r.action_names)
            ],
            ("index", "label", "(drow, dcol)", "class path"),
        )
    )
    print(f"\nneighbourhood: {r.neighbourhood}, offsets {[tuple(int(v) for v in o) for o in r.neighbour_offsets]}")
    print(
        f"cell sharing: at most {r.max_predators_per_cell} predator(s) and {r.max_prey_per_cell} prey per cell; "
        f"a prey may share with one predator: {'yes' if r.prey_may_share_with_predator else 'no'}"
    )
    print("\nlegality rules (pu:IllegalOption is their union):")
    print(
        _table(
            [
                (x.name, f"targetCell some {x.cell}", ", ".join(n for n, a in zip(r.action_names, x.applies_to) if a))
                for x in r.illegality_rules
            ],
            ("rule", "blocks", "applies to"),
        )
    )
    print(f"\nconflicts (two predators choose one cell): {r.conflict_resolution}")
    print(f"capture: a prey is captured when every neighbour is one of {', '.join(r.capture_blocking)}")
    print(f"step limit: {r.step_limit}")
    print(
        "prey modes: "
        + "; ".join(
            f"{m.code} = {m.label} (escapes: {m.escapes}, may stay: {m.may_stay})" for m in r.prey_modes.values()
        )
    )
    print("\nrewards (per predator):")
    print(_table([(x.name, x.event, f"{x.value:+g}") for x in r.rewards], ("component", "paid on", "value")))
    if args.verify:
        problems += _verify(kb, args.verify)
    if args.owlapi:
        problems += _owlapi(files)
    if problems:
        print("\nPROBLEMS:", file=sys.stderr)
        for p in problems:
            print(f"  - {p}", file=sys.stderr)
        return 1
    print("\nok")
    return 0


def _verify(kb, n: int) -> list[str]:
    import numpy as np

    from . import inquiry
    from .verify import State, verify_states

    rng = np.random.default_rng(0)
    states = []
    for _i in range(n):
        H, W = int(rng.integers(2, 7)), int(rng.integers(2, 7))
        cells = rng.permutation(H * W)[: min(H * W, 4)]
        k = max(1, len(cells) - 1)
        states.append(State((H, W), [divmod(int(c), W) for c in cells[:k]], [divmod(int(cells[-1]), W)]))
    t0 = time.perf_counter()
    verdicts = verify_states(kb, states)
    dt = time.perf_counter() - t0
    bad = []
    for s, v in zip(states, verdicts):
        m = inquiry.legal_action_mask(kb.rules, s.shape, s.predators, s.prey)[0]
        if not (m == v.legal).all() or not (~m == v.illegal).all():
            bad.append(f"compiled legal actions differ from HermiT's in state {s}")
    print(f"\nverify: {n} random states asked of HermiT in {dt:.1f} s: {n - len(bad)} agree with the compiled tables")
    return bad


def _owlapi(files) -> list[str]:
    try:
        from .owlapi_check import OwlApiUnavailable, check_files
    except ImportError as e:  # pragma: no cover
        return [f"OWL API checker unavailable: {e}"]
    try:
        reports = check_files(files)
    except OwlApiUnavailable as e:
        return [str(e)]
    print("\nOWL API (Protégé's parser):")
    out = []
    for rep in reports:
        print(f"  {Path(rep.file).name}: " + ("ok (OWL 2 DL, no unparsed triples)" if rep.ok else "PROBLEM"))
        if not rep.ok:
            out.append(rep.summary() if hasattr(rep, "summary") else str(rep))
    return out


def ontology_path(args) -> int:
    from . import load

    try:
        kb = load(args.dir)
        print(" ⊑ ".join(kb.class_path(args.term)))
    except KeyError as e:
        print(f"error: {e.args[0]}", file=sys.stderr)
        return 1
    except KbsError as e:
        print(f"PROBLEM: {e}", file=sys.stderr)
        return 1
    return 0


TRAIN_USAGE = """usage: kbs train [--config FILE|PRESET] [--resume NAME] [--KEY VALUE ...]

  --config FILE|PRESET  a TOML file of config keys (examples/paper.toml, examples/strong.toml) or a
                        preset's name (paper, strong); the command line overrides it
  --resume NAME         continue the run runs/NAME from its last checkpoint (its own config)
"""


def train_command(argv: list[str]) -> int:
    # The run's config is a typed dataclass: tyro makes its flags and --help from the docstrings.
    # Importing rl here keeps `kbs ontology ...` free of torch; kbs itself never imports rl at load.
    import tyro

    from rl.config import ConfigError, TrainConfig, load_toml
    from rl.train import format_summary, resume_config, train

    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--config")
    pre.add_argument("--resume")
    pre.add_argument("--runs-dir", dest="runs_dir")
    known, rest = pre.parse_known_args(argv)
    if "-h" in rest or "--help" in rest:
        print(TRAIN_USAGE)
        tyro.cli(TrainConfig, args=["--help"], prog="kbs train")
        return 0
    try:
        if known.resume:
            cfg = resume_config(known.resume, known.runs_dir or "runs")
            extra = [a for a in rest if a not in ("--no-progress", "--progress")]
            if extra:
                raise ConfigError(f"--resume continues a run with its own config; drop {' '.join(extra)}")
            if "--no-progress" in rest:
                cfg.progress = False
        else:
            base = load_toml(known.config) if known.config else TrainConfig()
            if known.runs_dir:
                base.runs_dir = known.runs_dir
            cfg = tyro.cli(TrainConfig, default=base, args=rest, prog="kbs train")
        run = train(cfg, resume=bool(known.resume))
    except (ConfigError, KbsError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(format_summary(run))
    return 0


EXPERIMENT_USAGE = """usage: kbs experiment [--config FILE|PRESET] [--name NAME] [--seeds N ...] [--modes F R]
                      [--methods baseline adaptable] [--workers N] [--runs-dir DIR] [TRAIN OVERRIDES ...]

The paper's protocol (default config: the paper preset, examples/paper.toml) with both
methods side by side: baseline (MADRL: PER, no guidance) and
adaptable (Adaptable MADRL: aPER, guided training episodes; the scripted oracle unless
--guidance names another source), for every prey mode and seed. Each run is a recorded
`kbs train` run under RUNS_DIR/NAME/; running the same command again continues a killed
experiment. Prints the table (mean ± sd over seeds, the paper's figures beside) and writes
RUNS_DIR/NAME/results.md, results.json and asr.png. Any `kbs train` key overrides every run
(`kbs train --help` lists them)."""


def experiment_command(argv: list[str]) -> int:
    import tyro

    from rl.config import ConfigError, TrainConfig, load_toml
    from rl.experiment import METHODS, run_experiment

    pre = argparse.ArgumentParser(prog="kbs experiment", add_help=False)
    pre.add_argument("--config")
    pre.add_argument("--name", default="experiment")
    pre.add_argument("--seeds", type=int, nargs="+", default=[0])
    pre.add_argument("--modes", nargs="+", default=None)
    pre.add_argument("--methods", nargs="+", default=list(METHODS))
    pre.add_argument("--workers", type=int, default=1)
    pre.add_argument("--runs-dir", dest="runs_dir")
    pre.add_argument("-h", "--help", action="store_true")
    try:
        known, rest = pre.parse_known_args(argv)
    except SystemExit:
        print(EXPERIMENT_USAGE, file=sys.stderr)
        return 2
    if known.help:
        print(EXPERIMENT_USAGE)
        return 0
    try:
        base = load_toml(known.config or "paper")  # the paper preset unless --config names another
        if known.runs_dir:
            base.runs_dir = known.runs_dir
        if rest:
            base = tyro.cli(TrainConfig, default=base, args=rest, prog="kbs experiment")
        if known.workers < 1:
            raise ConfigError(f"--workers must be at least 1, got {known.workers}")
        out = run_experiment(
            base, known.name, known.seeds, known.modes or [base.prey_mode], known.methods, workers=known.workers
        )
    except (ConfigError, KbsError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print()
    print(out["text"])
    print(f"written: {out['dir'] / 'results.md'}, results.json" + (f", {out['plot'].name}" if out["plot"] else ""))
    return 0


QUERY_EPILOG = """prefixes predeclared: act: st: pu: run: prov: rdf: rdfs: xsd: owl:
each run is a named graph (https://w3id.org/kbs/run/NAME) and the default graph is the union of
the selected runs. Several embedded runs: a query without aggregates or solution modifiers runs
on each run's store and the rows are concatenated; any other is evaluated over an in-memory
union of the selected runs (exact; costs a copy of them).
exit codes: 0 ok, 2 bad query or unknown run, 3 timeout, 1 other errors.
examples: kbs query -f examples/queries/asr_per_epoch.rq
          kbs query --run demo 'SELECT (COUNT(*) AS ?n) { ?d a run:Decision }'"""


def query_command(args) -> int:
    from .store import QuerySyntaxError, QueryTimeout, ReadOnlyError, StoreError, UnknownRunError, open_runs, open_store

    if (args.sparql is None) == (args.file is None):
        print("error: give a query, or -f FILE (not both)", file=sys.stderr)
        return 2
    try:
        text = Path(args.file).read_text(encoding="utf-8") if args.file else args.sparql
    except OSError as e:
        print(f"error: cannot read {args.file}: {e.strerror}", file=sys.stderr)
        return 2
    try:
        store = open_store(args.store) if args.store else open_runs(args.runs_dir)
        if not args.store and not store.runs():
            print(
                f"error: no recorded runs in {args.runs_dir} (each run is a directory with a store/)", file=sys.stderr
            )
            return 2
        try:
            if args.allow_update:
                from .store import _query_form

                if _query_form(text) == "update":
                    if args.store:
                        store.update(text, timeout=args.timeout)
                    else:
                        store.update(text, timeout=args.timeout, runs=args.run or None)
                    print("update applied")
                    return 0
            res = store.query(text, runs=args.run or None, timeout=args.timeout)
        finally:
            store.close()
    except StoreError as e:
        # exit codes: 2 bad query / unknown run / update refused, 3 timeout, 1 anything else
        code = (
            2
            if isinstance(e, (QuerySyntaxError, UnknownRunError, ReadOnlyError))
            else 3
            if isinstance(e, QueryTimeout)
            else 1
        )
        where = f" in {args.file}" if isinstance(e, QuerySyntaxError) and args.file else ""
        print(f"error{where}: {e}", file=sys.stderr)
        return code
    out = res.serialize(args.format)
    sys.stdout.write(out if out.endswith("\n") or not out else out + "\n")
    if res.note and args.format == "table":
        print(f"({res.note})", file=sys.stderr)
    return 0


def explain_command(argv: list[str]) -> int:
    # explain reads the recorded runs through kbs.store and the ontologies through kbs (never rl or torch)
    from explain.cli import main as explain_main

    return explain_main(argv, prog="kbs explain")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="kbs", description="ontology-first knowledge-base system with a multi-agent deep-RL plugin"
    )
    sub = p.add_subparsers(dest="command", required=True)
    onto = sub.add_parser("ontology", help="check and inspect the ontologies").add_subparsers(dest="sub", required=True)
    chk = onto.add_parser(
        "check", help="load, reason with HermiT, compile; print what was loaded; exit non-zero on a problem"
    )
    chk.add_argument("dir", nargs="?", help="directory of .owl files (default: ./ontologies)")
    chk.add_argument(
        "--verify",
        type=int,
        default=0,
        metavar="N",
        help="also ask HermiT about N random states and compare with the compiled tables",
    )
    chk.add_argument(
        "--owlapi",
        action="store_true",
        help="also parse the files with the OWL API (as Protégé does): needs libowlapi-java",
    )
    chk.set_defaults(func=ontology_check)
    pth = onto.add_parser("path", help="the class path of a term, e.g. right ⊑ HorizontalMove ⊑ Move ⊑ Action")
    pth.add_argument("term")
    pth.add_argument("dir", nargs="?")
    pth.set_defaults(func=ontology_path)
    sub.add_parser("train", help="train predators under the paper's protocol (kbs train --help)", add_help=False)
    sub.add_parser(
        "experiment", help="both methods side by side over seeds and modes (kbs experiment --help)", add_help=False
    )
    sub.add_parser(
        "explain", help="explain a recorded episode's decisions as ontology paths (kbs explain --help)", add_help=False
    )
    qry = sub.add_parser(
        "query",
        help="SPARQL over the recorded runs",
        epilog=QUERY_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    qry.add_argument("sparql", nargs="?", help="the query text (or -f FILE)")
    qry.add_argument("-f", "--file", help="read the query from a file (e.g. examples/queries/*.rq)")
    qry.add_argument(
        "--run", action="append", metavar="NAME", help="a run to query (repeat for several; default: every run)"
    )
    qry.add_argument("--runs-dir", default="runs", help="directory of the recorded runs (default: runs)")
    qry.add_argument("--store", metavar="URL", help="an external SPARQL 1.1 endpoint instead of the runs directory")
    qry.add_argument(
        "--format",
        choices=("table", "csv", "tsv", "json"),
        default="table",
        help="table, or a SPARQL 1.1 results format (csv, tsv, json)",
    )
    qry.add_argument("--timeout", type=float, metavar="S", help="give up after S seconds (exit 3)")
    qry.add_argument("--allow-update", action="store_true", help="allow SPARQL Update (queries are read-only)")
    qry.set_defaults(func=query_command)
    _add_runs(sub)
    return p


# ---------------------------------------------------------------------------------------- kbs runs
def _add_runs(sub) -> None:
    """`kbs runs list|check|rebuild|push` (kbs.runs)."""
    from .runs import add_parser

    add_parser(sub)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["train"]:
        return train_command(argv[1:])
    if argv[:1] == ["explain"]:
        return explain_command(argv[1:])
    if argv[:1] == ["experiment"]:
        return experiment_command(argv[1:])
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
