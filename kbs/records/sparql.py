"""SPARQL forms and results: query shape checks, the result table/CSV/JSON, deadlines, graph views."""

from __future__ import annotations

import json
import re
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field

from .errors import QuerySyntaxError, QueryTimeout, ReadOnlyError, ServiceRefusedError, StoreError
from .guard import RDFLIB_CHECK_MAX_CHARS, Shape, shape
from .iris import ACT, OWL, PROV, PU, RDF, RDFS, RUN, RUN_DATA, ST, XSD, run_iri

PREFIXES = {  # predeclared in every query
    "act": ACT,
    "st": ST,
    "pu": PU,
    "run": RUN,
    "prov": PROV,
    "rdf": RDF,
    "rdfs": RDFS,
    "xsd": XSD,
    "owl": OWL,
}


_POS = re.compile(r"error at (\d+):(\d+):\s*(.*)", re.S)


_POS2 = re.compile(r"line (\d+) column (\d+):?\s*(.*)", re.S)


def syntax_error(e: Exception, text: str, update: bool = False) -> QuerySyntaxError:
    """A QuerySyntaxError for pyoxigraph's SyntaxError on `text`, with the best position we have.

    Oxigraph's parser reports the furthest point it reached (often the end of the text);
    rdflib's parser (pyparsing) points at the start of the construct that fails, which is
    closer to the mistake, so its position is used when it also rejects the text.
    """
    msg = str(e.args[0] if e.args else e)
    line = col = None
    detail = msg
    for rx in (_POS, _POS2):
        m = rx.search(msg)
        if m:
            line, col, detail = int(m.group(1)), int(m.group(2)), m.group(3).strip()
            break
    if "Prefix not found" in detail:
        declared = set(PREFIXES) | {m.group(1) for m in re.finditer(r"PREFIX\s+([\w.-]*):", text, re.I)}
        body = _STRIP.sub(lambda m: " " * len(m.group(0)), text)
        for m in re.finditer(r"(?<![\w?$:])([A-Za-z][\w.-]*)?:[\w-]*", body):
            if (m.group(1) or "") not in declared:
                before = text[: m.start()]
                line, col = before.count("\n") + 1, m.start() - (before.rfind("\n") + 1) + 1
                return QuerySyntaxError(
                    f"unknown prefix {(m.group(1) or '')}: (predeclared: {', '.join(p + ':' for p in PREFIXES)})",
                    text,
                    line,
                    col,
                )
        detail = "unknown prefix"
    detail = detail.splitlines()[0] if detail else detail
    if len(detail) > 160:
        detail = detail[:160].rsplit(",", 1)[0] + ", ..."
    try:
        from rdflib.plugins.sparql.parser import parseQuery, parseUpdate

        if len(text) <= RDFLIB_CHECK_MAX_CHARS:  # pure Python: slow on long texts
            (parseUpdate if update else parseQuery)(text)
    except Exception as pe:  # noqa: BLE001 - pyparsing's ParseException and friends
        ln, cl = getattr(pe, "lineno", None), getattr(pe, "col", None)
        if isinstance(ln, int) and isinstance(cl, int):
            near = ""
            src = text.splitlines()[ln - 1] if 0 < ln <= len(text.splitlines()) else ""
            tok = re.match(r"\S+", src[cl - 1 :]) if src else None
            if tok:
                near = f"near {tok.group(0)[:30]!r}: "
            line, col, detail = ln, cl, near + detail
    return QuerySyntaxError(detail, text, line, col)


# ---------------------------------------------------------------------------------------- results
@dataclass
class Result:
    """A query's answer: ``kind`` is "select" (variables, rows of pyoxigraph terms or None),
    "ask" (boolean) or "graph" (triples)."""

    kind: str
    variables: list[str] = field(default_factory=list)
    rows: list[tuple] = field(default_factory=list)
    boolean: bool | None = None
    triples: list = field(default_factory=list)
    note: str = ""

    def __len__(self):
        return len(self.rows) if self.kind == "select" else len(self.triples)

    def values(self) -> list[tuple]:
        """Rows as plain Python values (ints, floats, bools, strings; IRIs as strings)."""
        return [tuple(python_value(t) for t in r) for r in self.rows]

    def column(self, name: str) -> list:
        i = self.variables.index(name)
        return [python_value(r[i]) for r in self.rows]

    # --- SPARQL 1.1 results formats
    def to_json(self) -> dict:
        if self.kind == "ask":
            return {"head": {}, "boolean": bool(self.boolean)}
        bindings = []
        for r in self.rows:
            b = {}
            for v, t in zip(self.variables, r):
                if t is not None:
                    b[v] = term_json(t)
            bindings.append(b)
        return {"head": {"vars": list(self.variables)}, "results": {"bindings": bindings}}

    def serialize(self, fmt: str = "table") -> str:
        """The answer as text: "table" (for people), or a SPARQL 1.1 results format (csv, tsv, json) as
        Oxigraph writes it, byte for byte (`_oxigraph_serialize`); a graph (CONSTRUCT, DESCRIBE) is
        N-Triples whatever ``fmt`` says. Each distinct term is written once by Oxigraph's own
        serializer and the rows are assembled from those cells: ~0.2 s for 80k rows, where the
        results' whole trip through Oxigraph's JSON parser and writer took ~2 s."""
        import pyoxigraph as ox

        if self.kind == "graph":
            return (ox.serialize(self.triples, format=ox.RdfFormat.N_TRIPLES) or b"").decode() if self.triples else ""
        if fmt == "table":
            if self.kind == "ask":
                return "true" if self.boolean else "false"
            return format_table(self.variables, self.rows)
        if fmt not in ("json", "csv", "tsv"):
            raise ValueError(f"unknown results format {fmt!r} (table, csv, tsv, json)")
        if self.kind == "ask":
            return self._oxigraph_serialize(fmt) if fmt == "json" else ("true" if self.boolean else "false")
        cell = _CellWriter(fmt)
        vs = self.variables
        if fmt == "json":
            keys = [json.dumps(v, ensure_ascii=False) + ":" for v in vs]  # (Oxigraph writes UTF-8)
            rows = ["{" + ",".join(k + cell(t) for k, t in zip(keys, r) if t is not None) + "}" for r in self.rows]
            head = (
                '{"head":{"vars":['
                + ",".join(json.dumps(v, ensure_ascii=False) for v in vs)
                + ']},"results":{"bindings":['
            )
            return head + ",".join(rows) + "]}}"
        sep, end = (",", "\r\n") if fmt == "csv" else ("\t", "\n")
        head = sep.join(vs if fmt == "csv" else ["?" + v for v in vs]) + end
        return head + "".join(sep.join("" if t is None else cell(t) for t in r) + end for r in self.rows)

    def _oxigraph_serialize(self, fmt: str) -> str:
        """csv, tsv or json written by Oxigraph from the whole answer (through its JSON results parser):
        what `serialize` gives, the slow way; `_CellWriter` writes each term through it."""
        import pyoxigraph as ox

        data = json.dumps(self.to_json()).encode()
        f = {"csv": ox.QueryResultsFormat.CSV, "tsv": ox.QueryResultsFormat.TSV, "json": ox.QueryResultsFormat.JSON}
        return (
            ox.parse_query_results(data, format=ox.QueryResultsFormat.JSON).serialize(format=f[fmt]) or b""
        ).decode()


class _CellWriter:
    """A term as one cell of a csv, tsv or json answer, as Oxigraph writes it: each distinct term is
    serialized once, as a one-row answer of its own, and its cell cut out of that (the header and the
    row's end are fixed text)."""

    def __init__(self, fmt: str):
        self.fmt = fmt
        self.cache: dict = {}

    def __call__(self, term) -> str:
        text = self.cache.get(term)
        if text is None:
            text = self.cache[term] = self._write(term)
        return text

    def _write(self, term) -> str:
        one = Result("select", ["v"], [(term,)])._oxigraph_serialize(self.fmt)
        frame = {
            "csv": ("v\r\n", "\r\n"),
            "tsv": ("?v\n", "\n"),
            "json": ('{"head":{"vars":["v"]},"results":{"bindings":[{"v":', "}]}}"),
        }
        head, tail = frame[self.fmt]
        if not (one.startswith(head) and one.endswith(tail)):
            raise RuntimeError(f"Oxigraph's {self.fmt} writer framed a one-row answer unexpectedly: {one[:200]!r}")
        return one[len(head) : len(one) - len(tail)]


def term_json(t) -> dict:
    import pyoxigraph as ox

    if isinstance(t, ox.NamedNode):
        return {"type": "uri", "value": t.value}
    if isinstance(t, ox.BlankNode):
        return {"type": "bnode", "value": t.value}
    if isinstance(t, ox.Literal):
        d = {"type": "literal", "value": t.value}
        if t.language:
            d["xml:lang"] = t.language
        elif t.datatype.value != XSD + "string":
            d["datatype"] = t.datatype.value
        return d
    return {"type": "literal", "value": str(t)}


_INTS = {
    XSD + x
    for x in (
        "integer",
        "int",
        "long",
        "short",
        "byte",
        "nonNegativeInteger",
        "positiveInteger",
        "negativeInteger",
        "nonPositiveInteger",
        "unsignedInt",
        "unsignedLong",
    )
}


def python_value(t):
    import pyoxigraph as ox

    if t is None:
        return None
    if isinstance(t, ox.Literal):
        dt = t.datatype.value
        try:
            if dt in _INTS:
                return int(t.value)
            if dt in (XSD + "double", XSD + "float", XSD + "decimal"):
                v = t.value
                return float({"INF": "inf", "-INF": "-inf", "NaN": "nan"}.get(v, v))
            if dt == XSD + "boolean":
                return t.value in ("true", "1")
        except ValueError:
            pass
        return t.value
    return t.value


def short(t) -> str:
    import pyoxigraph as ox

    if t is None:
        return ""
    if isinstance(t, ox.NamedNode):
        v = t.value
        for p, ns in PREFIXES.items():
            if v.startswith(ns) and re.fullmatch(r"[A-Za-z_][\w.-]*", v[len(ns) :] or "-"):
                return f"{p}:{v[len(ns) :]}"
        if v.startswith(RUN_DATA):
            return "<…/" + v[len(RUN_DATA) :] + ">"
        return f"<{v}>"
    if isinstance(t, ox.BlankNode):
        return f"_:{t.value}"
    if isinstance(t, ox.Literal):
        if t.language:
            return f"{t.value}@{t.language}"
        return t.value
    return str(t)


def format_table(variables: Sequence[str], rows: Sequence[tuple]) -> str:
    cells = [[short(x) for x in r] for r in rows]
    head = [f"?{v}" for v in variables]
    widths = [max([len(h)] + [len(c[i]) for c in cells]) for i, h in enumerate(head)]
    line = lambda r: "  ".join(x.ljust(w) for x, w in zip(r, widths)).rstrip()  # noqa: E731
    out = [line(head), "  ".join("-" * w for w in widths)] + [line(c) for c in cells]
    out.append(f"({len(rows)} row{'s' if len(rows) != 1 else ''})")
    return "\n".join(out)


# ---------------------------------------------------------------------------------------- query text
_STRIP = re.compile(
    r'"""[\s\S]*?"""|\'\'\'[\s\S]*?\'\'\'|"(?:[^"\\\n]|\\.)*"|\'(?:[^\'\\\n]|\\.)*\'|<[^<>"\s{}|^`\\]*>|#[^\n]*'
)


_GLOBAL = re.compile(
    r"\b(GROUP\s+BY|ORDER\s+BY|LIMIT|OFFSET|DISTINCT|REDUCED|HAVING|COUNT|SUM|AVG|MIN|MAX|SAMPLE|"
    r"GROUP_CONCAT)\b",
    re.I,
)


def is_per_run(sparql: str) -> bool:
    """True if the query's solutions can be computed run by run and concatenated (see module doc)."""
    body = _STRIP.sub(" ", sparql)
    return not _GLOBAL.search(body)


def _query_form(sparql: str) -> str:
    """select | ask | graph | update, from the text's first keyword (`kbs.records.guard`); runs nothing."""
    return shape(sparql).form


def check_sparql(sparql: str, *, allow_service: bool = False, update: bool = False) -> Shape:
    """The text's `Shape`, after refusing what it may not do: a text too long or too deeply nested
    (QueryTooLargeError), SERVICE or LOAD unless `allow_service` (ServiceRefusedError), an update
    where a query is expected (ReadOnlyError). Runs nothing, so nothing reaches the network."""
    sh = shape(sparql)
    if sh.load and not allow_service:
        raise ServiceRefusedError(
            "this SPARQL Update uses LOAD, which fetches a document over the network; refused unless "
            "asked: `kbs query --allow-update --allow-service` (update(..., allow_service=True))"
        )
    if sh.service and not allow_service:
        raise ServiceRefusedError(
            "this SPARQL uses SERVICE, which sends the query to another endpoint over the network; "
            "refused unless asked: `kbs query --allow-service` (query(..., allow_service=True))"
        )
    if sh.form == "update" and not update:
        raise ReadOnlyError(
            "this is a SPARQL Update, and queries are read-only; refused unless asked: `kbs query --allow-update` "
            "(update(...) in Python)"
        )
    return sh


def _local_syntax_check(sparql: str, sh: Shape) -> None:
    """Parse the text with Oxigraph (line and column of a mistake) before sending it to an endpoint:
    evaluated on an empty in-memory store, so only for a text without SERVICE or LOAD."""
    import pyoxigraph as ox

    if sh.service or sh.load:
        return
    try:
        if sh.form == "update":
            ox.Store().update(sparql, prefixes=PREFIXES)
        else:
            ox.Store().query(sparql, prefixes=PREFIXES)
    except SyntaxError as e:
        raise syntax_error(e, sparql, update=sh.form == "update") from None
    except Exception:  # noqa: BLE001 - an evaluation error: the endpoint will say it again
        pass


def _execute(store, sparql: str, **kw) -> Result:
    """store.query(...) materialized; Oxigraph's SyntaxError and OSError as our errors.

    The error is raised once the answer's iterator is gone: pyoxigraph's solutions belong to the
    thread that made them, and one kept alive by the error's traceback, then dropped on another
    thread (the command's), printed a stray RuntimeError after the error message."""
    try:
        r = store.query(sparql, prefixes=PREFIXES, **kw)
    except SyntaxError as e:
        raise syntax_error(e, sparql) from None
    except OSError as e:
        failed = str(e)
    else:
        try:
            return _materialize(r)
        except OSError as e:
            failed = str(e)
        del r  # (here, on this thread; the OSError and its traceback are gone with the except block)
    raise StoreError(f"the query failed: {failed}")


def _materialize(r) -> Result:
    import pyoxigraph as ox

    if isinstance(r, ox.QuerySolutions):
        vs = [v.value for v in r.variables]
        rows = [tuple(s) for s in r]  # a solution iterates over its values in variable order (None: unbound)
        return Result("select", vs, rows)
    if isinstance(r, ox.QueryBoolean):
        return Result("ask", boolean=bool(r))
    return Result("graph", triples=list(r))


def _with_deadline(fn, timeout: float | None, what: str):
    """Run fn() (which releases the GIL in pyoxigraph) with a wall-clock limit."""
    if timeout is None:
        return fn()
    box: dict = {}

    def work():
        try:
            box["v"] = fn()
        except BaseException as e:  # noqa: BLE001 - re-raised in the caller
            box["e"] = e

    th = threading.Thread(target=work, name="kbs-query", daemon=True)
    th.start()
    th.join(timeout)
    if th.is_alive():
        raise QueryTimeout(f"{what} did not finish within {timeout:g} s (--timeout)")
    if "e" in box:
        raise box["e"]
    return box["v"]


def _delete_episode_update(run: str, episode: int, in_graph: bool = True) -> str:
    """Delete what a recording of this episode left: the episode, its steps, their decisions and
    captures, the decisions' attended entities and the steps' guidance marks (shared individuals stay:
    other episodes use them; so do the guides). A mark left behind would lend its cell and guide to the
    new recording's mark of the same IRI (``e5/t0/mark0``). `in_graph=False`: the run is the store's
    default graph (an embedded run store)."""
    g = run_iri(run)
    e = f"{g}/e{int(episode)}"
    body = (
        f"{{ BIND(<{e}> AS ?s) ?s ?p ?o }} UNION {{ ?s run:inEpisode <{e}> . ?s ?p ?o }} UNION "
        f"{{ ?t run:inEpisode <{e}> . ?s run:inStep ?t . ?s ?p ?o }} UNION "
        f"{{ ?t run:inEpisode <{e}> . ?d run:inStep ?t . ?d run:observes ?s . ?s ?p ?o }} UNION "
        f"{{ ?t run:inEpisode <{e}> . ?t run:guidanceMark ?s . ?s ?p ?o }}"
    )
    if not in_graph:
        return f"DELETE {{ ?s ?p ?o }} WHERE {{ {body} }}"
    return f"DELETE {{ GRAPH <{g}> {{ ?s ?p ?o }} }} WHERE {{ GRAPH <{g}> {{ {body} }} }}"


_NOT_KEYWORDS = re.compile(
    r'"""[\s\S]*?"""|\'\'\'[\s\S]*?\'\'\'|"(?:[^"\\\n]|\\.)*"|\'(?:[^\'\\\n]|\\.)*\''
    r'|<[^<>"{}|^`\\\s]*>|#[^\n]*'
    r"|[?$]\w+|[A-Za-z_][\w.-]*:[\w.:%-]*|:[\w.:%-]+"
)  # and variables, prefixed names


_GRAPH_WORDS = re.compile(r"\b(GRAPH|FROM|USING|WITH)\b", re.I)


def mentions_graphs(sparql: str) -> bool:
    """Whether a query or update names graphs (the keywords GRAPH, FROM, USING or WITH; not inside
    strings, IRIs, comments, variable names such as ?from, or prefixed names such as ex:graph)."""
    return bool(_GRAPH_WORDS.search(_NOT_KEYWORDS.sub(" ", sparql)))


def _fmt(format: str):
    import pyoxigraph as ox

    f = format.lower().replace("-", "")
    if f in ("nquads", "nq"):
        return ox.RdfFormat.N_QUADS
    if f in ("trig",):
        return ox.RdfFormat.TRIG
    raise ValueError(f"unknown export format {format!r}: nquads or trig")


_TOKEN = re.compile(
    r'(?P<skip>"""[\s\S]*?"""|\'\'\'[\s\S]*?\'\'\'|"(?:[^"\\\n]|\\.)*"|\'(?:[^\'\\\n]|\\.)*\'|#[^\n]*)'
    r'|(?P<iri><[^<>"{}|^`\\\s]*>)|(?P<var>[?$]\w+)|(?P<pname>(?:[A-Za-z_][\w.-]*)?:[\w.:%-]*)'
    r"|(?P<word>[A-Za-z_]\w*)|(?P<brace>[{}])|(?P<other>\S)"
)


def graph_free(sparql: str, graph: str) -> str | None:
    """The query with every ``GRAPH <graph> { P }`` written ``{ P }`` and every ``GRAPH ?g { P }``
    written ``{ { P } VALUES ?g { <graph> } }``: the same answers on a store that holds the graph as
    its default graph and no named graph (an embedded run store, `LocalRunStore`), without copying
    the run into a named graph first. ``GRAPH`` naming another IRI is kept (no such graph: no
    solutions, as before). None when the text is not such a query: a dataset clause (FROM), SERVICE,
    BASE, a relative or escaped graph IRI, an unknown prefix, or braces that do not balance."""
    toks = [
        (m.lastgroup, m.group(), m.start(), m.end())
        for m in _TOKEN.finditer(sparql)
        if m.lastgroup != "skip"  # strings and comments are kept as they are, never rewritten
    ]
    words = {t[1].upper() for t in toks if t[0] == "word"}
    if words & {"FROM", "SERVICE", "BASE", "WITH", "USING", "INSERT", "DELETE", "LOAD", "CLEAR", "DROP", "CREATE"}:
        return None
    prefixes = dict(PREFIXES)
    for i, (kind, text, _, _) in enumerate(toks[:-2]):
        if kind == "word" and text.upper() == "PREFIX" and toks[i + 1][0] == "pname" and toks[i + 2][0] == "iri":
            prefixes[toks[i + 1][1].rstrip(":")] = toks[i + 2][1][1:-1]
    edits: list[tuple[int, int, str]] = []  # (start, end, replacement) of the original text
    for i, (kind, text, start, _) in enumerate(toks):
        if kind != "word" or text.upper() != "GRAPH":
            continue
        if i + 2 >= len(toks) or toks[i + 2][1] != "{":
            return None
        gk, gt, _, _ = toks[i + 1]
        if gk == "pname":
            pre, _, local = gt.partition(":")
            if pre not in prefixes or "\\" in local or "%" in local:
                return None
            gt, gk = f"<{prefixes[pre]}{local}>", "iri"
        if gk == "iri" and (not re.match(r"<[A-Za-z][\w+.-]*:", gt) or "\\" in gt):
            return None
        depth, j = 0, i + 2
        for j in range(i + 2, len(toks)):
            if toks[j][0] == "brace":
                depth += 1 if toks[j][1] == "{" else -1
                if depth == 0:
                    break
        if depth != 0:
            return None
        open_end, close_start = toks[i + 2][3], toks[j][2]
        if gk == "var":
            edits.append((start, open_end, "{ {"))
            edits.append((close_start, close_start, f"}} VALUES {gt} {{ <{graph}> }} "))
        elif gk == "iri" and gt[1:-1] == graph:
            edits.append((start, open_end, "{"))
        elif gk != "iri":
            return None
    out, pos = [], 0
    for s, e, r in sorted(edits, key=lambda x: (x[0], x[1])):
        out.append(sparql[pos:s])
        out.append(r)
        pos = e
    out.append(sparql[pos:])
    return "".join(out)
