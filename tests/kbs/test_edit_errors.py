"""The usual Protégé slips are refused with a message that says where (file, line, term) and what to do."""

import re

import owlready2
import pytest

import kbs
from kbs.errors import InconsistentOntologyError, OntologyError, OntologySyntaxError, WrongValueError
from tests.kbs.conftest import protege_edit


def _line(path, pattern):
    """1-based line numbers of `path` matching the regex."""
    return [i for i, line in enumerate(path.read_text().splitlines(), 1) if re.search(pattern, line)]


# ---------------------------------------------------------------------------- actionIndex gaps
def edit_delete_down(world, ns):
    """Delete the action `down` (actionIndex 1), leaving the others' indices 0, 2, 3, 4."""
    from kbs.ontology import ACT

    owlready2.destroy_entity(world[ACT + "down"])


def test_deleting_down_leaves_an_action_index_gap_that_is_refused_not_renumbered(tmp_path):
    d = protege_edit(tmp_path / "o", edit_delete_down)
    with pytest.raises(WrongValueError) as e:
        kbs.load(d, cache=False)
    err = e.value
    msg = str(err)
    assert "actionIndex values must run 0..3 with no gap" in msg
    assert "missing: 1" in msg and "up 0" in msg and "left 2" in msg
    assert err.term == "left.actionIndex" and err.file == str(d / "action.owl")
    assert err.line in _line(d / "action.owl", r'rdf:about="#left"')
    assert "left 1, right 2, stay 3" in err.hint  # what to do


def test_two_actions_of_one_action_index_are_named_with_a_line(tmp_path):
    """right given up's actionIndex 0: the message named the file only."""
    from kbs.ontology import ACT

    def edit(world, ns):
        world[ACT + "actionIndex"][world[ACT + "right"]] = [0]

    d = protege_edit(tmp_path / "o", edit)
    with pytest.raises(WrongValueError) as e:
        kbs.load(d, cache=False)
    err = e.value
    assert "actions ['up', 'right'] share actionIndex [0]" in str(err) and err.term == "right.actionIndex"
    assert err.file == str(d / "action.owl") and err.line in _line(d / "action.owl", r'rdf:about="#right"')


def test_actions_numbered_after_a_deletion_load(tmp_path):
    from kbs.ontology import ACT

    def edit(world, ns):
        owlready2.destroy_entity(world[ACT + "down"])
        for name, i in (("left", 1), ("right", 2), ("stay", 3)):
            world[ACT + "actionIndex"][world[ACT + name]] = [i]

    kb = kbs.load(protege_edit(tmp_path / "o", edit), cache=False)
    assert kb.rules.action_names == ("up", "left", "right", "stay")


# ---------------------------------------------------------------------------- named before HermiT runs
@pytest.fixture
def no_java(monkeypatch):
    """HermiT cannot run: an error other than ReasonerUnavailableError proves it was found before HermiT."""
    monkeypatch.setenv("KBS_JAVA", "/nonexistent/java")


def test_a_second_step_limit_added_in_protege_is_named_before_hermit(tmp_path, no_java):
    from kbs.ontology import PU

    def edit(world, ns):
        world[PU + "stepLimit"][world[PU + "paperGame"]] = [100, 200]

    d = protege_edit(tmp_path / "o", edit)
    with pytest.raises(WrongValueError) as e:
        kbs.load(d, cache=False)
    err = e.value
    f = d / "pursuit.owl"
    (l100,) = _line(f, r"<stepLimit\b.*>100</stepLimit>")
    (l200,) = _line(f, r"<stepLimit\b.*>200</stepLimit>")
    assert err.message.startswith(
        f"paperGame.stepLimit has 2 values, 100 (pursuit.owl:{l100}) and 200 (pursuit.owl:{l200}), "
        "but stepLimit is a functional property"
    )
    assert (err.file, err.line, err.term) == (str(f), l200, "paperGame.stepLimit")
    assert "delete the other stepLimit assertion of paperGame" in err.hint


def test_a_second_step_limit_typed_into_the_rdf_xml_names_its_line(onto_copy, no_java):
    f = onto_copy / "pursuit.owl"
    lines = f.read_text().splitlines(keepends=True)
    (first,) = _line(f, r"<stepLimit\b")
    lines.insert(first, lines[first - 1].replace(">100<", ">150<"))
    f.write_text("".join(lines))
    with pytest.raises(WrongValueError) as e:
        kbs.load(onto_copy, cache=False)
    assert f"100 (pursuit.owl:{first}) and 150 (pursuit.owl:{first + 1})" in e.value.message
    assert e.value.line == first + 1
    assert str(e.value).startswith(f"{f}:{first + 1}: paperGame.stepLimit has 2 values")


def test_one_value_typed_twice_is_not_two_values(onto_copy):
    f = onto_copy / "pursuit.owl"
    lines = f.read_text().splitlines(keepends=True)
    (first,) = _line(f, r"<stepLimit\b")
    lines.insert(first, lines[first - 1])
    f.write_text("".join(lines))
    assert kbs.load(onto_copy, cache=False).rules.step_limit == 100


@pytest.mark.parametrize(
    "action, extra, message",
    [
        (
            "stay",
            "HorizontalMove",
            "stay is asserted to be a HorizontalMove (a Move) and a Stay, but Move and Stay are disjoint",
        ),
        ("up", "HorizontalMove", "up is asserted to be a VerticalMove and a HorizontalMove, but VerticalMove and "),
    ],
)
def test_an_action_in_two_disjoint_classes_is_named_before_hermit(tmp_path, no_java, action, extra, message):
    from kbs.ontology import ACT

    def edit(world, ns):
        world[ACT + action].is_a.append(world[ACT + extra])

    d = protege_edit(tmp_path / "o", edit)
    with pytest.raises(InconsistentOntologyError) as e:
        kbs.load(d, cache=False)
    err = e.value
    f = d / "action.owl"
    assert err.message.startswith(message), err.message
    assert err.term == action and err.file == str(f)
    assert err.line in _line(f, rf'rdf:about="#{action}"')
    # and the disjointness axiom's own line
    m = re.search(r"disjoint \(action\.owl:(\d+)\)", err.message)
    assert m, err.message
    axiom = f.read_text().splitlines()[int(m.group(1)) - 1]
    assert "disjointWith" in axiom or "AllDisjointClasses" in axiom


# ---------------------------------------------------------------------------- formats
def _same_game(a, b):
    import dataclasses

    import numpy as np

    for f in dataclasses.fields(a):
        if f.name in ("ontology_hash", "ontology_files"):
            continue
        x, y = getattr(a, f.name), getattr(b, f.name)
        if f.name == "illegality_rules":
            assert [(r.name, r.cell, r.applies_to.tolist()) for r in x] == [
                (r.name, r.cell, r.applies_to.tolist()) for r in y
            ]
        elif isinstance(x, np.ndarray):
            assert np.array_equal(x, y), f.name
        else:
            assert x == y, f.name


def _resave(path, fmt):
    """The file re-saved in another syntax (rdflib's serializer; Protégé's File > Save as does the same)."""
    import rdflib

    g = rdflib.Graph().parse(path, format="xml")
    return g.serialize(format=fmt, encoding="utf-8")


@pytest.mark.parametrize("fmt", ["turtle", "nt"])
def test_turtle_or_ntriples_saved_as_owl_loads_to_the_same_game(onto_copy, rules, fmt):
    f = onto_copy / "pursuit.owl"
    f.write_bytes(_resave(f, fmt))
    from kbs.ontology import read_header

    assert read_header(f).syntax == {"turtle": "turtle", "nt": "ntriples"}[fmt]
    kb = kbs.load(onto_copy, cache=False)
    _same_game(kb.rules, rules)


@pytest.mark.parametrize("relative", [False, True])
def test_a_turtle_file_with_its_own_suffix_is_loaded(onto_copy, rules, relative, monkeypatch):
    """... from a directory named by its absolute path or by one relative to the working directory
    (a file URI needs an absolute path: the relative one once failed)."""
    f = onto_copy / "action.owl"
    (onto_copy / "action.ttl").write_bytes(_resave(f, "turtle"))
    f.unlink()
    if relative:
        monkeypatch.chdir(onto_copy.parent)
    kb = kbs.load(onto_copy.name if relative else onto_copy, cache=False)
    assert any(p.name == "action.ttl" for p in kb.files)
    _same_game(kb.rules, rules)


def test_pursuit_ttl_beside_the_old_pursuit_owl_is_refused_naming_both(onto_copy):
    (onto_copy / "pursuit.ttl").write_bytes(_resave(onto_copy / "pursuit.owl", "turtle"))
    with pytest.raises(OntologyError) as e:
        kbs.load(onto_copy, cache=False)
    msg = str(e.value)
    assert f"2 files define the ontology <https://w3id.org/kbs/pursuit>: {onto_copy / 'pursuit.owl'} and " in msg
    assert str(onto_copy / "pursuit.ttl") in msg and "keep one of them" in msg


def test_broken_turtle_names_the_syntax_and_line(onto_copy):
    f = onto_copy / "pursuit.owl"
    lines = _resave(f, "turtle").decode().splitlines()
    bad = next(i for i, ln in enumerate(lines) if "stepLimit" in ln and ln.strip().startswith(":stepLimit"))
    lines[bad] = lines[bad].replace(" ;", " ;;;;", 1).replace("100", '"100', 1)
    f.write_text("\n".join(lines) + "\n")
    with pytest.raises(OntologySyntaxError) as e:
        kbs.load(onto_copy, cache=False)
    assert "reads as Turtle" in e.value.message and "malformed XML" not in str(e.value)
    assert e.value.line == bad + 1


def test_functional_syntax_is_refused_by_name(onto_copy):
    (onto_copy / "state.owl").write_text(
        "Prefix(:=<https://w3id.org/kbs/state#>)\nOntology(<https://w3id.org/kbs/state>\n)\n"
    )
    with pytest.raises(OntologySyntaxError, match="OWL functional syntax, which kbs does not read") as e:
        kbs.load(onto_copy, cache=False)
    assert "RDF/XML" in e.value.hint and e.value.file == str(onto_copy / "state.owl")


def test_an_owl_xml_file_is_read(onto_copy):
    from kbs.ontology import find_files, load_world, read_header

    (onto_copy / "notes.owx").write_text(
        '<?xml version="1.0"?>\n'
        '<Ontology xmlns="http://www.w3.org/2002/07/owl#" ontologyIRI="https://example.org/notes">\n'
        "  <Import>https://w3id.org/kbs/pursuit</Import>\n"
        '  <Declaration><Class IRI="https://example.org/notes#Remark"/></Declaration>\n'
        "</Ontology>\n"
    )
    h = read_header(onto_copy / "notes.owx")
    assert (h.syntax, h.iri, h.imports) == ("owlxml", "https://example.org/notes", ["https://w3id.org/kbs/pursuit"])
    world = load_world(find_files(onto_copy))
    assert world["https://example.org/notes#Remark"] is not None
    assert kbs.load(onto_copy, cache=False).rules.step_limit == 100


def test_an_unclosed_element_is_reported_at_its_own_line(onto_copy):
    """Expat notices a deleted end tag at the next closing tag; kbs names the line of the element left open."""
    f = onto_copy / "action.owl"
    lines = f.read_text().splitlines()
    bad = next(i for i, ln in enumerate(lines) if "<rdfs:label" in ln and "</rdfs:label>" in ln)
    lines[bad] = lines[bad].replace("</rdfs:label>", "")
    f.write_text("\n".join(lines) + "\n")
    with pytest.raises(OntologySyntaxError) as e:
        kbs.load(onto_copy, cache=False)
    assert e.value.line == bad + 1 and e.value.column == lines[bad].index("<rdfs:label") + 1
    assert "<rdfs:label> is not closed" in e.value.message
    assert str(e.value).startswith(f"{f}:{bad + 1}:")
