"""Load the ontology files into an owlready2 world and run HermiT on them, with clear errors.

Nothing is fetched from the internet: every owl:imports must name an ontology whose file is
in the same directory. Files are checked as XML first, so a malformed file is reported with
its line and column rather than as a parser stack trace.
"""

from __future__ import annotations

import hashlib
import math
import os
import re
import shutil
import subprocess
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

from . import vocab
from .errors import (
    InconsistentOntologyError,
    OntologyError,
    OntologyImportError,
    OntologySyntaxError,
    ReasonerUnavailableError,
    WrongValueError,
)

RDF_NS, OWL_NS, XSD_NS = vocab.RDF_IRI, vocab.OWL_IRI, vocab.XSD_IRI

# our namespaces, from the generated closed vocabulary (plain strings: no rdflib import)
ACT, ST, PU = vocab.ACT_IRI, vocab.ST_IRI, vocab.PU_IRI

#: The ontology HermiT's inferences are written into (`reason`): what is not in it was told by the files.
INFERENCES = "http://kbs.invalid/inferences#"


def default_ontology_dir() -> Path:
    """$KBS_ONTOLOGIES, else ./ontologies if it exists, else the ontologies shipped beside the package."""
    env = os.environ.get("KBS_ONTOLOGIES")
    if env:
        return Path(env)
    here = Path("ontologies")
    if ontology_files_in(here):
        return here
    from .data import shipped_ontology_dir

    return shipped_ontology_dir()


#: The file name endings kbs reads as ontologies (whatever the ending, the syntax is read from the content).
ONTOLOGY_SUFFIXES = (".owl", ".rdf", ".owx", ".ttl", ".nt")

#: The syntaxes kbs loads, by the name `read_header` gives them.
SYNTAX_NAMES = {"rdfxml": "RDF/XML", "owlxml": "OWL/XML", "turtle": "Turtle", "ntriples": "N-Triples"}


@dataclass
class OntologyFile:
    path: Path
    iri: str  #: the owl:Ontology IRI (no trailing '#')
    imports: list[str] = field(default_factory=list)
    data: bytes = b""  #: what owlready2 parses (Turtle converted to N-Triples)
    syntax: str = "rdfxml"  #: the file's own syntax: a key of SYNTAX_NAMES
    load_format: str = "rdfxml"  #: owlready2's name of the format of `data`


def ontology_files_in(directory: str | os.PathLike) -> list[Path]:
    """The files of `directory` kbs reads as ontologies (by ONTOLOGY_SUFFIXES), sorted; [] if it is not a directory."""
    d = Path(directory)
    if not d.is_dir():
        return []
    return sorted(f for f in d.iterdir() if f.suffix.lower() in ONTOLOGY_SUFFIXES and f.is_file())


def find_files(path: str | os.PathLike | None = None) -> list[Path]:
    """The ontology files of a directory (or one file), sorted by name: every ``.owl``, ``.rdf``,
    ``.owx``, ``.ttl`` and ``.nt`` file (two files defining one ontology are refused by `load_world`)."""
    p = Path(path) if path is not None else default_ontology_dir()
    if p.is_file():
        return [p]
    if not p.is_dir():
        raise OntologyError(
            f"no ontology directory or file at {p}",
            hint="pass the directory holding action.owl, state.owl and pursuit.owl (default: ./ontologies)",
        )
    files = ontology_files_in(p)
    if not files:
        raise OntologyError(
            f"no ontology files ({', '.join('*' + x for x in ONTOLOGY_SUFFIXES)}) in {p}",
            file=str(p),
            hint="the directory must hold the ontologies, saved from Protégé (RDF/XML .owl is what kbs ships)",
        )
    return files


def content_hash(files: list[Path], salt: str = "") -> str:
    h = hashlib.sha256(salt.encode())
    for f in sorted(files, key=lambda x: x.name):
        h.update(f.name.encode() + b"\0")
        h.update(f.read_bytes())
        h.update(b"\0")
    return h.hexdigest()


def sniff_syntax(data: bytes) -> str:
    """The syntax of an ontology file from its content, whatever its name ends in.

    "xml" (RDF/XML or OWL/XML: the root element decides), "turtle", "ntriples", "functional" (OWL
    functional syntax), "manchester" (Manchester syntax), or "unknown".
    """
    text = data.lstrip(b"\xef\xbb\xbf").decode("utf-8", errors="replace")
    lines = [ln.strip() for ln in text.splitlines()]
    lines = [ln for ln in lines if ln and not ln.startswith("#")]
    if not lines:
        return "unknown"
    first = lines[0]
    if first.startswith("<") and not re.match(r"<[^>\s]*>\s", first):  # an element, not an N-Triples <iri>
        return "xml"
    if re.match(r"(Prefix|Ontology|Import|Declaration)\(", first):
        return "functional"
    if re.match(r"(Prefix|Ontology|Class|ObjectProperty|DataProperty|Individual):", first):
        return "manchester"
    if re.match(r"(@prefix|@base)\b", first) or re.match(r"(PREFIX|BASE)\b", first, re.IGNORECASE):
        return "turtle"
    nt = re.compile(r'^(<[^>]*>|_:\S+)\s+<[^>]*>\s+(<[^>]*>|_:\S+|".*"(\^\^<[^>]*>|@[\w-]+)?)\s*\.$')
    if all(nt.match(ln) for ln in lines):
        return "ntriples"
    return "turtle"  # Turtle need not declare a prefix; rdflib says where it is wrong if it is not Turtle


def _xml_error(path: Path, data: bytes, e: ET.ParseError) -> OntologySyntaxError:
    """The error for malformed XML, at the line where the mistake is.

    Expat reports where it noticed the mistake: for an element left unclosed (a deleted
    ``</rdfs:label>``) that is the closing tag of the element around it, on a later line. The start
    tag left open is found by replaying the parse up to the error.
    """
    import xml.parsers.expat

    line, col = e.position
    msg = str(e.msg) if hasattr(e, "msg") else str(e)
    msg = re.sub(r": line \d+, column \d+$", "", msg)
    hint = "fix the XML at that line (an unclosed tag, a stray character), or re-save the file from Protégé"
    if msg.startswith("mismatched tag"):
        parser = xml.parsers.expat.ParserCreate()
        stack: list[tuple[str, int, int]] = []
        parser.StartElementHandler = lambda name, attrs: stack.append(
            (name, parser.CurrentLineNumber, parser.CurrentColumnNumber)
        )
        parser.EndElementHandler = lambda name: stack.pop() if stack else None
        try:
            parser.Parse(data, True)
        except xml.parsers.expat.ExpatError:
            pass
        if stack:
            name, sline, scol = stack[-1]
            lines = data.decode("utf-8", errors="replace").splitlines()
            closing = lines[line - 1][col:].split(">")[0] + ">" if line <= len(lines) else "a closing tag"
            return OntologySyntaxError(
                f"malformed XML: <{name}> is not closed (the next closing tag, {closing.strip()} at line {line}, "
                "belongs to an element around it)",
                file=str(path),
                line=sline,
                column=scol + 1,
                hint=f"close <{name}> with </{name}> on that line, or re-save the file from Protégé",
            )
    return OntologySyntaxError(f"malformed XML: {msg}", file=str(path), line=line, column=col + 1, hint=hint)


_LEXICAL = {  # the lexical forms XML Schema allows (surrounding white space is collapsed)
    "integer": r"[+-]?\d+",
    "int": r"[+-]?\d+",
    "long": r"[+-]?\d+",
    "short": r"[+-]?\d+",
    "positiveInteger": r"\+?0*[1-9]\d*",
    "nonNegativeInteger": r"\+?\d+|-0+",
    "negativeInteger": r"-0*[1-9]\d*",
    "nonPositiveInteger": r"-\d+|\+?0+",
    "decimal": r"[+-]?(\d+(\.\d*)?|\.\d+)",
    "double": r"[+-]?(\d+(\.\d*)?|\.\d+)([eE][+-]?\d+)?|[+-]?INF|NaN",
    "float": r"[+-]?(\d+(\.\d*)?|\.\d+)([eE][+-]?\d+)?|[+-]?INF|NaN",
    "boolean": r"true|false|1|0",
}


_REAL = ("decimal", "double", "float")  # the kinds whose lexical forms may name a value beyond any float


def _check_typed_literals(path: Path, root, data: bytes) -> None:
    """Refuse an RDF/XML numeric or boolean literal whose text is not of its datatype (``stepLimit``
    "a hundred" as xsd:positiveInteger), naming the file, line, property and datatype: owlready2's
    parser would print its own traceback and report only a line and column of "???". Read from the
    parsed tree (comments and processing instructions skipped, character references and the DTD's
    entities such as ``&xsd;`` expanded, ``rdf:parseType="Literal"`` content left alone)."""
    datatype, parse_type = f"{{{RDF_NS}}}datatype", f"{{{RDF_NS}}}parseType"

    def walk(el):
        if el.get(parse_type) == "Literal":
            return
        kind = el.get(datatype, "")
        if kind.startswith(XSD_NS) and len(el) == 0:
            kind = kind[len(XSD_NS) :]
            pattern = _LEXICAL.get(kind)
            text = (el.text or "").strip()
            if pattern is not None and not re.fullmatch(pattern, text):
                wrong, want = (
                    f"not an xsd:{kind}",
                    f"an xsd:{kind} value (in Protégé: the literal's value and datatype)",
                )
            elif kind in _REAL and not math.isfinite(float(text)):
                # lexically an xsd:double, but no reward or limit: owlready2 fails on NaN with a traceback and
                # writes INF as "inf", which HermiT refuses as malformed (seen as Java failing, exit 8)
                wrong, want = "not a finite number", "a finite value (in Protégé: the literal's value)"
            else:
                return  # a well-formed literal (a leaf: nothing below it to walk)
            prop = el.tag.rpartition("}")[2]
            raise WrongValueError(
                f"{prop} is {text!r}, which is {wrong}",
                file=str(path),
                line=_line_of_element(data, prop, text),
                term=prop,
                hint=f"give {prop} {want}",
            )
        for child in el:
            walk(child)

    walk(root)


def _line_of_element(data: bytes, local_name: str, text: str) -> int | None:
    """The line of the first ``<prefix:local_name ...>text<`` in the file, if it is written that plainly."""
    m = re.search(
        rb"<(?:[\w.-]+:)?" + re.escape(local_name.encode()) + rb"\b[^<>]*>\s*" + re.escape(text.encode()) + rb"\s*<",
        data,
    )
    return data.count(b"\n", 0, m.start()) + 1 if m else None


def _line_of_value(data: bytes, text: str) -> int | None:
    """The line of the first ``"text"`` in the file (a Turtle or N-Triples literal)."""
    m = re.search(rb'"' + re.escape(text.encode()) + rb'"', data, re.IGNORECASE)
    return data.count(b"\n", 0, m.start()) + 1 if m else None


def _rdf_graph_header(path: Path, data: bytes, syntax: str) -> OntologyFile:
    """Read a Turtle or N-Triples file with rdflib: its ontology IRI and imports, and N-Triples for owlready2."""
    import rdflib
    from rdflib.namespace import OWL, RDF

    name = SYNTAX_NAMES[syntax]
    g = rdflib.Graph()
    try:
        g.parse(
            data=data.decode("utf-8"), format="turtle" if syntax == "turtle" else "nt", publicID=path.resolve().as_uri()
        )  # (as_uri needs an absolute path)
    except Exception as e:  # rdflib's parser errors: BadSyntax, ParserError, ...
        text = str(e)
        m = re.search(r"line (\d+)", text)
        raise OntologySyntaxError(
            f"the file reads as {name} (kbs found no XML in it), and rdflib cannot parse it: "
            f"{' '.join(text.split())[:400]}",
            file=str(path),
            line=int(m.group(1)) if m else None,
            hint=f"fix the {name} at that line, or save the ontology from Protégé as RDF/XML "
            "(File > Save as > RDF/XML Syntax)",
        ) from None
    ontos = sorted(str(o) for o in g.subjects(RDF.type, OWL.Ontology))
    if len(ontos) != 1:
        raise OntologyError(
            f"the {name} file declares {len(ontos)} ontologies (subjects of rdf:type owl:Ontology), not one"
            + (f": {', '.join(ontos)}" if ontos else ""),
            file=str(path),
            hint="every file must declare its one ontology IRI (Protégé does this on save)",
        )
    for _s, p, o in g:  # as _check_typed_literals does for RDF/XML
        kind = str(getattr(o, "datatype", None) or "")[len(XSD_NS) :]
        if isinstance(o, rdflib.Literal) and kind in _REAL:
            try:
                finite = math.isfinite(float(str(o)))  # rdflib writes NaN as 'nan'
            except ValueError:
                continue  # not a number at all: owlready2 and HermiT say so
            if not finite:
                prop = str(p).rpartition("#")[2]
                raise WrongValueError(
                    f"{prop} is {str(o)!r}, which is not a finite number",
                    file=str(path),
                    line=_line_of_value(data, str(o)),
                    term=prop,
                    hint=f"give {prop} a finite value (in Protégé: the literal's value)",
                )
    iri = ontos[0]
    imports = sorted(str(o).rstrip("#") for o in g.objects(rdflib.URIRef(iri), OWL.imports))
    nt = g.serialize(format="nt", encoding="utf-8")
    return OntologyFile(path=path, iri=iri.rstrip("#"), imports=imports, data=nt, syntax=syntax, load_format="ntriples")


def read_header(path: Path) -> OntologyFile:
    """Read the file's syntax from its content (RDF/XML, OWL/XML, Turtle, N-Triples; others are refused by name)
    and its ontology IRI and imports; malformed XML is reported with its line and column."""
    data = path.read_bytes()
    syntax = sniff_syntax(data)
    if syntax in ("functional", "manchester"):
        name = "OWL functional syntax" if syntax == "functional" else "Manchester syntax"
        raise OntologySyntaxError(
            f"the file is in {name}, which kbs does not read (it reads RDF/XML, OWL/XML, Turtle and N-Triples)",
            file=str(path),
            line=1,
            hint="in Protégé: File > Save as..., choose RDF/XML Syntax (or Turtle or OWL/XML)",
        )
    if syntax in ("turtle", "ntriples"):
        return _rdf_graph_header(path, data, syntax)
    if syntax == "unknown":
        raise OntologySyntaxError(
            "the file is empty", file=str(path), hint="save the ontology from Protégé in the RDF/XML format"
        )
    try:
        root = ET.fromstring(data)
    except ET.ParseError as e:
        raise _xml_error(path, data, e) from None
    _check_typed_literals(path, root, data)
    if root.tag == f"{{{OWL_NS}}}Ontology":  # OWL/XML: owlready2 reads it
        iri = (root.get("ontologyIRI") or "").rstrip("#")
        if not iri:
            raise OntologyError(
                "the OWL/XML file's Ontology element has no ontologyIRI",
                file=str(path),
                line=1,
                hint="every file must declare its ontology IRI (Protégé does this on save)",
            )
        imports = [(e.text or "").strip().rstrip("#") for e in root.findall(f"{{{OWL_NS}}}Import")]
        return OntologyFile(path=path, iri=iri, imports=imports, data=data, syntax="owlxml", load_format="owlxml")
    if root.tag != f"{{{RDF_NS}}}RDF":
        raise OntologySyntaxError(
            f"not an RDF/XML or OWL/XML document: the root element is {root.tag}, expected rdf:RDF "
            f"(RDF/XML) or owl:Ontology (OWL/XML)",
            file=str(path),
            line=1,
            hint="save the ontology from Protégé in the RDF/XML format",
        )
    onto = root.find(f"{{{OWL_NS}}}Ontology")
    if onto is None:
        raise OntologyError(
            "no owl:Ontology header in the file",
            file=str(path),
            hint="every file must declare its ontology IRI (Protégé does this on save)",
        )
    iri = onto.get(f"{{{RDF_NS}}}about", "").rstrip("#")
    imports = [e.get(f"{{{RDF_NS}}}resource", "").rstrip("#") for e in onto.findall(f"{{{OWL_NS}}}imports")]
    return OntologyFile(path=path, iri=iri, imports=imports, data=data)


def load_order(headers: list[OntologyFile]) -> list[OntologyFile]:
    """Imported ontologies before those importing them; every import must be one of the files."""
    by_iri = {h.iri: h for h in headers}
    for h in headers:
        for imp in h.imports:
            if imp not in by_iri:
                raise OntologyImportError(
                    f"owl:imports <{imp}> is not one of the ontology files here "
                    f"({', '.join(sorted(by_iri)) or 'none'})",
                    file=str(h.path),
                    line=line_of(h.path, imp),
                    term=imp,
                    hint="kbs never fetches ontologies from the internet: put the imported ontology's .owl "
                    "file in the same directory, or remove the import",
                )
    order: list[OntologyFile] = []
    seen: set[str] = set()

    def visit(h: OntologyFile, stack: tuple[str, ...] = ()):
        if h.iri in seen:
            return
        if h.iri in stack:
            return  # cyclic imports are legal in OWL; load in any order
        for imp in h.imports:
            visit(by_iri[imp], stack + (h.iri,))
        seen.add(h.iri)
        order.append(h)

    for h in headers:
        visit(h)
    return order


def defining_element(lines: list[str], iri: str) -> int | None:
    """The 0-based index of the line whose rdf:about element defines `iri` (full IRI or ``#local``):
    one that holds the term's axioms before a bare mention of it (``<rdf:Description
    rdf:about="#ConflictBlockedOption"/>`` in pu:IllegalOption's union, above the rule's own
    definition); None if no element is about it."""
    local = re.split(r"[#/]", iri)[-1]
    about = [i for i, text in enumerate(lines) if "rdf:about" in text and (f'"{iri}"' in text or f'#{local}"' in text)]
    return next((i for i in about if not lines[i].rstrip().endswith("/>")), about[0] if about else None)


def line_of(path: Path, term_or_iri: str) -> int | None:
    """The first line of `path` that defines (rdf:about) or mentions the term, for error messages.

    An element that holds the term's axioms comes before a bare mention of it (``<rdf:Description
    rdf:about="#ConflictBlockedOption"/>`` in pu:IllegalOption's union, above the rule's own definition)."""
    local = re.split(r"[#/]", term_or_iri)[-1]
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError:
        return None
    found = defining_element(lines, term_or_iri)
    if found is not None:
        return found + 1
    for i, line in enumerate(lines, 1):
        if local and local in line:
            return i
    return None


def java_executable() -> str:
    """The java binary owlready2 will run HermiT with, or a clear error if there is none."""
    import owlready2

    java = os.environ.get("KBS_JAVA") or owlready2.JAVA_EXE
    found = shutil.which(java) if not os.path.isabs(java) else (java if os.path.exists(java) else None)
    if not found:
        raise ReasonerUnavailableError(
            "the HermiT reasoner needs Java, and no 'java' executable was found "
            f"(looked for {java!r}). Reasoning runs when the ontologies change (a cold compile), for "
            "`kbs ontology check` and for verification; a warm start from the cache does not need Java. "
            "Install a Java runtime (Debian: apt-get install openjdk-17-jre-headless) or set KBS_JAVA "
            "to the java binary."
        )
    try:
        subprocess.run([found, "-version"], capture_output=True, timeout=30, check=True)
    except (OSError, subprocess.SubprocessError) as e:
        raise ReasonerUnavailableError(
            f"Java at {found} does not run ({e}); HermiT needs a working Java runtime"
        ) from None
    owlready2.JAVA_EXE = found
    return found


def load_world(files: list[Path]):
    """A fresh owlready2 World holding the files' ontologies (not yet reasoned)."""
    import owlready2

    headers = [read_header(f) for f in files]
    by_iri: dict[str, list[OntologyFile]] = {}
    for h in headers:
        by_iri.setdefault(h.iri, []).append(h)
    for iri, same in by_iri.items():
        if len(same) > 1:
            paths = [str(h.path) for h in same]
            raise OntologyError(
                f"{len(same)} files define the ontology <{iri}>: {' and '.join(paths)}; kbs loads every "
                f"{'/'.join(ONTOLOGY_SUFFIXES)} file of the folder and cannot tell which one you mean",
                file=paths[-1],
                term=iri,
                hint="keep one of them in the folder (move the other away, e.g. an old pursuit.owl beside a new "
                "pursuit.ttl)",
            )
    world = owlready2.World()
    for h in load_order(headers):
        onto = world.get_ontology(h.iri + "#")
        try:
            import io

            onto.load(fileobj=io.BytesIO(h.data), reload=True, format=h.load_format)
        except OntologyError:
            raise
        except Exception as e:  # owlready2's parser errors carry no position; name the file at least
            raise OntologySyntaxError(
                f"owlready2 could not parse the file: {e}",
                file=str(h.path),
                hint="open it in Protégé, which shows where the RDF/XML is wrong, and re-save it",
            ) from None
    world._kbs_files = {h.iri: h.path for h in headers}
    return world


def file_of(world, entity) -> Path | None:
    """The file that defines an owlready2 entity (by its namespace's ontology)."""
    files = getattr(world, "_kbs_files", {})
    iri = entity.iri if hasattr(entity, "iri") else str(entity)
    for onto_iri, path in files.items():
        if iri.startswith(onto_iri + "#") or iri.startswith(onto_iri + "/"):
            return path
    return None


def reason(world) -> None:
    """Run HermiT once over the world (class hierarchy and individuals' types); raise on inconsistency."""
    import owlready2

    java_executable()
    try:
        with world.get_ontology(INFERENCES):
            owlready2.sync_reasoner_hermit(world, infer_property_values=False, debug=0)
    except owlready2.OwlReadyInconsistentOntologyError:
        raise InconsistentOntologyError(
            "HermiT found the ontologies inconsistent: no interpretation satisfies all axioms "
            "(typically an individual asserted to be in two disjoint classes, a functional property "
            "given two different values, or a cardinality restriction violated)",
            hint="`kbs ontology check` names a minimal set of axioms that causes it (as Protégé's "
            "'Explain inconsistency' does), each with its file and line",
        ) from None
    except owlready2.OwlReadyJavaError as e:
        raise ReasonerUnavailableError(f"HermiT failed to run under Java: {str(e).strip()[:2000]}") from None
    bad = [c for c in world.inconsistent_classes() if c is not owlready2.Nothing]
    if bad:
        bad = sorted(bad, key=lambda c: c.name)
        names = [c.name for c in bad]
        first = bad[0]
        path = file_of(world, first)
        raise InconsistentOntologyError(
            f"HermiT found unsatisfiable classes (no individual can belong to them): {', '.join(names)}",
            unsatisfiable=names,
            unsatisfiable_iris=[c.iri for c in bad],
            file=str(path) if path else None,
            line=line_of(path, first.iri) if path else None,
            term=first.name,
            hint="a class equivalent to owl:Nothing usually sits below two disjoint classes; "
            "`kbs ontology check` names a minimal set of axioms that causes it, each with its file and line",
        )


def check_datatypes(world) -> None:
    """Every data value has its property's declared range type, checked before the reasoner runs.

    HermiT would only say "inconsistent" about a string where an integer belongs; this names
    the individual, the property, the value and the line instead.
    """
    import decimal

    from .errors import WrongValueError

    numeric = (int, float, decimal.Decimal)
    for prop in world.data_properties():
        kinds = [r for r in prop.range if isinstance(r, type)]
        if not kinds:
            continue
        for subj, value in prop.get_relations():
            ok = False
            for k in kinds:
                if k is bool:
                    ok |= isinstance(value, bool)
                elif k in (float, decimal.Decimal):
                    ok |= isinstance(value, numeric) and not isinstance(value, bool)
                else:
                    ok |= isinstance(value, k) and not (k is int and isinstance(value, bool))
            if not ok:
                path = file_of(world, subj)
                want = " or ".join(f"xsd:{_XSD_NAME.get(k, k.__name__)}" for k in kinds)
                raise WrongValueError(
                    f"{subj.name}.{prop.name} is {value!r} ({type(value).__name__}); its range is {want}",
                    file=str(path) if path else None,
                    line=line_of(path, subj.iri) if path else None,
                    term=f"{subj.name}.{prop.name}",
                    hint=f"give {prop.name} a literal of type {want} (in Protégé: the datatype of the value)",
                )


_XSD_NAME = {int: "integer", float: "decimal", str: "string", bool: "boolean"}


# ---------------------------------------------------------------------------- pre-checks before HermiT
def precheck(world) -> None:
    """The cheap checks that name the cause of what HermiT would only call "inconsistent".

    A data value of the wrong type (`check_datatypes`), a functional data property given two
    values (`check_functional`), an individual asserted in two disjoint classes
    (`check_disjoint_types`). Each raises with the individual, the property or classes, the values
    and the file and line.
    """
    check_datatypes(world)
    check_functional(world)
    check_disjoint_types(world)


def _value_key(v) -> tuple:
    import decimal

    if isinstance(v, bool):
        return ("boolean", v)
    if isinstance(v, (int, float, decimal.Decimal)):
        return ("number", float(v))  # 100 and 100.0 are one value (xsd:integer is derived from xsd:decimal)
    return (type(v).__name__, str(v), str(getattr(v, "lang", "")))


def _loaded_files(world) -> list[Path]:
    return list(getattr(world, "_kbs_files", {}).values())


def _value_lines(world, subj, prop, values) -> list[tuple[Path | None, int | None]]:
    """(file, line) of each of `values` of `prop` on `subj`, found by reading the files (best effort)."""
    local = prop.name
    tag = re.compile(rf"<(?:[\w.-]+:)?{re.escape(local)}\b[^>]*>([^<]*)<")
    about = re.compile(rf'rdf:about="(?:{re.escape(subj.iri)}|#{re.escape(subj.name)})"')
    found: list[tuple[Path, int, str]] = []
    files = _loaded_files(world)
    home = file_of(world, subj)
    for path in sorted(files, key=lambda p: p != home):  # the subject's own file first
        try:
            lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
        except OSError:
            continue
        inside = None  # the closing tag of the subject's element we are in
        for i, line in enumerate(lines, 1):
            if inside is None:
                m = re.match(r"\s*<([\w.:-]+)\b", line)
                if m and about.search(line) and not line.rstrip().endswith("/>"):
                    inside = f"</{m.group(1)}>"
                continue
            if inside in line:
                inside = None
                continue
            t = tag.search(line)
            if t:
                found.append((path, i, t.group(1).strip()))
    out: list[tuple[Path | None, int | None]] = []
    used: set[int] = set()
    for v in values:
        hit = None
        for k, (_path, _i, text) in enumerate(found):
            if k in used:
                continue
            try:
                same = _value_key(v)[0] == "number" and float(text) == float(v)
            except ValueError:
                same = False
            if same or text == str(v) or (isinstance(v, bool) and text.lower() == str(v).lower()):
                hit = k
                break
        if hit is None:
            out.append((home, line_of(home, subj.iri) if home else None))
        else:
            used.add(hit)
            out.append((found[hit][0], found[hit][1]))
    return out


def _where(path: Path | None, line: int | None) -> str:
    if path is None:
        return "?"
    return f"{path.name}:{line}" if line else path.name


def check_functional(world) -> None:
    """A functional data property (``owl:FunctionalProperty``, at most one value) with two values is named.

    The usual slip in Protégé: a second `stepLimit` added beside the first. HermiT would only say
    the ontologies are inconsistent; this names the individual, the property, both values and their
    lines, before HermiT runs.
    """
    import owlready2

    from .errors import WrongValueError

    for prop in world.data_properties():
        if owlready2.FunctionalProperty not in prop.is_a:
            continue
        seen: dict = {}
        for subj, value in prop.get_relations():
            vals = seen.setdefault(subj, {})
            vals.setdefault(_value_key(value), value)
        for subj, vals in seen.items():
            if len(vals) < 2:
                continue
            values = list(vals.values())
            where = _value_lines(world, subj, prop, values)
            shown = " and ".join(f"{v!r} ({_where(p, n)})" for v, (p, n) in zip(values, where))
            path, line = where[1]
            raise WrongValueError(
                f"{subj.name}.{prop.name} has {len(values)} values, {shown}, but {prop.name} is a functional "
                "property (at most one value per individual); HermiT would only call the ontologies inconsistent",
                file=str(path) if path else None,
                line=line,
                term=f"{subj.name}.{prop.name}",
                hint=f"keep one value: in Protégé, delete the other {prop.name} assertion of {subj.name} "
                "(Individuals tab, Property assertions)",
            )


def _disjoint_line(world, a, b) -> tuple[Path | None, int | None]:
    """Where a and b are declared disjoint: an owl:disjointWith in one's block, or an owl:AllDisjointClasses."""
    for path in _loaded_files(world):
        try:
            lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
        except OSError:
            continue
        for x, y in ((a, b), (b, a)):
            start = line_of(path, x.iri) if file_of(world, x) == path else None
            if start:
                for i in range(start, min(start + 40, len(lines)) + 1):
                    text = lines[i - 1]
                    if "disjointWith" in text and (f'#{y.name}"' in text or f'"{y.iri}"' in text):
                        return path, i
                    if i > start and re.match(r"\s*</", text):
                        break
        group: tuple[int, set[str]] | None = None
        for i, text in enumerate(lines, 1):
            if "AllDisjointClasses" in text and not text.strip().startswith("</"):
                group = (i, set())
            elif group is not None:
                for z in (a, b):
                    if f'#{z.name}"' in text or f'"{z.iri}"' in text:
                        group[1].add(z.name)
                if "</owl:AllDisjointClasses>" in text:
                    if group[1] == {a.name, b.name}:
                        return path, group[0]
                    group = None
    return None, None


def check_disjoint_types(world) -> None:
    """An individual whose asserted classes (with their told superclasses) include two disjoint classes is named.

    A cheap check before HermiT (the told hierarchy only; what needs reasoning is left to HermiT): it
    names the individual, the two asserted classes, the disjoint pair they fall under and where
    each is stated.
    """
    import owlready2

    from .errors import InconsistentOntologyError

    groups = [[e for e in d.entities if isinstance(e, owlready2.ThingClass)] for d in world.disjoint_classes()]
    groups = [g for g in groups if len(g) >= 2]
    if not groups:
        return
    for ind in world.individuals():
        told = [c for c in ind.is_a if isinstance(c, owlready2.ThingClass)]
        if len(told) < 2:
            continue
        via: dict = {}  # ancestor -> the asserted class it comes from
        for c in told:
            for anc in c.ancestors():
                via.setdefault(anc, c)
        for g in groups:
            hit = [e for e in g if e in via]
            pairs = [(x, y) for i, x in enumerate(hit) for y in hit[i + 1 :] if via[x] is not via[y]]
            if not pairs:
                continue
            x, y = pairs[0]
            cx, cy = via[x], via[y]
            path = file_of(world, ind)
            line = line_of(path, ind.iri) if path else None
            dpath, dline = _disjoint_line(world, x, y)

            def how(asserted, cls):
                return asserted.name if asserted is cls else f"{asserted.name} (a {cls.name})"

            raise InconsistentOntologyError(
                f"{ind.name} is asserted to be a {how(cx, x)} and a {how(cy, y)}, but {x.name} and {y.name} are "
                f"disjoint ({_where(dpath, dline) if dpath else 'a disjointness axiom'}); no individual can be both, "
                "so the ontologies are inconsistent",
                file=str(path) if path else None,
                line=line,
                term=ind.name,
                hint=f"in Protégé remove one of {ind.name}'s types ({cx.name} or {cy.name}), "
                f"or the disjointness of {x.name} and {y.name} (Reasoner > HermiT, then Explain inconsistency, "
                "shows the same axioms)",
            )
