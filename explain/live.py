"""A live state's options, worded as `kbs explain` words them: for the guidance page (rl.guide_server).

`kbs explain` reads a recorded step; a page that shows the episode being trained has no record
yet, only positions. `options` asks the knowledge base (`kbs.inquiry`: the legal actions and the
rule of pursuit.owl that blocks each illegal one) and words each illegal option with the very
functions the explanation renderers use (`explain.reader._reason`, `explain.describe.illegal`),
so the page and `kbs explain` say the same thing about the same state. explain never imports rl.

    options(rules, (5, 5), {"predator_0": (0, 4), ...}, {"prey_0": (2, 2)}, "predator_0")
    # -> [{"action": "up", "legal": False, "rules": ["BoundaryBlockedOption"],
    #      "why": "up is illegal: the cell above (-1, 4) is an OffGridCell: ... — rule ..."}, ...]
"""

from __future__ import annotations

import numpy as np

from . import describe
from .model import Option, StepExplanation
from .ontology import OntologyView
from .reader import _reason


def options(rules, shape, predators: dict, prey: dict, agent: str, view: OntologyView | None = None) -> list[dict]:
    """Every action of the action ontology for `agent` in this state: legal or not, and why not.

    predators: name -> (row, col) in index order; prey: name -> (row, col) of the live prey."""
    from kbs import inquiry

    view = view or OntologyView(rules)
    names = list(predators)
    i = names.index(agent)
    pred = np.asarray([list(predators[n]) for n in names], dtype=np.int64)[None]
    prey_a = np.asarray([list(c) for c in prey.values()], dtype=np.int64).reshape(1, -1, 2)
    alive = np.ones(prey_a.shape[:2], dtype=bool)
    legal = inquiry.legal_action_mask(rules, tuple(shape), pred, prey_a, alive)[0, i]
    blocked = inquiry.illegality_reasons(rules, tuple(shape), pred, prey_a, alive)[0, i]
    step = StepExplanation(t=0, predators={n: tuple(predators[n]) for n in names}, prey=dict(prey))
    here = tuple(predators[agent])
    out = []
    for a, name in enumerate(rules.action_names):
        delta = view.action_delta(name)
        target = (here[0] + delta[0], here[1] + delta[1]) if delta is not None else here
        op = Option(action=view.term(name), legal=bool(legal[a]), target=target)
        rules_fired = [r for k, r in enumerate(rules.illegality_rules) if blocked[a, k]]
        if not op.legal:
            for r in rules_fired:
                op.reasons.append(_reason(view, r.iri, target, delta, tuple(shape), step, agent))
        out.append(
            {
                "action": name,
                "legal": op.legal,
                "target": list(target),
                "rules": [r.name for r in rules_fired] if not op.legal else [],
                "why": describe.illegal(op) if not op.legal else "",
            }
        )
    return out
