"""Summaries of an episode: HIGHLIGHTS (Amir & Amir, 2018), the k most important moments.

A decision's importance is ``max Q - min Q`` over its legal actions: how much it mattered,
by the agent's own estimate, which action was taken there. A step's importance is the largest
of its (shown) decisions'. `highlights` keeps the k steps of highest importance, most important
first (ties: the earlier step first), each with its full explanation.
"""

from __future__ import annotations

import copy

SUMMARIES = ("highlights",)


def importance(q_values, legal) -> float | None:
    """max Q - min Q over the legal actions (None without Q-values or legal actions)."""
    qs = [q for q, ok in zip(q_values, legal) if ok and q is not None]
    return (max(qs) - min(qs)) if qs else None


def highlights(ex, k: int = 5):
    """A copy of the explanation holding only its k most important steps, ranked."""
    if k < 1:
        raise ValueError("--k must be at least 1")
    scored = [s for s in ex.steps if s.importance is not None]
    scored.sort(key=lambda s: (-s.importance, s.t))
    out = copy.copy(ex)
    out.steps = []
    for rank, s in enumerate(scored[:k], start=1):
        s = copy.copy(s)
        s.rank = rank
        out.steps.append(s)
    out.summary, out.k = "highlights", k
    if not scored:
        out.notes = list(ex.notes) + ["no step has Q-values recorded: nothing to rank"]
    return out


def summarize(ex, kind: str, k: int = 5):
    if kind == "highlights":
        return highlights(ex, k)
    from .errors import ExplainError

    raise ExplainError(f"unknown summary {kind!r}; the summaries are: {', '.join(SUMMARIES)}")
