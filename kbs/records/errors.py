"""The records layer's errors, each with its exit code from kbs.errors (a damaged store 5, an unknown
run or bad query 2, a timeout 3, a refused SERVICE/LOAD/update 6, an endpoint down 8, a store another
process is writing 9).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

from kbs.errors import (
    EXIT_REFUSED,
    EXIT_TIMEOUT,
    EXIT_UNAVAILABLE,
    EXIT_USAGE,
    BusyError,
    DamagedRunError,
    KbsError,
    RefusedError,
    UsageError,
)

from .guard import QueryTooLargeError as QueryTooLargeError  # a ResourceLimitError (exit 7), raised here too


class RecordError(KbsError, ValueError):
    """An episode record that does not have the documented shape, or a recorder that failed."""


# ---------------------------------------------------------------------------------------- errors
class StoreError(KbsError):
    """A store that cannot be opened or written."""


class DamagedStoreError(StoreError, DamagedRunError):
    """A run's store, or its journal, is damaged (exit 5): the message names the file and what to do."""


class StoreLockedError(StoreError, BusyError):
    """The store is open for writing by another process (a run still recording; exit 9)."""


class EndpointUnavailableError(StoreError):
    """A SPARQL endpoint that cannot be reached, or does not answer in time (exit 8)."""

    exit_code = EXIT_UNAVAILABLE


def what_to_do(run_dir: str | os.PathLike) -> str:
    """The commands that diagnose and repair a damaged run (named with its runs directory)."""
    d = Path(run_dir)
    where = "" if d.parent.name == "runs" and not d.parent.is_absolute() else f" --runs-dir {d.parent}"
    return (
        f"what to do: `kbs runs check {d.name}{where}` shows what agrees and what does not; "
        f"`kbs runs rebuild {d.name}{where}` writes the store anew from the run's journal"
    )


class QuerySyntaxError(StoreError, UsageError):
    """A SPARQL text that does not parse; ``line`` and ``column`` are 1-based."""

    exit_code = EXIT_USAGE

    def __init__(self, message: str, query: str = "", line: int | None = None, column: int | None = None):
        self.detail, self.query, self.line, self.column = message, query, line, column
        super().__init__(self.render())

    def render(self) -> str:
        if self.line is None:
            return f"bad SPARQL: {self.detail}"
        out = f"bad SPARQL at line {self.line}, column {self.column}: {self.detail}"
        lines = self.query.splitlines()
        if 1 <= self.line <= len(lines):
            src = lines[self.line - 1]
            out += f"\n  {self.line:>4} | {src}\n       | {' ' * max(0, (self.column or 1) - 1)}^"
        return out


class UnknownRunError(StoreError, UsageError):
    exit_code = EXIT_USAGE

    def __init__(self, name: str, known: Sequence[str], where: str = ""):
        self.name, self.known = name, list(known)
        there = ", ".join(self.known) if self.known else "none"
        super().__init__(f"no run named {name!r}{' in ' + where if where else ''}; the runs there are: {there}")


class QueryTimeout(StoreError):
    """A query or update that did not finish within its timeout (exit 3)."""

    exit_code = EXIT_TIMEOUT


class ReadOnlyError(StoreError, RefusedError):
    """An update of a store opened read-only, or given where only queries are allowed (exit 6)."""

    exit_code = EXIT_REFUSED


class ServiceRefusedError(StoreError, RefusedError):
    """A SERVICE or LOAD (network access) that was not allowed (exit 6)."""

    exit_code = EXIT_REFUSED
