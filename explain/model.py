"""The explanation data model: plain dataclasses, built by `explain.load_episode`, read by the renderers.

An `Explanation` is one episode of one recorded run (or the part of it asked for: some steps,
one predator). Each `StepExplanation` holds the state before the step (where every predator and
every live prey stood, the guide's salient cells), one `DecisionExplanation` per predator and
the captures the step brought. A decision is written as paths through the ontologies:

- where the predator stood (`cell`) and what it observed (`observations`: entities typed by the
  state ontology's classes, each with its compass direction, distance and attention weight);
- every option (`options`: one per action of the action ontology), legal or not, with its Q-value;
  an illegal one carries its `reasons`: the rule of pursuit.owl that blocked it (as recorded in
  run:blockedBy) and the fact behind it (the target cell and the state-ontology class it belongs
  to, and who occupies it);
- the chosen action with its class path, Q-value, margin over the next best legal action, whether
  it was exploratory, the attention over entities, the salient cell it moved toward, the reward
  and its named parts.

Everything is JSON-able through `to_dict()` (the json renderer's output).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

Cell = tuple  # (row, col)

SCHEMA = "kbs-explanation/1"


def _plain(x: Any) -> Any:
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {f.name: _plain(getattr(x, f.name)) for f in dataclasses.fields(x)}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, float) and x != x:
        return None
    return x


@dataclass
class Term:
    """An ontology term: its local name, prefixed name, label and class path to its root."""

    name: str  #: local name, e.g. "ConflictCell", "right"
    qname: str  #: prefixed name, e.g. "st:ConflictCell", "act:right"
    label: str = ""  #: rdfs:label
    #: class path, most specific first: [right, HorizontalMove, Move, Action]
    path: list[str] = field(default_factory=list)
    comment: str = ""  #: rdfs:comment

    def path_text(self, sep: str = " ⊑ ") -> str:
        return sep.join(self.path or [self.name])


@dataclass
class Observation:
    """One entity the predator observed: a st:ObservedEntity typed by its state-ontology class."""

    name: str  #: "self", "prey_0", "predator_2", "salient_0"
    entity_class: Term  #: st:PreyLocation, st:OtherPredatorLocation, ...
    cell: Cell | None  #: (row, col)
    agent: str | None = None  #: the observed agent's name (rdfs:label), if any
    #: compass direction from the observer, a st:NeighbourOffset name ("north_east"); "" = the same cell
    direction: str = ""
    direction_label: str = ""  #: its label ("north-east"), or "same cell"
    d_rows: int = 0  #: rows away (+ = south)
    d_cols: int = 0  #: columns away (+ = east)
    distance: int = 0  #: moves away: the fewest of the action ontology's moves on the empty grid (kbs.grid)
    attention: float | None = None  #: the knowledge attention network's weight


@dataclass
class Reason:
    """Why an option is illegal: one rule (run:blockedBy) and the fact about the target cell behind it."""

    rule: Term  #: the rule class of pursuit.owl, e.g. pu:ConflictBlockedOption
    cell_class: Term | None  #: the class of the target cell that blocks, e.g. st:ConflictCell
    target: Cell  #: the cell the action leads to
    where: str  #: "the cell above", "the cell to the left", ...
    off_grid: bool  #: the target is beyond the grid's boundary
    occupants: list[str] = field(default_factory=list)  #: who occupies the target cell (names)
    #: one sentence: "the cell above (0, 3) is a ConflictCell because predator_2 occupies it"
    fact: str = ""
    holds: bool | None = None  #: the fact holds on the recorded positions (None: the rule's cell class is unknown)


@dataclass
class Option:
    """One action of the action ontology in this decision (a pu:Option)."""

    action: Term  #: act:up ... with its class path
    legal: bool
    q: float | None = None
    target: Cell | None = None
    reasons: list[Reason] = field(default_factory=list)  #: empty when legal


@dataclass
class RewardPart:
    component: Term  #: the pu: reward component
    value: float


@dataclass
class Guidance:
    """A salient cell of the step and what the decision did about it."""

    cell: Cell
    distance_before: int  #: in the action ontology's moves on the empty grid (kbs.grid), as Observation.distance
    distance_after: int
    toward: bool  #: the predator's move brought it closer
    by: str = ""  #: who marked it (the run:Guide's id: person-N, oracle, replay-SHA), if recorded
    latency_ms: float | None = (
        None  #: from the step shown on the page to the click (run:shownStep), for a click at this step
    )


@dataclass
class Capture:
    prey: str
    cell: Cell | None


@dataclass
class DecisionExplanation:
    """What one predator did in one step, and why, as paths through the ontologies."""

    agent: str  #: "predator_1"
    index: int
    cell: Cell  #: where it stood (its st:SelfLocation)
    to_cell: Cell  #: where it ended
    edges: list[str] = field(default_factory=list)  #: the grid boundaries it stands on ("top", "left", ...)
    observations: list[Observation] = field(default_factory=list)
    options: list[Option] = field(default_factory=list)
    chosen: Term | None = None  #: the chosen action (act:right ⊑ HorizontalMove ⊑ Move ⊑ Action)
    chosen_legal: bool = True
    q: float | None = None  #: Q of the chosen action
    runner_up: str | None = None  #: the next best legal action
    runner_up_q: float | None = None
    margin: float | None = None  #: q[chosen] - q[runner_up] (None: no other legal action or no Q-values)
    greedy: str | None = None  #: the legal action of highest Q
    explored: bool = False  #: the choice differs from the greedy one (run:explored)
    drawn: bool = False  #: an exploration draw happened (run:explorationDraw; it may land on the greedy action)
    attention: list[Observation] = field(default_factory=list)  #: observations by attention, highest first
    guidance: list[Guidance] = field(default_factory=list)
    toward: Cell | None = None  #: the salient cell it moved toward, if any
    moved: str = ""  #: "moved right to (0, 2)", "stayed on (0, 1)", ...
    reward: float = 0.0
    reward_parts: list[RewardPart] = field(default_factory=list)
    captures: list[Capture] = field(default_factory=list)  #: the captures of the step (shared by its decisions)
    importance: float | None = None  #: max Q - min Q over the legal actions (HIGHLIGHTS)

    def option(self, action: str) -> Option:
        for o in self.options:
            if o.action.name == action:
                return o
        raise KeyError(action)

    @property
    def illegal(self) -> list[Option]:
        return [o for o in self.options if not o.legal]


@dataclass
class Verification:
    """HermiT's legal actions for one recorded step against the recorded ones."""

    step: int
    agrees: bool
    #: per predator: {agent, recorded, hermit, recorded_rules, hermit_rules, agrees}
    per_agent: list[dict] = field(default_factory=list)
    seconds: float = 0.0
    note: str = ""


@dataclass
class StepExplanation:
    t: int
    episode: int | None = None  #: the episode's number (the step's own: e12/t3 is step 3 of episode 12)
    predators: dict[str, Cell] = field(default_factory=dict)  #: every predator's cell before the step
    prey: dict[str, Cell] = field(default_factory=dict)  #: every live prey's cell before the step
    salient: list[Cell] = field(default_factory=list)
    #: salient cell -> (guide id, latency ms or None, (episode, t) the page showed at the click, or None)
    marked_by: dict = field(default_factory=dict)
    decisions: list[DecisionExplanation] = field(default_factory=list)
    captures: list[Capture] = field(default_factory=list)
    importance: float | None = None  #: the largest importance of its decisions
    rank: int | None = None  #: 1-based rank among the highlights (when summarised)

    def decision(self, agent: str) -> DecisionExplanation:
        for d in self.decisions:
            if d.agent == agent:
                return d
        raise KeyError(agent)


@dataclass
class EpisodeInfo:
    number: int
    kind: str  #: "train" or "test"
    epoch: int | None
    shape: tuple  #: (rows, cols)
    success: bool
    score: float
    steps_taken: int
    n_episodes: int = 0  #: episodes recorded in the run
    predators: list[str] = field(default_factory=list)
    prey: list[str] = field(default_factory=list)


@dataclass
class RunInfo:
    name: str
    iri: str
    source: str = ""  #: where it was read from (a directory or an endpoint)
    chosen_as: str = ""  #: why this run, e.g. "the most recent run in runs/"
    ontology_hash: str = ""
    ontology_files: list[dict] = field(default_factory=list)  #: {file, sha256, path, matches}
    ontology_note: str = ""  #: whether the ontologies explanations use are the run's
    network: str = ""


@dataclass
class Explanation:
    """One episode of a recorded run, step by step and predator by predator."""

    run: RunInfo
    episode: EpisodeInfo
    steps: list[StepExplanation] = field(default_factory=list)
    summary: str = ""  #: "" (every selected step) or "highlights"
    k: int | None = None
    agent: str | None = None  #: the --agent filter
    verification: Verification | None = None
    notes: list[str] = field(default_factory=list)
    schema: str = SCHEMA

    def step(self, t: int) -> StepExplanation:
        for s in self.steps:
            if s.t == t:
                return s
        raise KeyError(t)

    def to_dict(self) -> dict:
        return _plain(self)
