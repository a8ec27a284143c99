import json
import subprocess
import sys

import numpy as np
import pytest

import kbs
from kbs import inquiry
from tests.conftest import ONTOLOGIES


def test_paper_defaults_compiled_from_ontologies(rules):
    assert rules.action_names == ("up", "down", "left", "right", "stay")
    assert rules.action_delta.tolist() == [[-1, 0], [1, 0], [0, -1], [0, 1], [0, 0]]
    assert rules.is_stay.tolist() == [False, False, False, False, True]
    assert rules.neighbourhood == "vonNeumann4"
    assert sorted(map(tuple, rules.neighbour_offsets.tolist())) == [(-1, 0), (0, -1), (0, 1), (1, 0)]
    assert rules.step_limit == 100
    assert set(rules.prey_modes) == {"F", "R"}
    assert rules.prey_modes["R"].escapes and not rules.prey_modes["F"].escapes
    assert (rules.max_predators_per_cell, rules.max_prey_per_cell, rules.prey_may_share_with_predator) == (1, 1, True)
    assert [r.name for r in rules.illegality_rules] == ["BoundaryBlockedOption", "ConflictBlockedOption"]
    conflict = rules.illegality_rules[1]
    assert conflict.cell == "ConflictCell" and conflict.applies_to.tolist() == [True, True, True, True, False]
    assert set(rules.capture_blocking) == {"OffGridCell", "ConflictCell"}
    assert {r.name: (r.event, r.value) for r in rules.rewards} == {
        "step_cost": ("step", -1.0),
        "capture_reward": ("capture", 10.0),
        "conflict_penalty": ("conflict", -1.0),
        "distance_cost": ("blocking_distance", -0.1),
    }


def test_class_paths(kb):
    assert kb.class_path("right") == ["right", "HorizontalMove", "Move", "Action"]
    assert kb.class_path("up") == ["up", "VerticalMove", "Move", "Action"]
    assert kb.class_path("stay") == ["stay", "Stay", "Action"]
    assert kb.class_path("ConflictCell")[0] == "ConflictCell"
    with pytest.raises(KeyError, match="not an action"):
        kb.class_path("jump")


def test_labels_and_comments_everywhere(rules):
    # every term of our vocabularies carries a label and a comment (Protégé shows them)
    missing = [n for n in rules.labels if not rules.comments.get(n)]
    assert not missing, f"terms without rdfs:comment: {missing}"


def test_warm_start_reads_the_cache_without_owlready2(tmp_path):
    env = {"KBS_CACHE_DIR": str(tmp_path), "PATH": "/usr/bin:/bin"}
    code = (
        f"import sys, time, kbs; t=time.perf_counter(); kb=kbs.load({str(ONTOLOGIES)!r}); "
        "print(__import__('json').dumps({'cache': kb.from_cache, 'owlready2': 'owlready2' in sys.modules, "
        "'s': time.perf_counter()-t}))"
    )
    cold = json.loads(
        subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout
    )
    warm = json.loads(
        subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout
    )
    assert cold["cache"] is False and cold["owlready2"] is True
    assert warm["cache"] is True and warm["owlready2"] is False
    assert warm["s"] < cold["s"]


def test_cache_is_keyed_by_content(onto_copy, tmp_path, monkeypatch):
    monkeypatch.setenv("KBS_CACHE_DIR", str(tmp_path / "cache"))
    a = kbs.load(onto_copy)
    assert not a.from_cache
    assert kbs.load(onto_copy).from_cache
    p = onto_copy / "pursuit.owl"
    p.write_text(p.read_text().replace(">100<", ">37<"))
    b = kbs.load(onto_copy)
    assert not b.from_cache and b.rules.step_limit == 37


def test_legal_actions_batched(kb):
    rules = kb.rules
    # 3x4 grid: predator 0 in the top-left corner, predator 1 right of it, prey below predator 0
    preds = np.array([[[0, 0], [0, 1]]])
    prey = np.array([[[1, 0]]])
    mask = kb.legal_actions((3, 4), preds, prey)
    up, down, left, right, stay = (rules.action_index(a) for a in ("up", "down", "left", "right", "stay"))
    assert mask.shape == (1, 2, 5)
    assert not mask[0, 0, up] and not mask[0, 0, left]  # boundary
    assert not mask[0, 0, right]  # predator 1 is there: a ConflictCell
    assert mask[0, 0, down] and mask[0, 0, stay]  # the prey's cell may be shared
    assert not mask[0, 1, left] and mask[0, 1, right] and mask[0, 1, down]
    reasons = inquiry.illegality_reasons(rules, (3, 4), preds, prey)
    assert reasons[0, 0, up].tolist() == [True, False] and reasons[0, 0, right].tolist() == [False, True]


def test_conflict_free_cells_and_paths(kb):
    preds = np.array([[0, 0], [1, 1], [2, 0]])
    free = kb.conflict_free_cells((3, 3), preds, np.array([[0, 2]]))[0]
    assert free[0, 0, 0] and not free[0, 1, 1] and not free[0, 2, 0]  # own cell free, others' not
    assert free[1, 1, 1] and not free[1, 0, 0]
    path = kb.shortest_path((3, 3), preds, np.array([[0, 2]]), 0, (2, 2))
    assert path[0] == (0, 0) and path[-1] == (2, 2) and (1, 1) not in path and len(path) == 5
    walled = np.array([[0, 0], [0, 1], [1, 0]])
    assert kb.shortest_path((3, 3), walled, np.zeros((0, 2)), 0, (2, 2)) is None


def test_capture_rule(kb):
    r = kb.rules
    # corner prey, two predators on its two neighbours: captured
    assert inquiry.capture_mask(r, (4, 4), [[0, 1], [1, 0]], [[0, 0]])[0, 0]
    # edge prey needs three
    assert not inquiry.capture_mask(r, (4, 4), [[0, 0], [1, 1]], [[0, 1]])[0, 0]
    assert inquiry.capture_mask(r, (4, 4), [[0, 0], [1, 1], [0, 2]], [[0, 1]])[0, 0]
    # a predator on the prey's own cell does not prevent the capture
    assert inquiry.capture_mask(r, (4, 4), [[0, 0], [1, 1], [0, 2], [0, 1]], [[0, 1]])[0, 0]
    # interior prey with three predators is never captured
    assert not inquiry.capture_mask(r, (4, 4), [[0, 1], [1, 0], [1, 2]], [[1, 1]])[0, 0]
    # a dead prey is not captured again
    assert not inquiry.capture_mask(r, (4, 4), [[0, 1], [1, 0]], [[0, 0]], [[False]])[0, 0]
