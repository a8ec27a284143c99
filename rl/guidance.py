"""Guidance sources: who marks salient cells during training (the paper's adaptable method, IV.D).

A guidance source gives, at any step of a training episode, a set of salient cells for each
grid (possibly none). One interface, chosen by name (``TrainConfig.guidance``)::

    none            no guidance (the baseline)
    oracle          a scripted guide: the free cells around each live prey that a predator must
                    still take to capture it (rl.policies.blocking_cells minus the cells
                    predators already hold), marked at a step with probability guidance_rate
    replay:PATH     the cells of a guidance log replayed (a run's guidance.jsonl, written by
                    every guided run, so a person's session can be replayed exactly)

A person guiding through a web page is a source behind the same interface (the adaptable
interface's issue); the scripted oracle is its reproducible twin for experiments and tests.

How training uses the cells (rl.train): an exploring predator (an epsilon draw) moves along a
legal action that brings it closer to its nearest salient cell, when one does (steering
exploration toward salient cells); a transition is *guided* when the predator's step brought it
closer to a salient cell of that step, and aPER raises guided transitions' priority
(rl.replay). The cells are recorded with each step (run:salientCell) and show in explanations.

    src = make_source("oracle", rules, shape=(10, 10), seed=0, rate=1.0)
    cells = src.salient(episode=3, t=0, predators=(B,P,2), prey=(B,Q,2), prey_alive=(B,Q))
    # -> [[(r, c), ...] for each grid]
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Protocol

import numpy as np

from kbs.rules import Rules

Cells = list[tuple[int, int]]


class GuidanceSource(Protocol):
    name: str

    def salient(
        self, episode: int, t: int, predators: np.ndarray, prey: np.ndarray, prey_alive: np.ndarray
    ) -> list[Cells]:
        """The salient cells of each grid (B lists) at step t; grid b plays the run's episode number
        ``episode + b``. predators (B, P, 2), prey (B, Q, 2), prey_alive (B, Q)."""
        ...


class NoGuidance:
    name = "none"

    def salient(self, episode, t, predators, prey, prey_alive) -> list[Cells]:
        return [[] for _ in range(len(predators))]


class ScriptedOracle:
    """Marks, for each live prey, its neighbour cells that predators must block and do not yet hold."""

    name = "oracle"

    def __init__(self, rules: Rules, shape, seed: int = 0, rate: float = 1.0, rng: np.random.Generator | None = None):
        from .policies import blocking_cells

        if not 0.0 <= rate <= 1.0:
            raise ValueError(f"guidance_rate must be in [0, 1], got {rate}")
        self.rules, self.shape, self.rate = rules, tuple(shape), float(rate)
        self.rng = rng if rng is not None else np.random.default_rng([int(seed), 0x6775])
        H, W = self.shape
        self._needed = {
            (r, c): [x for x in blocking_cells(rules, self.shape, (r, c)) if 0 <= x[0] < H and 0 <= x[1] < W]
            for r in range(H)
            for c in range(W)
        }

    def salient(self, episode, t, predators, prey, prey_alive) -> list[Cells]:
        predators, prey, alive = np.asarray(predators), np.asarray(prey), np.asarray(prey_alive, bool)
        out = []
        marks = self.rng.random(len(predators)) < self.rate
        for b in range(len(predators)):
            cells: Cells = []
            if marks[b]:
                held = {tuple(x) for x in predators[b].tolist()}
                for q in np.flatnonzero(alive[b]).tolist():
                    for cell in self._needed[tuple(prey[b, q].tolist())]:
                        if cell not in held and cell not in cells:
                            cells.append(cell)
            out.append(cells)
        return out


class ReplayedGuidance:
    """The cells of a guidance log (JSON lines ``{"episode", "t", "cells"}``; "grid" is informational), replayed."""

    name = "replay"

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"no guidance log at {self.path} (a guided run writes runs/NAME/guidance.jsonl)")
        self._cells: dict[tuple[int, int], Cells] = {}
        for i, line in enumerate(self.path.read_text().splitlines(), 1):
            if not line.strip():
                continue
            try:
                row = json.loads(line)
                key = (int(row["episode"]), int(row["t"]))
                self._cells[key] = [(int(r), int(c)) for r, c in row["cells"]]
            except (ValueError, KeyError, TypeError) as e:
                raise ValueError(
                    f"{self.path}, line {i}: not a guidance record ({e}); expected "
                    '{"episode": N, "t": T, "grid": G, "cells": [[row, col], ...]}'
                ) from None

    def salient(self, episode, t, predators, prey, prey_alive) -> list[Cells]:
        return [list(self._cells.get((int(episode) + b, int(t)), [])) for b in range(len(predators))]


def make_source(
    spec: str, rules: Rules, shape, seed: int = 0, rate: float = 1.0, rng: np.random.Generator | None = None
) -> GuidanceSource:
    """A guidance source by name: ``none``, ``oracle``, ``replay:PATH`` (see the module docstring)."""
    name, _, arg = str(spec).partition(":")
    if name == "none":
        return NoGuidance()
    if name == "oracle":
        return ScriptedOracle(rules, shape, seed=seed, rate=rate, rng=rng)
    if name == "replay":
        if not arg:
            raise ValueError("guidance 'replay:PATH' needs the path of a guidance log")
        return ReplayedGuidance(arg)
    raise ValueError(f"unknown guidance source {spec!r}: none, oracle or replay:PATH")


# ---------------------------------------------------------------------------------------- steering
def toward(rules: Rules, predators: np.ndarray, cells: Sequence[Cells], mask: np.ndarray) -> np.ndarray:
    """(B, P, A) bool: the legal actions that bring each predator closer (Manhattan) to its nearest
    salient cell of its grid; all False where the grid has no salient cell or no action does."""
    predators = np.asarray(predators)
    B, P, _ = predators.shape
    out = np.zeros(mask.shape, dtype=bool)
    delta = np.asarray(rules.action_delta)  # (A, 2)
    for b in range(B):
        if not cells[b]:
            continue
        g = np.asarray(cells[b])  # (G, 2)
        here = np.abs(predators[b][:, None, :] - g[None]).sum(-1)  # (P, G)
        nearest = g[here.argmin(1)]  # (P, 2)
        now = here.min(1)  # (P,)
        after = np.abs(predators[b][:, None, :] + delta[None] - nearest[:, None, :]).sum(-1)  # (P, A)
        out[b] = (after < now[:, None]) & mask[b]
    return out


def closer(predators: np.ndarray, next_predators: np.ndarray, cells: Sequence[Cells]) -> np.ndarray:
    """(B, P) bool: the predators whose step brought them closer to a salient cell of their grid."""
    predators, next_predators = np.asarray(predators), np.asarray(next_predators)
    B, P, _ = predators.shape
    out = np.zeros((B, P), dtype=bool)
    for b in range(B):
        if not cells[b]:
            continue
        g = np.asarray(cells[b])
        before = np.abs(predators[b][:, None, :] - g[None]).sum(-1).min(1)
        after = np.abs(next_predators[b][:, None, :] - g[None]).sum(-1).min(1)
        out[b] = after < before
    return out
