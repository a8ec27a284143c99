"""The ontologies must load cleanly in the OWL API, the parser Protégé uses.

Needs the Debian package libowlapi-java and a JDK (.ci/run installs them).
Without them these tests FAIL on purpose: a skip would hide that the check
never ran.
"""

from pathlib import Path

import pytest

from kbs.owlapi_check import FileReport, OwlApiUnavailable, check_files
from tests.conftest import ONTOLOGIES

ONTOLOGY_FILES = sorted(ONTOLOGIES.glob("*.owl"))


def _check(paths, **kw) -> list[FileReport]:
    try:
        return check_files(paths, **kw)
    except OwlApiUnavailable as e:  # fail, never skip
        pytest.fail(f"OWL API checker unavailable: {e}", pytrace=False)


@pytest.fixture(scope="module")
def ontology_reports() -> dict[str, FileReport]:
    return {Path(r.file).name: r for r in _check(ONTOLOGY_FILES)}


def test_there_are_ontologies():
    assert ONTOLOGY_FILES, f"no *.owl in {ONTOLOGIES}"


@pytest.mark.parametrize("path", ONTOLOGY_FILES, ids=lambda p: p.name)
def test_ontology_is_clean_in_owlapi(ontology_reports, path):
    r = ontology_reports[path.name]
    # ok = parsed, all imports local, no unparsed triples, no OWL 2 DL violations
    assert r.ok, "the OWL API (Protégé's parser) objects:\n" + r.summary()
    assert r.triple_count > 0


# --------------------------------------------------------------------------
# the checker must catch what it is there to catch

RDF_HEAD = """<?xml version="1.0"?>
<rdf:RDF xmlns:owl="http://www.w3.org/2002/07/owl#"
         xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#"
         xmlns:rdfs="http://www.w3.org/2000/01/rdf-schema#"
         xmlns:ex="http://example.org/t#">
"""
RDF_TAIL = "</rdf:RDF>\n"

CASES = {
    # a valid ontology, imported below from a sibling file by ontology IRI
    "base.owl": """
  <owl:Ontology rdf:about="http://example.org/base"/>
  <owl:Class rdf:about="http://example.org/t#Thing"/>
  <owl:ObjectProperty rdf:about="http://example.org/t#p"/>
""",
    # valid, and its owl:imports must resolve to base.owl locally
    "good_import.owl": """
  <owl:Ontology rdf:about="http://example.org/good">
    <owl:imports rdf:resource="http://example.org/base"/>
  </owl:Ontology>
  <owl:Class rdf:about="http://example.org/t#Agent">
    <rdfs:subClassOf rdf:resource="http://example.org/t#Thing"/>
    <rdfs:subClassOf>
      <owl:Restriction>
        <owl:onProperty rdf:resource="http://example.org/t#p"/>
        <owl:someValuesFrom rdf:resource="http://example.org/t#Thing"/>
      </owl:Restriction>
    </rdfs:subClassOf>
  </owl:Class>
""",
    # owl:Restriction without owl:onProperty: the OWL API cannot build it
    "restriction_without_property.owl": """
  <owl:Ontology rdf:about="http://example.org/norestr"/>
  <owl:Class rdf:about="http://example.org/t#A">
    <rdfs:subClassOf>
      <owl:Restriction>
        <owl:someValuesFrom rdf:resource="http://example.org/t#B"/>
      </owl:Restriction>
    </rdfs:subClassOf>
  </owl:Class>
  <owl:Class rdf:about="http://example.org/t#B"/>
""",
    # a stray restriction triple on a named class: no axiom, dropped
    "stray_triple.owl": """
  <owl:Ontology rdf:about="http://example.org/stray"/>
  <owl:Class rdf:about="http://example.org/t#A"/>
  <owl:Class rdf:about="http://example.org/t#B"/>
  <owl:ObjectProperty rdf:about="http://example.org/t#p"/>
  <rdf:Description rdf:about="http://example.org/t#A">
    <owl:onProperty rdf:resource="http://example.org/t#p"/>
  </rdf:Description>
""",
    # property used but never declared: outside OWL 2 DL
    "undeclared_property.owl": """
  <owl:Ontology rdf:about="http://example.org/undeclared"/>
  <owl:Class rdf:about="http://example.org/t#A"/>
  <owl:NamedIndividual rdf:about="http://example.org/t#x">
    <rdf:type rdf:resource="http://example.org/t#A"/>
    <ex:neverDeclared rdf:resource="http://example.org/t#y"/>
  </owl:NamedIndividual>
""",
    # an import that is not one of the local files: reported, not fetched
    "missing_import.owl": """
  <owl:Ontology rdf:about="http://example.org/lonely">
    <owl:imports rdf:resource="http://example.org/not-a-local-file"/>
  </owl:Ontology>
""",
}


@pytest.fixture(scope="module")
def case_reports(tmp_path_factory) -> dict[str, FileReport]:
    d = tmp_path_factory.mktemp("owlapi-cases")
    for name, body in CASES.items():
        (d / name).write_text(RDF_HEAD + body + RDF_TAIL, encoding="utf-8")
    (d / "not_xml.owl").write_text("this is < not RDF/XML\n", encoding="utf-8")
    paths = [d / n for n in CASES] + [d / "not_xml.owl", d / "does_not_exist.owl"]
    reports = _check(paths)
    assert [r.file for r in reports] == [str(p) for p in paths]
    return {Path(r.file).name: r for r in reports}


def test_valid_files_pass(case_reports):
    for name in ("base.owl", "good_import.owl"):
        r = case_reports[name]
        assert r.ok, r.summary()
        assert r.unparsed_triples == [] and r.dl_violations == [] and r.error is None
    assert case_reports["good_import.owl"].ontology_iri == "http://example.org/good"


def test_restriction_without_onproperty_is_caught(case_reports):
    r = case_reports["restriction_without_property.owl"]
    assert not r.ok
    assert any("someValuesFrom" in t for t in r.unparsed_triples), r.summary()
    # the OWL API puts an error class in its place, which is not OWL 2 DL
    assert any("owlapi/error#Error" in v for v in r.dl_violations), r.summary()


def test_stray_triple_is_unparsed(case_reports):
    r = case_reports["stray_triple.owl"]
    assert not r.ok
    assert r.unparsed_triples == [
        "http://example.org/t#A -> http://www.w3.org/2002/07/owl#onProperty -> http://example.org/t#p"
    ], r.summary()


def test_undeclared_property_violates_dl(case_reports):
    r = case_reports["undeclared_property.owl"]
    assert not r.ok
    assert any("undeclared" in v and "neverDeclared" in v for v in r.dl_violations), r.summary()


def test_missing_import_is_reported_not_fetched(case_reports):
    r = case_reports["missing_import.owl"]
    assert not r.ok
    assert r.error is None
    assert len(r.missing_imports) == 1
    assert r.missing_imports[0].startswith("http://example.org/not-a-local-file")


def test_unparsable_and_absent_files_are_errors(case_reports):
    r = case_reports["not_xml.owl"]
    assert not r.ok and r.error and "RDF/XML" in r.error
    r = case_reports["does_not_exist.owl"]
    assert not r.ok and r.error and "not found" in r.error


def test_no_files_no_jvm():
    assert check_files([]) == []


def test_missing_owlapi_is_a_clear_error(monkeypatch, tmp_path):
    import kbs.owlapi_check as oc

    monkeypatch.delenv("KBS_OWLAPI_CLASSPATH", raising=False)
    monkeypatch.setattr(oc, "JAVA_DIR", tmp_path)  # no jars there
    with pytest.raises(OwlApiUnavailable, match="libowlapi-java"):
        oc.check_files([ONTOLOGY_FILES[0] if ONTOLOGY_FILES else "x.owl"])


# --------------------------------------------------------------------------
# a round trip through the OWL API's serializer, as Protégé's File > Save writes


def test_every_shipped_ontology_saved_by_the_owl_api_loads_to_the_same_game(tmp_path, rules):
    """Each shipped .owl loaded and saved by the OWL API (RDF/XML with the file's prefixes, what
    Protégé's File > Save writes) compiles to the same game: the serializer reorders lists and
    axioms, types plain literals, writes disjointness the other way round, and kbs must not care."""
    import kbs
    from tests.kbs.test_edit_errors import _same_game

    reports = _check(ONTOLOGY_FILES, save_dir=tmp_path)
    for r in reports:
        assert r.ok and r.saved_to, r.summary()
    saved = sorted(tmp_path.glob("*.owl"))
    assert [p.name for p in saved] == [p.name for p in ONTOLOGY_FILES]
    for p in saved:  # really the OWL API's own output, not a copy
        assert p.read_bytes() != (ONTOLOGIES / p.name).read_bytes(), p.name
    resaved = kbs.load(tmp_path, cache=False).rules
    assert resaved.ontology_hash != rules.ontology_hash  # other bytes ...
    _same_game(rules, resaved)  # ... the same game


def test_the_run_vocabulary_saved_by_the_owl_api_declares_the_same_terms(tmp_path):
    """run.owl (the record's vocabulary, kbs.vocab) keeps every class and property through the round trip."""
    import rdflib
    from rdflib.namespace import OWL, RDF

    (r,) = _check([ONTOLOGIES / "run.owl"], save_dir=tmp_path)
    assert r.ok and r.saved_to, r.summary()

    def terms(path):
        g = rdflib.Graph().parse(path, format="xml")
        kinds = (OWL.Class, OWL.ObjectProperty, OWL.DatatypeProperty, OWL.AnnotationProperty)
        return {(s, k) for k in kinds for s in g.subjects(RDF.type, k) if isinstance(s, rdflib.URIRef)}

    want = terms(ONTOLOGIES / "run.owl")
    assert len(want) > 20 and terms(tmp_path / "run.owl") == want


def test_save_dir_must_exist(tmp_path):
    from kbs.owlapi_check import OwlApiError

    with pytest.raises(OwlApiError, match="not a directory"):
        _check(ONTOLOGY_FILES[:1], save_dir=tmp_path / "missing")
