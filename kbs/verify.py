"""Ask HermiT directly about concrete states, to check the compiled tables against the reasoner.

Each state becomes an ABox: its grid cells (st:GridCell) and the off-grid cells just outside
them (st:OffGridCell), the agents and the cells they occupy, each cell's neighbours under the
game's neighbourhood, and one pu:Option per predator and action (its target cell is where the
action's displacement leads). OWL reasons under the open world, so the ABox also states what
is *not* there (closure axioms): each grid cell is occupied by exactly the agents listed
(``max 0`` for an empty cell, ``occupiedBy only Prey`` where only prey stand), and a prey's
cell has exactly the neighbours listed (``hasNeighbour max K`` over K distinct cells).
Then HermiT classifies every option (pu:LegalOption, or the rule classes of pu:IllegalOption),
every cell (st:ConflictFreeCell) and every prey (pu:CapturedPrey). Several states share one
reasoner call as disjoint grids (their individuals are prefixed per state).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .ontology import PU, ST, load_world, reason


@dataclass
class State:
    """One concrete grid state: shape (H, W), predators (P, 2), prey (Q, 2), which prey are alive."""

    shape: tuple[int, int]
    predators: np.ndarray
    prey: np.ndarray
    prey_alive: np.ndarray | None = None

    def __post_init__(self):
        self.shape = (int(self.shape[0]), int(self.shape[1]))
        self.predators = np.asarray(self.predators, dtype=np.int64).reshape(-1, 2)
        self.prey = np.asarray(self.prey, dtype=np.int64).reshape(-1, 2)
        if self.prey_alive is None:
            self.prey_alive = np.ones(len(self.prey), dtype=bool)
        self.prey_alive = np.asarray(self.prey_alive, dtype=bool)


@dataclass
class Verdict:
    """What HermiT concluded about one state."""

    legal: np.ndarray  #: (P, A) bool: option entailed to be a pu:LegalOption
    illegal: np.ndarray  #: (P, A) bool: option entailed to be a pu:IllegalOption
    rule_hits: np.ndarray  #: (P, A, R) bool: option entailed to be in rule class r
    conflict_free: np.ndarray  #: (H, W) bool: cell entailed to be a st:ConflictFreeCell
    conflict: np.ndarray  #: (H, W) bool: cell entailed to be a st:ConflictCell
    captured: np.ndarray  #: (Q,) bool: live prey entailed to be a pu:CapturedPrey


def _cell_name(k: int, r: int, c: int) -> str:
    return f"s{k}_r{r}_c{c}".replace("-", "m")


def verify_states(kb, states: list[State], *, per_call: int = 8) -> list[Verdict]:
    """A Verdict per state; `per_call` states share one HermiT call as disjoint grids.

    HermiT's realization grows faster than linearly with the ABox, so a few states per call
    (8 by default) is quicker overall than one call for all of them.
    """
    out: list[Verdict] = []
    for i in range(0, len(states), max(1, per_call)):
        out.extend(_verify_chunk(kb, states[i : i + per_call]))
    return out


def _verify_chunk(kb, states: list[State]) -> list[Verdict]:
    import owlready2

    rules = kb.rules
    world = load_world(kb.files)
    W_ = world
    c_GridCell, c_OffGrid = W_[ST + "GridCell"], W_[ST + "OffGridCell"]
    c_Pred, c_Prey = W_[ST + "Predator"], W_[ST + "Prey"]
    p_occupies, p_occupiedBy, p_nb = W_[ST + "occupies"], W_[ST + "occupiedBy"], W_[ST + "hasNeighbour"]
    c_Option = W_[PU + "Option"]
    p_ofAgent, p_ofAction = W_[PU + "ofAgent"], W_[PU + "ofAction"]
    p_from, p_target = W_[PU + "fromCell"], W_[PU + "targetCell"]
    actions = [W_[iri] for iri in rules.action_iris]
    offsets = [tuple(int(x) for x in o) for o in rules.neighbour_offsets]

    abox = world.get_ontology("http://kbs.invalid/verify-abox#")
    handles = []
    with abox:
        for k, s in enumerate(states):
            H, Wd = s.shape
            cells: dict[tuple[int, int], Any] = {}

            def cell(r, c):
                key = (r, c)
                if key not in cells:
                    inside = 0 <= r < H and 0 <= c < Wd
                    cells[key] = (c_GridCell if inside else c_OffGrid)(_cell_name(k, r, c))
                return cells[key]

            occupants: dict[tuple[int, int], list] = {}
            preds = []
            for i, (r, c) in enumerate(s.predators):
                a = c_Pred(f"s{k}_predator_{i}")
                p_occupies[a] = [cell(int(r), int(c))]
                occupants.setdefault((int(r), int(c)), []).append(a)
                preds.append(a)
            prey_inds: list[Any] = []
            for j, (r, c) in enumerate(s.prey):
                if s.prey_alive is not None and not s.prey_alive[j]:
                    prey_inds.append(None)
                    continue
                a = c_Prey(f"s{k}_prey_{j}")
                p_occupies[a] = [cell(int(r), int(c))]
                occupants.setdefault((int(r), int(c)), []).append(a)
                prey_inds.append(a)
            for r in range(H):
                for c in range(Wd):
                    cell(r, c)
            options = {}
            for i, (r, c) in enumerate(s.predators):
                for a_idx, act in enumerate(actions):
                    dr, dc = (int(x) for x in rules.action_delta[a_idx])
                    o = c_Option(f"s{k}_option_{i}_{a_idx}")
                    p_ofAgent[o] = [preds[i]]
                    p_ofAction[o] = [act]
                    p_from[o] = [cell(int(r), int(c))]
                    p_target[o] = [cell(int(r) + dr, int(c) + dc)]
                    options[(i, a_idx)] = o
            # neighbours of prey cells (what the capture rule looks at), closed
            for j, a in enumerate(prey_inds):
                if a is None:
                    continue
                r, c = (int(x) for x in s.prey[j])
                home = cell(r, c)
                nbs = [cell(r + dr, c + dc) for dr, dc in offsets]
                p_nb[home] = nbs
                # closed: these K distinct cells and no others (cheaper for HermiT than a nominal)
                home.is_a.append(p_nb.max(len(nbs)))
                owlready2.AllDifferent(nbs)
            # closure: every grid cell is occupied by exactly the agents listed
            for (r, c), ind in cells.items():
                if not (0 <= r < H and 0 <= c < Wd):
                    continue
                occ = occupants.get((r, c), [])
                if not occ:
                    ind.is_a.append(p_occupiedBy.max(0))
                elif not any(o in preds for o in occ):
                    # only prey here: no predator can be (nominals would say more, at a high price)
                    ind.is_a.append(p_occupiedBy.only(c_Prey))
            handles.append((s, cells, options, prey_inds))
    reason(world)

    c_Legal, c_Illegal = W_[PU + "LegalOption"], W_[PU + "IllegalOption"]
    c_CFC, c_CC = W_[ST + "ConflictFreeCell"], W_[ST + "ConflictCell"]
    c_Captured = W_[PU + "CapturedPrey"]
    rule_classes = [W_[r.iri] for r in rules.illegality_rules]
    out = []
    for s, cells, options, prey_inds in handles:
        H, Wd = s.shape
        P, A, R = len(s.predators), len(actions), len(rule_classes)
        legal = np.zeros((P, A), bool)
        illegal = np.zeros((P, A), bool)
        hits = np.zeros((P, A, R), bool)
        for (i, a), o in options.items():
            types = set(o.INDIRECT_is_a)
            legal[i, a] = c_Legal in types
            illegal[i, a] = c_Illegal in types
            for ri, rc in enumerate(rule_classes):
                hits[i, a, ri] = rc in types
        cfc = np.zeros((H, Wd), bool)
        cc = np.zeros((H, Wd), bool)
        for (r, c), ind in cells.items():
            if 0 <= r < H and 0 <= c < Wd:
                types = set(ind.INDIRECT_is_a)
                cfc[r, c] = c_CFC in types
                cc[r, c] = c_CC in types
        captured = np.array([a is not None and c_Captured in set(a.INDIRECT_is_a) for a in prey_inds], dtype=bool)
        out.append(
            Verdict(legal=legal, illegal=illegal, rule_hits=hits, conflict_free=cfc, conflict=cc, captured=captured)
        )
    return out
