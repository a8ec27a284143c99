"""The `kbs` command line.

kbs ontology check [DIR] [--verify N] [--owlapi]   load, reason, compile; print what was loaded
kbs ontology path TERM [DIR]                       the class path of a term
kbs train [--config FILE|PRESET] [--name N] [--seed S] [--KEY VALUE ...]   one training run
kbs train --resume NAME                            continue a killed run where it stopped
kbs query 'SELECT ...' | -f Q.rq [--run NAME ...] [--format table|csv|tsv|json]   SPARQL over recorded runs
kbs explain --episode N [--run NAME] [--step S] [--agent A] [--format F] [--summary highlights]   why, per step
kbs runs list|check NAME|rebuild NAME|push NAME [--runs-dir DIR]   what a run holds; repair a damaged one

Each command is registered under the entry-point group kbs.commands (kbs/commands.py) by the
package that owns it; `main` only dispatches by name.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

from . import commands
from .commands import Command
from .errors import EXIT_USAGE, KbsError, exit_code_of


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
        return exit_code_of(e)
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
        pred = np.array([divmod(int(c), W) for c in cells[:k]])
        states.append(State((H, W), pred, np.array([divmod(int(cells[-1]), W)])))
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
        return EXIT_USAGE
    except KbsError as e:
        print(f"PROBLEM: {e}", file=sys.stderr)
        return exit_code_of(e)
    return 0


QUERY_EPILOG = """prefixes predeclared: act: st: pu: run: prov: rdf: rdfs: xsd: owl:
each run is a named graph (https://w3id.org/kbs/run/NAME) and the default graph is the union of
the selected runs. Several embedded runs: a query without aggregates or solution modifiers runs
on each run's store and the rows are concatenated; any other is evaluated over an in-memory
union of the selected runs (exact; costs a copy of them).
nothing reaches the network unless asked: SERVICE needs --allow-service, LOAD --allow-update
--allow-service. --timeout S bounds all of it (checks, opening the runs, evaluating); a query
text is at most 1 MB. An update is atomic: a run's store holds all of it or none of it.
exit codes: 0 ok, 2 bad query or unknown run, 3 timeout, 6 refused (an update without
--allow-update, SERVICE/LOAD without --allow-service), 7 query too large, 1 other errors.
examples: kbs query -f examples/queries/asr_per_epoch.rq
          kbs query --run demo 'SELECT (COUNT(*) AS ?n) { ?d a run:Decision }'"""


def _seconds(text: str) -> float:
    """argparse type of --timeout: a positive, finite number of seconds."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number of seconds: {text!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive, finite number of seconds, not {text!r}")
    return value


def query_command(args) -> int:
    """`kbs query`. With --timeout the work runs in a worker thread under a watchdog: past the
    limit the command reports the timeout and, run as a program, ends the process (`os._exit(3)`)
    so that no native work (Oxigraph evaluation, a hanging SERVICE) keeps it alive."""
    import os
    import threading

    from .errors import EXIT_TIMEOUT

    if args.timeout is None:
        code, out, err = _query_work(args)
    else:
        box: dict = {}

        def work():
            try:
                box["r"] = _query_work(args)
            except BaseException as e:  # noqa: BLE001 - re-raised below
                box["e"] = e

        th = threading.Thread(target=work, name="kbs-query-command", daemon=True)
        th.start()
        th.join(args.timeout + 0.25)  # the store's own deadline fires first; this is the backstop
        if th.is_alive():
            code, out, err = EXIT_TIMEOUT, "", f"error: the query did not finish within {args.timeout:g} s (--timeout)"
        elif "e" in box:
            raise box["e"]
        else:
            code, out, err = box["r"]
    if out:
        sys.stdout.write(out)
    if err:
        print(err, file=sys.stderr)
    if code == EXIT_TIMEOUT and getattr(args, "hard_exit", _running_as_program()):
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)  # the abandoned work may be native code that would keep the process alive
    return code


def _running_as_program() -> bool:
    """Whether this process is the `kbs` program (python -m kbs, the console script), not a
    caller of `main` such as a test: only then may a timed-out query end the process."""
    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    return (spec is not None and spec.name in ("kbs.__main__", "kbs.cli")) or Path(sys.argv[0]).name == "kbs"


def _query_work(args) -> tuple[int, str, str]:
    """(exit code, stdout text, stderr text) of `kbs query`."""
    from .errors import exit_code_of
    from .store import QuerySyntaxError, open_runs, open_store

    if (args.sparql is None) == (args.file is None):
        return 2, "", "error: give a query, or -f FILE (not both)"
    try:
        text = Path(args.file).read_text(encoding="utf-8") if args.file else args.sparql
    except OSError as e:
        return 2, "", f"error: cannot read {args.file}: {e.strerror}"
    except UnicodeDecodeError as e:
        return 2, "", f"error: {args.file} is not UTF-8 text: {e.reason} at byte {e.start}"
    allow_service = bool(getattr(args, "allow_service", False))
    try:
        store = open_store(args.store) if args.store else open_runs(args.runs_dir)
        if not args.store and not store.runs():
            return 2, "", f"error: no recorded runs in {args.runs_dir} (each run is a directory with a store/)"
        try:
            from .store import check_sparql

            if args.allow_update and check_sparql(text, allow_service=allow_service, update=True).form == "update":
                if args.store:
                    store.update(text, timeout=args.timeout, allow_service=allow_service)
                else:
                    store.update(  # type: ignore[call-arg]  # RunsDirectory.update takes runs
                        text, timeout=args.timeout, runs=args.run or None, allow_service=allow_service
                    )
                return 0, "update applied\n", ""
            res = store.query(text, runs=args.run or None, timeout=args.timeout, allow_service=allow_service)
        finally:
            store.close()
    except KbsError as e:
        where = f" in {args.file}" if isinstance(e, QuerySyntaxError) and args.file else ""
        return exit_code_of(e), "", f"error{where}: {e}"
    out = res.serialize(args.format)
    out = out if out.endswith("\n") or not out else out + "\n"
    note = f"({res.note})" if res.note and args.format == "table" else ""
    return 0, out, note


def _ontology_parser(prog: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description="check and inspect the ontologies")
    onto = p.add_subparsers(dest="sub", required=True)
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
    return p


def _query_parser(prog: str) -> argparse.ArgumentParser:
    qry = argparse.ArgumentParser(
        prog=prog,
        description="SPARQL over the recorded runs",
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
    qry.add_argument(
        "--timeout", type=_seconds, metavar="S", help="give up after S seconds, all of it included (exit 3)"
    )
    qry.add_argument("--allow-update", action="store_true", help="allow SPARQL Update (queries are read-only)")
    qry.add_argument(
        "--allow-service",
        action="store_true",
        help="allow network access: SERVICE (and LOAD, with --allow-update); refused otherwise (exit 6)",
    )
    return qry


def _argparse_main(parser_for, run):
    """A Command main over an argparse parser: argparse's own exit (help 0, bad usage 2) is returned."""

    def main(argv: list[str], prog: str) -> int:
        try:
            args = parser_for(prog).parse_args(argv)
        except SystemExit as e:
            return int(e.code or 0)
        return int(run(args) or 0)

    return main


ONTOLOGY = Command(
    "ontology", "check and inspect the ontologies (check, path)", _argparse_main(_ontology_parser, lambda a: a.func(a))
)
QUERY = Command("query", "SPARQL over the recorded runs", _argparse_main(_query_parser, lambda a: query_command(a)))

USAGE = """usage: kbs COMMAND [ARGS ...]     (kbs COMMAND --help for each)

ontology-first knowledge-base system with a multi-agent deep-RL plugin

commands:
{commands}

exit codes (every command):
{codes}"""


def _usage() -> str:
    from .errors import EXIT_CODES

    lines = []
    for name in sorted(commands.registered()):
        try:
            lines.append(f"  {name:<12}{commands.load(name).help}")
        except Exception as e:  # a broken plugin must not hide the others
            lines.append(f"  {name:<12}(cannot be loaded: {type(e).__name__}: {e})")
    codes = "\n".join(f"  {k:>3}  {v}" for k, v in EXIT_CODES.items())
    return USAGE.format(
        commands="\n".join(lines) or "  (none registered: is kbs installed? pip install -e .)", codes=codes
    )


def main(argv: list[str] | None = None) -> int:
    try:
        return _dispatch(sys.argv[1:] if argv is None else list(argv))
    except BrokenPipeError:  # `kbs ... | head`: the reader left; say nothing more
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


def _dispatch(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0 if argv else EXIT_USAGE
    name, rest = argv[0], argv[1:]
    try:
        command = commands.load(name)
    except commands.CommandNotFound:
        known = sorted(commands.registered())
        print(f"error: no kbs command {name!r}; the commands are: {', '.join(known)}", file=sys.stderr)
        return EXIT_USAGE
    try:
        return int(command.main(rest, f"kbs {name}") or 0)
    except KbsError as e:  # a command that let one through: still no traceback
        print(f"error: {e}", file=sys.stderr)
        return exit_code_of(e)
    except KeyboardInterrupt:
        return exit_code_of(KeyboardInterrupt())


if __name__ == "__main__":
    sys.exit(main())
