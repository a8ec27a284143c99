"""`kbs explain`: a recorded episode's decisions as paths through the ontologies.

    kbs explain --episode 12 [--run NAME] [--runs-dir runs] [--step S] [--agent predator_1]
                [--format text|markdown|json|html] [--summary highlights --k 5] [--verify] [-o FILE]

The default run is the most recent one in the runs directory (the output says which). Exit
codes (kbs's table): 0 ok, 1 HermiT disagrees with the record (--verify, as `kbs ontology check
--verify`) or another error, 2 bad input (unknown run, episode, step, agent or format; an output file
that cannot be written), 4 an --ontologies directory that does not load, 5 a damaged store (`kbs runs
check`), 8 no Java for --verify's HermiT, 130 interrupted.
"""

from __future__ import annotations

import argparse
import sys

from kbs.commands import Command

EPILOG = """examples:
  kbs explain --episode 12                         every step of episode 12 of the most recent run
  kbs explain --episode 12 --step 3 --agent predator_1
  kbs explain --episode 12 --summary highlights --k 5 --format html -o ep12.html
  kbs explain --episode 12 --step 3 --verify       ask HermiT whether the recorded legal actions hold
exit codes: 0 ok, 1 HermiT disagrees with the record (--verify) or another error, 2 bad input,
4 --ontologies do not load, 5 damaged store, 8 no Java for --verify, 130 interrupted"""


def build_parser(prog: str = "kbs explain") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=prog,
        description="Explain a recorded episode's decisions as paths through the ontologies.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--episode", "-e", type=int, required=True, help="the episode number (1-based, over the whole run)")
    p.add_argument("--run", metavar="NAME", help="the run (default: the most recent run in --runs-dir)")
    p.add_argument("--runs-dir", default="runs", help="directory of the recorded runs (default: runs)")
    p.add_argument(
        "--store",
        metavar="URL",
        help="read the run from a SPARQL 1.1 endpoint instead (needs --run unless it holds one run)",
    )
    p.add_argument(
        "--step", "-s", type=int, action="append", metavar="S", help="only step S (0-based; repeat for several)"
    )
    p.add_argument("--agent", "-a", metavar="NAME", help="only this predator's decisions (e.g. predator_1)")
    p.add_argument(
        "--format",
        "-f",
        default="text",
        metavar="FORMAT",
        help="text (default), markdown, json or html (or a registered renderer)",
    )
    p.add_argument(
        "--summary",
        choices=("highlights",),
        help="highlights: the k most important steps (importance = max Q - min Q over the legal actions)",
    )
    p.add_argument("--k", type=int, default=5, help="how many highlights (default 5)")
    p.add_argument(
        "--verify",
        action="store_true",
        help="ask HermiT for the legal actions of one step's recorded "
        "state (the first shown) and say whether they match the record",
    )
    p.add_argument("--ontologies", metavar="DIR", help="label with these ontologies (default: the run's own files)")
    p.add_argument("-o", "--output", metavar="FILE", help="write to FILE instead of standard output")
    return p


def main(argv: list[str] | None = None, prog: str = "kbs explain") -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(prog)
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # argparse already printed its message (exit 2) or the help (exit 0)
        return int(e.code or 0)
    from kbs.errors import EXIT_INTERRUPTED, KbsError, exit_code_of

    try:
        return _run(args)
    except KbsError as e:  # bad input (ExplainError: 2), or the store could not be opened or read
        print(f"error: {e}", file=sys.stderr)
        return exit_code_of(e)
    except OSError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED


def _run(args) -> int:
    from . import plugin
    from .errors import ExplainError, UnknownFormatError
    from .reader import load_episode

    if args.format not in plugin.names():
        raise UnknownFormatError(args.format, plugin.names())
    if args.k < 1:
        raise ExplainError("--k must be at least 1")
    if args.episode < 0:
        raise ExplainError("--episode must be a positive episode number")
    source = args.store or args.runs_dir
    ex = load_episode(source, args.episode, run=args.run, steps=args.step, agent=args.agent, ontologies=args.ontologies)
    if args.summary:
        from .summary import summarize

        ex = summarize(ex, args.summary, args.k)
    code = 0
    if args.verify:
        from .verify import verify_step

        if not ex.steps:
            raise ExplainError("no step to verify")
        ex.verification = verify_step(ex, ex.steps[0].t)
        code = 0 if ex.verification.agrees else 1  # (kbs's table: 3 is a time limit)
    text = plugin.render(ex, args.format)
    if args.output:
        try:
            with open(args.output, "w", encoding="utf-8") as f:
                f.write(text)
        except OSError as e:
            raise ExplainError(f"cannot write -o {args.output}: {e.strerror or e}") from None
        print(
            f"wrote {args.output} ({args.format}; run {ex.run.name}, episode {ex.episode.number}, "
            f"{len(ex.steps)} step{'s' if len(ex.steps) != 1 else ''})",
            file=sys.stderr,
        )
    else:
        sys.stdout.write(text)
    return code


if __name__ == "__main__":
    sys.exit(main())


COMMAND = Command("explain", "explain a recorded episode's decisions as paths through the ontologies", main)
