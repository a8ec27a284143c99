"""explain: decisions read from recorded runs, rendered as paths through the ontologies.

    import explain
    ex = explain.load_episode("runs/demo", 12)          # an Explanation (explain.model)
    print(explain.render(ex, "text"))                    # text | markdown | json | html
    top = explain.highlights(ex, k=5)                    # the 5 most important steps (max Q - min Q)
    top.verification = explain.verify_step(top)          # HermiT re-derives a step's legal actions

`kbs explain --episode 12` is the command line (explain.cli). explain reads records through
SPARQL on the run's store and the ontologies through kbs; it never imports rl or torch, and
imports owlready2 only to verify. Submodules load on first use, to keep start-up short.
"""

from __future__ import annotations

from importlib import import_module

_LAZY = {
    "load_episode": ("explain.reader", "load_episode"),
    "resolve_run": ("explain.reader", "resolve_run"),
    "list_runs": ("explain.reader", "list_runs"),
    "render": ("explain.plugin", "render"),
    "renderers": ("explain.plugin", "names"),
    "highlights": ("explain.summary", "highlights"),
    "verify_step": ("explain.verify", "verify_step"),
    "Explanation": ("explain.model", "Explanation"),
    "StepExplanation": ("explain.model", "StepExplanation"),
    "DecisionExplanation": ("explain.model", "DecisionExplanation"),
    "ExplainError": ("explain.errors", "ExplainError"),
}

__all__ = sorted(_LAZY)


def __getattr__(name):
    if name in _LAZY:
        mod, attr = _LAZY[name]
        value = getattr(import_module(mod), attr)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'explain' has no attribute {name!r}")
