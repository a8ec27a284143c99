"""The `kbs` subcommands, found by name: each package registers its own.

A command is a `Command` (a name, a one-line help, and `main(argv, prog) -> exit code`) that a
package exposes under the entry-point group ``kbs.commands`` in its pyproject.toml::

    [project.entry-points."kbs.commands"]
    train = "rl.cli:TRAIN"

`kbs` itself only knows the group, so this bottom package imports nothing above it: `rl` owns
`train` and `experiment`, `explain` owns `explain`, the records layer `query` and `runs`, and a
third-party package can add a command the same way.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from importlib.metadata import entry_points

GROUP = "kbs.commands"


@dataclass(frozen=True)
class Command:
    name: str
    help: str
    main: Callable[[list[str], str], int]
    """Runs the command on its arguments (without the command's name); `prog` is e.g. "kbs train"."""


class CommandNotFound(LookupError):
    pass


def registered() -> dict[str, str]:
    """name -> "module:attribute" of every registered command (nothing is imported)."""
    return {ep.name: ep.value for ep in entry_points(group=GROUP)}


def load(name: str) -> Command:
    """The command of that name (imports only the package that registered it)."""
    for ep in entry_points(group=GROUP):
        if ep.name == name:
            cmd = ep.load()
            if not isinstance(cmd, Command) or cmd.name != name:
                raise TypeError(f"entry point {GROUP}:{name} = {ep.value} is not a kbs.commands.Command named {name!r}")
            return cmd
    raise CommandNotFound(name)


def argparse_main(parser_for, run):
    """A Command's main over an argparse parser built by `parser_for(prog)`; `run(args)` does the
    work. argparse's own exits (the help: 0, a usage error: 2) are returned, not raised."""

    def main(argv: list[str], prog: str) -> int:
        try:
            args = parser_for(prog).parse_args(argv)
        except SystemExit as e:
            return int(e.code or 0)
        return int(run(args) or 0)

    return main
