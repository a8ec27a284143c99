"""Which axioms cause an inconsistency or an unsatisfiable class: a minimal set, each with its file and line.

HermiT only says *that* the ontologies are inconsistent (or that a class can have no member). Protégé's
"Explain inconsistency" says *why*, with a justification: a minimal set of axioms that is already
inconsistent, so removing any one of them repairs that clash. This module computes one the same
black-box way, by asking HermiT about subsets of the axioms:

- **Axioms.** Each file is parsed as RDF; an axiom is a triple whose subject is a named term, together
  with the blank nodes below its object (a restriction, a list), or a blank-node axiom such as an
  ``owl:AllDisjointClasses`` with everything below it. Declarations (``rdf:type owl:Class``, ...),
  annotations (labels, comments) are kept in every subset and never blamed; the ontology headers
  (imports, versions) are left out, the subsets being one merged graph.
- **A window first** (for an unsatisfiable class): the axioms that mention the class, then those that
  mention any term of those, and so on, until the window already shows the problem; most of the
  ontology never reaches HermiT.
- **QuickXplain** (Junker, AAAI 2004) inside the window: split, keep the half that still shows the
  problem with what was kept so far, recurse; about ``2 k log2(n / k)`` HermiT runs for ``k`` blamed
  axioms out of ``n``, each a fresh owlready2 world (about a second here).

``justify(files)`` explains the inconsistency of the ontologies, ``justify(files, target=IRI)`` the
unsatisfiability of one class; each returns a list of :class:`Axiom` (text, file, line).
``kbs ontology check`` prints one when HermiT finds a problem.
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from . import vocab
from .ontology import INFERENCES

__all__ = ["Axiom", "Justification", "justify"]

_OWL, _RDF, _RDFS, _XSD = vocab.OWL_IRI, vocab.RDF_IRI, vocab.RDFS_IRI, vocab.XSD_IRI
_DECLARATIONS = {
    _OWL + n for n in ("Class", "ObjectProperty", "DatatypeProperty", "AnnotationProperty", "NamedIndividual")
}
_BACKGROUND_PREDICATES = {
    _RDFS + "label",
    _RDFS + "comment",
    _RDFS + "seeAlso",
    _RDFS + "isDefinedBy",
    _OWL + "versionInfo",
}


@dataclass(frozen=True)
class Axiom:
    """One axiom of a file: its triples (rdflib terms), how it reads, where it is."""

    triples: tuple
    text: str
    file: str
    line: int | None

    def __str__(self) -> str:
        where = f"{Path(self.file).name}:{self.line}" if self.line else Path(self.file).name
        return f"{self.text}  ({where})"


@dataclass
class Justification:
    """A minimal set of axioms showing the problem, and what finding it cost."""

    axioms: list[Axiom]
    checks: int  #: HermiT runs
    seconds: float
    complete: bool  #: False when the check budget ran out (the axioms then show the problem but may not be minimal)


def _vocabulary(term) -> bool:
    s = str(term)
    return s.startswith((_OWL, _RDF, _RDFS, _XSD))


def _parse(path: Path):
    import rdflib

    g = rdflib.Graph()
    text = path.read_text(encoding="utf-8", errors="replace")
    head = text.lstrip()[:200]
    fmt = "xml" if head.startswith("<") else ("nt" if path.suffix == ".nt" else "turtle")
    g.parse(data=text, format=fmt)
    return g, text.splitlines()


def _closure(g, node, seen) -> list:
    """The triples below a blank node (depth first, each blank node once)."""
    import rdflib

    out: list = []
    if not isinstance(node, rdflib.BNode) or node in seen:
        return out
    seen.add(node)
    for p, o in g.predicate_objects(node):
        out.append((node, p, o))
        out += _closure(g, o, seen)
    return out


_PREFIXES = {
    "https://w3id.org/kbs/action#": "act",
    "https://w3id.org/kbs/state#": "st",
    "https://w3id.org/kbs/pursuit#": "pu",
    "https://w3id.org/kbs/run#": "run",
    _OWL: "owl",
    _RDF: "rdf",
    _RDFS: "rdfs",
    _XSD: "xsd",
}


def _qname(g, term) -> str:
    import rdflib

    if isinstance(term, rdflib.Literal):
        return f'"{term}"'
    if isinstance(term, rdflib.BNode):
        return "_"
    for ns, prefix in _PREFIXES.items():
        if str(term).startswith(ns):
            return f"{prefix}:{str(term)[len(ns) :]}"
    try:
        prefix, _, local = g.namespace_manager.compute_qname(str(term), generate=False)
        return f"{prefix}:{local}" if prefix else local
    except (ValueError, KeyError):
        return str(term).rsplit("#", 1)[-1].rsplit("/", 1)[-1]


def _render(g, node, seen=None) -> str:
    """A blank node as a short bracketed text: a list as (a, b), else [p o; ...]."""
    import rdflib

    seen = set() if seen is None else seen
    if not isinstance(node, rdflib.BNode):
        return _qname(g, node)
    if node in seen:
        return "_"
    seen.add(node)
    first = g.value(node, rdflib.RDF.first)
    if first is not None:
        items: list[str] = []
        cur = node
        while cur is not None and cur != rdflib.RDF.nil and len(items) < 50:
            items.append(_render(g, g.value(cur, rdflib.RDF.first), seen))
            cur = g.value(cur, rdflib.RDF.rest)
        return "(" + ", ".join(items) + ")"
    parts = [
        f"{_qname(g, p)} {_render(g, o, seen)}" for p, o in sorted(g.predicate_objects(node)) if p != rdflib.RDF.type
    ]
    kinds = [_qname(g, o) for o in g.objects(node, rdflib.RDF.type)]
    return "[" + " ".join(kinds + ["; ".join(parts)]).strip() + "]"


def _line(lines: list[str], subject: str | None, words: list[str]) -> int | None:
    """The line of the axiom: from the subject's element (rdf:about), the first line naming all of
    ``words`` (the predicate's and the object's local names), else the first naming the first word."""
    start = 0
    if subject:
        from .ontology import defining_element

        start = defining_element(lines, subject) or 0  # the element holding the subject's axioms
    words = [w for w in words if w]
    for want in (words, words[:1]):
        for i in range(start, min(len(lines), start + 400)):
            if all(w in lines[i] for w in want):
                return i + 1
    return start + 1 if subject else None


def _local(term) -> str:
    import rdflib

    return "" if isinstance(term, rdflib.BNode) else str(term).rsplit("#", 1)[-1].rsplit("/", 1)[-1]


def _axioms(files: Sequence[Path]):
    """(background triples, candidate axioms) of the files."""
    import rdflib

    background: list = []
    axioms: list[Axiom] = []
    for path in files:
        g, lines = _parse(Path(path))
        seen: set = set()
        # the ontology headers (imports, versions) are left out: the subsets are one merged graph, and
        # an owl:imports would send owlready2 to the network for what is already in it
        headers = set(g.subjects(rdflib.RDF.type, rdflib.OWL.Ontology))
        for s, p, o in sorted(g, key=lambda t: (str(t[0]), str(t[1]), str(t[2]))):
            if isinstance(s, rdflib.BNode) or s in headers:
                continue
            if (p == rdflib.RDF.type and str(o) in _DECLARATIONS) or str(p) in _BACKGROUND_PREDICATES:
                background.append((s, p, o))
                continue
            triples = ((s, p, o), *_closure(g, o, seen))
            text = f"{_qname(g, s)} {_qname(g, p)} {_render(g, o)}"
            axioms.append(Axiom(triples, text, str(path), _line(lines, str(s), [_local(p), _local(o)])))
        roots = [
            b
            for b in g.subjects()
            if isinstance(b, rdflib.BNode) and b not in seen and not any(True for _ in g.subject_predicates(b))
        ]
        for b in sorted(set(roots), key=str):
            triples = tuple(_closure(g, b, seen))
            kinds = [str(o).rsplit("#", 1)[-1] for o in g.objects(b, rdflib.RDF.type)]
            members = [
                str(t[2]).rsplit("#", 1)[-1]
                for t in triples
                if isinstance(t[2], rdflib.URIRef) and not _vocabulary(t[2])
            ]
            axioms.append(Axiom(triples, _render(g, b), str(path), _line(lines, None, kinds[:1] + members[:1])))
    return background, axioms


def _entities(ax: Axiom) -> set:
    import rdflib

    return {t for tr in ax.triples for t in tr if isinstance(t, rdflib.URIRef) and not _vocabulary(t)}


def _hermit_says(background: list, subset: list[Axiom], target: str | None) -> bool:
    """True when HermiT finds ``background + subset`` inconsistent (or, with ``target``, that class unsatisfiable)."""
    import owlready2
    import rdflib

    g = rdflib.Graph()
    for t in background:
        g.add(t)
    for ax in subset:
        for t in ax.triples:
            g.add(t)
    with tempfile.TemporaryDirectory(prefix="kbs-justify-") as tmp:
        path = Path(tmp) / "subset.owl"
        g.serialize(path, format="xml")
        world = owlready2.World()
        try:
            world.get_ontology(path.resolve().as_uri()).load()
            try:
                with world.get_ontology(INFERENCES):
                    owlready2.sync_reasoner_hermit(world, infer_property_values=False, debug=0)
            except owlready2.OwlReadyInconsistentOntologyError:
                return True
            if target is None:
                return False
            cls = world[target]
            return cls is not None and cls in set(world.inconsistent_classes())
        finally:
            world.close()


class _Budget(Exception):
    pass


def _quickxplain(bad: Callable[[list], bool], background: list, candidates: list) -> list:
    """Junker's QuickXplain: a minimal subset of ``candidates`` that, with ``background`` (a list of
    axioms kept), is bad; assumes ``background + candidates`` is bad and ``background`` alone is not."""

    def qx(kept: list, delta: bool, c: list) -> list:
        if delta and bad(kept):
            return []
        if len(c) == 1:
            return c
        half = len(c) // 2
        c1, c2 = c[:half], c[half:]
        d2 = qx(kept + c1, bool(c1), c2)
        d1 = qx(kept + d2, bool(d2), c1)
        return d1 + d2

    return qx(list(background), False, list(candidates))


def justify(
    files: Sequence[str | Path],
    target: str | None = None,
    *,
    max_checks: int = 80,
    progress: Callable[[str], None] | None = None,
) -> Justification:
    """A minimal set of the files' axioms that makes the ontologies inconsistent (``target`` None) or
    the class ``target`` (an IRI) unsatisfiable. Raises ``ValueError`` when the whole set shows no
    such problem. At most ``max_checks`` HermiT runs: past that the axioms found so far are returned
    with ``complete=False`` (they still show the problem)."""
    t0 = time.perf_counter()
    background, axioms = _axioms([Path(f) for f in files])
    checks = 0

    def bad(subset: list) -> bool:
        nonlocal checks
        if checks >= max_checks:
            raise _Budget
        checks += 1
        if progress:
            progress(f"HermiT run {checks}: {len(subset)} axioms")
        return _hermit_says(background, subset, target)

    if not bad(axioms):
        what = "inconsistent" if target is None else f"{target} unsatisfiable"
        raise ValueError(f"HermiT does not find the ontologies {what}: nothing to explain")
    window = axioms
    if target is not None:  # grow a window of axioms around the class until it shows the problem
        import rdflib

        terms = {rdflib.URIRef(target)}
        taken: list[Axiom] = []
        while True:
            layer = [a for a in axioms if a not in taken and _entities(a) & terms]
            if not layer:
                break
            taken += layer
            if len(taken) == len(axioms):
                break
            try:
                if bad(taken):
                    window = taken
                    break
            except _Budget:
                break
            for a in layer:
                terms |= _entities(a)
    try:
        found = _quickxplain(bad, [], window)
        complete = True
    except _Budget:
        found, complete = window, False
    return Justification(found, checks, time.perf_counter() - t0, complete)
