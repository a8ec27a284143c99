"""Bad ontologies get a clear error naming the file, the line or term, and what to do."""

import re

import pytest

import kbs
from kbs.errors import (
    InconsistentOntologyError,
    MissingTermError,
    OntologyImportError,
    OntologySyntaxError,
    ReasonerUnavailableError,
    WrongValueError,
)
from tests.kbs.conftest import protege_edit


def _replace(path, old, new, count=1):
    text = path.read_text()
    assert old in text, f"{old!r} not in {path}"
    path.write_text(text.replace(old, new, count))


def test_malformed_xml_names_file_and_line(onto_copy):
    p = onto_copy / "action.owl"
    lines = p.read_text().splitlines()
    bad_line = next(i for i, l in enumerate(lines) if "<rdfs:label" in l)
    lines[bad_line] = lines[bad_line].replace("</rdfs:label>", "</rdfs:labl>")
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(OntologySyntaxError) as e:
        kbs.load(onto_copy, cache=False)
    assert e.value.file.endswith("action.owl") and e.value.line == bad_line + 1
    assert f"action.owl:{bad_line + 1}:" in str(e.value) and "what to do" in str(e.value)


def test_inconsistent_ontology(onto_copy):
    # 'up' asserted to be a Stay as well: Move and Stay are disjoint
    def edit(world, ns):
        up = world[ns["act"].base_iri + "up"]
        up.is_a.append(world[ns["act"].base_iri + "Stay"])

    protege_edit(onto_copy, edit)
    with pytest.raises(InconsistentOntologyError, match="inconsistent") as e:
        kbs.load(onto_copy, cache=False)
    assert "Explain inconsistency" in str(e.value)
    # named before HermiT runs: the action, its two classes and the disjointness
    assert "up is asserted to be a VerticalMove (a Move) and a Stay, but Move and Stay are disjoint" in str(e.value)


def test_unsatisfiable_class_is_named(onto_copy):
    import owlready2

    def edit(world, ns):
        act = ns["act"]
        with act:
            weird = owlready2.types.new_class("HoverMove", (world[act.base_iri + "Move"],))
            weird.is_a.append(world[act.base_iri + "Stay"])
            weird.label = ["hover move"]
            weird.comment = ["a move that stays: unsatisfiable"]

    protege_edit(onto_copy, edit)
    with pytest.raises(InconsistentOntologyError) as e:
        kbs.load(onto_copy, cache=False)
    assert e.value.unsatisfiable == ["HoverMove"]
    assert e.value.file.endswith("action.owl") and e.value.line is not None and "HoverMove" in str(e.value)


def test_missing_required_term(onto_copy):
    p = onto_copy / "pursuit.owl"
    text = p.read_text()
    text2 = re.sub(r"\s*<stepLimit[^>]*>100</stepLimit>", "", text)
    assert text2 != text
    p.write_text(text2)
    with pytest.raises(MissingTermError) as e:
        kbs.load(onto_copy, cache=False)
    assert "paperGame has no stepLimit" in str(e.value)
    assert e.value.file.endswith("pursuit.owl") and e.value.line and "what to do" in str(e.value)


def test_no_actions(onto_copy):
    def edit(world, ns):
        import owlready2

        for a in list(world[ns["act"].base_iri + "Action"].instances(world=world)):
            owlready2.destroy_entity(a)

    protege_edit(onto_copy, edit)
    with pytest.raises(MissingTermError, match="no actions"):
        kbs.load(onto_copy, cache=False)


@pytest.mark.parametrize(
    "lexical, kind", [("a hundred", "positiveInteger"), ("0", "positiveInteger"), ("1.5", "integer"), ("ten", "double")]
)
def test_a_literal_that_is_not_of_its_datatype_is_named_with_its_line(onto_copy, capfd, lexical, kind):
    """A numeric literal whose text is not of its own datatype (stepLimit "a hundred" as an
    xsd:positiveInteger): the file, line, property and datatype, before owlready2's parser (which printed
    its own traceback and 'line 396 of ???')."""
    f = onto_copy / "pursuit.owl"
    old = 'datatype="http://www.w3.org/2001/XMLSchema#positiveInteger">100<'
    line = f.read_text()[: f.read_text().index(old)].count("\n") + 1
    _replace(f, old, f'datatype="http://www.w3.org/2001/XMLSchema#{kind}">{lexical}<')
    with pytest.raises(WrongValueError) as e:
        kbs.load(onto_copy, cache=False)
    assert e.value.message == f"stepLimit is {lexical!r}, which is not an xsd:{kind}"
    assert e.value.line == line and e.value.file.endswith("pursuit.owl") and e.value.term == "stepLimit"
    assert "Traceback" not in capfd.readouterr().err


@pytest.mark.parametrize(
    "lexical, kind", [("NaN", "double"), ("INF", "double"), ("-INF", "float"), ("1e400", "double")]
)
@pytest.mark.parametrize("syntax", ["rdfxml", "turtle"])
def test_a_reward_that_is_not_a_finite_number_is_named_with_its_line(onto_copy, capfd, lexical, kind, syntax):
    """capture_reward "NaN"^^xsd:double (lexically a double): owlready2's parser failed with a traceback
    (TypeError, exit 1); "INF" reached HermiT as "inf", which it refused as malformed (reported as Java failing, exit
    8); "1e400" would have paid an infinite reward. Now the file, line and property, before HermiT runs."""
    f = onto_copy / "pursuit.owl"
    old = 'datatype="http://www.w3.org/2001/XMLSchema#decimal">10.0<'
    _replace(f, old, f'datatype="http://www.w3.org/2001/XMLSchema#{kind}">{lexical}<')
    if syntax == "turtle":
        import rdflib

        t = onto_copy / "pursuit.ttl"
        t.write_bytes(rdflib.Graph().parse(f, format="xml").serialize(format="turtle", encoding="utf-8"))
        f.unlink()
        f = t
    odd = re.compile(r'[>"]([+-]?inf|nan|1e400)[<"]', re.IGNORECASE)  # rdflib writes NaN and 1e400 as nan, inf
    line = next(i for i, text in enumerate(f.read_text().splitlines(), 1) if odd.search(text))
    with pytest.raises(WrongValueError) as e:
        kbs.load(onto_copy, cache=False)
    assert e.value.message.startswith("rewardValue is ") and e.value.message.endswith("which is not a finite number")
    assert e.value.line == line and e.value.file == str(f) and e.value.term == "rewardValue"
    assert "Traceback" not in capfd.readouterr().err


def test_value_of_wrong_type(onto_copy):
    _replace(
        onto_copy / "pursuit.owl",
        'datatype="http://www.w3.org/2001/XMLSchema#positiveInteger">100<',
        'datatype="http://www.w3.org/2001/XMLSchema#string">a hundred<',
    )
    with pytest.raises(WrongValueError) as e:
        kbs.load(onto_copy, cache=False)
    assert (
        "paperGame.stepLimit" in str(e.value)
        and "'a hundred'" in str(e.value)
        and e.value.line
        and e.value.file.endswith("pursuit.owl")
    )


def test_missing_import(onto_copy):
    (onto_copy / "state.owl").unlink()
    with pytest.raises(OntologyImportError) as e:
        kbs.load(onto_copy, cache=False)
    assert "https://w3id.org/kbs/state" in str(e.value) and e.value.file.endswith("pursuit.owl")


def test_java_missing_is_a_clear_message(onto_copy, monkeypatch):
    monkeypatch.setenv("KBS_JAVA", "/nonexistent/java")
    with pytest.raises(ReasonerUnavailableError) as e:
        kbs.load(onto_copy, cache=False)
    msg = str(e.value)
    assert "needs Java" in msg and "openjdk" in msg and "Traceback" not in msg


def test_warm_cache_does_not_need_java(onto_copy, monkeypatch, tmp_path):
    monkeypatch.setenv("KBS_CACHE_DIR", str(tmp_path / "c"))
    kbs.load(onto_copy)
    monkeypatch.setenv("KBS_JAVA", "/nonexistent/java")
    assert kbs.load(onto_copy).from_cache


def test_the_literal_check_reads_the_xml_as_a_parser_does():
    """Comments, processing instructions and rdf:parseType="Literal" content are not literals; character
    references and the DTD's entities (Protégé's &xsd;) are expanded before the check."""
    import xml.etree.ElementTree as ET
    from pathlib import Path

    from kbs.ontology import _check_typed_literals

    head = (
        '<?xml version="1.0"?>\n<!DOCTYPE rdf:RDF [ <!ENTITY xsd "http://www.w3.org/2001/XMLSchema#" > ]>\n'
        '<rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#" xmlns:pu="https://w3id.org/kbs/pursuit#">\n'
        '<rdf:Description rdf:about="https://w3id.org/kbs/pursuit#g">\n'
    )
    tail = "</rdf:Description>\n</rdf:RDF>\n"

    def check(body):
        data = (head + body + tail).encode()
        _check_typed_literals(Path("x.owl"), ET.fromstring(data), data)

    check('<!-- <pu:stepLimit rdf:datatype="&xsd;integer">TODO</pu:stepLimit> -->\n')
    check('<?note <pu:stepLimit rdf:datatype="&xsd;boolean">yes</pu:stepLimit> ?>\n')
    check('<pu:stepLimit rdf:datatype="&xsd;positiveInteger">&#49;00</pu:stepLimit>\n')
    check('<pu:note rdf:parseType="Literal"><pu:x rdf:datatype="&xsd;integer">many</pu:x></pu:note>\n')
    check('<pu:stepLimit rdf:datatype="http://www.w3.org/2001/XMLSchema#double">\n  1.5e3\n</pu:stepLimit>\n')
    with pytest.raises(WrongValueError) as e:
        check('<pu:a>1</pu:a>\n<pu:stepLimit rdf:datatype="&xsd;positiveInteger">ten</pu:stepLimit>\n')
    assert e.value.message == "stepLimit is 'ten', which is not an xsd:positiveInteger" and e.value.line == 6
