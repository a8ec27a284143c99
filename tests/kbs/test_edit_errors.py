"""The usual Protégé slips are refused with a message that says where (file, line, term) and what to do."""

import re

import owlready2
import pytest

import kbs
from kbs.errors import WrongValueError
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
