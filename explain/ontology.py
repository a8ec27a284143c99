"""What explanations need from the ontologies: terms, labels, class paths, rules, directions.

`OntologyView` answers from the compiled `kbs.Rules` of the run's ontologies (`kbs.load`, which
reads the compile cache: no reasoner, no owlready2 on a warm cache). Without them (the files are
gone or the reasoner cannot run) it still answers with the names found in the record, so an
explanation never fails for want of labels: it just has shorter paths.
"""

from __future__ import annotations

from kbs.records.sparql import PREFIXES

from .model import Term

NAMESPACES = {k: PREFIXES[k] for k in ("act", "st", "pu", "run")}

#: The compass directions of the state ontology (st:NeighbourOffset individuals) by the sign of
#: their (rowOffset, colOffset); row 0 is the top row, so north is -1.
DIRECTIONS = {
    (-1, 0): "north",
    (1, 0): "south",
    (0, 1): "east",
    (0, -1): "west",
    (-1, 1): "north_east",
    (-1, -1): "north_west",
    (1, 1): "south_east",
    (1, -1): "south_west",
}

_WHERE = {
    (-1, 0): "the cell above",
    (1, 0): "the cell below",
    (0, -1): "the cell to the left",
    (0, 1): "the cell to the right",
    (0, 0): "its own cell",
    (-1, 1): "the cell above and to the right",
    (-1, -1): "the cell above and to the left",
    (1, 1): "the cell below and to the right",
    (1, -1): "the cell below and to the left",
}


def local_name(iri: str) -> str:
    for sep in ("#", "/"):
        if sep in iri:
            return iri.rsplit(sep, 1)[1]
    return iri


def qname(iri: str) -> str:
    for p, ns in NAMESPACES.items():
        if iri.startswith(ns):
            return f"{p}:{iri[len(ns) :]}"
    return f"<{iri}>"


def where(delta) -> str:
    dr, dc = int(delta[0]), int(delta[1])
    if (dr, dc) in _WHERE:
        return _WHERE[(dr, dc)]
    parts = []
    if dr:
        parts.append(f"{abs(dr)} row{'s' if abs(dr) != 1 else ''} {'up' if dr < 0 else 'down'}")
    if dc:
        parts.append(f"{abs(dc)} column{'s' if abs(dc) != 1 else ''} {'left' if dc < 0 else 'right'}")
    return "the cell " + " and ".join(parts)


def _sign(x: int) -> int:
    return (x > 0) - (x < 0)


class OntologyView:
    """Terms of the kbs ontologies for explanations, from compiled `Rules` (or none)."""

    def __init__(self, rules=None):
        self.rules = rules
        self._rule_by_iri = {r.iri: r for r in rules.illegality_rules} if rules is not None else {}
        self._reward_by_iri = {r.iri: r for r in rules.rewards} if rules is not None else {}

    # ------------------------------------------------------------------ terms
    def term(self, iri_or_name: str) -> Term:
        """A Term for an IRI (or a local name the rules know), with its label, comment and class path."""
        if "://" in iri_or_name or iri_or_name.startswith("urn:"):
            iri = iri_or_name
            name = local_name(iri)
        else:
            name = iri_or_name
            iri = self.rules.iris.get(name, "") if self.rules is not None else ""
        r = self.rules
        label = comment = ""
        path = [name]
        if r is not None:
            label = r.labels.get(name, "")
            comment = r.comments.get(name, "")
            if name in r.action_names:
                path = [name, *r.action_classes[r.action_names.index(name)]]
            elif name in r.class_parents:
                from kbs.inquiry import class_path

                path = class_path(r, name)
        return Term(name=name, qname=qname(iri) if iri else name, label=label or name, path=path, comment=comment)

    def action_delta(self, name: str) -> tuple | None:
        r = self.rules
        if r is None or name not in r.action_names:
            return None
        d = r.action_delta[r.action_names.index(name)]
        return int(d[0]), int(d[1])

    def rule_cell(self, rule_iri: str) -> str | None:
        """The st: cell class whose membership of the target cell makes the rule fire."""
        rule = self._rule_by_iri.get(rule_iri)
        if rule is not None:
            return rule.cell
        return None

    def direction(self, d_rows: int, d_cols: int) -> tuple[str, str]:
        """The compass direction (st:NeighbourOffset name and label) of a displacement; ("", "same cell") for none."""
        key = (_sign(d_rows), _sign(d_cols))
        if key == (0, 0):
            return "", "same cell"
        name = DIRECTIONS[key]
        label = self.rules.labels.get(name, "") if self.rules is not None else ""
        return name, label or name.replace("_", "-")

    def action_names(self) -> list[str]:
        return list(self.rules.action_names) if self.rules is not None else []
