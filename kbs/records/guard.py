r"""What a SPARQL text may do, decided before anything runs it: its size, its nesting, its form,
and whether it reaches the network (``SERVICE``, ``LOAD``).

Nothing here executes the text. The forms are found by a SPARQL lexer: every token that may hold
letters without being a keyword (strings, short and long, with their escapes; IRIs; comments;
variables; blank node labels; prefixed names' local parts, with their ``\``-escapes) is masked,
and what is left (keywords in any case, prefixes, language tags) is searched for SERVICE and
LOAD. In SPARQL a bare ``SERVICE`` or ``LOAD`` is that operator wherever it stands (a subquery,
an OPTIONAL, a UNION, an update's WHERE), so one left after masking is refused; a lexer that
failed to recognise a token masks less and refuses more, never less. Oxigraph applies
``\uXXXX`` escapes only inside strings and IRIs, so a keyword cannot be spelled with escapes.
When the text holds the letters only where they were masked, rdflib's SPARQL parser is asked too
(on texts small enough for it: it is pure Python and slow), and a ``ServiceGraphPattern`` or
``Load`` node in its syntax tree is refused as well: both would have to miss the operator.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

from kbs.errors import ResourceLimitError, UsageError

MAX_QUERY_BYTES = 1_000_000  # a SPARQL text longer than this is refused (ResourceLimitError)


MAX_NESTING = 256  # brackets ( { [ nested deeper are refused: Oxigraph's parser recurses (3000 crashed it)


RDFLIB_CHECK_MAX_CHARS = 64_000  # rdflib parses ~5-30 KB/s; above this the lexer decides alone


# One alternative per token that may hold letters but is not a keyword (masked), then keywords
# and brackets. Order matters only between tokens starting at the same character.
_PN_LOCAL_ESC = r"\\[_~.\-!$&'()*+,;=/?#@%]"


_TOKEN = re.compile(
    r'(?P<mask>"""(?:[^"\\]|\\.|"(?!""))*"""'
    r"|'''(?:[^'\\]|\\.|'(?!''))*'''"
    r'|"(?:[^"\\\n\r]|\\.)*"'
    r"|'(?:[^'\\\n\r]|\\.)*'"
    r"|#[^\n\r]*"
    r'|<(?:[^<>"{}|^`\\\x00-\x20]|\\u[0-9A-Fa-f]{4}|\\U[0-9A-Fa-f]{8})*>'
    r"|[?$][\w\u00b7\u0300-\u036f\u203f-\u2040]+"
    r"|_:[\w.\-\u00b7]+"
    r")"
    r"|(?P<langtag>@[A-Za-z]+(?:-[A-Za-z0-9]+)*)"
    r"|(?P<pname>(?:[^\W\d_][\w.\-\u00b7]*)?:(?:[\w.:\-\u00b7]|%[0-9A-Fa-f]{2}|" + _PN_LOCAL_ESC + r")*)"
    r"|(?P<word>[A-Za-z_]\w*)"
    r"|(?P<open>[({\[])|(?P<close>[)}\]])"
)


_QUERY_FORMS = {"SELECT": "select", "ASK": "ask", "CONSTRUCT": "graph", "DESCRIBE": "graph"}


_UPDATE_WORDS = {"INSERT", "DELETE", "LOAD", "CLEAR", "CREATE", "DROP", "COPY", "MOVE", "ADD", "WITH"}


class QueryTooLargeError(ResourceLimitError):
    """A SPARQL text longer than MAX_QUERY_BYTES, or nested deeper than MAX_NESTING."""


@dataclass(frozen=True)
class Shape:
    """What the lexer (and, where it helps, rdflib's parser) found in a SPARQL text."""

    form: str  # select | ask | graph | update
    service: bool  # a SERVICE operator (the query or update reaches out to another endpoint)
    load: bool  # a LOAD operation (the update fetches a document)


def check_timeout(timeout) -> float | None:
    """None, or a positive finite number of seconds; anything else is a UsageError."""
    if timeout is None:
        return None
    if isinstance(timeout, bool) or not isinstance(timeout, (int, float)):
        raise UsageError(f"a timeout is a number of seconds, not {timeout!r}")
    if not math.isfinite(timeout) or timeout <= 0:
        raise UsageError(f"a timeout must be a positive, finite number of seconds, not {timeout!r} (--timeout S)")
    return float(timeout)


def shape(text: str) -> Shape:
    """The form of a SPARQL text and whether it uses SERVICE or LOAD; raises QueryTooLargeError.

    Linear in the text's length; runs nothing (see the module's doc)."""
    if not isinstance(text, str):
        raise UsageError(f"a SPARQL text is a string, not {type(text).__name__}")
    size = len(text.encode("utf-8", "surrogatepass"))
    if size > MAX_QUERY_BYTES:
        raise QueryTooLargeError(
            f"the SPARQL text is {size:,} bytes; the limit is {MAX_QUERY_BYTES:,} "
            "(a large VALUES block belongs in a file loaded into a run, not in a query)"
        )
    form = None
    service = load = False
    depth = deepest = 0
    for m in _TOKEN.finditer(text):
        kind = m.lastgroup
        if kind in ("word", "pname", "langtag"):
            # Oxigraph's (PEG) parser reads `SERVICE:a` and even `servicex:a` as SERVICE then the
            # name `:a` / `x:a`, `LOAD:a` as LOAD, and may split `trueSERVICE` after `true`: a word,
            # a prefixed name's prefix or a language tag holding the letters counts, at the cost of
            # refusing a prefix named e.g. `service:` (variables and IRIs are read whole by both)
            w = m.group().upper()
            if kind == "pname":
                w = w.split(":", 1)[0]
            if "SERVICE" in w:
                service = True
            if "LOAD" in w:
                load = True
            if kind != "word":
                continue
            if form is None:
                if w in _QUERY_FORMS:
                    form = _QUERY_FORMS[w]
                elif w in _UPDATE_WORDS:
                    form = "update"
        elif kind == "open":
            depth += 1
            if depth > deepest:
                deepest = depth
                if deepest > MAX_NESTING:
                    raise QueryTooLargeError(
                        f"the SPARQL text nests brackets deeper than {MAX_NESTING} levels (at character {m.start()})"
                    )
        elif kind == "close":
            depth = max(0, depth - 1)
    if (not service or not load) and len(text) <= RDFLIB_CHECK_MAX_CHARS:
        low = text.lower()
        if ("service" in low and not service) or ("load" in low and not load):
            s2, l2 = _parsed_network_forms(text, form == "update")
            service, load = service or s2, load or l2
    return Shape(form or "select", service, load)


def _parsed_network_forms(text: str, update: bool) -> tuple[bool, bool]:
    """(SERVICE, LOAD) in rdflib's syntax tree of the text; (False, False) if rdflib cannot parse it."""
    try:
        from rdflib.plugins.sparql.parser import parseQuery, parseUpdate
        from rdflib.plugins.sparql.parserutils import CompValue
    except ImportError:  # pragma: no cover - rdflib is a dependency
        return False, False
    names: set[str] = set()
    for parse in (parseUpdate, parseQuery) if update else (parseQuery, parseUpdate):
        try:
            tree = parse(text)
        except Exception:  # noqa: BLE001 - pyparsing's ParseException, RecursionError, ...
            continue
        stack = [tree]
        while stack:
            node = stack.pop()
            if isinstance(node, CompValue):
                names.add(node.name)
                stack.extend(node.values())
            elif isinstance(node, dict):
                stack.extend(node.values())
            elif isinstance(node, (list, tuple)) or type(node).__name__ == "ParseResults":
                stack.extend(node)
        break
    return "ServiceGraphPattern" in names, "Load" in names
