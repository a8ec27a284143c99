"""Record a run as RDF in the run vocabulary (``ontologies/run.owl``), one transaction per episode.

The training loop hands the recorder plain episode records (dicts of numpy arrays, below); the
recorder turns each into N-Triples text in one pass — f-strings over the arrays, no rdflib or
pyoxigraph term objects — and appends it to a store (`kbs.store`) as the run's named graph.
kbs never imports rl: the records are plain data.

    from kbs.record import RunRecorder
    from kbs.store import open_store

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
                "reward_parts": {component: (P,)}, "captured": (Q,), "next_predators": (P, 2)}, ...]}

What is written, per episode (IRIs under ``https://w3id.org/kbs/run/NAME/``; see run.owl)::

    e12                a run:Episode, run:TrainingEpisode ; run:inRun <run> ; run:inEpoch <epoch1> ;
                       run:episodeNumber 12 ; run:success ; run:score ; run:stepsTaken ; run:gridRows/Cols
    e12/t3             a run:Step ; run:inEpisode e12 ; run:stepIndex 3 ; run:salientCell cell/2/5
    e12/t3/capture0    a run:Capture ; run:inStep e12/t3 ; run:capturedPrey prey_0 ; run:atCell cell/0/0
    e12/t3/p1          a run:Decision ; run:inStep ; run:decidedBy predator_1 ; run:fromCell ; run:toCell ;
                       run:chosenAction act:right ; run:explored false ; run:reward -1 ; run:rewardPart reward/step_cost/-1
    e12/t3/p1/up       run:option of e12/t3/p1: pu:ofAction act:up ; a pu:IllegalOption ;
                       run:blockedBy pu:BoundaryBlockedOption ; run:qValue 0.12      (or a pu:LegalOption)
    e12/t3/p1/prey0    run:observes of e12/t3/p1: a st:PreyLocation ; run:atCell cell/4/4 ;
                       run:observedAgent prey_0 ; run:attentionWeight 0.61
    cell/4/4           a st:GridCell ; st:row 4 ; st:col 4

Observed entities follow the attention slots (``entity_types``; without it, the canonical order
self, prey in index order, the other predators in index order, one per guidance cell): the k-th
``PreyLocation`` slot is prey k, the k-th ``OtherPredatorLocation`` slot is the k-th other
predator (indices other than the decider's, ascending), the k-th ``SalientCellLocation`` slot is
guidance cell k. A captured prey or an absent salient cell is not observed (its slot is masked
out of attention) and is not recorded. Reward parts equal to 0 are not recorded.

Durability: with a local store the recorder writes each episode's N-Triples to the store's
journal (``runs/NAME/store-pending/``, one file, renamed into place) before `record_episode`
returns, and a background thread commits it to Oxigraph (one transaction) and then deletes the
file. A run killed at any moment (kill -9) therefore loses no episode whose `record_episode`
returned: the store holds every committed one, and opening it replays the journal
(`kbs.store.open_store`). Recording an episode number that is already in the store (a resumed
run replaying the episodes after its last checkpoint) replaces it.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
from base64 import urlsafe_b64encode
from pathlib import Path
from typing import Any, Sequence
from urllib.parse import quote

import numpy as np

RUN = "https://w3id.org/kbs/run#"
RUN_DATA = "https://w3id.org/kbs/run/"
ST = "https://w3id.org/kbs/state#"
PROV = "http://www.w3.org/ns/prov#"
RDF_TYPE = "<http://www.w3.org/1999/02/22-rdf-syntax-ns#type>"
RDFS_LABEL = "<http://www.w3.org/2000/01/rdf-schema#label>"
XSD = "http://www.w3.org/2001/XMLSchema#"
_INT = f"^^<{XSD}integer>"
_DBL = f"^^<{XSD}double>"
_BOOL = f"^^<{XSD}boolean>"
_TRUE, _FALSE = f'"true"{_BOOL}', f'"false"{_BOOL}'

ENTITY_SELF, ENTITY_PREY, ENTITY_OTHER, ENTITY_SALIENT = (
    "SelfLocation", "PreyLocation", "OtherPredatorLocation", "SalientCellLocation")


def run_iri(name: str) -> str:
    """The IRI of a run, which is also the name of the run's named graph."""
    return RUN_DATA + quote(str(name), safe="-._~")


def check_run_name(name: str) -> str:
    name = str(name)
    if not name or name in (".", "..") or "/" in name or "\\" in name or name.strip() != name:
        raise ValueError(f"bad run name {name!r}: a run name is a directory name under runs/ "
                         "(no slashes, no leading or trailing spaces)")
    return name


def file_iri(sha256_hex: str) -> str:
    """An RFC 6920 named-information IRI for content with this SHA-256: ``ni:///sha-256;...``."""
    digest = bytes.fromhex(sha256_hex)
    return "ni:///sha-256;" + urlsafe_b64encode(digest).decode().rstrip("=")


def lit_str(s: str) -> str:
    s = str(s).replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n").replace("\r", "\\r")
    return f'"{s}"'


def lit_double(x: float) -> str:
    x = float(x)
    if x != x:
        return f'"NaN"{_DBL}'
    if x in (float("inf"), float("-inf")):
        return f'"{"-" if x < 0 else ""}INF"{_DBL}'
    return f'"{x!r}"{_DBL}'


def _dbl_strings(a: np.ndarray) -> list:
    """xsd:double literals of an array (float32 keeps 9 significant digits: it round-trips)."""
    a = np.asarray(a, dtype=np.float64)
    if np.isfinite(a).all():
        return [f'"{"%.9g" % v}"{_DBL}' for v in a.ravel().tolist()]
    return [lit_double(v) for v in a.ravel().tolist()]


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _dt_lit(s: str) -> str:
    return f'"{s}"^^<{XSD}dateTime>'


class RecordError(ValueError):
    """An episode record that does not have the documented shape."""


class RunRecorder:
    """Turns episode records into RDF and appends them to a store, one transaction per episode.

    Parameters: the store (`kbs.store.open_store`), the run's name, the compiled `Rules` (action,
    rule, reward component and state class IRIs come from it), the run's config (a JSON-able
    dict), the ontology files the run used and the ontology set's content hash.
    `background=None` commits in a background thread when the store has a journal (local
    stores), else synchronously. `commit="transaction"` commits each episode in one Oxigraph
    transaction; `commit="bulk"` lets the background thread commit its backlog with Oxigraph's
    bulk loader (cheaper on a large store; crash safety from the journal, see
    `kbs.store.LocalRunStore.add_episodes_bulk`).
    """

    def __init__(self, store, run_name: str, rules, config: dict, ontology_files: Sequence[str | os.PathLike],
                 ontology_hash: str, *, background: bool | None = None, commit: str = "transaction"):
        self.store = store
        self.name = check_run_name(run_name)
        self.rules = rules
        self.config = dict(config or {})
        self.ontology_files = [Path(f) for f in ontology_files]
        self.ontology_hash = str(ontology_hash or "")
        self.run = run_iri(self.name)
        self.base = self.run + "/"
        self._writer = None
        self._background = background
        self._commit = commit
        self._recorded: set[int] = set()
        self._cells: set[tuple[int, int]] = set()
        self._agents: set[tuple[str, int]] = set()
        self._epochs: set[int] = set()
        self._parts: set[tuple[str, str]] = set()
        self._started = False
        self._closed = False
        # vocabulary from the rules
        self._actions = [f"<{a}>" for a in rules.action_iris]
        self._action_slug = [quote(str(n), safe="-._~") for n in rules.action_names]
        self._rules_iri = [f"<{r.iri}>" for r in rules.illegality_rules]
        self._components = {r.name: r.iri for r in rules.rewards}
        self.episodes_recorded = 0

    # ------------------------------------------------------------------ IRIs
    def _cell(self, r: int, c: int) -> str:
        return f"<{self.base}cell/{r}/{c}>"

    def _cell_lines(self, r: int, c: int, out: list) -> None:
        key = (r, c)
        if key in self._cells:
            return
        self._cells.add(key)
        iri = self._cell(r, c)
        out.append(f"{iri} {RDF_TYPE} <{ST}GridCell> .\n{iri} <{ST}row> \"{r}\"{_INT} .\n"
                   f"{iri} <{ST}col> \"{c}\"{_INT} .\n")

    def _agent_lines(self, kind: str, i: int, out: list) -> str:
        name = f"{kind}_{i}"
        iri = f"<{self.base}{name}>"
        if (kind, i) not in self._agents:
            self._agents.add((kind, i))
            cls = "Predator" if kind == "predator" else "Prey"
            out.append(f"{iri} {RDF_TYPE} <{ST}{cls}> .\n{iri} {RDFS_LABEL} \"{name}\" .\n"
                       f"{iri} <{RUN}agentIndex> \"{i}\"{_INT} .\n")
        return iri

    def _entity_class(self, name: str) -> str:
        iri = self.rules.iris.get(name)
        if iri is None:
            if name in (ENTITY_SELF, ENTITY_PREY, ENTITY_OTHER, ENTITY_SALIENT):
                iri = ST + name
            else:
                raise RecordError(f"entity type {name!r} is not a class of the state ontology "
                                  f"(expected {ENTITY_SELF}, {ENTITY_PREY}, {ENTITY_OTHER} or {ENTITY_SALIENT})")
        return f"<{iri}>"

    # ------------------------------------------------------------------ provenance
    def start(self) -> None:
        """Write the run's provenance (idempotent: a resumed run keeps its first start time)."""
        if self._started:
            return
        if hasattr(self.store, "recover"):
            self.store.recover(self.name)
        known = self.store.has_run(self.name)
        self._recorded = set(self.store.episode_numbers(self.name)) if known else set()
        r = f"<{self.run}>"
        cfg = f"<{self.base}config>"
        lines = [f"{r} {RDF_TYPE} <{RUN}Run> .\n", f"{r} <{RUN}runName> {lit_str(self.name)} .\n",
                 f"{r} {RDFS_LABEL} {lit_str('run ' + self.name)} .\n",
                 f"{r} <{RUN}configuration> {cfg} .\n", f"{cfg} {RDF_TYPE} <{RUN}Configuration> .\n",
                 f"{cfg} <{RUN}configJson> {lit_str(json.dumps(self.config, sort_keys=True, default=str))} .\n"]
        if self.ontology_hash:
            lines.append(f"{r} <{RUN}ontologyHash> {lit_str(self.ontology_hash)} .\n")
        for key, value in sorted(self.config.items()):
            s = f"<{self.base}config/{quote(str(key), safe='-._~')}>"
            lines += [f"{cfg} <{RUN}setting> {s} .\n", f"{s} {RDF_TYPE} <{RUN}Setting> .\n",
                      f"{s} <{RUN}settingKey> {lit_str(key)} .\n",
                      f"{s} <{RUN}settingValue> {lit_str(json.dumps(value, sort_keys=True, default=str))} .\n"]
        for f in self.ontology_files:
            digest = hashlib.sha256(f.read_bytes()).hexdigest()
            fi = f"<{file_iri(digest)}>"
            lines += [f"{r} <{RUN}ontologyFile> {fi} .\n", f"{fi} {RDF_TYPE} <{RUN}OntologyFile> .\n",
                      f"{fi} <{RUN}fileName> {lit_str(f.name)} .\n", f"{fi} <{RUN}sha256> {lit_str(digest)} .\n"]
        if not known:
            lines.append(f"{r} <{PROV}startedAtTime> {_dt_lit(_now())} .\n")
        self.store.add_run_quads(self.name, "".join(lines).encode())
        background = self._background
        if background is None:
            background = bool(getattr(self.store, "journal_dir", None))
        if background:
            from .store import BackgroundWriter

            self._writer = BackgroundWriter(self.store, self.name, mode=self._commit)
        self._started = True

    # ------------------------------------------------------------------ episodes
    def format_episode(self, ep: dict[str, Any]) -> bytes:
        """The N-Triples of one episode record (no store access)."""
        try:
            return self._format(ep)
        except (KeyError, IndexError, TypeError) as e:
            raise RecordError(f"bad episode record ({type(e).__name__}: {e}); see kbs.record for the format") from None

    def _format(self, ep: dict[str, Any]) -> bytes:
        base = self.base
        n_ep = int(ep["episode"])
        n_epoch = int(ep["epoch"])
        kind = str(ep["kind"])
        if kind not in ("train", "test"):
            raise RecordError(f"episode {n_ep}: kind must be 'train' or 'test', not {kind!r}")
        H, W = (int(x) for x in ep["shape"])
        out: list[str] = []
        E = f"<{base}e{n_ep}>"
        run = f"<{self.run}>"
        if n_epoch not in self._epochs:
            self._epochs.add(n_epoch)
            ei = f"<{base}epoch{n_epoch}>"
            out.append(f"{ei} {RDF_TYPE} <{RUN}Epoch> .\n{ei} <{RUN}inRun> {run} .\n"
                       f"{ei} <{RUN}epochNumber> \"{n_epoch}\"{_INT} .\n")
        out.append(
            f"{E} {RDF_TYPE} <{RUN}Episode> .\n"
            f"{E} {RDF_TYPE} <{RUN}{'TrainingEpisode' if kind == 'train' else 'TestEpisode'}> .\n"
            f"{E} <{RUN}inRun> {run} .\n{E} <{RUN}inEpoch> <{base}epoch{n_epoch}> .\n"
            f"{E} <{RUN}episodeNumber> \"{n_ep}\"{_INT} .\n"
            f"{E} <{RUN}success> {_TRUE if ep['success'] else _FALSE} .\n"
            f"{E} <{RUN}score> {lit_double(ep['score'])} .\n"
            f"{E} <{RUN}stepsTaken> \"{int(ep['steps_taken'])}\"{_INT} .\n"
            f"{E} <{RUN}gridRows> \"{H}\"{_INT} .\n{E} <{RUN}gridCols> \"{W}\"{_INT} .\n"
            f"{E} <{PROV}endedAtTime> {_dt_lit(_now())} .\n")
        entity_types = ep.get("entity_types")
        ent_cls = [self._entity_class(n) for n in entity_types] if entity_types is not None else None
        A = len(self._actions)
        actions, slugs, rule_iris = self._actions, self._action_slug, self._rules_iri
        p_option, p_ofaction, p_q = f"<{RUN}option>", "<https://w3id.org/kbs/pursuit#ofAction>", f"<{RUN}qValue>"
        legal_t = f"{RDF_TYPE} <https://w3id.org/kbs/pursuit#LegalOption>"
        illegal_t = f"{RDF_TYPE} <https://w3id.org/kbs/pursuit#IllegalOption>"
        p_blocked = f"<{RUN}blockedBy>"
        p_obs, p_at, p_agent, p_w = f"<{RUN}observes>", f"<{RUN}atCell>", f"<{RUN}observedAgent>", f"<{RUN}attentionWeight>"
        t_dec = f"{RDF_TYPE} <{RUN}Decision>"
        cls_self, cls_prey, cls_other, cls_sal = (self._entity_class(n) for n in
                                                  (ENTITY_SELF, ENTITY_PREY, ENTITY_OTHER, ENTITY_SALIENT))
        pred_iris: list[str] = []
        prey_iris: list[str] = []
        cell = self._cell
        for st in ep["steps"]:
            t = int(st["t"])
            S = f"<{base}e{n_ep}/t{t}>"
            preds = np.asarray(st["predators"], dtype=np.int64).reshape(-1, 2)
            nxt = np.asarray(st["next_predators"], dtype=np.int64).reshape(-1, 2)
            prey = np.asarray(st["prey"], dtype=np.int64).reshape(-1, 2)
            P, Q = len(preds), len(prey)
            alive = np.asarray(st.get("prey_alive", np.ones(Q, bool)), dtype=bool).reshape(Q)
            while len(pred_iris) < P:
                pred_iris.append(self._agent_lines("predator", len(pred_iris), out))
            while len(prey_iris) < Q:
                prey_iris.append(self._agent_lines("prey", len(prey_iris), out))
            pl, nl, ql = preds.tolist(), nxt.tolist(), prey.tolist()
            for r, c in pl + nl + [q for q, a in zip(ql, alive.tolist()) if a]:
                self._cell_lines(r, c, out)
            pcell = [cell(r, c) for r, c in pl]
            ncell = [cell(r, c) for r, c in nl]
            qcell = [cell(r, c) for r, c in ql]
            guidance = [(int(r), int(c)) for r, c in (st.get("guidance") or ())]
            for r, c in guidance:
                self._cell_lines(r, c, out)
            gcell = [cell(r, c) for r, c in guidance]
            out.append(f"{S} {RDF_TYPE} <{RUN}Step> .\n{S} <{RUN}inEpisode> {E} .\n{S} <{RUN}stepIndex> \"{t}\"{_INT} .\n")
            for g in gcell:
                out.append(f"{S} <{RUN}salientCell> {g} .\n")
            captured = np.asarray(st.get("captured", np.zeros(Q, bool)), dtype=bool).reshape(Q)
            for q in np.flatnonzero(captured).tolist():
                C = f"<{base}e{n_ep}/t{t}/capture{q}>"
                self._cell_lines(*ql[q], out)
                out.append(f"{C} {RDF_TYPE} <{RUN}Capture> .\n{C} <{RUN}inStep> {S} .\n"
                           f"{C} <{RUN}capturedPrey> {prey_iris[q]} .\n{C} {p_at} {qcell[q]} .\n")
            legal = np.asarray(st["legal"], dtype=bool).reshape(P, A).tolist()
            blocked = np.asarray(st["blocked_by"], dtype=bool).reshape(P, A, len(rule_iris)).tolist()
            action = np.asarray(st["action"], dtype=np.int64).reshape(P).tolist()
            explored = np.asarray(st["explored"], dtype=bool).reshape(P).tolist()
            reward = _dbl_strings(np.asarray(st["reward"]).reshape(P))
            qv = st.get("q")
            qs = _dbl_strings(np.asarray(qv).reshape(P, A)) if qv is not None else None
            att = st.get("attention")
            atts = None
            if att is not None:
                att = np.asarray(att).reshape(P, -1)
                atts = _dbl_strings(att)
                n_slots = att.shape[1]
            parts = []
            for name, vals in (st.get("reward_parts") or {}).items():
                comp = self._components.get(name) or self.rules.iris.get(name)
                if comp is None:
                    raise RecordError(f"reward part {name!r} is not a reward component of the ontology "
                                      f"({', '.join(sorted(self._components))})")
                vals = np.asarray(vals, dtype=np.float64).reshape(P)
                parts.append((name, comp, vals.tolist(), _dbl_strings(vals)))
            for p in range(P):
                D = f"<{base}e{n_ep}/t{t}/p{p}>"
                Dn = D[:-1]
                a = action[p]
                out.append(f"{D} {t_dec} .\n{D} <{RUN}inStep> {S} .\n{D} <{RUN}decidedBy> {pred_iris[p]} .\n"
                           f"{D} <{RUN}fromCell> {pcell[p]} .\n{D} <{RUN}toCell> {ncell[p]} .\n"
                           f"{D} <{RUN}chosenAction> {actions[a]} .\n"
                           f"{D} <{RUN}explored> {_TRUE if explored[p] else _FALSE} .\n"
                           f"{D} <{RUN}reward> {reward[p]} .\n")
                for name, comp, vals, lits in parts:
                    v = vals[p]
                    if v == 0.0:
                        continue
                    RP = f"<{base}reward/{name}/{lits[p].split(chr(34))[1]}>"
                    if (name, RP) not in self._parts:
                        self._parts.add((name, RP))
                        out.append(f"{RP} {RDF_TYPE} <{RUN}RewardPart> .\n{RP} <{RUN}component> <{comp}> .\n"
                                   f"{RP} <{RUN}partValue> {lits[p]} .\n")
                    out.append(f"{D} <{RUN}rewardPart> {RP} .\n")
                lg, bl = legal[p], blocked[p]
                for k in range(A):
                    O = f"{Dn}/{slugs[k]}>"
                    if lg[k]:
                        out.append(f"{D} {p_option} {O} .\n{O} {p_ofaction} {actions[k]} .\n{O} {legal_t} .\n")
                    else:
                        out.append(f"{D} {p_option} {O} .\n{O} {p_ofaction} {actions[k]} .\n{O} {illegal_t} .\n")
                        for ri, b in zip(rule_iris, bl[k]):
                            if b:
                                out.append(f"{O} {p_blocked} {ri} .\n")
                    if qs is not None:
                        out.append(f"{O} {p_q} {qs[p * A + k]} .\n")
                # observed entities, one per attention slot
                if ent_cls is None:
                    slots = ([cls_self] + [cls_prey] * Q + [cls_other] * (P - 1) + [cls_sal] * len(gcell))
                else:
                    slots = ent_cls
                if atts is not None and len(slots) != n_slots:
                    raise RecordError(f"episode {n_ep} step {t}: attention has {n_slots} slots but "
                                      f"entity_types names {len(slots)}")
                i_prey = i_other = i_sal = 0
                others = [j for j in range(P) if j != p]
                for e, ec in enumerate(slots):
                    agent = None
                    if ec == cls_self:
                        at, slug = pcell[p], "self"
                    elif ec == cls_prey:
                        q = i_prey
                        i_prey += 1
                        if q >= Q or not alive[q]:
                            continue
                        at, slug, agent = qcell[q], f"prey{q}", prey_iris[q]
                    elif ec == cls_other:
                        k = i_other
                        i_other += 1
                        if k >= len(others):
                            continue
                        j = others[k]
                        at, slug, agent = pcell[j], f"pred{j}", pred_iris[j]
                    elif ec == cls_sal:
                        k = i_sal
                        i_sal += 1
                        if k >= len(gcell):
                            continue
                        at, slug = gcell[k], f"salient{k}"
                    else:
                        at, slug = None, f"entity{e}"
                    N = f"{Dn}/{slug}>"
                    out.append(f"{D} {p_obs} {N} .\n{N} {RDF_TYPE} {ec} .\n")
                    if at is not None:
                        out.append(f"{N} {p_at} {at} .\n")
                    if agent is not None:
                        out.append(f"{N} {p_agent} {agent} .\n")
                    if atts is not None:
                        out.append(f"{N} {p_w} {atts[p * n_slots + e]} .\n")
        return "".join(out).encode()

    def record_episode(self, ep: dict[str, Any]) -> None:
        """Format one finished episode and append it (one transaction; see the module doc)."""
        if not self._started:
            self.start()
        if self._closed:
            raise RuntimeError("the recorder is closed")
        data = self.format_episode(ep)
        n = int(ep["episode"])
        replace = n in self._recorded
        self._recorded.add(n)
        if self._writer is not None:
            self._writer.submit(n, data, replace)
        else:
            self.store.add_episode_quads(self.name, n, data, replace=replace)
        self.episodes_recorded += 1

    def flush(self) -> None:
        """Wait until every recorded episode is committed."""
        if self._writer is not None:
            self._writer.flush()

    def close(self) -> None:
        """Commit what is pending, stamp the run's end time; the store stays open."""
        if self._closed:
            return
        if self._started:
            if self._writer is not None:
                self._writer.close()
                self._writer = None
            r = f"<{self.run}>"
            self.store.set_run_end(self.name, f"{r} <{PROV}endedAtTime> {_dt_lit(_now())} .\n".encode())
            if hasattr(self.store, "flush"):
                self.store.flush()  # readers then open the SST files, not a replay of the log
        self._closed = True

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.close()


# --------------------------------------------------------------------------- a recorder in its own process
def _recorder_main(conn, target, name, rules, config, ontology_files, ontology_hash):
    """The child: owns the store and a RunRecorder; formats and commits what the parent sends."""
    from .store import open_store

    store = open_store(target)
    rec = RunRecorder(store, name, rules, config, ontology_files, ontology_hash, background=False)
    parent = os.getppid()
    try:
        while True:
            if not conn.poll(1.0):
                if os.getppid() != parent:      # the trainer was killed: keep what arrived, then stop
                    break
                continue
            try:
                msg = conn.recv()
            except EOFError:                    # the trainer died: what was sent is recorded
                break
            kind = msg[0]
            if kind == "start":
                rec.start()
            elif kind == "episode":
                rec.record_episode(msg[1])
            elif kind == "close":
                rec.close()
                conn.send(("closed", rec.episodes_recorded))
                return
    finally:
        if not rec._closed:
            if hasattr(store, "flush"):
                store.flush()


class RecorderProcess:
    """A `RunRecorder` in a child process, so formatting and committing overlap the training.

    The training loop pays only for sending an episode's arrays down a pipe; the child turns
    them into RDF and commits one transaction per episode, on the machine's other core. `close()`
    waits until every episode sent is committed. If the trainer is killed, the child records what
    it has received and exits.
    """

    def __init__(self, target, run_name: str, rules, config: dict, ontology_files, ontology_hash: str):
        import multiprocessing as mp

        ctx = mp.get_context("spawn")   # the child imports only kbs, never torch or the trainer's threads
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_recorder_main, name=f"kbs-recorder-{run_name}",
                                 args=(child, str(target), run_name, rules, dict(config),
                                       [str(f) for f in ontology_files], ontology_hash))
        self._proc.start()
        child.close()
        self.episodes_sent = 0

    def start(self) -> None:
        self._conn.send(("start",))

    def record_episode(self, ep: dict[str, Any]) -> None:
        if not self._proc.is_alive():
            raise RecordError(f"the recorder process stopped (exit code {self._proc.exitcode})")
        self._conn.send(("episode", ep))
        self.episodes_sent += 1

    def close(self) -> int:
        """Wait until everything sent is committed; returns the number of episodes recorded."""
        if self._proc is None:
            return self.episodes_sent
        n = self.episodes_sent
        try:
            self._conn.send(("close",))
            if self._conn.poll(3600):
                _, n = self._conn.recv()
        except (BrokenPipeError, EOFError):
            pass
        self._proc.join(timeout=60)
        code = self._proc.exitcode
        self._proc = None
        if code not in (0, None):
            raise RecordError(f"the recorder process failed (exit code {code}); the run's metrics are intact")
        return n
