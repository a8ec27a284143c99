"""kbs.justify: the axioms that cause an inconsistency or an unsatisfiable class, with HermiT, by file and line."""

import subprocess
import sys

from kbs.justify import justify
from kbs.ontology import ACT
from tests.kbs.conftest import protege_edit


def _teleport(world, ns):  # a class below two disjoint classes (act:Move, act:Stay), as Protégé saves it
    with ns["act"]:
        t = type("Teleport", (world[ACT + "Move"], world[ACT + "Stay"]), {})
        t.label = ["teleport"]


def test_kbs_ontology_check_names_the_axioms_of_an_unsatisfiable_class(tmp_path):
    d = protege_edit(tmp_path / "o", _teleport)
    p = subprocess.run(
        [sys.executable, "-m", "kbs", "ontology", "check", str(d)], capture_output=True, text=True, timeout=600
    )
    assert p.returncode == 4 and "Traceback" not in p.stderr, p.stderr[-2000:]
    why = p.stderr.split("why: a minimal set of axioms that makes Teleport unsatisfiable", 1)[1].splitlines()[1:]
    assert sorted(line.split("  (")[0].strip() for line in why) == [
        "act:Move owl:disjointWith act:Stay",
        "act:Teleport rdfs:subClassOf act:Move",
        "act:Teleport rdfs:subClassOf act:Stay",
    ]
    text = (d / "action.owl").read_text().splitlines()
    for line in why:  # each printed line points at the axiom's own line of the file
        where = line.rsplit("(", 1)[1].rstrip(")")
        name, number = where.split(":")
        assert name == "action.owl"
        axiom = line.split("  (")[0].split()
        assert axiom[2].split(":")[1] in text[int(number) - 1], (line, text[int(number) - 1])


ONTO = """<?xml version="1.0"?>
<rdf:RDF xmlns:owl="http://www.w3.org/2002/07/owl#" xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#"
         xmlns:rdfs="http://www.w3.org/2000/01/rdf-schema#" xml:base="http://example.org/t"
         xmlns="http://example.org/t#">
  <owl:Ontology rdf:about="http://example.org/t"/>
  <owl:Class rdf:about="#A"><owl:disjointWith rdf:resource="#B"/></owl:Class>
  <owl:Class rdf:about="#B"/>
  <owl:Class rdf:about="#C"><rdfs:subClassOf rdf:resource="#A"/><rdfs:subClassOf rdf:resource="#B"/></owl:Class>
  <owl:Class rdf:about="#D"><rdfs:subClassOf rdf:resource="#A"/></owl:Class>
  <owl:Class rdf:about="#E"><rdfs:subClassOf rdf:resource="#D"/></owl:Class>
  <owl:NamedIndividual rdf:about="#y"><rdf:type rdf:resource="#E"/></owl:NamedIndividual>
  <owl:NamedIndividual rdf:about="#z"><rdf:type rdf:resource="#B"/></owl:NamedIndividual>
  <owl:NamedIndividual rdf:about="#x"><rdf:type rdf:resource="#C"/></owl:NamedIndividual>
</rdf:RDF>
"""


def test_an_inconsistency_is_explained_by_a_minimal_set_of_axioms(tmp_path):
    f = tmp_path / "t.owl"
    f.write_text(ONTO)
    j = justify([f])
    assert j.complete and j.checks > 2
    got = sorted((a.text.split("#")[-1], a.line) for a in j.axioms)
    texts = sorted(a.text for a in j.axioms)
    assert texts == ["A owl:disjointWith B", "C rdfs:subClassOf A", "C rdfs:subClassOf B", "x rdf:type C"], got
    lines = f.read_text().splitlines()
    for a in j.axioms:
        subject, _, obj = a.text.split()
        assert f'#{subject}"' in lines[a.line - 1] and f'#{obj}"' in lines[a.line - 1], (a, lines[a.line - 1])


def test_nothing_to_explain_is_said_so(tmp_path):
    f = tmp_path / "t.owl"
    f.write_text(ONTO.replace('<rdf:type rdf:resource="#C"/>', '<rdf:type rdf:resource="#D"/>'))
    try:
        justify([f])
    except ValueError as e:
        assert "nothing to explain" in str(e)
    else:
        raise AssertionError("a consistent ontology has no justification")


def test_an_axiom_is_placed_at_its_subjects_own_element_not_at_a_mention_before_it():
    """pu:ConflictBlockedOption's definition was placed at pursuit.owl:170, inside pu:IllegalOption's union (whose
    <rdf:Description rdf:about="#ConflictBlockedOption"/> comes first), in every 'why' that named it."""
    from kbs.justify import _axioms
    from tests.conftest import ONTOLOGIES

    pursuit = ONTOLOGIES / "pursuit.owl"
    lines = pursuit.read_text().splitlines()
    _, axioms = _axioms([pursuit])
    for rule in ("BoundaryBlockedOption", "ConflictBlockedOption"):
        ax = next(a for a in axioms if a.text.startswith(f"pu:{rule} owl:equivalentClass"))
        opens = next(i for i, t in enumerate(lines, 1) if f'<owl:Class rdf:about="#{rule}">' in t)
        assert opens <= ax.line and "equivalentClass" in lines[ax.line - 1], (rule, ax.line, opens)
        assert all("</owl:Class>" != t for t in lines[opens : ax.line - 1])  # within the rule's own element
