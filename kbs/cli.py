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
import os
import sys
import time
from pathlib import Path

from . import commands
from .commands import Command, argparse_main
from .errors import EXIT_USAGE, InconsistentOntologyError, KbsError, exit_code_of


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
        if isinstance(e, InconsistentOntologyError):
            _explain_inconsistency(files, e)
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


def _explain_inconsistency(files, e) -> None:
    """Print a minimal set of axioms that causes the inconsistency (or the first unsatisfiable class)."""
    from .justify import justify

    target = e.unsatisfiable_iris[0] if e.unsatisfiable_iris else None
    what = f"{e.unsatisfiable[0]} unsatisfiable" if target else "the ontologies inconsistent"
    print(f"\nfinding which axioms make {what} (HermiT on subsets of them) ...", file=sys.stderr, flush=True)
    try:
        j = justify(files, target=target)
    except (KbsError, ValueError, OSError) as err:  # the explanation is a help: its failure must not hide the problem
        print(f"  (no explanation: {err})", file=sys.stderr)
        return
    minimal = (
        "a minimal set of axioms" if j.complete else "axioms (the search stopped at its budget: maybe not minimal)"
    )
    print(f"why: {minimal} that makes {what} ({j.checks} HermiT runs, {j.seconds:.0f} s):", file=sys.stderr)
    for ax in j.axioms:
        print(f"  {ax}", file=sys.stderr)


def _verify(kb, n: int, engines=None) -> list[str]:
    import numpy as np

    from .verify import State, compare, registered_engines

    rng = np.random.default_rng(0)
    states = []
    for _i in range(n):
        H, W = int(rng.integers(2, 7)), int(rng.integers(2, 7))
        cells = rng.permutation(H * W)[: min(H * W, 4)]
        k = max(1, len(cells) - 1)
        pred = np.array([divmod(int(c), W) for c in cells[:k]])
        states.append(State((H, W), pred, np.array([divmod(int(cells[-1]), W)])))
    t0 = time.perf_counter()
    report = compare(kb, states, engines=registered_engines() if engines is None else engines)
    dt = time.perf_counter() - t0
    print(f"\nverify: {n} random states asked of HermiT in {dt:.1f} s: {report.n_agree} agree with the compiled tables")
    for line in report.checked:
        print(f"  checked: {line}")
    for line in report.not_checked:
        print(f"  not checked: {line}")
    return [f"HermiT disagrees with the compiled game in {d}" for d in report.disagreements]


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


def _states(text: str) -> int:
    """argparse type of --verify N: a whole number of states, 0 or more."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number of states: {text!r}") from None
    if n < 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more states, not {text!r}")
    return n


def _ontology_parser(prog: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description="check and inspect the ontologies")
    onto = p.add_subparsers(dest="sub", required=True)
    chk = onto.add_parser(
        "check", help="load, reason with HermiT, compile; print what was loaded; exit non-zero on a problem"
    )
    chk.add_argument(
        "dir", nargs="?", help="directory of ontology files: .owl .rdf .owx .ttl .nt (default: ./ontologies)"
    )
    chk.add_argument(
        "--verify",
        type=_states,
        default=0,
        metavar="N",
        help="also ask HermiT about N random states and compare with the compiled game: legal actions, "
        "blocking rules, conflict-free cells, captures, and each state's step under a joint action: conflict "
        "outcomes and reward components (exit 1 on a disagreement)",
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


ONTOLOGY = Command(
    "ontology", "check and inspect the ontologies (check, path)", argparse_main(_ontology_parser, lambda a: a.func(a))
)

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
    except OSError as e:  # a full disk under any command (a cache, a temporary file): one line, exit 7
        from .diskspace import DiskFullError, is_enospc

        if not is_enospc(e):
            raise
        where = f" writing {e.filename}" if e.filename else ""
        err = DiskFullError(f"the disk is full ({e.strerror}{where}): free some space, then run the command again")
        print(f"error: {err}", file=sys.stderr)
        return exit_code_of(err)


if __name__ == "__main__":
    sys.exit(main())
