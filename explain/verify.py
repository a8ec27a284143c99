"""`--verify`: ask HermiT (kbs.verify) for the legal actions of one recorded state and compare.

The state is rebuilt from the record alone: the grid's shape, every predator's cell before the
step (run:fromCell), and the live prey's cells (the st:PreyLocation entities the predators
observed). HermiT classifies each predator's options (pu:LegalOption, and the rule classes of
pu:IllegalOption); the verdict agrees when, for every shown predator, the legal actions and
the rules behind each illegal one are those recorded (run:blockedBy). This is the only part of
explain that imports owlready2 and starts Java.
"""

from __future__ import annotations

import time

import numpy as np

from .model import Verification


def verify_step(ex, t: int | None = None, kb=None) -> Verification:
    from kbs.verify import State, verify_states

    if not ex.steps:
        raise ValueError("no step to verify")
    step = ex.steps[0] if t is None else ex.step(t)
    kb = kb if kb is not None else getattr(ex, "_kb", None)
    if kb is None:
        return Verification(
            step=step.t, agrees=False, note="the run's ontologies could not be loaded: nothing to ask HermiT"
        )
    rules = kb.rules
    preds = [step.predators[n] for n in ex.episode.predators]
    prey_names = sorted(set(ex.episode.prey) | set(step.prey))
    prey = [step.prey.get(n, (0, 0)) for n in prey_names]
    alive = [n in step.prey for n in prey_names]
    state = State(
        ex.episode.shape,
        np.array(preds, dtype=np.int64).reshape(-1, 2),
        np.array(prey, dtype=np.int64).reshape(-1, 2),
        np.array(alive, dtype=bool),
    )
    t0 = time.perf_counter()
    verdict = verify_states(kb, [state])[0]
    dt = time.perf_counter() - t0
    names = list(rules.action_names)
    rule_names = [r.name for r in rules.illegality_rules]
    per_agent = []
    for d in step.decisions:
        i = ex.episode.predators.index(d.agent)
        hermit = [names[a] for a in range(len(names)) if verdict.legal[i, a]]
        hermit_rules = {
            names[a]: [rule_names[r] for r in range(len(rule_names)) if verdict.rule_hits[i, a, r]]
            for a in range(len(names))
            if not verdict.legal[i, a]
        }
        recorded = [o.action.name for o in d.options if o.legal]
        recorded_rules = {o.action.name: [r.rule.name for r in o.reasons] for o in d.options if not o.legal}
        illegal_entailed = all(verdict.illegal[i, a] for a in range(len(names)) if not verdict.legal[i, a])
        same_rules = {a: sorted(r) for a, r in hermit_rules.items()} == {
            a: sorted(r) for a, r in recorded_rules.items()
        }
        agrees = sorted(hermit) == sorted(recorded) and illegal_entailed and same_rules
        per_agent.append(
            {
                "agent": d.agent,
                "recorded": recorded,
                "hermit": hermit,
                "recorded_rules": recorded_rules,
                "hermit_rules": hermit_rules,
                "agrees": bool(agrees),
            }
        )
    note = ""
    if not all(f.get("matches", True) for f in ex.run.ontology_files):
        note = "the ontology files changed since the run: HermiT reasoned over the current ones"
    return Verification(
        step=step.t, agrees=all(a["agrees"] for a in per_agent), per_agent=per_agent, seconds=dt, note=note
    )
