"""Record a run as RDF in the run vocabulary (``ontologies/run.owl``), append-only, episode by episode.

The training loop hands the recorder plain episode records (dicts of numpy arrays, below); the
recorder turns each into N-Triples text in one pass — f-strings over the arrays, no rdflib or
pyoxigraph term objects — and appends it to a store (`kbs.records`) as the run's named graph.
kbs never imports rl: the records are plain data.

    from kbs.records import RunRecorder
    from kbs.records import open_store

    store = open_store("runs/demo")                      # runs/demo/store/, an on-disk Oxigraph store
    rec = RunRecorder(store, "demo", kb.rules, config, ontology_files, kb.rules.ontology_hash)
    rec.start()                                          # provenance: idempotent on resume
    rec.record_episode(episode)                          # one per finished episode
    rec.close()

The episode record::

    {"epoch": 1, "episode": 12, "kind": "train" | "test", "shape": (H, W), "success": bool,
     "score": float, "steps_taken": int,
     "entity_types": ["SelfLocation", "PreyLocation", ...] or None,   # st: class of each attention slot
     "steps": [{"t": 0, "predators": (P, 2), "prey": (Q, 2), "prey_alive": (Q,), "legal": (P, A),
                "blocked_by": (P, A, R), "action": (P,), "explored": (P,), "q": (P, A) or None,
                "attention": (P, E) or None, "guidance": [(row, col), ...], "reward": (P,),
                "reward_parts": {component: (P,)}, "captured": (Q,), "next_predators": (P, 2),
                "next_prey": (Q, 2) (optional: the prey's cells after the step),
                "exploration_draw": (P,) (optional: the action was drawn, not taken greedily)}, ...]}

``steps`` may instead be one dict of the same keys with every array stacked along a first axis
of length T (``guidance`` a list of T lists of cells): `stack_steps`. That is what `kbs train`
sends, because a dict of a dozen arrays crosses a process boundary far cheaper than T dicts.

What is written, per episode (IRIs under ``https://w3id.org/kbs/run/NAME/``; see run.owl)::

    e12                a run:Episode, run:TrainingEpisode ; run:inRun <run> ; run:inEpoch <epoch1> ;
                       run:episodeNumber 12 ; run:success ; run:score ; run:stepsTaken ; run:gridRows/Cols
    e12/t3             a run:Step ; run:inEpisode e12 ; run:stepIndex 3 ; run:salientCell cell/2/5 ;
                       run:position position/prey_0/4/4                     (each live prey)
                       run:positionAfter position/prey_0/4/5    (the last step only: each prey
                                                        alive after it, where it stood then)
    e12/t3/capture0    a run:Capture ; run:inStep e12/t3 ; run:capturedPrey prey_0 ; run:atCell cell/0/0
    e12/t3/p1          a run:Decision ; run:inStep e12/t3 ; run:choice choice/predator_1/2/5/right/2/6/9f1c0e5a7b3d ;
                       run:qValues "0.12 -0.3 0.5 0.41 0.2" ; run:importance 0.8 ;
                       run:explored true          (only if it was: the choice was not the greedy one)
                       run:explorationDraw true   (only if it was: the action was drawn at random)
    choice/predator_1/2/5/right/2/6/9f1c0e5a7b3d   (once per run: every decision alike shares it)
                       a run:Choice ; run:decidedBy predator_1 ; run:fromCell cell/2/5 ; run:toCell cell/2/6 ;
                       run:chosenAction act:right ; run:reward -1.1 ;
                       run:rewardBreakdown reward/step_cost=-1+distance_cost=-0.1 ;
                       run:legalActions actions/down+right+stay ; run:option option/up/BoundaryBlockedOption
                       (the IRI's last part: a hash of the legal actions, options and reward, the same in every process)
    actions/down+right+stay   a run:ActionSet ; run:member act:down, act:right, act:stay    (once per run)
    option/up/BoundaryBlockedOption   a pu:IllegalOption ; pu:ofAction act:up ;
                       run:blockedBy pu:BoundaryBlockedOption                (once per run)
    e12/t3/p1/prey0    (attention networks only) a st:PreyLocation ; run:observedAgent prey_0 ;
                       run:attentionWeight 0.61
    e12/t3/p1/prey0nb2 (prey_neighbours) a st:PreyNeighbourCellLocation ; run:observedAgent prey_0 ;
                       run:atCell cell/5/4 ; run:attentionWeight 0.05
    cell/4/4           a st:GridCell ; st:row 4 ; st:col 4                  (once per run, as are:)
    position/prey_0/4/4   a run:Position ; run:ofAgent prey_0 ; run:atCell cell/4/4
    reward/step_cost=-1+distance_cost=-0.1   a run:RewardBreakdown ;
                       run:rewardPart reward/step_cost/-1, reward/distance_cost/-0.1
    reward/step_cost/-1   a run:RewardPart ; run:component pu:step_cost ; run:partValue -1

About 8 triples a decision (paper preset: 1.18M for 144k decisions; 13 before choices were shared):
a decision holds its step, its ``run:Choice``, its Q-values (one literal in the run's
``run:actionOrder``), importance and exploration flags. Everything else it shares: a run:Choice
(who, from and to which cell, the action, the reward, the legal actions and illegal options) is
written once per run for all the decisions alike in it (~30k choices for 144k decisions), the legal
actions are one shared ``run:ActionSet``, an illegal option one shared individual per action and
set of blocking rules, the reward's parts one shared ``run:RewardBreakdown`` and a prey's position
one shared ``run:Position``; and what a predator observed is its step's state (its own
``run:choice/run:fromCell``, the other decisions' cells, the prey's ``run:position``), not a copy
per decision. Bulk loading costs Oxigraph a few microseconds of CPU a quad, so the quads a decision
takes are most of what recording costs (issue 12).

Attended entities follow the attention slots (``entity_types``; without it, the canonical order
self, prey in index order, the other predators in index order, one per guidance cell): the k-th
``PreyLocation`` slot is prey k, the k-th ``OtherPredatorLocation`` slot is the k-th other
predator (indices other than the decider's, ascending), the k-th ``SalientCellLocation`` slot is
the k-th guidance cell nearest the decider (the fewest of the action ontology's moves from its
``fromCell``, kbs.grid; Manhattan for a journal without the moves; ties by
(row, col): the order of ``rl.tokens.salient_fields``, so the step's ``guidance`` must be the cells
the observation's salient fields were made of; recorded as ``.../salient{g}`` with g the cell's
index in ``guidance``), the k-th ``PreyNeighbourCellLocation`` slot is neighbour ``k % K`` of prey
``k // K`` (K = ``len(rules.neighbour_offsets)``; ``run:observedAgent`` the prey, ``run:atCell``
the neighbour cell, an ``st:OffGridCell`` past the boundary), the k-th ``FreeNeighbourCellLocation``
slot is prey k's nearest fillable neighbour cell (``run:observedAgent`` the prey; its cell is not
recorded). A captured prey (and its neighbour cells) or an absent salient cell is not attended to
(its slot is masked out of attention, weight exactly 0) and is not recorded, so the recorded
weights of a decision sum to 1. ``attention`` is the mean over the network's heads
(``KnowledgeAttentionNet.forward``); each head's weights sum to 1 over the same entities
(``forward_heads``), hence so does their mean. Reward parts equal to 0 are not recorded.

Durability: with a local store the episode's record is in the run's journal
(``runs/NAME/journal/``, `kbs.records.journal`: one file of raw arrays, renamed into place) before
`record_episode` returns; a background thread commits the backlog to Oxigraph and then deletes
the files. `kbs train` goes further: its training loop only writes the journal file, and a
`RecorderProcess` on the other core formats and commits. A run killed at any moment (kill -9,
trainer and recorder alike) therefore loses no episode whose `record_episode` returned: the
store holds every committed one, and opening it for writing commits the journal
(`kbs.records.local.LocalRunStore.recover`). Recording an episode number that is already in the store
(a resumed run replaying the episodes after its last checkpoint) replaces it.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any
from urllib.parse import quote

import numpy as np

from ..grid import moves_distance_table, moves_of
from .committer import _Committer
from .errors import RecordError
from .iris import (
    _FALSE,
    _INT,
    _TRUE,
    ENTITY_CLASSES,
    ENTITY_FREE,
    ENTITY_NEIGHBOUR,
    ENTITY_OTHER,
    ENTITY_PREY,
    ENTITY_SALIENT,
    ENTITY_SELF,
    PROV,
    RDF_TYPE,
    RDFS_LABEL,
    RUN,
    ST,
    _dbl,
    _dbl_strings,
    _dt_lit,
    _now,
    check_run_name,
    file_iri,
    lit_double,
    lit_str,
    run_iri,
)
from .journal import stack_steps


def guidance_provenance(base: str, run: str, n_ep: int, guides, marks, declared: set) -> str:
    """The N-Triples of who marked an episode's salient cells (issue 11): each guide once per run
    (``<base>guide/ID``, a run:Guide and prov:Agent: a prov:Person per page connection, the oracle
    or a run:GuidanceReplay, a prov:SoftwareAgent acting on behalf of the log's guides) and one
    run:GuidanceMark per salient cell and step (``e12/t3/mark0``: run:atCell, prov:wasAttributedTo,
    run:latencyMs for a click that took effect at that step, and run:shownStep the step the page showed
    when the person clicked). ``guides`` {id: {"kind", "label", "file"?, "on_behalf_of"?}}; ``marks``
    [[t, row, col, guide id, latency_ms or None, [shown episode, shown t] or None (optional)], ...]."""
    if not marks:
        return ""
    out: list[str] = []
    guides = guides or {}

    def guide(gid: str) -> str:
        iri = f"<{base}guide/{quote(str(gid), safe='-._~')}>"
        if gid in declared:
            return iri
        declared.add(gid)
        info = guides.get(gid) or {"kind": "person" if str(gid).startswith("person") else "unknown"}
        kinds = {"person": f"<{PROV}Person>", "oracle": f"<{PROV}SoftwareAgent>", "replay": f"<{RUN}GuidanceReplay>"}
        out.append(
            f"{iri} {RDF_TYPE} <{RUN}Guide> .\n{iri} {RDF_TYPE} <{PROV}Agent> .\n"
            f"{iri} <{RUN}guideId> {lit_str(str(gid))} .\n{iri} {RDFS_LABEL} {lit_str(info.get('label') or str(gid))} .\n"
            f"<{run}> <{PROV}wasAssociatedWith> {iri} .\n"
        )
        if info.get("kind") in kinds:
            out.append(f"{iri} {RDF_TYPE} {kinds[info['kind']]} .\n")
        if info.get("kind") == "replay":
            out.append(f"{iri} {RDF_TYPE} <{PROV}SoftwareAgent> .\n")
            if info.get("file"):
                out.append(f"{iri} <{RUN}replaysFile> <{file_iri(str(info['file']))}> .\n")
            for other in info.get("on_behalf_of") or ():
                out.append(f"{iri} <{PROV}actedOnBehalfOf> {guide(str(other))} .\n")
        return iri

    k_of: dict[int, int] = {}
    for t, r, c, gid, latency, *shown in marks:
        t = int(t)
        k = k_of.get(t, 0)
        k_of[t] = k + 1
        S = f"<{base}e{n_ep}/t{t}"
        M = f"{S}/mark{k}>"
        out.append(
            f"{S}> <{RUN}guidanceMark> {M} .\n{M} {RDF_TYPE} <{RUN}GuidanceMark> .\n"
            f"{M} <{RUN}atCell> <{base}cell/{int(r)}/{int(c)}> .\n{M} <{PROV}wasAttributedTo> {guide(str(gid))} .\n"
        )
        if latency is not None:
            out.append(f"{M} <{RUN}latencyMs> {lit_double(float(latency))} .\n")
        if shown and shown[0] is not None:
            out.append(f"{M} <{RUN}shownStep> <{base}e{int(shown[0][0])}/t{int(shown[0][1])}> .\n")
    return "".join(out)


def _bit_columns(bits: np.ndarray) -> list[np.ndarray]:
    """The rows of an (N, k) bool array as integer columns of at most 62 bits each (for keys)."""
    n, k = bits.shape
    out = []
    for lo in range(0, k, 62):
        chunk = bits[:, lo : lo + 62].astype(np.int64)
        out.append(chunk @ (np.int64(1) << np.arange(chunk.shape[1], dtype=np.int64)))
    return out or [np.zeros(n, np.int64)]


def _moves_apart(dist, H: int, W: int, a, b) -> int:
    """Moves from cell a to cell b by the distance table (``kbs.grid``), or Manhattan when it is None."""
    dr, dc = int(b[0]) - int(a[0]), int(b[1]) - int(a[1])
    if dist is None:
        return abs(dr) + abs(dc)
    return int(dist[H - 1 + dr, W - 1 + dc])


def vocabulary(rules) -> dict:
    """What the recorder needs of the compiled rules, as JSON-able data (saved with the journal)."""
    if isinstance(rules, dict):
        return rules
    return {
        "action_iris": list(rules.action_iris),
        "action_names": list(rules.action_names),
        "rule_iris": [r.iri for r in rules.illegality_rules],
        "components": {r.name: r.iri for r in rules.rewards},
        "iris": dict(rules.iris),
        "neighbour_offsets": np.asarray(rules.neighbour_offsets).reshape(-1, 2).tolist(),
        # the action ontology's moves: salient slots are ordered by the fewest of them (kbs.grid)
        "moves": [list(m) for m in moves_of(rules)],
    }


class RunRecorder:
    """Turns episode records into RDF and appends them to a store.

    Parameters: the store (`kbs.records.open_store`), the run's name, the compiled `Rules` (action,
    rule, reward component and state class IRIs come from it; or the `vocabulary` dict of them),
    the run's config (a JSON-able dict), the ontology files the run used and the ontology set's
    content hash.

    `background=None` commits in a background thread when there is a run directory (`run_dir`,
    default the local store's), else synchronously: `record_episode` then formats the episode, writes its record to
    the run's journal (`kbs.records.journal`) and returns; the thread commits the backlog and deletes the
    journal files. `commit="bulk"` commits with Oxigraph's bulk loader (several times cheaper than
    a transaction; not atomic, which the journal makes up for: see
    `kbs.records.local.LocalRunStore.add_episodes_bulk`), `commit="transaction"` one transaction an episode.
    """

    def __init__(
        self,
        store,
        run_name: str,
        rules,
        config: dict,
        ontology_files: Sequence[str | os.PathLike],
        ontology_hash: str,
        *,
        background: bool | None = None,
        commit: str = "bulk",
        run_dir: str | os.PathLike | None = None,
        started: str | None = None,
    ):
        if commit not in ("transaction", "bulk"):
            raise ValueError(f"commit must be 'transaction' or 'bulk', not {commit!r}")
        self.store = store
        self.name = check_run_name(run_name)
        self.vocabulary = vocabulary(rules)
        self.config = dict(config or {})
        self.ontology_files = [Path(f) for f in ontology_files]
        self.ontology_hash = str(ontology_hash or "")
        self.run = run_iri(self.name)
        self.base = self.run + "/"
        self._writer: Any = None  # a _Committer when recording in the background
        self._journal: Any = None  # an EpisodeJournal when the run has a journal
        self._background = background
        self._commit = commit
        self._run_dir = Path(run_dir) if run_dir is not None else getattr(store, "run_dir", None)
        self._recorded: set[int] = set()
        self._cells: set[tuple[int, int]] = set()
        self._agents: set[tuple[str, int]] = set()
        self._epochs: set[int] = set()
        self._parts: set[tuple[str, str]] = set()
        self._legal_sets: dict[tuple, str] = {}
        self._breakdowns: dict[tuple, str] = {}
        self._positions: dict[tuple, str] = {}
        self._options: dict[tuple, str] = {}
        self._choices: dict[bytes, str] = {}  # a decision's key (see _choice_iris) -> its run:Choice
        self._guides: set[str] = set()
        self._started = False
        self._started_at = started  # the run's start time (xsd:dateTime text); default: now
        self._closed = False
        v = self.vocabulary
        self._iris = v["iris"]
        self._actions = [f"<{a}>" for a in v["action_iris"]]
        self._action_slug = [quote(str(n), safe="-._~") for n in v["action_names"]]
        self._rules_iri = [f"<{r}>" for r in v["rule_iris"]]
        self._rule_slug = [quote(r.rsplit("#", 1)[-1].rsplit("/", 1)[-1], safe="-._~") for r in v["rule_iris"]]
        self._components = dict(v["components"])
        self.episodes_recorded = 0
        self.stats = {"format_s": 0.0, "commit_s": 0.0, "bytes": 0}  # where recording time goes

    # ------------------------------------------------------------------ IRIs
    def _cell(self, r: int, c: int) -> str:
        return f"<{self.base}cell/{r}/{c}>"

    def _cell_lines(self, r: int, c: int, out: list, off_grid: bool = False) -> None:
        key = (r, c)
        if key in self._cells:
            return
        self._cells.add(key)
        iri = self._cell(r, c)
        cls = "OffGridCell" if off_grid else "GridCell"
        out.append(f'{iri} {RDF_TYPE} <{ST}{cls}> .\n{iri} <{ST}row> "{r}"{_INT} .\n{iri} <{ST}col> "{c}"{_INT} .\n')

    def _position(self, k: int, rc, prey_iri: str, out: list) -> str:
        """Prey k's run:Position at cell rc: one individual per prey and cell, declared once per run."""
        key = (k, int(rc[0]), int(rc[1]))
        N = self._positions.get(key)
        if N is None:
            N = f"<{self.base}position/prey_{k}/{key[1]}/{key[2]}>"
            self._positions[key] = N
            out.append(
                f"{N} {RDF_TYPE} <{RUN}Position> .\n{N} <{RUN}ofAgent> {prey_iri} .\n"
                f"{N} <{RUN}atCell> {self._cell(key[1], key[2])} .\n"
            )
        return N

    def _agent_lines(self, kind: str, i: int, out: list) -> str:
        name = f"{kind}_{i}"
        iri = f"<{self.base}{name}>"
        if (kind, i) not in self._agents:
            self._agents.add((kind, i))
            cls = "Predator" if kind == "predator" else "Prey"
            out.append(
                f'{iri} {RDF_TYPE} <{ST}{cls}> .\n{iri} {RDFS_LABEL} "{name}" .\n'
                f'{iri} <{RUN}agentIndex> "{i}"{_INT} .\n'
            )
        return iri

    def _entity_class(self, name: str) -> str:
        iri = self._iris.get(name)
        if iri is None:
            if name in ENTITY_CLASSES:
                iri = ST + name
            else:
                raise RecordError(
                    f"entity type {name!r} is not a class of the state ontology (expected one of {', '.join(ENTITY_CLASSES)})"
                )
        return f"<{iri}>"

    # ------------------------------------------------------------------ provenance
    def start(self) -> None:
        """Write the run's provenance (idempotent: a resumed run keeps its first start time)."""
        if self._started:
            return
        known = self.store.has_run(self.name)
        self._recorded = set(self.store.episode_numbers(self.name)) if known else set()
        r = f"<{self.run}>"
        cfg = f"<{self.base}config>"
        lines = [
            f"{r} {RDF_TYPE} <{RUN}Run> .\n",
            f"{r} <{RUN}runName> {lit_str(self.name)} .\n",
            f"{r} {RDFS_LABEL} {lit_str('run ' + self.name)} .\n",
            f"{r} <{RUN}configuration> {cfg} .\n",
            f"{cfg} {RDF_TYPE} <{RUN}Configuration> .\n",
            f"{cfg} <{RUN}configJson> {lit_str(json.dumps(self.config, sort_keys=True, default=str))} .\n",
            f"{r} <{RUN}actionOrder> {lit_str(' '.join(a[1:-1] for a in self._actions))} .\n",
        ]
        if self.ontology_hash:
            lines.append(f"{r} <{RUN}ontologyHash> {lit_str(self.ontology_hash)} .\n")
        for key, value in sorted(self.config.items()):
            s = f"<{self.base}config/{quote(str(key), safe='-._~')}>"
            lines += [
                f"{cfg} <{RUN}setting> {s} .\n",
                f"{s} {RDF_TYPE} <{RUN}Setting> .\n",
                f"{s} <{RUN}settingKey> {lit_str(key)} .\n",
                f"{s} <{RUN}settingValue> {lit_str(json.dumps(value, sort_keys=True, default=str))} .\n",
            ]
        for f in self.ontology_files:
            digest = hashlib.sha256(f.read_bytes()).hexdigest()
            fi = f"<{file_iri(digest)}>"
            lines += [
                f"{r} <{RUN}ontologyFile> {fi} .\n",
                f"{fi} {RDF_TYPE} <{RUN}OntologyFile> .\n",
                f"{fi} <{RUN}fileName> {lit_str(f.name)} .\n",
                f"{fi} <{RUN}sha256> {lit_str(digest)} .\n",
            ]
        if not known:
            lines.append(f"{r} <{PROV}startedAtTime> {_dt_lit(self._started_at or _now())} .\n")
        self.store.add_run_quads(self.name, "".join(lines).encode())
        background = self._background
        run_dir = self._run_dir
        if background is None:
            background = run_dir is not None
        if background:
            if run_dir is None:
                raise ValueError("background recording needs a run directory for its journal (run_dir=)")
            from .journal import EpisodeJournal

            self._journal = EpisodeJournal(run_dir)
            self._journal.save_vocabulary(self.vocabulary)
            self._writer = _Committer(self.store, self.name, self._commit, self.stats)
        self._started = True

    # ------------------------------------------------------------------ episodes
    def format_episode(self, ep: dict[str, Any]) -> bytes:
        """The N-Triples of one episode record (no store access)."""
        try:
            return self._format(ep)
        except (KeyError, IndexError, TypeError) as e:
            raise RecordError(
                f"bad episode record ({type(e).__name__}: {e}); see kbs.records.quads for the format"
            ) from None

    def _format(self, ep: dict[str, Any]) -> bytes:
        base = self.base
        n_ep = int(ep["episode"])
        n_epoch = int(ep["epoch"])
        kind = str(ep["kind"])
        if kind not in ("train", "test"):
            raise RecordError(f"episode {n_ep}: kind must be 'train' or 'test', not {kind!r}")
        H, W = (int(x) for x in ep["shape"])
        st = stack_steps(ep["steps"])
        out: list[str] = []
        E = f"<{base}e{n_ep}>"
        run = f"<{self.run}>"
        if n_epoch not in self._epochs:
            self._epochs.add(n_epoch)
            ei = f"<{base}epoch{n_epoch}>"
            out.append(
                f"{ei} {RDF_TYPE} <{RUN}Epoch> .\n{ei} <{RUN}inRun> {run} .\n"
                f'{ei} <{RUN}epochNumber> "{n_epoch}"{_INT} .\n'
            )
        out.append(
            f"{E} {RDF_TYPE} <{RUN}Episode> .\n"
            f"{E} {RDF_TYPE} <{RUN}{'TrainingEpisode' if kind == 'train' else 'TestEpisode'}> .\n"
            f"{E} <{RUN}inRun> {run} .\n{E} <{RUN}inEpoch> <{base}epoch{n_epoch}> .\n"
            f'{E} <{RUN}episodeNumber> "{n_ep}"{_INT} .\n'
            f"{E} <{RUN}success> {_TRUE if ep['success'] else _FALSE} .\n"
            f"{E} <{RUN}score> {lit_double(ep['score'])} .\n"
            f'{E} <{RUN}stepsTaken> "{int(ep["steps_taken"])}"{_INT} .\n'
            f'{E} <{RUN}gridRows> "{H}"{_INT} .\n{E} <{RUN}gridCols> "{W}"{_INT} .\n'
            f"{E} <{PROV}endedAtTime> {_dt_lit(ep.get('ended_at') or _now())} .\n"
        )
        T = len(st["t"])
        if T == 0:
            return "".join(out).encode()
        A, R = len(self._actions), len(self._rules_iri)
        preds, nxt, prey = st["predators"], st["next_predators"], st["prey"]
        P, Q = preds.shape[1], prey.shape[1]
        alive, captured = st["prey_alive"], st["captured"]
        legal = st["legal"].reshape(T, P, A)
        entity_types = ep.get("entity_types")
        ent_cls = [self._entity_class(n) for n in entity_types] if entity_types is not None else None
        pred_iris = [self._agent_lines("predator", i, out) for i in range(P)]
        prey_iris = [self._agent_lines("prey", i, out) for i in range(Q)]
        # cells: the IRIs of every cell the episode touches, declared once per run
        for r, c in set(
            map(tuple, np.concatenate([preds.reshape(-1, 2), nxt.reshape(-1, 2), prey.reshape(-1, 2)]).tolist())
        ):
            self._cell_lines(r, c, out)
        guidance = st["guidance"]
        for cells in guidance:
            for r, c in cells:
                self._cell_lines(r, c, out)
        cell = self._cell
        # the reward parts: each a reward component of the ontology
        for name in st["reward_parts"]:
            if (self._components.get(name) or self._iris.get(name)) is None:
                raise RecordError(
                    f"reward part {name!r} is not a reward component of the ontology "
                    f"({', '.join(sorted(self._components))})"
                )
        nq = st.get("next_prey")
        if nq is not None:  # the prey after the last step (the state no recorded step starts from)
            nq = np.asarray(nq).reshape(T, Q, 2)[-1].tolist()
            for r, c in nq:
                self._cell_lines(r, c, out)
        p_in, p_at, p_pos = f"<{RUN}inStep>", f"<{RUN}atCell>", f"<{RUN}position>"
        ts = st["t"].tolist()
        ql_all = prey.tolist()
        alive_l, captured_l = alive.tolist(), captured.tolist()
        # the steps: their salient cells, the live prey's positions, the captures
        steps: list[str] = []
        for i in range(T):
            t = ts[i]
            S = f"<{base}e{n_ep}/t{t}>"
            steps.append(S)
            out.append(
                f'{S} {RDF_TYPE} <{RUN}Step> .\n{S} <{RUN}inEpisode> {E} .\n{S} <{RUN}stepIndex> "{t}"{_INT} .\n'
            )
            for r, c in guidance[i]:
                out.append(f"{S} <{RUN}salientCell> {cell(r, c)} .\n")
            for k in range(Q):
                if alive_l[i][k]:
                    out.append(f"{S} {p_pos} {self._position(k, ql_all[i][k], prey_iris[k], out)} .\n")
                if nq is not None and i == T - 1 and alive_l[i][k] and not captured_l[i][k]:
                    out.append(f"{S} <{RUN}positionAfter> {self._position(k, nq[k], prey_iris[k], out)} .\n")
                if captured_l[i][k]:
                    C = f"{S[:-1]}/capture{k}>"
                    out.append(
                        f"{C} {RDF_TYPE} <{RUN}Capture> .\n{C} {p_in} {S} .\n"
                        f"{C} <{RUN}capturedPrey> {prey_iris[k]} .\n{C} {p_at} {cell(*ql_all[i][k])} .\n"
                    )
        # the decisions: a handful of triples each, what they share in their run:Choice
        choices = self._choice_iris(st, T, P, A, R, pred_iris, out)
        q = st["q"]
        N = T * P
        if q is not None:
            q = np.asarray(q, dtype=np.float64).reshape(T, P, A)
            if np.isfinite(q).all():  # one C-level %-format for the episode ("%.9g" is f"{v:.9g}")
                fmt = " ".join(["%.9g"] * A)
                q_text = (((fmt + "\0") * N)[:-1] % tuple(q.ravel().tolist())).split("\0")
            else:
                q_text = [" ".join(f"{v:.9g}" for v in row) for row in q.reshape(N, A).tolist()]
            has_legal = legal.any(-1)
            big = np.where(legal, q, -np.inf).max(-1)
            small = np.where(legal, q, np.inf).min(-1)
            importance = _dbl_strings(np.where(has_legal, big - small, 0.0))
            has_l = has_legal.reshape(N).tolist()
        # one f-string a decision over precomputed columns; the rare flags patched in after
        Ds = [f"{S[:-1]}/p{p}>" for S in steps for p in range(P)]
        Ss = [S for S in steps for _ in range(P)]
        head = f" {RDF_TYPE} <{RUN}Decision> .\n"
        p_in_ = f" {p_in} "
        if q is None:
            lines = [f"{D}{head}{D}{p_in_}{S} .\n{D} <{RUN}choice> {C} .\n" for D, S, C in zip(Ds, Ss, choices)]
        else:
            lines = [
                f'{D}{head}{D}{p_in_}{S} .\n{D} <{RUN}choice> {C} .\n{D} <{RUN}qValues> "{qt}" .\n'
                f"{D} <{RUN}importance> {imp} .\n"
                if hl
                else f'{D}{head}{D}{p_in_}{S} .\n{D} <{RUN}choice> {C} .\n{D} <{RUN}qValues> "{qt}" .\n'
                for D, S, C, qt, imp, hl in zip(Ds, Ss, choices, q_text, importance, has_l)
            ]
        flags = st["explored"].reshape(N)
        for j in np.flatnonzero(flags).tolist():
            lines[j] += f"{Ds[j]} <{RUN}explored> {_TRUE} .\n"
        if "exploration_draw" in st:
            for j in np.flatnonzero(st["exploration_draw"].reshape(N)).tolist():
                lines[j] += f"{Ds[j]} <{RUN}explorationDraw> {_TRUE} .\n"
        out += lines
        att = st["attention"]
        if att is not None:
            self._attention_lines(ep, st, n_ep, T, P, Q, H, W, ent_cls, steps, pred_iris, prey_iris, out)
        out.append(guidance_provenance(base, self.run, n_ep, ep.get("guides"), ep.get("marks"), self._guides))
        return "".join(out).encode()

    def _choice_iris(self, st, T: int, P: int, A: int, R: int, pred_iris: list, out: list) -> list[str]:
        """The run:Choice of each decision (t-major, then predator), declaring the new ones.

        A choice is what a decision was apart from its Q-values and exploration: who decided, from
        and to which cell, which action, the reward and its parts, the legal actions and the
        illegal options. A run has ~30k of them for ~150k decisions (paper preset), so each is
        written once per run. Decisions are keyed array-wise (one integer row each, the same in every
        process: a choice's IRI ends with a hash of it)."""
        n = T * P
        legal = st["legal"].reshape(n, A)
        blocked = st["blocked_by"].reshape(n, A, R) & ~legal[:, :, None]  # a legal action's rules do not count
        preds = st["predators"].reshape(n, 2)
        nxt = st["next_predators"].reshape(n, 2)
        action = st["action"].reshape(n)
        reward = np.asarray(st["reward"], dtype=np.float64).reshape(n) + 0.0  # + 0.0: -0.0 is 0.0
        names = list(st["reward_parts"])  # the episode's order: a RewardBreakdown's IRI lists its parts in it
        parts = [np.asarray(st["reward_parts"][k], dtype=np.float64).reshape(n) + 0.0 for k in names]
        cols = [np.tile(np.arange(P), T), preds[:, 0], preds[:, 1], action, nxt[:, 0], nxt[:, 1]]
        cols += _bit_columns(legal) + _bit_columns(blocked.reshape(n, A * R))
        cols += [reward.view(np.int64)] + [v.view(np.int64) for v in parts]
        keys = np.ascontiguousarray(np.column_stack([np.asarray(c, dtype=np.int64) for c in cols]))
        # each row's bytes are its key: a dict of bytes (hashed in C, not tracked by the garbage
        # collector, unlike ~30k tuples of a dozen ints) answers the decisions alike in one pass
        rows: list[Any] = keys.view(np.dtype((np.void, keys.shape[1] * 8))).reshape(n).tolist()
        known = self._choices
        iris: list[Any] = [known.get(b) for b in rows]
        if None in iris:  # new choices: only their rows become Python lists
            new = [j for j, C in enumerate(iris) if C is None]
            cols_new = (keys[new], preds[new], nxt[new], action[new], reward[new], legal[new], blocked[new])
            kl, pl, nl, al, rl, ll, bl = (c.tolist() for c in cols_new)
            vl = [v[new].tolist() for v in parts]
            for m, j in enumerate(new):
                b = rows[j]
                C = known.get(b)  # an earlier decision of this episode alike
                if C is None:
                    combo = tuple((k, _dbl(v[m])) for k, v in zip(names, vl) if v[m] != 0.0)
                    C = known[b] = self._choice_lines(
                        tuple(kl[m]),  # its repr is hashed into the IRI
                        pred_iris[j % P],
                        pl[m],
                        nl[m],
                        al[m],
                        _dbl(rl[m]),
                        combo,
                        tuple(ll[m]),
                        bl[m],
                        out,
                    )
                iris[j] = C
        return iris

    def _choice_lines(self, key, who, fr, to, a, reward, combo, lg, why, out) -> str:
        base, A = self.base, len(self._actions)
        digest = hashlib.blake2b(repr(key).encode(), digest_size=6).hexdigest()  # the same in every process
        C = f"<{base}choice/{who[len(base) + 1 : -1]}/{fr[0]}/{fr[1]}/{self._action_slug[a]}/{to[0]}/{to[1]}/{digest}>"
        lines = [
            f"{C} {RDF_TYPE} <{RUN}Choice> .\n{C} <{RUN}decidedBy> {who} .\n"
            f"{C} <{RUN}fromCell> {self._cell(*fr)} .\n{C} <{RUN}toCell> {self._cell(*to)} .\n"
            f"{C} <{RUN}chosenAction> {self._actions[a]} .\n{C} <{RUN}reward> {reward} .\n"
            f"{C} <{RUN}legalActions> {self._legal_set(lg, out)} .\n"
        ]
        if combo:
            lines.append(f"{C} <{RUN}rewardBreakdown> {self._breakdown(combo, out)} .\n")
        for k in range(A):
            if not lg[k]:
                lines.append(f"{C} <{RUN}option> {self._option(k, tuple(why[k]), out)} .\n")
        out.extend(lines)
        return C

    def _legal_set(self, lg: tuple, out: list) -> str:
        """The run:ActionSet of these legal actions: one individual per distinct set, declared once per run."""
        LS = self._legal_sets.get(lg)
        if LS is None:
            slugs = self._action_slug
            LS = f"<{self.base}actions/{'+'.join(slugs[k] for k in range(len(lg)) if lg[k]) or 'none'}>"
            self._legal_sets[lg] = LS
            out.append(f"{LS} {RDF_TYPE} <{RUN}ActionSet> .\n")
            out.extend(f"{LS} <{RUN}member> {self._actions[k]} .\n" for k in range(len(lg)) if lg[k])
        return LS

    def _option(self, k: int, why: tuple, out: list) -> str:
        """The pu:IllegalOption of action k blocked by these rules: one per action and set of rules, per run."""
        O = self._options.get((k, why))
        if O is None:
            O = f"<{self.base}option/{self._action_slug[k]}" + "".join(
                "/" + self._rule_slug[r] for r, b in enumerate(why) if b
            )
            O += ">"
            self._options[(k, why)] = O
            out.append(
                f"{O} {RDF_TYPE} <https://w3id.org/kbs/pursuit#IllegalOption> .\n"
                f"{O} <https://w3id.org/kbs/pursuit#ofAction> {self._actions[k]} .\n"
            )
            out.extend(f"{O} <{RUN}blockedBy> {self._rules_iri[r]} .\n" for r, b in enumerate(why) if b)
        return O

    def _breakdown(self, combo: tuple, out: list) -> str:
        """The run:RewardBreakdown of these (component, literal) parts: one per combination, per run."""
        RB = self._breakdowns.get(combo)
        if RB is None:
            base = self.base
            RB = f"<{base}reward/" + "+".join(f"{n}={lit.split(chr(34))[1]}" for n, lit in combo) + ">"
            self._breakdowns[combo] = RB
            out.append(f"{RB} {RDF_TYPE} <{RUN}RewardBreakdown> .\n")
            for name, lit in combo:
                RP = f"<{base}reward/{name}/{lit.split(chr(34))[1]}>"
                if (name, RP) not in self._parts:
                    self._parts.add((name, RP))
                    comp = self._components.get(name) or self._iris.get(name)
                    out.append(
                        f"{RP} {RDF_TYPE} <{RUN}RewardPart> .\n{RP} <{RUN}component> "
                        f"<{comp}> .\n{RP} <{RUN}partValue> {lit} .\n"
                    )
                out.append(f"{RB} <{RUN}rewardPart> {RP} .\n")
        return RB

    def _attention_lines(self, ep, st, n_ep, T, P, Q, H, W, ent_cls, steps, pred_iris, prey_iris, out) -> None:
        """Attended entities, one per attention slot (see the module docstring)."""
        cell = self._cell
        moves = self.vocabulary.get("moves")
        dist = moves_distance_table(moves, H, W) if moves else None
        att = np.asarray(st["attention"], dtype=np.float64).reshape(T, P, -1)
        att_text = np.asarray(_dbl_strings(att), dtype=object).reshape(att.shape)
        p_obs, p_at, p_agent, p_w = (
            f"<{RUN}observes>",
            f"<{RUN}atCell>",
            f"<{RUN}observedAgent>",
            f"<{RUN}attentionWeight>",
        )
        cls_self, cls_prey, cls_other, cls_sal, cls_nb, cls_free = (
            self._entity_class(n)
            for n in (ENTITY_SELF, ENTITY_PREY, ENTITY_OTHER, ENTITY_SALIENT, ENTITY_NEIGHBOUR, ENTITY_FREE)
        )
        # absent from a journal written before they were kept
        offsets: list = self.vocabulary.get("neighbour_offsets") or []
        K = len(offsets)
        guidance = st["guidance"]
        ts = st["t"].tolist()
        pl_all, ql_all = st["predators"].tolist(), st["prey"].tolist()
        alive_l = st["prey_alive"].tolist()
        for i in range(T):
            t = ts[i]
            gcell = [cell(r, c) for r, c in guidance[i]]
            for p in range(P):
                D = f"{steps[i][:-1]}/p{p}>"
                Dn = D[:-1]
                slots = (
                    ent_cls
                    if ent_cls is not None
                    else ([cls_self] + [cls_prey] * Q + [cls_other] * (P - 1) + [cls_sal] * len(gcell))
                )
                if len(slots) != att.shape[2]:
                    raise RecordError(
                        f"episode {n_ep} step {t}: attention has {att.shape[2]} slots but "
                        f"entity_types names {len(slots)}"
                    )
                i_prey = i_other = i_sal = i_nb = i_free = 0
                others = [j for j in range(P) if j != p]
                # salient slots are nearest first from this predator, in the ontology's moves
                # (rl.tokens.salient_fields; Manhattan for a journal written before the moves were kept)
                sal_order = sorted(
                    range(len(gcell)),
                    key=lambda g: (
                        _moves_apart(dist, H, W, pl_all[i][p], guidance[i][g]),
                        guidance[i][g][0],
                        guidance[i][g][1],
                    ),
                )
                for e, ec in enumerate(slots):
                    extra = ""
                    if ec == cls_self:
                        slug = "self"
                    elif ec == cls_prey:
                        k = i_prey
                        i_prey += 1
                        if k >= Q or not alive_l[i][k]:
                            continue
                        slug, extra = f"prey{k}", f" .\n{{N}} {p_agent} {prey_iris[k]}"
                    elif ec == cls_other:
                        k = i_other
                        i_other += 1
                        if k >= len(others):
                            continue
                        j = others[k]
                        slug, extra = f"pred{j}", f" .\n{{N}} {p_agent} {pred_iris[j]}"
                    elif ec == cls_sal:
                        k = i_sal
                        i_sal += 1
                        if k >= len(gcell):
                            continue
                        s_k = sal_order[k]
                        slug, extra = f"salient{s_k}", f" .\n{{N}} {p_at} {gcell[s_k]}"
                    elif ec == cls_nb:
                        k = i_nb
                        i_nb += 1
                        q_k, n_k = divmod(k, K) if K else (k, 0)
                        if q_k >= Q or not alive_l[i][q_k]:
                            continue
                        slug, extra = f"prey{q_k}nb{n_k}", f" .\n{{N}} {p_agent} {prey_iris[q_k]}"
                        if K:
                            r = ql_all[i][q_k][0] + int(offsets[n_k][0])
                            c = ql_all[i][q_k][1] + int(offsets[n_k][1])
                            self._cell_lines(r, c, out, off_grid=not (0 <= r < H and 0 <= c < W))
                            extra += f" .\n{{N}} {p_at} {cell(r, c)}"
                    elif ec == cls_free:
                        k = i_free
                        i_free += 1
                        if k >= Q or not alive_l[i][k]:
                            continue
                        slug, extra = f"prey{k}free", f" .\n{{N}} {p_agent} {prey_iris[k]}"
                    else:
                        slug = f"entity{e}"
                    N = f"{Dn}/{slug}>"
                    out.append(
                        f"{D} {p_obs} {N} .\n{N} {RDF_TYPE} {ec} .\n{N} {p_w} {att_text[i, p, e]}"
                        + extra.replace("{N}", N)
                        + " .\n"
                    )

    def record_episode(self, ep: dict[str, Any], journal_file: str | os.PathLike | None = None) -> None:
        """Format one finished episode and append it. In the background mode it is in the journal
        when this returns (`journal_file`: already written there by the caller) and committed
        later; otherwise it is committed when this returns."""
        if not self._started:
            self.start()
        if self._closed:
            raise RuntimeError("the recorder is closed")
        t0 = time.perf_counter()
        data = self.format_episode(ep)
        self.stats["format_s"] += time.perf_counter() - t0
        self.stats["bytes"] += len(data)
        n = int(ep["episode"])
        replace = n in self._recorded
        self._recorded.add(n)
        if self._writer is not None:
            path = Path(journal_file) if journal_file is not None else self._journal.write(ep)
            self._writer.submit(n, data, replace, path)
        else:
            t0 = time.perf_counter()
            self.store.add_episodes(self.name, [(n, data, replace)], bulk=self._commit == "bulk")
            self.stats["commit_s"] += time.perf_counter() - t0
        self.episodes_recorded += 1

    def flush(self) -> None:
        """Wait until every recorded episode is committed."""
        if self._writer is not None:
            self._writer.flush()

    def close(self, ended: str | None = None) -> None:
        """Commit what is pending, stamp the run's end time (`ended`, default now); the store stays open."""
        if self._closed:
            return
        if self._started:
            if self._writer is not None:
                self._writer.close()
                self._writer = None
            r = f"<{self.run}>"
            self.store.set_run_end(self.name, f"{r} <{PROV}endedAtTime> {_dt_lit(ended or _now())} .\n".encode())
            if hasattr(self.store, "flush"):
                self.store.flush()  # readers then open the SST files, not a replay of the log
        self._closed = True

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.close()
