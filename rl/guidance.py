"""Guidance sources: who marks salient cells during training (the paper's adaptable method, IV.D).

A guidance source gives, at any step of a training episode, a set of salient cells for each
grid (possibly none). One interface, chosen by name (``TrainConfig.guidance``)::

    none            no guidance (the baseline)
    oracle          a scripted guide: the free cells around each live prey that a predator must
                    still take to capture it (rl.policies.blocking_cells minus the cells
                    predators already hold), marked at a step with probability guidance_rate
    replay:PATH     the cells of a guidance log replayed (a run's guidance.jsonl, written by
                    every guided run, so a person's session can be replayed exactly)
    web             a person at a web page (rl.guide_server): clicks mark cells salient while the
                    predators train; the page shows the live grid and the KBS's legal actions

The scripted oracle is the person's reproducible twin for experiments and tests. Every source
says who marked each cell (``last_provenance``: per grid, the agent of each cell and the clicks
that took effect at this step, with their latency) and describes its agents (``agents``: the
prov:Agent individuals of the run store): a person (one per page connection), the oracle, or a
replayed log acting on behalf of whoever made it.

How training uses the cells (rl.train), part by part, each a config switch (``kbs experiment --ablation``):

- guided exploration (``guided_exploration``): each predator gets one target cell (:class:`Steering`:
  predators spread over the cells, distances in the action ontology's moves); an exploring predator (an
  epsilon draw) takes a legal action toward its target when one gets closer, and on guided exploration's
  own schedule (``guide_explore_start`` -> ``guide_explore_end``) a predator steers even when it would not
  explore, so guidance keeps acting after epsilon has decayed;
- aPER (``replay = "aper"``): a transition is *guided* when the step brought the predator closer to its
  target **and** its action was not the greedy one: information the agent did not already act on. aPER
  raises guided transitions' priority (rl.replay, ``aper_variant``);
- potential-based shaping (``shaping``): the learning reward gets gamma * phi(s') - phi(s), with phi minus
  the moves to the target (Ng, Harada & Russell 1999: the optimal policy is kept);
- salient-cell inputs (``salient_tokens``): the nearest ``salient_slots`` cells, as offsets, are appended
  to each predator's observation (the knowledge attention network's SalientCellLocation tokens).

The cells are recorded with each step (run:salientCell) and show in explanations.

    src = make_source("oracle", rules, shape=(10, 10), seed=0, rate=1.0)
    cells = src.salient(episode=3, t=0, predators=(B,P,2), prey=(B,Q,2), prey_alive=(B,Q))
    # -> [[(r, c), ...] for each grid]
"""

from __future__ import annotations

import json
import queue
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Protocol

import numpy as np

from kbs.grid import move_distance_table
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
    agents: dict[str, dict] = {}
    last_provenance = None

    def salient(self, episode, t, predators, prey, prey_alive) -> list[Cells]:
        return [[] for _ in range(len(predators))]


class ScriptedOracle:
    """Marks, for each live prey, its neighbour cells that predators must block and do not yet hold."""

    name = "oracle"
    agents = {"oracle": {"kind": "oracle", "label": "the scripted oracle (rl.guidance.ScriptedOracle)"}}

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
        self.last_provenance = [(["oracle"] * len(c), []) for c in out]
        return out


def _whole(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


class ReplayedGuidance:
    """The cells of a guidance log (JSON lines ``{"episode", "t", "cells"}``; "grid" is informational), replayed.

    ``shape``: the replaying run's grid; a cell outside it (a log of another grid size) is refused, as is
    a line that is not a record (numbers that are not whole, "by" that is not a list of names): it would
    steer predators toward a cell that is not there and be recorded as marked."""

    name = "replay"

    def __init__(self, path: str | Path, shape=None):
        self.path = Path(path)
        if self.path.is_dir():  # a run's directory, most likely: its log is inside
            raise FileNotFoundError(
                f"{self.path} is a directory, not a guidance log (a guided run writes runs/NAME/guidance.jsonl: "
                f"replay:{self.path / 'guidance.jsonl'})"
            )
        if not self.path.is_file():
            raise FileNotFoundError(f"no guidance log at {self.path} (a guided run writes runs/NAME/guidance.jsonl)")
        self._cells: dict[tuple[int, int], Cells] = {}
        self._prov: dict[tuple[int, int], tuple[list[str], list[dict]]] = {}
        self._line: dict[tuple[int, int], int] = {}  # the line of each step, for an error naming both
        import hashlib

        digest = hashlib.sha256()
        made_by: list[str] = []
        with open(self.path, "rb") as f:  # line by line: one pass, and not the whole file in memory twice
            for i, raw in enumerate(f, 1):
                digest.update(raw)
                try:
                    line = raw.decode("utf-8")
                    if not line.strip():
                        continue
                    row = json.loads(line)
                    key = (row["episode"], row["t"])
                    cells = [tuple(x) for x in row["cells"]]
                    by, marks = row.get("by", []), row.get("marks", [])
                    if not (all(map(_whole, key)) and all(len(x) == 2 and all(map(_whole, x)) for x in cells)):
                        raise ValueError("episode, t and each cell's row and col must be whole numbers")
                    if not (isinstance(by, list) and all(isinstance(x, str) for x in by) and isinstance(marks, list)):
                        raise ValueError('"by" must be a list of names and "marks" a list')
                except (ValueError, KeyError, TypeError) as e:
                    raise ValueError(
                        f"{self.path}, line {i}: not a guidance record ({e}); expected "
                        '{"episode": N, "t": T, "grid": G, "cells": [[row, col], ...]}'
                    ) from None
                off = [
                    list(x) for x in cells if shape is not None and not (0 <= x[0] < shape[0] and 0 <= x[1] < shape[1])
                ]
                if off:
                    raise ValueError(
                        f"{self.path}, line {i}: cell {off[0]} is outside this run's {shape[0]}x{shape[1]} grid "
                        "(a log of a run on another grid: replay it with that run's --grid-size and --grid-width)"
                    )
                if key in self._line:  # two logs joined, or one appended to twice: which to replay is not known
                    raise ValueError(
                        f"{self.path}, line {i}: episode {key[0]} step {key[1]} again (first at line "
                        f"{self._line[key]}): a guidance log has one line a step"
                    )
                self._line[key] = i
                self._cells[key] = cells
                self._prov[key] = (by, marks)
                made_by += [x for x in by if x not in made_by]
        self.sha256 = digest.hexdigest()
        self.agent = f"replay-{self.sha256[:12]}"

        self.agents = {
            self.agent: {
                "kind": "replay",
                "label": f"a replay of {self.path.name} (sha-256 {self.sha256[:12]})",
                "file": self.sha256,
                "on_behalf_of": made_by,
            }
        }

    def salient(self, episode, t, predators, prey, prey_alive) -> list[Cells]:
        keys = [(int(episode) + b, int(t)) for b in range(len(predators))]
        out = [list(self._cells.get(k, [])) for k in keys]
        # the log's own attribution is kept (a replayed log equals the original); the run store says
        # the replay marked them, on behalf of those (rl.train records self.agent beside)
        self.last_provenance = [
            (self._prov[k][0] if k in self._prov else [], self._prov[k][1] if k in self._prov else []) for k in keys
        ]
        return out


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
        return ReplayedGuidance(arg, shape)
    if name == "web":
        return WebGuidance(rules, shape)
    raise ValueError(f"unknown guidance source {spec!r}: none, oracle, replay:PATH or web")


# ---------------------------------------------------------------------------------------- steering
class Steering:
    """How salient cells steer predators, in the action ontology's own distance (kbs.grid's move-distance table).

    Each predator of a grid is given one salient cell, its *target*: pairs (predator, cell) are taken nearest
    first, each cell and each predator once, so predators spread over the marked cells instead of all heading
    for the same one; a predator left over (more predators than cells) takes its nearest cell. Distances are
    the fewest moves on the empty grid (so with diagonal moves they are not Manhattan).

        st = Steering(rules, (H, W))
        target, has = st.targets(predators (B, P, 2), cells)      # (B, P, 2) int, (B, P) bool
        ok = st.toward(predators, cells, mask)                     # (B, P, A) legal actions that get closer
        st.closer(predators, next_predators, cells)                # (B, P) the step got closer to the target
    """

    def __init__(self, rules: Rules, shape):
        self.rules = rules
        self.H, self.W = int(shape[0]), int(shape[1])
        self.table = move_distance_table(rules, self.H, self.W)
        self._rows = self.table.tolist()  # the same table as Python floats: targets() looks up a dozen entries
        self._origin = np.array([self.H - 1, self.W - 1])  # the table's index of displacement (0, 0)
        self._last = np.array([2 * self.H - 2, 2 * self.W - 2])
        self.delta = np.asarray(rules.action_delta, dtype=np.int64)  # (A, 2)

    def distance(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Fewest moves from cells ``a`` to cells ``b`` (broadcast, (..., 2) each) on the empty grid."""
        d = np.subtract(b, a)
        # the table's index, a move off the grid clipped (it is illegal anyway): in place on both columns at once,
        # with minimum/maximum, as np.clip costs ~10x more here
        d += self._origin
        np.maximum(d, 0, out=d)
        np.minimum(d, self._last, out=d)
        return self.table[d[..., 0], d[..., 1]]

    def targets(self, predators: np.ndarray, cells: Sequence[Cells]) -> tuple[np.ndarray, np.ndarray]:
        """Each predator's target cell (B, P, 2) int64 and whether it has one (B, P) bool (the class docstring).
        A few predators and cells a grid: Python numbers, not numpy arrays of a dozen entries."""
        predators = np.asarray(predators)
        B, P, _ = predators.shape
        if not any(cells[b] for b in range(B)):
            return np.zeros((B, P, 2), dtype=np.int64), np.zeros((B, P), dtype=bool)
        H, W, rows = self.H, self.W, self._rows
        target = [[[0, 0]] * P for _ in range(B)]
        has = [[False] * P for _ in range(B)]
        for b, here in enumerate(predators.tolist()):
            if not cells[b]:
                continue
            g = np.asarray(cells[b], dtype=np.int64).reshape(-1, 2).tolist()
            # moves from each predator to each cell: distance(), displacements clipped to the table
            d = [
                [rows[min(max(r - pr + H - 1, 0), 2 * H - 2)][min(max(c - pc + W - 1, 0), 2 * W - 2)] for r, c in g]
                for pr, pc in here
            ]
            free_p, free_k = list(range(P)), list(range(len(g)))
            for _ in range(min(P, len(g))):
                best, bp, bk = np.inf, free_p[0], free_k[0]
                for p in free_p:  # nearest pair first; ties in index order (row-major, as np.argmin)
                    dp = d[p]
                    for k in free_k:
                        if dp[k] < best:
                            best, bp, bk = dp[k], p, k
                target[b][bp], has[b][bp] = g[bk], True
                free_p.remove(bp)
                free_k.remove(bk)
            for p in free_p:  # left over: its own nearest cell (the first on ties)
                dp = d[p]
                target[b][p], has[b][p] = g[dp.index(min(dp))], True
        return np.array(target, dtype=np.int64).reshape(B, P, 2), np.array(has, dtype=bool).reshape(B, P)

    def toward(self, predators: np.ndarray, cells: Sequence[Cells], mask: np.ndarray, targets=None) -> np.ndarray:
        """``targets``: this step's ``targets(predators, cells)`` when the caller has them already."""
        predators = np.asarray(predators)
        target, has = targets or self.targets(predators, cells)
        now = self.distance(predators, target)  # (B, P)
        after = self.distance(predators[:, :, None, :] + self.delta, target[:, :, None, :])  # (B, P, A)
        return (after < now[..., None]) & np.asarray(mask, bool) & has[..., None]

    def closer(
        self, predators: np.ndarray, next_predators: np.ndarray, cells: Sequence[Cells], targets=None
    ) -> np.ndarray:
        target, has = targets or self.targets(predators, cells)
        return has & (self.distance(next_predators, target) < self.distance(predators, target))

    def potential(self, predators: np.ndarray, cells: Sequence[Cells], scale: float = 1.0, targets=None) -> np.ndarray:
        """(B, P) float32 shaping potential: -scale * moves to the target / (H + W - 2); 0 without a salient cell."""
        target, has = targets or self.targets(predators, cells)
        d = self.distance(predators, target) / max(1, self.H + self.W - 2)
        return np.where(has, -float(scale) * d, 0.0).astype(np.float32)


def _grid_of(predators, cells) -> tuple[int, int]:
    """A grid shape holding every predator and cell (for the shape-free helpers below)."""
    top = np.asarray(predators).reshape(-1, 2).max(0) if np.size(predators) else np.zeros(2, int)
    for g in cells:
        if g:
            top = np.maximum(top, np.asarray(g).reshape(-1, 2).max(0))
    return int(top[0]) + 2, int(top[1]) + 2


def toward(rules: Rules, predators: np.ndarray, cells: Sequence[Cells], mask: np.ndarray, shape=None) -> np.ndarray:
    """(B, P, A) bool: the legal actions that bring each predator closer to its target salient cell
    (:class:`Steering`); all False where the grid has no salient cell or no action does."""
    return Steering(rules, shape or _grid_of(predators, cells)).toward(predators, cells, mask)


def closer(
    rules: Rules, predators: np.ndarray, next_predators: np.ndarray, cells: Sequence[Cells], shape=None
) -> np.ndarray:
    """(B, P) bool: the predators whose step brought them closer to their target salient cell (:class:`Steering`)."""
    grid = shape or _grid_of(np.concatenate([np.asarray(predators), np.asarray(next_predators)], 1), cells)
    return Steering(rules, grid).closer(predators, next_predators, cells)


# ---------------------------------------------------------------------------------------- a person
_SHARED: dict = {}  # the one page of `kbs experiment --guidance web`, shared by its runs


def next_person(logs) -> int:
    """The number of the next ``person-N`` for runs with these guidance logs (paths; missing ones are
    skipped): one after the highest any of them names. A person is one page connection, and a run
    killed and resumed (or an experiment run again) serves a new page whose first tab would otherwise
    be ``person-1`` again: the record would take two sessions' people for one."""
    import re

    top = 0
    for p in logs:
        try:
            text = Path(p).read_text(errors="replace")
        except OSError:
            continue
        top = max([top, *(int(n) for n in re.findall(r'"person-(\d+)"', text))])
    return top + 1


def shared_page(shape, n_predators: int, host: str = "", port: int = 0, logs=()):
    """Start (once) the guidance page every WebGuidance of this process then uses (kbs experiment);
    ``logs``: the guidance logs of the runs it will serve (`next_person`)."""
    srv = _SHARED.get("server")
    if srv is None:
        src = WebGuidance(None, shape)
        src._n_predators = int(n_predators)
        srv = _SHARED["server"] = src.start(host, port, first_person=next_person(logs))
    return srv


class WebGuidance:
    """A person at a web page marks the salient cells (issue 11): ``--guidance web``.

    The page (rl.guide_server, on its own thread) shows the training episode's first grid; a
    click toggles a cell salient for the coming steps, a shift-click marks it for one step only.
    Each page connection is its own person (``person-N``), and the marks of each are kept apart: a
    cell is salient while any person holds it, attributed to the first who marked it; a person's
    marks end when the page closes. Pause / step / resume, the pace (steps a second while someone
    watches) and how often guidance is asked for (every N steps the training pauses for it) are
    the page's too. With no one connected `salient` only looks at an empty queue: training runs at
    full speed, never waiting for the page.
    """

    name = "web"

    def __init__(self, rules: Rules, shape, *, host: str = "", port: int = 0, run: str = "", log=print):
        self.rules, self.shape = rules, (int(shape[0]), int(shape[1]))
        self.host, self.port, self.run, self.log = host, int(port), run, log
        self.server = None
        self.shared = False
        self.agents: dict[str, dict] = {}
        self.marks: dict[str, dict[tuple[int, int], float]] = {}  # person -> cell -> when marked
        self.once: list[tuple[str, tuple[int, int]]] = []
        self.clicks: list[dict] = []  # clicks not yet taken effect
        self.paused, self.pace, self.ask_every, self.credit = False, 0.0, 0, 0
        self.status: dict = {"epoch": 0, "epochs": 0, "asr": [], "phase": "train"}
        self.last_actions: dict | None = None
        self.last_provenance = None
        self.seq = 0
        self._n_predators = 0
        self._view = None
        self._opt_cache: tuple | None = None
        self._steps, self._t0, self._sps = 0, time.perf_counter(), 0.0
        self._last_step_time = 0.0
        self._episode, self._shown_ended = None, False  # the episode asked about, and whether its first grid ended

    # ------------------------------------------------------------------ lifecycle
    def attach(self, trainer) -> None:
        """Start the page's server for `trainer` and print its address (one line)."""
        cfg = trainer.cfg
        self.run = cfg.run_name()
        self._n_predators = cfg.n_predators
        self.status["epochs"] = cfg.epochs
        self._trainer = trainer
        shared = _SHARED.get("server")
        if shared is not None:  # an experiment's page: this run takes it over, and its watchers
            self.server, self.shared = shared, True
            shared._options = self._options
            # the page's settings are the person's, not a run's: the pace and how often guidance is
            # asked for carry over from the experiment's previous run
            self.pace, self.ask_every = _SHARED.get("controls", (self.pace, self.ask_every))
            for who in list(shared._conns):
                self._handle(("join", who, time.time()))
        elif self.server is None:
            # numbered after the people of the run's log (read before a resume cuts it: none is numbered again)
            self.start(cfg.guide_host, cfg.guide_port, first_person=next_person([trainer.dir / "guidance.jsonl"]))
            trainer.log(f"guidance page: {self.server.url}")
            sys.stdout.flush()

    def start(self, host: str = "", port: int = 0, first_person: int = 1):
        from .guide_server import GuideServer, warn_if_exposed

        warn_if_exposed(host)
        agents = [f"predator_{i}" for i in range(self._n_predators or 0)]
        self.server = GuideServer(
            self.shape,
            agents,
            host=host or "127.0.0.1",
            port=port,
            options=self._options,
            first_person=first_person,
        )
        self.server.start()
        return self.server

    def close(self) -> None:
        if self.server is not None and not self.shared:
            self.server.stop()

    # ------------------------------------------------------------------ the page's knowledge
    def _options(self, snap: dict, agent: str) -> list[dict]:
        """The agent's options in the snapshot's state, as `kbs explain` words them (server thread)."""
        key = (snap.get("seq"), agent)
        cached = self._opt_cache
        if cached is not None and cached[0] == key:
            return cached[1]
        from explain.live import options
        from explain.ontology import OntologyView

        if self._view is None:
            self._view = OntologyView(self.rules)
        preds = {k: tuple(v) for k, v in snap["predators"].items()}
        prey = {k: tuple(v) for k, v in snap["prey"].items()}
        out = options(self.rules, self.shape, preds, prey, agent, self._view)
        self._opt_cache = (key, out)
        return out

    # ------------------------------------------------------------------ events from the pages
    def _handle(self, ev) -> None:
        kind, who = ev[0], ev[1]
        if kind == "join":
            self.agents.setdefault(who, {"kind": "person", "label": f"a person at the guidance page ({who})"})
            self.marks.setdefault(who, {})
            return
        if kind == "leave":
            self.marks.pop(who, None)
            self.once = [(w, c) for w, c in self.once if w != who]
            if self.server is not None and not self.server.watching:
                self.paused, self.credit = False, 0  # no one left: training goes on
            return
        msg, at = ev[2], ev[3]
        t = msg["type"]
        if t == "mark":
            cell = (int(msg["cell"][0]), int(msg["cell"][1]))
            mine = self.marks.setdefault(who, {})
            if msg.get("once"):
                how = "once"
                self.once.append((who, cell))
            elif cell in mine:
                how = "off"
                del mine[cell]
            else:
                how = "on"
                mine[cell] = at
            click = {"cell": list(cell), "agent": who, "kind": how}
            if "latency_ms" in msg:
                click["latency_ms"] = round(float(msg["latency_ms"]), 1)
            if "shown" in msg:
                click["shown"] = {k: int(v) for k, v in msg["shown"].items() if k != "seq"}
            self.clicks.append(click)
        elif t == "pause":
            self.paused = True
        elif t == "resume":
            self.paused, self.credit = False, 0
        elif t == "step":
            self.paused, self.credit = True, self.credit + 1
        elif t == "pace":
            self.pace = float(msg["steps_per_s"])
        elif t == "ask_every":
            self.ask_every = int(msg["steps"])
        if t in ("pace", "ask_every") and self.shared:
            _SHARED["controls"] = (self.pace, self.ask_every)

    def _drain(self) -> bool:
        q = self.server.events
        if q.empty():
            return False
        while not q.empty():
            self._handle(q.get_nowait())
        return True

    # ------------------------------------------------------------------ snapshot
    def _publish(self, episode, t, predators, prey, prey_alive, asked=False) -> None:
        self.seq += 1
        cells, by = self._cells()
        snap = {
            "seq": self.seq,
            "run": self.run,
            "phase": self.status["phase"],
            "episode": int(episode),
            "t": int(t),
            "epoch": self.status["epoch"] + 1,
            "epochs": self.status["epochs"],
            "asr": self.status["asr"],
            "steps_per_s": round(self._sps, 1),
            "shape": list(self.shape),
            "predators": {f"predator_{i}": [int(r), int(c)] for i, (r, c) in enumerate(np.asarray(predators).tolist())},
            "prey": {
                f"prey_{i}": [int(r), int(c)]
                for i, (r, c) in enumerate(np.asarray(prey).tolist())
                if prey_alive is None or bool(np.asarray(prey_alive)[i])
            },
            "salient": [{"cell": list(c), "by": b} for c, b in zip(cells, by)],
            "marks": {w: [list(c) for c in m] for w, m in self.marks.items()},
            "last": self.last_actions,
            "paused": bool(self.paused and not self.credit),
            "asked": bool(asked),
            "pace": self.pace,
            "ask_every": self.ask_every,
            "watchers": self.server.watchers,
            "time": time.time(),
        }
        self.server.publish(snap)

    def _cells(self) -> tuple[Cells, list[str]]:
        cells: Cells = []
        by: list[str] = []
        marked = sorted(((at, w, c) for w, m in self.marks.items() for c, at in m.items()), key=lambda x: x[0])
        for _, w, c in marked:
            if c not in cells:
                cells.append(c)
                by.append(w)
        for w, c in self.once:
            if c not in cells:
                cells.append(c)
                by.append(w)
        return cells, by

    # ------------------------------------------------------------------ the loop's side
    def salient(self, episode, t, predators, prey, prey_alive) -> list[Cells]:
        srv = self.server
        B = len(predators)
        self._steps += 1
        now = time.perf_counter()
        if now - self._t0 >= 0.5:
            self._sps, self._steps, self._t0 = self._steps / (now - self._t0), 0, now
        if srv is not None and (srv.watchers or not srv.events.empty()):
            self._drain()
            if srv.watching:
                self._wait(episode, t, predators[0], prey[0], prey_alive[0])
        if episode != self._episode:  # a new episode: its first grid (the one shown) plays
            self._episode, self._shown_ended = episode, False
        if self._shown_ended:
            # the shown grid's episode ended while the others play on: its cells and clicks would not be
            # logged (rl.train logs the grids still playing), so this step's clicks and once-marks wait for
            # the next episode's first step, where they take effect (and are logged)
            self.last_provenance = [([], []) for _ in range(B)]
            return [[] for _ in range(B)]
        cells, by = self._cells() if srv is not None else ([], [])
        self.once = []
        clicks, self.clicks = self.clicks, []
        self.last_provenance = [(by, clicks)] + [([], []) for _ in range(B - 1)]
        return [list(cells)] + [[] for _ in range(B - 1)]

    def _wait(self, episode, t, predators, prey, alive) -> None:
        """While a person watches: publish the state about to be acted on, then hold the step while
        paused (or asked for guidance) and keep the pace; events are handled as they come."""
        srv = self.server
        asked = bool(self.ask_every) and int(t) % self.ask_every == 0
        if asked:
            self.paused = True
        self._publish(episode, t, predators, prey, alive, asked)
        while srv.watching:
            if self.paused and self.credit == 0:
                timeout = 0.25
            elif self.pace > 0:
                timeout = self._last_step_time + 1.0 / self.pace - time.perf_counter()
                if timeout <= 0:
                    break
            else:
                break
            try:
                ev = srv.events.get(timeout=timeout)
            except queue.Empty:
                continue
            self._handle(ev)
            self._drain()
            self._publish(episode, t, predators, prey, alive, asked and self.paused)
        if self.credit:
            self.credit -= 1
        self._last_step_time = time.perf_counter()

    def hook(self, kind: str, trainer, **kw) -> None:
        """What the training loop tells the page: a step's actions, a test phase, an epoch's end."""
        if kind == "step":
            self._shown_ended = bool(np.asarray(kw["done"])[0])  # (several grids: the others may play on)
            if self.server is None or not self.server.watching:
                return
            names = self.rules.action_names
            acts = np.asarray(kw["actions"])[0].tolist()
            rew = np.asarray(kw["rewards"])[0].tolist()
            self.last_actions = {
                f"predator_{i}": {"action": names[a], "reward": round(float(r), 3)}
                for i, (a, r) in enumerate(zip(acts, rew))
            }
        elif kind == "test":
            self.status["phase"] = "test"
            if self.server is not None and self.server.watching and self.server._latest:
                self.seq += 1
                self.server.publish(dict(self.server._latest, seq=self.seq, phase="test", paused=False))
        elif kind == "epoch":
            self.status["asr"] = [round(float(r["ASR"]), 4) for r in trainer.epochs]
            self.status["epoch"] = len(trainer.epochs)
            self.status["phase"] = "train"
