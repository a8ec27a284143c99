"""The usual Protégé slips are refused with a message that says where (file, line, term) and what to do."""

import re

import owlready2
import pytest

import kbs
from kbs.errors import InconsistentOntologyError, WrongValueError
from tests.kbs.conftest import protege_edit


def _line(path, pattern):
    """1-based line numbers of `path` matching the regex."""
    return [i for i, line in enumerate(path.read_text().splitlines(), 1) if re.search(pattern, line)]


# ---------------------------------------------------------------------------- actionIndex gaps
def test_deleting_down_leaves_an_action_index_gap_that_is_refused_not_renumbered(tmp_path):
    from kbs.ontology import ACT

    def edit(world, ns):
        owlready2.destroy_entity(world[ACT + "down"])

    d = protege_edit(tmp_path / "o", edit)
    with pytest.raises(WrongValueError) as e:
        kbs.load(d, cache=False)
    err = e.value
    msg = str(err)
    assert "actionIndex values must run 0..3 with no gap" in msg
    assert "missing: 1" in msg and "up 0" in msg and "left 2" in msg
    assert err.term == "left.actionIndex" and err.file == str(d / "action.owl")
    assert err.line in _line(d / "action.owl", r'rdf:about="#left"')
    assert "left 1, right 2, stay 3" in err.hint  # what to do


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
