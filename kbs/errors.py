"""Errors the knowledge base raises: each names the file, the line or term, and what to do."""

from __future__ import annotations

# Exit codes, one per kind of error, the same for every `kbs` command (README: "Exit codes").
# A command prints `error: MESSAGE` (no traceback) and exits with its error's `exit_code`.
EXIT_OK = 0
EXIT_ERROR = 1  # any other KbsError
EXIT_USAGE = 2  # a bad argument, config, query or name; an unknown run, episode or agent
EXIT_TIMEOUT = 3  # a time limit was reached (a query's --timeout)
EXIT_ONTOLOGY = 4  # the ontology files are malformed, inconsistent or miss a term
EXIT_DAMAGED = 5  # a run directory, store, journal or checkpoint is damaged
EXIT_REFUSED = 6  # refused for safety: a path outside its directory, an untrusted file, network access not asked for
EXIT_RESOURCES = 7  # a limit of this machine (memory, disk, size) would be exceeded
EXIT_UNAVAILABLE = 8  # something outside kbs is missing or down (Java, an endpoint)
EXIT_BUSY = 9  # another process is using it: a run being trained, a store open for writing
EXIT_INTERRUPTED = 130  # Ctrl-C

EXIT_CODES = {
    EXIT_OK: "ok",
    EXIT_ERROR: "other error",
    EXIT_USAGE: "bad argument, config, query or name; unknown run, episode or agent",
    EXIT_TIMEOUT: "time limit reached",
    EXIT_ONTOLOGY: "ontology malformed, inconsistent or missing a term",
    EXIT_DAMAGED: "run directory, store, journal or checkpoint damaged",
    EXIT_REFUSED: "refused for safety (path escape, untrusted file, network not allowed)",
    EXIT_RESOURCES: "machine limit (memory, disk, size) would be exceeded",
    EXIT_UNAVAILABLE: "an outside dependency is missing or down (Java, endpoint)",
    EXIT_BUSY: "in use by another process (a run being trained, a store being written)",
    EXIT_INTERRUPTED: "interrupted (Ctrl-C)",
}


class KbsError(Exception):
    """Base of every error kbs raises on bad input. `exit_code` is the command's exit status."""

    exit_code = EXIT_ERROR


class UsageError(KbsError):
    """A bad argument, name or setting given on the command line or in a file."""

    exit_code = EXIT_USAGE


class RefusedError(KbsError):
    """Refused for safety: a path outside its directory, an untrusted file, network access not asked for."""

    exit_code = EXIT_REFUSED


class DamagedRunError(KbsError):
    """A run directory, store, journal or checkpoint is damaged; the message names the file and what to do."""

    exit_code = EXIT_DAMAGED


class ResourceLimitError(KbsError):
    """A setting would exceed a limit of this machine (memory, disk, size)."""

    exit_code = EXIT_RESOURCES


class BusyError(KbsError):
    """Another process is using it (a run being trained, a store open for writing): wait, or stop that one."""

    exit_code = EXIT_BUSY


def exit_code_of(error: BaseException) -> int:
    """The exit status for an error a command caught (KeyboardInterrupt: 130)."""
    if isinstance(error, KeyboardInterrupt):
        return EXIT_INTERRUPTED
    return getattr(error, "exit_code", EXIT_ERROR) if isinstance(error, KbsError) else EXIT_ERROR


class OntologyError(KbsError):
    """A problem with the ontology files. `file`, `line` and `term` say where, `hint` what to do."""

    exit_code = EXIT_ONTOLOGY

    def __init__(
        self,
        message: str,
        *,
        file: str | None = None,
        line: int | None = None,
        column: int | None = None,
        term: str | None = None,
        hint: str | None = None,
    ):
        self.message = message
        self.file = file
        self.line = line
        self.column = column
        self.term = term
        self.hint = hint
        super().__init__(str(self))

    def __str__(self) -> str:
        where = ""
        if self.file:
            where = self.file
            if self.line:
                where += f":{self.line}"
                if self.column:
                    where += f":{self.column}"
            where += ": "
        text = where + self.message
        if self.term and self.term not in self.message:
            text += f" (term: {self.term})"
        if self.hint:
            text += f"\n  what to do: {self.hint}"
        return text


class OntologySyntaxError(OntologyError):
    """The file is not well-formed RDF/XML (the XML parser's line and column are given)."""


class OntologyImportError(OntologyError):
    """An owl:imports names an ontology that is not among the loaded files."""


class InconsistentOntologyError(OntologyError):
    """HermiT found the ontologies inconsistent, or some classes unsatisfiable."""

    def __init__(
        self, message: str, *, unsatisfiable: list[str] | None = None, unsatisfiable_iris: list[str] | None = None, **kw
    ):
        self.unsatisfiable = list(unsatisfiable or [])
        self.unsatisfiable_iris = list(unsatisfiable_iris or [])  #: the same classes' IRIs (kbs.justify)
        super().__init__(message, **kw)


class MissingTermError(OntologyError):
    """A term the game needs is not stated in the ontologies."""


class WrongValueError(OntologyError):
    """A term has a value of the wrong type, or an impossible value."""


class ReasonerUnavailableError(KbsError):
    """The reasoner cannot run (Java missing or broken)."""

    exit_code = EXIT_UNAVAILABLE
