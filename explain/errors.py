"""Errors `kbs explain` reports on bad input (exit 2), each saying what there is instead."""

from __future__ import annotations

from collections.abc import Sequence

from kbs.errors import UsageError
from kbs.records import errors as records_errors


class ExplainError(UsageError):
    """Bad input to an explanation: an unknown run, an episode, step or agent that is not recorded."""


class NoRunsError(ExplainError):
    pass


# One UnknownRunError for every command: the records layer's (a UsageError, exit 2).
UnknownRunError = records_errors.UnknownRunError


class EpisodeOutOfRange(ExplainError):
    def __init__(self, episode: int, run: str, numbers: list[int], pending: Sequence[int] = (), journal: str = ""):
        """``pending``: the episodes still in the run's journal (``journal``: its directory, and how they
        get to the store), not yet in its store: a run killed a moment ago, its recorder still committing."""
        self.episode, self.run, self.numbers = episode, run, list(numbers)
        if episode in pending or (pending and not numbers):
            msg = (
                f"episode {episode} of run {run!r} is not in its store yet: "
                + (f"it is in the journal, {journal}" if episode in pending else f"{len(pending)} episode"
                   f"{'s' if len(pending) != 1 else ''} are in the journal, {journal}")
            )  # fmt: skip
        elif not numbers:
            msg = f"run {run!r} has no recorded episodes (was it trained with --no-record?)"
        else:
            lo, hi = min(numbers), max(numbers)
            span = f"{lo}-{hi}" if len(numbers) == hi - lo + 1 else ", ".join(map(str, numbers[:20]))
            msg = (
                f"episode {episode} is not recorded in run {run!r}: it has {len(numbers)} "
                f"episode{'s' if len(numbers) != 1 else ''} ({span})"
            )
        super().__init__(msg)


class StepOutOfRange(ExplainError):
    def __init__(self, steps: list[int], episode: int, known: list[int]):
        self.steps, self.known = list(steps), list(known)
        bad = ", ".join(str(s) for s in steps)
        span = f"{min(known)}-{max(known)}" if known else "none"
        super().__init__(
            f"step {bad} is not in episode {episode}: it has {len(known)} "
            f"step{'s' if len(known) != 1 else ''} (t = {span})"
        )


class UnknownAgentError(ExplainError):
    def __init__(self, agent: str, known: list[str]):
        self.agent, self.known = agent, list(known)
        super().__init__(f"no predator named {agent!r} in this episode; the predators are: {', '.join(known)}")


class UnknownFormatError(ExplainError):
    def __init__(self, name: str, known: list[str]):
        self.name, self.known = name, list(known)
        super().__init__(f"unknown explanation format {name!r}; the formats are: {', '.join(known)}")
