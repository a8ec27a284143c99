"""The records layer's commands: `kbs query` (SPARQL over recorded runs) and `kbs runs`
(list, check, rebuild, push), registered under the entry-point group kbs.commands.
"""

from __future__ import annotations

import argparse
import math
import re
import sys
from pathlib import Path

from kbs.commands import Command, argparse_main
from kbs.errors import (
    KbsError,
)

from .directory import MAX_UNION_QUADS
from .runs import _run_dir, _span, check_run, format_check, list_runs, push_run, rebuild_run

# ---------------------------------------------------------------------------------------- command line
RUNS_EPILOG = """a run is written by one process at a time: while `kbs train` or `kbs experiment` trains it (or
a rebuild or push writes it), `runs list` shows it as training and rebuild and push are refused.
exit codes: 0 ok, 2 unknown run or bad argument, 5 damaged (check: what disagrees), 6 refused
(rebuild: the old store holds episodes the journal lacks; --force), 8 endpoint unreachable, 9 another
process is writing the run, 1 other errors."""


def add_parser(sub) -> None:
    """The `kbs runs` subcommands, on the `kbs` parser's subparsers."""
    runs = sub.add_parser(
        "runs",
        help="list, check, rebuild and push recorded runs (kbs runs --help)",
        epilog=RUNS_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    rsub = runs.add_subparsers(dest="runs_sub", required=True)
    p = rsub.add_parser("list", help="the runs of a runs directory, with what each holds")
    p.add_argument("--runs-dir", default="runs", help="the directory of runs (default: runs)")
    p = rsub.add_parser("check", help="store vs episodes.jsonl vs checkpoint vs journal; exit 0 agree, 5 damaged")
    p.add_argument("name", help="the run's name: one directory in --runs-dir")
    p.add_argument("--runs-dir", default="runs", help="the directory of runs (default: runs)")
    p.add_argument(
        "--store", type=_endpoint_url, metavar="URL", help="the endpoint the run records to (default: its own)"
    )
    p = rsub.add_parser("rebuild", help="write the run's store anew from its journal, swapped in by a rename")
    p.add_argument("name", help="the run's name: one directory in --runs-dir")
    p.add_argument("--runs-dir", default="runs", help="the directory of runs (default: runs)")
    p.add_argument(
        "--force", action="store_true", help="rebuild even if the old store holds episodes the journal lacks"
    )
    p = rsub.add_parser("push", help="commit the pending journal to the run's store or endpoint")
    p.add_argument("name", help="the run's name: one directory in --runs-dir")
    p.add_argument("--runs-dir", default="runs", help="the directory of runs (default: runs)")
    p.add_argument(
        "--store", type=_endpoint_url, metavar="URL", help="the endpoint to push to (default: the run's own)"
    )
    runs.set_defaults(func=runs_command)


def runs_command(args) -> int:
    from kbs.errors import exit_code_of

    try:
        if args.runs_sub == "list":
            where = Path(args.runs_dir)
            if not where.is_dir():
                what = "is a file, not a directory" if where.exists() else "does not exist"
                print(f"error: the runs directory {where} {what} (--runs-dir)", file=sys.stderr)
                return 2
            rows = list_runs(args.runs_dir)
            if not rows:
                print(f"no runs in {args.runs_dir}")
                return 0
            head = ("run", "state", "epochs", "episodes", "store", "pending", "committed")
            table = [head] + [tuple(str(x) for x in r) for r in rows]
            w = [max(len(r[i]) for r in table) for i in range(len(head))]
            for r in table:
                print("  ".join(x.ljust(w[i]) for i, x in enumerate(r)).rstrip())
            return 0
        d = _run_dir(args.name, args.runs_dir)
        if args.runs_sub == "check":
            res = check_run(d, store=args.store)
            print(format_check(args.name, res))
            return res["code"]
        if args.runs_sub == "rebuild":
            out = rebuild_run(d, force=args.force)
            print(
                f"rebuilt {d / 'store'}: {len(out['episodes'])} episode(s) ({_span(out['episodes'])}) from {d / 'journal'}"
            )
            if out["kept"]:
                print(f"the old store is kept as {out['kept']} (delete it once the new one serves you)")
            for p, e in out["bad"]:
                print(f"  not recovered: {p} ({e})")
            if out["lost"]:
                print(f"  lost (no journal file): episodes {_span(out['lost'])}")
            return 0
        if args.runs_sub == "push":
            n = push_run(d, store=args.store)
            print(f"pushed run {args.name}: the journal is committed ({n} episode file(s) committed in all)")
            return 0
    except KbsError as e:
        print(f"error: {e}", file=sys.stderr)
        return exit_code_of(e)
    return 2


def runs_main(argv: list[str], prog: str = "kbs runs") -> int:
    root = argparse.ArgumentParser(prog=prog.rsplit(" ", 1)[0] or "kbs")
    add_parser(root.add_subparsers(dest="command"))
    try:
        args = root.parse_args(["runs", *argv])
    except SystemExit as e:  # argparse printed the help (0) or the usage error (2)
        return int(e.code or 0)
    return runs_command(args)


RUNS = Command("runs", "list, check, rebuild and push recorded runs", runs_main)


QUERY_EPILOG = """prefixes predeclared: act: st: pu: run: prov: rdf: rdfs: xsd: owl:
each run is a named graph (https://w3id.org/kbs/run/NAME) and the default graph is the union of
the selected runs. Several embedded runs: a query without aggregates or solution modifiers runs
on each run's store and the rows are concatenated; any other is evaluated over an in-memory
union of the selected runs (exact; costs a copy of them, ~10 s a million quads: refused past
--max-union-quads, exit 7).
nothing reaches the network unless asked: SERVICE needs --allow-service, LOAD --allow-update
--allow-service. --timeout S bounds all of it (checks, opening the runs, evaluating); a query
text is at most 1 MB. An update is atomic: a run's store holds all of it or none of it.
exit codes: 0 ok, 2 bad query or unknown run, 3 timeout, 5 damaged store (see kbs runs check),
6 refused (an update without --allow-update, SERVICE/LOAD without --allow-service), 7 query
text or union too large, 8 endpoint unreachable, 9 an update to a store a run is recording to,
130 interrupted, 1 other errors.
examples: kbs query -f examples/queries/asr_per_epoch.rq
          kbs query --run demo 'SELECT (COUNT(*) AS ?n) { ?d a run:Decision }'"""


_STRIP_COMMENTS = re.compile(r"#[^\n]*")  # (for the emptiness check only)


def _endpoint_url(text: str) -> str:
    """argparse type of --store: an http(s):// SPARQL endpoint, never a path (a path would be opened
    for writing, or a store created there)."""
    from .stores import is_url

    if not is_url(text):
        raise argparse.ArgumentTypeError(
            f"{text!r} is not an http(s):// endpoint URL (e.g. http://localhost:7878); "
            "for recorded runs on disk use --runs-dir DIR (and --run NAME)"
        )
    return text


def _quads(text: str) -> int:
    """argparse type of --max-union-quads: a positive whole number."""
    try:
        value = int(text.replace("_", "").replace(",", ""))
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number of quads: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, not {text!r}")
    return value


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
    """`kbs query`. The work runs in a worker thread, so that Ctrl-C reaches the command while
    Oxigraph evaluates (native code, which holds the main thread until it returns): the command then
    exits 130. With --timeout a watchdog also bounds it: past the limit the command reports the
    timeout. Either way, run as a program, it ends the process (`os._exit`) so that no native work
    (an evaluation, a hanging SERVICE) keeps it alive."""
    import os
    import threading
    import time

    from kbs.errors import EXIT_INTERRUPTED, EXIT_TIMEOUT

    box: dict = {}

    def work():
        try:
            box["r"] = _query_work(args)
        except BaseException as e:  # noqa: BLE001 - re-raised below
            box["e"] = e

    th = threading.Thread(target=work, name="kbs-query-command", daemon=True)
    th.start()
    # the store's own deadline fires first; the watchdog's 0.25 s more is the backstop
    deadline = None if args.timeout is None else time.monotonic() + args.timeout + 0.25
    try:
        while th.is_alive() and (deadline is None or time.monotonic() < deadline):
            th.join(0.1 if deadline is None else max(0.0, min(0.1, deadline - time.monotonic())))
    except KeyboardInterrupt:
        what = (
            "the update was interrupted: a run it had reached may hold it"
            if args.allow_update
            else "the query was abandoned"
        )
        code, out, err = EXIT_INTERRUPTED, "", f"interrupted: {what}"
    else:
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
    if code in (EXIT_TIMEOUT, EXIT_INTERRUPTED) and th.is_alive() and getattr(args, "hard_exit", _running_as_program()):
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
    from kbs.errors import exit_code_of

    from .directory import open_runs
    from .errors import QuerySyntaxError
    from .stores import open_store

    if (args.sparql is None) == (args.file is None):
        return 2, "", "error: give a query, or -f FILE (not both)"
    try:
        text = Path(args.file).read_text(encoding="utf-8") if args.file else args.sparql
    except OSError as e:
        return 2, "", f"error: cannot read {args.file}: {e.strerror}"
    except UnicodeDecodeError as e:
        return 2, "", f"error: {args.file} is not UTF-8 text: {e.reason} at byte {e.start}"
    allow_service = bool(getattr(args, "allow_service", False))
    if not _STRIP_COMMENTS.sub("", text).strip():
        return (
            2,
            "",
            f"error: the query{' in ' + args.file if args.file else ''} is empty (nothing but white space and comments)",
        )
    try:
        store = (
            open_store(args.store)
            if args.store
            else open_runs(args.runs_dir, max_union_quads=getattr(args, "max_union_quads", MAX_UNION_QUADS))
        )
        if not args.store and not store.runs():
            here = Path(args.runs_dir)
            if (here / "store").is_dir():  # a run's own directory, not the directory of runs
                return (
                    2,
                    "",
                    (
                        f"error: {here} is a run, not a directory of runs: "
                        f"--runs-dir {here.resolve().parent} --run {here.resolve().name}"
                    ),
                )
            return 2, "", f"error: no recorded runs in {args.runs_dir} (each run is a directory with a store/)"
        try:
            from .sparql import check_sparql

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
    if res.kind == "graph" and args.format != "table":
        note = f"(a CONSTRUCT or DESCRIBE answer is a graph, written as N-Triples: --format {args.format} is for SELECT and ASK)"
    return 0, out, note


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
    qry.add_argument(
        "--store",
        type=_endpoint_url,
        metavar="URL",
        help="an external SPARQL 1.1 endpoint (http(s)://) instead of the runs directory",
    )
    qry.add_argument(
        "--format",
        choices=("table", "csv", "tsv", "json"),
        default="table",
        help="table, or a SPARQL 1.1 results format (csv, tsv, json)",
    )
    qry.add_argument(
        "--timeout", type=_seconds, metavar="S", help="give up after S seconds, all of it included (exit 3)"
    )
    qry.add_argument(
        "--max-union-quads",
        type=_quads,
        default=MAX_UNION_QUADS,
        metavar="N",
        help=f"at most N quads copied into memory for a query over several runs (default {MAX_UNION_QUADS:,}; exit 7 above)",
    )
    qry.add_argument("--allow-update", action="store_true", help="allow SPARQL Update (queries are read-only)")
    qry.add_argument(
        "--allow-service",
        action="store_true",
        help="allow network access: SERVICE (and LOAD, with --allow-update); refused otherwise (exit 6)",
    )
    return qry


QUERY = Command("query", "SPARQL over the recorded runs", argparse_main(_query_parser, lambda a: query_command(a)))
