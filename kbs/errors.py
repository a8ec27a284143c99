"""Errors the knowledge base raises: each names the file, the line or term, and what to do."""

from __future__ import annotations


class KbsError(Exception):
    """Base of every error kbs raises on bad input."""


class OntologyError(KbsError):
    """A problem with the ontology files. `file`, `line` and `term` say where, `hint` what to do."""

    def __init__(self, message: str, *, file: str | None = None, line: int | None = None,
                 column: int | None = None, term: str | None = None, hint: str | None = None):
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

    def __init__(self, message: str, *, unsatisfiable: list[str] | None = None, **kw):
        self.unsatisfiable = list(unsatisfiable or [])
        super().__init__(message, **kw)


class MissingTermError(OntologyError):
    """A term the game needs is not stated in the ontologies."""


class WrongValueError(OntologyError):
    """A term has a value of the wrong type, or an impossible value."""


class ReasonerUnavailableError(KbsError):
    """The reasoner cannot run (Java missing or broken)."""
