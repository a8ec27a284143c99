"""Read one episode of a recorded run (SPARQL on its store) and build its `Explanation`.

    import explain
    ex = explain.load_episode("runs/demo", 12)                    # a run directory
    ex = explain.load_episode("runs", 12)                          # the most recent run in runs/
    ex = explain.load_episode("runs", 12, run="demo", steps=[3], agent="predator_1")
    ex = explain.load_episode(store, 12, run="demo")               # any kbs.records RunStore (or an endpoint URL)

Everything comes from the record (the shapes `kbs.records.quads` writes; see `ontologies/run.owl`):
positions, options with legality, the rules that blocked them (run:blockedBy), Q-values,
observed entities with attention, salient cells, reward parts and captures. The ontologies add
labels and class paths (`explain.ontology.OntologyView`, from the compiled rules of the run's
ontology files). Nothing here imports rl or torch, and owlready2 only for `--verify`.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from collections import defaultdict
from collections.abc import Iterable, Sequence
from pathlib import Path

from kbs.grid import move_distance
from kbs.ontology import ontology_files_in
from kbs.records.iris import PROV, PU, RDF, RDFS, RUN, RUN_DATA, ST  # one home for the IRIs
from kbs.rules import CELL_PREDICATES

from .errors import EpisodeOutOfRange, NoRunsError, StepOutOfRange, UnknownAgentError, UnknownRunError
from .model import (
    Capture,
    DecisionExplanation,
    EpisodeInfo,
    Explanation,
    Guidance,
    Observation,
    Option,
    Reason,
    RewardPart,
    RunInfo,
    StepExplanation,
)
from .ontology import OntologyView, local_name, where

ENTITY_ORDER = {
    "SelfLocation": 0,
    "PreyLocation": 1,
    "OtherPredatorLocation": 2,
    "PreyNeighbourCellLocation": 3,
    "FreeNeighbourCellLocation": 4,
    "SalientCellLocation": 5,
}
_STATE_ENTITIES = ("SelfLocation", "PreyLocation", "OtherPredatorLocation", "SalientCellLocation")


# ---------------------------------------------------------------------------------------- runs
def _is_run_dir(p: Path) -> bool:
    return (p / "store").is_dir() or (p / "journal").is_dir()


def _recency(p: Path) -> float:
    """When a run directory was last written to (its store, its metrics, the directory itself)."""
    best = 0.0
    for q in (p, p / "store", p / "metrics.jsonl", p / "episodes.jsonl", p / "config.toml"):
        try:
            best = max(best, q.stat().st_mtime)
        except OSError:
            pass
    return best


def list_runs(runs_dir: str | os.PathLike) -> list[str]:
    d = Path(runs_dir)
    if not d.is_dir():
        return []
    return sorted(p.name for p in d.iterdir() if p.is_dir() and _is_run_dir(p))


def resolve_run(runs_dir: str | os.PathLike = "runs", name: str | None = None) -> tuple[Path, str]:
    """The directory of run `name` under `runs_dir`, or of the most recent run there; and why it was chosen."""
    d = Path(runs_dir)
    known = list_runs(d)
    if name is not None:
        if name not in known:
            if (d / name / "config.toml").is_file():
                raise NoRunsError(
                    f"run {name!r} in {d}/ has no recorded store (was it trained with --no-record?); "
                    f"the recorded runs there are: {', '.join(known) or 'none'}"
                )
            inner = list_runs(d / name)
            if inner:  # an experiment: a directory of runs itself
                raise NoRunsError(
                    f"{d / name} is a directory of runs (an experiment), not a run: "
                    f"--runs-dir {d / name} --run NAME, one of {', '.join(inner[:6])}"
                    + (", ..." if len(inner) > 6 else "")
                )
            raise UnknownRunError(name, known, str(d))
        return d / name, ""
    if not known:
        raise NoRunsError(f"no recorded runs in {d}/ (train one with `kbs train --runs-dir {d}`)")
    latest = max(known, key=lambda n: (_recency(d / n), n))
    why = f"the most recent run in {d}/" + (f" (of {len(known)}: --run NAME picks another)" if len(known) > 1 else "")
    return d / latest, why


def _open(source, run: str | None):
    """(store, run name, run dir or None, source text, owned, why chosen) for a run dir, a runs dir, a URL
    or a RunStore."""
    from kbs.records.base import RunStore
    from kbs.records.directory import open_runs
    from kbs.records.stores import is_url, open_store

    if isinstance(source, RunStore):
        names = source.runs()
        if run is None:
            if len(names) != 1:
                raise UnknownRunError("(none given)", names, "the store")
            run = names[0]
        elif run not in names:
            raise UnknownRunError(run, names, "the store")
        return source, run, getattr(source, "run_dir", None), "a store", False, ""
    if is_url(source):
        st = open_store(str(source))
        names = st.runs()
        if run is None:
            if len(names) != 1:
                raise UnknownRunError("(none given)", names, str(source))
            run = names[0]
        elif run not in names:
            raise UnknownRunError(run, names, str(source))
        return st, run, None, str(source), True, ""
    p = Path(source)
    if not p.exists():
        raise NoRunsError(f"no run or runs directory at {p}")
    why = ""
    if _is_run_dir(p):
        if run is not None and run != p.name:
            raise UnknownRunError(run, [p.name], str(p))
        run_dir = p
    else:
        run_dir, why = resolve_run(p, run)
    runs = open_runs(run_dir.parent)  # recovers a killed run's journal, else opens read-only
    _open_with_retry(runs, run_dir.name)
    return runs, run_dir.name, run_dir, str(run_dir), True, why


def _open_with_retry(runs, name: str, attempts: int = 4) -> None:
    """Open a run's store; a run still recording can rotate a RocksDB log file just as a read-only
    reader opens it (``No such file or directory ... .log``), so try again briefly."""
    import time

    from kbs.records.errors import StoreError

    for i in range(attempts):
        try:
            runs.store_of(name)
            return
        except StoreError as e:
            if "No such file" not in str(e) or i == attempts - 1:
                raise
            time.sleep(0.2 * (i + 1))


def _pending(run_dir: Path | None) -> tuple[list[int], str]:
    """The episodes a run's journal holds that its store does not yet, and where they are / what commits
    them: a run killed a moment ago (its recorder still committing) or whose recorder stopped."""
    if run_dir is None:
        return [], ""
    from kbs.records import journal
    from kbs.records.runs import store_locked

    eps = sorted({journal.episode_of(p) for p in journal.pending(run_dir)})
    if not eps:
        return [], ""
    # (episodes pending: this process did not recover the journal, so it holds the store read-only and
    # the POSIX lock probe below cannot drop a lock of its own)
    if store_locked(run_dir / "store"):
        todo = "its recorder is committing it: try again in a moment"
    else:
        todo = f"`kbs runs push {run_dir.name} --runs-dir {run_dir.parent}` commits it"
    return eps, f"{run_dir / 'journal'} ({todo})"


_SHOWN_STEP = re.compile(r"/e(\d+)/t(\d+)$")  # a run:shownStep's IRI: .../e12/t3


# ---------------------------------------------------------------------------------------- queries
def _q(store, run: str, text: str):
    return store.query(text, runs=[run]).values()


def _values_clause(var: str, items: Iterable[int] | None) -> str:
    if items is None:
        return ""
    return f"VALUES ?{var} {{ {' '.join(str(int(x)) for x in items)} }}\n"


def _run_info(store, run: str, run_iri: str) -> tuple[dict, list[dict]]:
    rows = _q(
        store,
        run,
        f"""SELECT ?hash ?cfg WHERE {{ <{run_iri}> a run:Run .
        OPTIONAL {{ <{run_iri}> run:ontologyHash ?hash }}
        OPTIONAL {{ <{run_iri}> run:configuration ?c . ?c run:configJson ?cfg }} }}""",
    )
    if not rows:
        raise UnknownRunError(run, [], "the store (no run:Run of that name)")
    h, cfg = rows[0]
    files = _q(
        store,
        run,
        f"""SELECT ?name ?sha WHERE {{ <{run_iri}> run:ontologyFile ?f .
        ?f run:fileName ?name ; run:sha256 ?sha }} ORDER BY ?name""",
    )
    try:
        config = json.loads(cfg) if cfg else {}
    except ValueError:
        config = {}
    config["_ontology_hash"] = h or ""
    return config, [{"file": n, "sha256": s} for n, s in files]


def _sha256(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def _ontology_dir(run_dir: Path | None, config: dict, ontologies) -> Path | None:
    if ontologies:
        return Path(ontologies)
    if run_dir is not None:
        own = run_dir / "ontologies"  # the copy `kbs train` keeps with the run
        if ontology_files_in(own):
            return own
        f = run_dir / "ontology.json"
        try:
            files = [Path(x) for x in json.loads(f.read_text()).get("files", [])]
        except (OSError, ValueError):
            files = []
        dirs = {x.parent for x in files if x.exists()}
        if len(dirs) == 1:
            return dirs.pop()
    if config.get("ontologies"):
        return Path(config["ontologies"])
    return None


def load_ontologies(run_dir: Path | None, config: dict, recorded_files: list[dict], ontologies=None, kb=None):
    """(kb or None, OntologyView, file rows with `matches`, note) for the run's ontology files.

    The run records each ontology file's SHA-256 and keeps a copy of the files in
    ``runs/NAME/ontologies/`` (older runs: wherever they were loaded from, ``runs/NAME/ontology.json``).
    If they have changed since, the explanation uses them anyway and says so.
    """
    import kbs
    from kbs.errors import KbsError
    from kbs.ontology import default_ontology_dir

    d = _ontology_dir(run_dir, config, ontologies)
    where_from = d if d is not None else default_ontology_dir()
    if ontologies and not Path(ontologies).is_dir():  # asked for: an error, not a quiet fallback
        from .errors import ExplainError

        what = "is not a directory" if Path(ontologies).exists() else "does not exist"
        raise ExplainError(f"--ontologies {ontologies} {what}: give a directory of ontology files")
    rows = []
    for r in recorded_files:
        p = Path(where_from) / r["file"]
        rows.append({**r, "path": str(p), "matches": p.is_file() and _sha256(p) == r["sha256"]})
    if kb is None:
        try:
            kb = kbs.load(where_from)
        except KbsError as e:
            if ontologies:  # the directory the user named: its error is the answer (exit 4)
                raise
            return (
                None,
                OntologyView(None),
                rows,
                (
                    f"the ontologies at {where_from} could not be loaded ({e}); "
                    "explaining with the names in the record only"
                ),
            )
    changed = [r["file"] for r in rows if not r["matches"]]
    recorded = {r["file"] for r in rows}
    # a file beside the run's own is loaded with them and changes the game as an edit of one would (a new action)
    added = sorted(p.name for p in kb.files if rows and p.name not in recorded)
    recorded_hash = config.get("_ontology_hash", "")
    if not rows and not recorded_hash:
        note = f"ontologies: {where_from} (the run recorded no ontology files)"
    elif not changed and not added and (not recorded_hash or recorded_hash == kb.rules.ontology_hash or rows):
        note = f"ontologies: the run's own ({', '.join(r['file'] for r in rows)} in {where_from}, SHA-256 as recorded)"
    else:
        what = ", ".join(
            (
                [f"{', '.join(changed) or 'the content hash'} changed since it was recorded"]
                if changed or not added
                else []
            )
            + ([f"{', '.join(added)} not the run's"] if added else [])
        )
        note = (
            f"ontologies: {where_from} differ from the run's ({what}); labels, paths and distances come from "
            "the current files"
        )
    return kb, OntologyView(kb.rules), rows, note


def episode_numbers(store, run: str) -> list[int]:
    iri = _recorded_iri(store, run)
    rows = _q(store, run, f"SELECT ?n WHERE {{ ?e run:inRun <{iri}> ; run:episodeNumber ?n }}")
    return sorted(int(v[0]) for v in rows)


def _recorded_iri(store, run: str) -> str:
    """The IRI the run was recorded under: that of the name its store holds (a run directory renamed or
    copied under another name keeps its IRIs), or of ``run`` for a store that is not a runs directory."""
    of = getattr(store, "store_of", None)
    return _run_iri(of(run).name if of is not None else run)


def _run_iri(name: str) -> str:
    from urllib.parse import quote

    return RUN_DATA + quote(str(name), safe="-._~")


def _cell_key(r, c):
    return (int(r), int(c))


# ---------------------------------------------------------------------------------------- load
def load_episode(
    source,
    episode: int,
    *,
    run: str | None = None,
    steps: Sequence[int] | None = None,
    agent: str | None = None,
    ontologies=None,
    kb=None,
    chosen_as: str = "",
) -> Explanation:
    """The `Explanation` of one recorded episode (of the steps asked for, of one predator if `agent`).

    `source`: a run directory (``runs/NAME``), a runs directory (``run`` names the run, default
    the most recent one), an ``http(s)://`` SPARQL endpoint, or a `kbs.records` RunStore.
    `ontologies`: the ontology directory to label with (default: where the run loaded its own).
    """
    store, run, run_dir, src_text, owned, why = _open(source, run)
    chosen_as = chosen_as or why
    try:
        return _load(store, run, run_dir, src_text, int(episode), steps, agent, ontologies, kb, chosen_as)
    finally:
        if owned:
            store.close()


def _load(store, run, run_dir, src_text, n_ep, steps, agent, ontologies, kb, chosen_as) -> Explanation:
    run_iri = _recorded_iri(store, run)
    config, files = _run_info(store, run, run_iri)
    ep_rows = _q(
        store,
        run,
        f"""SELECT ?e ?kind ?epoch ?success ?score ?taken ?H ?W WHERE {{
        ?e run:inRun <{run_iri}> ; run:episodeNumber {n_ep} ; a ?kind .
        FILTER(?kind IN (run:TrainingEpisode, run:TestEpisode))
        OPTIONAL {{ ?e run:inEpoch ?ep . ?ep run:epochNumber ?epoch }}
        OPTIONAL {{ ?e run:success ?success }} OPTIONAL {{ ?e run:score ?score }}
        OPTIONAL {{ ?e run:stepsTaken ?taken }} OPTIONAL {{ ?e run:gridRows ?H }}
        OPTIONAL {{ ?e run:gridCols ?W }} }}""",
    )
    numbers = episode_numbers(store, run)
    if not ep_rows:
        raise EpisodeOutOfRange(n_ep, run, numbers, *_pending(run_dir))
    e_iri, kind, epoch, success, score, taken, H, W = ep_rows[0]
    if H is None or W is None:
        g = config.get("grid_size") or 0
        H = H or g
        W = W or config.get("grid_width") or g
    shape = (int(H), int(W))
    kb, view, file_rows, onto_note = load_ontologies(run_dir, config, files, ontologies, kb)
    info = RunInfo(
        name=run,
        iri=run_iri,
        source=src_text,
        chosen_as=chosen_as,
        ontology_hash=config.get("_ontology_hash", ""),
        ontology_files=file_rows,
        ontology_note=onto_note,
        network=str(config.get("network", "")),
    )
    epi = EpisodeInfo(
        number=n_ep,
        kind="train" if kind.endswith("TrainingEpisode") else "test",
        epoch=epoch,
        shape=shape,
        success=bool(success),
        score=float(score or 0.0),
        steps_taken=int(taken or 0),
        n_episodes=len(numbers),
    )

    # which steps
    rows = _q(store, run, f"SELECT ?t WHERE {{ ?s run:inEpisode <{e_iri}> ; run:stepIndex ?t }}")
    all_steps = sorted(int(v[0]) for v in rows)
    if steps is not None:
        want = sorted({int(s) for s in steps})
        bad = [s for s in want if s not in set(all_steps)]
        if bad:
            raise StepOutOfRange(bad, n_ep, all_steps)
    # the salient cells are in a predator's input only with salient_tokens (a run recorded before the key
    # existed: as then, in it); else they steered its exploration, unseen: "saw" must not list them
    seen = bool(config.get("salient_tokens", True)) and config.get("agent") != "joint"
    decs, salient, captures, agents = _episode_records(store, run, e_iri, None if steps is None else want, seen)

    pred_names = sorted({d["name"]: i for s in decs.values() for i, d in s.items()}.items(), key=lambda kv: kv[1])
    epi.predators = [n for n, _ in pred_names]
    if agent is not None and agent not in epi.predators:
        raise UnknownAgentError(agent, epi.predators)
    prey_names = set(agents["prey"])
    out_steps = []
    for t in sorted(decs):
        sd = decs[t]
        preds = {sd[i]["name"]: sd[i]["from"] for i in sorted(sd)}
        prey: dict[str, tuple] = {}
        for d in sd.values():
            for o in d["obs"]:
                if local_name(o["cls"]) == "PreyLocation" and o["cell"] is not None:
                    prey[o["agent"] or f"prey_{o['agent_index']}"] = o["cell"]
        prey_names |= set(prey)
        for cap in captures.get(t, []):
            prey_names.add(cap.prey)
        step = StepExplanation(
            t=t,
            episode=n_ep,
            predators=preds,
            prey=dict(sorted(prey.items())),
            salient=salient.get(t, []),
            marked_by=dict(agents.get("marked_by", {}).get(t, {})),
            captures=sorted(captures.get(t, []), key=lambda c: c.prey),
        )
        for i in sorted(sd):
            d = sd[i]
            if agent is not None and d["name"] != agent:
                continue
            step.decisions.append(_decision(view, shape, step, i, d))
        imps = [d.importance for d in step.decisions if d.importance is not None]
        step.importance = max(imps) if imps else None
        out_steps.append(step)
    epi.prey = sorted(prey_names, key=lambda n: (agents["prey"].index(n) if n in agents["prey"] else 1 << 30, n))
    ex = Explanation(run=info, episode=epi, steps=out_steps, agent=agent)
    if view.rules is None:
        ex.notes.append(onto_note)
    ex._kb = kb  # for --verify (not part of the data model)
    return ex


# ---------------------------------------------------------------------------------------- the records
RDF_TYPE = RDF + "type"
RDFS_LABEL = RDFS + "label"
R = RUN


def _episode_triples(store, run: str, e_iri: str, steps: list[int] | None):
    """Every triple of the episode's steps, decisions (and their run:Choice), captures and observed entities.

    One query, a property path walked from the episode's IRI: Oxigraph follows it through the
    indexes (a few ms per step), where a join of many triple patterns over the whole run can be
    planned as a scan of it. The run's cells, agents, reward parts, action sets and illegal options (shared by its decisions)
    come in a second, small query.
    """
    if steps is None:
        q = f"""SELECT ?x ?p ?v WHERE {{
            <{e_iri}> ^run:inEpisode/(^run:inStep/(run:observes|run:choice)?|run:guidanceMark)? ?x . ?x ?p ?v }}"""
    else:
        q = f"""SELECT ?x ?p ?v WHERE {{ {_values_clause("t", steps)}
            ?s run:inEpisode <{e_iri}> ; run:stepIndex ?t .
            ?s (^run:inStep/(run:observes|run:choice)?|run:guidanceMark)? ?x . ?x ?p ?v }}"""
    aux = """SELECT ?x ?p ?v WHERE {
        { ?x run:agentIndex ?i } UNION { ?x a st:GridCell } UNION { ?x a run:RewardPart }
        UNION { ?x a run:Run . ?x run:actionOrder ?o } UNION { ?x a run:ActionSet } UNION { ?x a pu:IllegalOption }
        UNION { ?x a run:RewardBreakdown } UNION { ?x a run:Position } UNION { ?x a run:Guide }
        ?x ?p ?v }"""
    by: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    for query in (q, aux):
        for x, p, v in _q(store, run, query):
            by[x][p].append(v)
    return by


def _one(props: dict, key: str, default=None):
    v = props.get(key)
    return v[0] if v else default


def _episode_records(store, run: str, e_iri: str, steps: list[int] | None, salient_seen: bool = True):
    """(decisions {t: {agent index: dict}}, salient cells {t: [cell]}, captures {t: [Capture]},
    the run's agents {"predator": [names by index], "prey": [...]}); ``salient_seen``: the salient
    cells were in the predators' input (salient_tokens), so they are among what each observed."""
    by = _episode_triples(store, run, e_iri, steps)

    def cell_of(iri):
        c = by.get(iri) if iri is not None else None
        if not c or ST + "row" not in c:
            return None
        return _cell_key(c[ST + "row"][0], c[ST + "col"][0])

    def label_of(iri, fallback):
        a = by.get(iri)
        return (_one(a, RDFS_LABEL) if a else None) or fallback

    step_t = {
        x: int(_one(p, R + "stepIndex"))
        for x, p in by.items()
        if R + "stepIndex" in p and R + "Step" in p.get(RDF_TYPE, ())
    }
    order = next((_one(p, R + "actionOrder").split() for p in by.values() if R + "actionOrder" in p), [])
    prey_at: dict[int, dict[str, tuple]] = defaultdict(dict)  # t -> prey IRI -> cell
    decs: dict[int, dict[int, dict]] = defaultdict(dict)
    salient: dict[int, list] = defaultdict(list)
    marked_by: dict[int, dict] = defaultdict(dict)
    captures: dict[int, list] = defaultdict(list)
    for s_iri, t in step_t.items():
        for pos in by[s_iri].get(R + "position", ()):
            pp = by.get(pos, {})
            a, cell = _one(pp, R + "ofAgent"), cell_of(_one(pp, R + "atCell"))
            if a is not None and cell is not None:
                prey_at[t][a] = cell
        for c in by[s_iri].get(R + "salientCell", ()):
            cell = cell_of(c)
            if cell is not None and cell not in salient[t]:
                salient[t].append(cell)
        for m in by[s_iri].get(R + "guidanceMark", ()):  # who marked each salient cell (issue 11)
            mp = by.get(m, {})
            cell, g = cell_of(_one(mp, R + "atCell")), _one(mp, PROV + "wasAttributedTo")
            if cell is not None and g is not None:
                gp = by.get(g, {})
                lat = _one(mp, R + "latencyMs")
                seen = _SHOWN_STEP.search(str(_one(mp, R + "shownStep") or ""))
                marked_by[t][cell] = (
                    str(_one(gp, R + "guideId") or local_name(g)),
                    None if lat is None else float(lat),
                    (int(seen.group(1)), int(seen.group(2))) if seen else None,  # the step the page showed
                )
    for x, p in by.items():
        types = p.get(RDF_TYPE, ())
        t = step_t.get(_one(p, R + "inStep"))
        if t is None:
            continue
        if R + "Capture" in types:
            prey = _one(p, R + "capturedPrey")
            captures[t].append(
                Capture(prey=label_of(prey, local_name(prey or "prey")), cell=cell_of(_one(p, R + "atCell")))
            )
            continue
        if R + "Decision" not in types:
            continue
        # what the decision shares with alike ones (who, from, to, action, reward, options) is its run:Choice
        p = {**by.get(_one(p, R + "choice"), {}), **p}
        agent = _one(p, R + "decidedBy")
        i = _one(by.get(agent, {}), R + "agentIndex")
        if i is None:
            continue
        i = int(i)
        d = {
            "name": label_of(agent, f"predator_{i}"),
            "from": cell_of(_one(p, R + "fromCell")),
            "to": cell_of(_one(p, R + "toCell")),
            "act_iri": _one(p, R + "chosenAction", ""),
            "explored": bool(_one(p, R + "explored", False)),
            "drawn": bool(_one(p, R + "explorationDraw", False)),  # absent: no draw, or recorded before it existed
            "reward": float(_one(p, R + "reward", 0.0)),
            "options": {},
            "obs": [],
            "parts": [],
        }
        d["act"] = local_name(d["act_iri"])
        if d["to"] is None:
            d["to"] = d["from"]
        qs = _one(p, R + "qValues")
        q_of = dict(zip(order, (float(x) for x in qs.split()))) if qs and order else {}
        for act in by.get(_one(p, R + "legalActions"), {}).get(R + "member", ()):
            d["options"][act] = {"legal": True, "q": q_of.get(act), "rules": []}
        for o in p.get(R + "option", ()):
            op = by.get(o, {})
            act = _one(op, PU + "ofAction")
            if act is None:
                continue
            d["options"][act] = {"legal": False, "q": q_of.get(act), "rules": sorted(set(op.get(R + "blockedBy", ())))}
        # attended entities (attention networks only): their weights, by class and agent or cell
        for n in p.get(R + "observes", ()):
            ob = by.get(n, {})
            cls = next((c for c in ob.get(RDF_TYPE, ()) if c.startswith(ST) and c != ST + "ObservedEntity"), None)
            if cls is None:
                continue
            d["obs"].append(
                {
                    "iri": n,
                    "cls": cls,
                    "agent_iri": _one(ob, R + "observedAgent"),
                    "cell": cell_of(_one(ob, R + "atCell")),
                    "w": _one(ob, R + "attentionWeight"),
                }
            )
        for rp in by.get(_one(p, R + "rewardBreakdown"), {}).get(R + "rewardPart", ()):
            part = by.get(rp, {})
            comp, v = _one(part, R + "component"), _one(part, R + "partValue")
            if comp is not None and v is not None:
                d["parts"].append((comp, float(v)))
        d["iri"], d["agent_iri"] = x, agent
        if d["from"] is not None:
            decs[t][i] = d
    agents = {"predator": [], "prey": []}
    for x, p in by.items():
        types = p.get(RDF_TYPE, ())
        kind = "predator" if ST + "Predator" in types else ("prey" if ST + "Prey" in types else None)
        if kind and R + "agentIndex" in p:
            agents[kind].append((int(p[R + "agentIndex"][0]), label_of(x, f"{kind}_{p[R + 'agentIndex'][0]}")))
    agents = {k: [n for _, n in sorted(v)] for k, v in agents.items()}
    # what each predator observed: its step's state (self, prey, the other predators, salient cells)
    idx_of = {x: int(p[R + "agentIndex"][0]) for x, p in by.items() if R + "agentIndex" in p}
    for t, sd in decs.items():
        pred_iri = {i: d["agent_iri"] for i, d in sd.items()}
        for i, d in sd.items():
            w = {}
            d["obs_recorded"] = d["obs"]
            for o in d["obs"]:
                w[
                    (
                        local_name(o["cls"]),
                        o["agent_iri"] or (o["cell"] if o["cls"].endswith("SalientCellLocation") else None),
                    )
                ] = o["w"]
            obs = [
                {
                    "iri": f"{d['iri']}/self",
                    "cls": ST + "SelfLocation",
                    "cell": d["from"],
                    "agent": None,
                    "agent_index": None,
                    "w": w.get(("SelfLocation", None)),
                }
            ]
            for a, cell in sorted(prey_at.get(t, {}).items(), key=lambda kv: (idx_of.get(kv[0], 0), kv[0])):
                obs.append(
                    {
                        "iri": f"{d['iri']}/{local_name(a)}",
                        "cls": ST + "PreyLocation",
                        "cell": cell,
                        "agent": label_of(a, local_name(a)),
                        "agent_index": idx_of.get(a),
                        "w": w.get(("PreyLocation", a)),
                    }
                )
            for j, other in sorted(sd.items()):
                if j == i:
                    continue
                obs.append(
                    {
                        "iri": f"{d['iri']}/{local_name(pred_iri[j])}",
                        "cls": ST + "OtherPredatorLocation",
                        "cell": other["from"],
                        "agent": other["name"],
                        "agent_index": j,
                        "w": w.get(("OtherPredatorLocation", pred_iri[j])),
                    }
                )
            for k, g in enumerate(salient.get(t, []) if salient_seen else ()):
                obs.append(
                    {
                        "iri": f"{d['iri']}/salient{k}",
                        "cls": ST + "SalientCellLocation",
                        "cell": g,
                        "agent": None,
                        "agent_index": None,
                        "w": w.get(("SalientCellLocation", g)),
                    }
                )
            # entities that are not the step's state itself (a prey's neighbour cells, its nearest
            # free one): shown as recorded, with the prey they belong to
            for o in d["obs_recorded"]:
                if local_name(o["cls"]) in _STATE_ENTITIES:
                    continue
                a = o["agent_iri"]
                obs.append(
                    {
                        "iri": o["iri"],
                        "cls": o["cls"],
                        "cell": o["cell"],
                        "agent": label_of(a, local_name(a)) if a else None,
                        "agent_index": idx_of.get(a),
                        "w": o["w"],
                    }
                )
            d["obs"] = obs
    agents["marked_by"] = marked_by  # type: ignore[assignment]
    return decs, salient, captures, agents


# ---------------------------------------------------------------------------------------- one decision
def _edges(cell, shape) -> list[str]:
    r, c = cell
    H, W = shape
    out = []
    if r == 0:
        out.append("top")
    if r == H - 1:
        out.append("bottom")
    if c == 0:
        out.append("left")
    if c == W - 1:
        out.append("right")
    return out


def _moves_between(view: OntologyView, shape, a, b) -> int:
    """The fewest of the run's moves from cell ``a`` to cell ``b`` on the empty grid (kbs.grid: with
    diagonal moves not the Manhattan distance); the Manhattan distance when the run's rules are unknown."""
    if view.rules is None or shape is None:
        return abs(a[0] - b[0]) + abs(a[1] - b[1])
    return move_distance(view.rules, shape, a, b)


def _boundary_text(target, shape) -> str:
    r, c = target
    H, W = shape
    bits = []
    if r < 0:
        bits.append(f"row {r} is past the grid's top boundary (rows 0-{H - 1})")
    elif r >= H:
        bits.append(f"row {r} is past the grid's bottom boundary (rows 0-{H - 1})")
    if c < 0:
        bits.append(f"column {c} is past the grid's left boundary (columns 0-{W - 1})")
    elif c >= W:
        bits.append(f"column {c} is past the grid's right boundary (columns 0-{W - 1})")
    return " and ".join(bits)


def _article(word: str) -> str:
    return "an" if word[:1].lower() in "aeiou" else "a"


def _holds_on_grid(rules, meaning, target, shape, step: StepExplanation, me: str) -> bool:
    """Whether the cell `target` is of the compiled class `meaning` in the step's state, evaluated on the grid
    as the game evaluates it (kbs.grid.cell_class_at: its neighbours, and `me` as the asking predator)."""
    import numpy as np

    from kbs.grid import cell_class_at, grid_tables, occupancy_counts

    H, W = shape
    tables = grid_tables(rules, H, W)
    flat = lambda rc: int(rc[0]) * W + int(rc[1])  # noqa: E731
    preds = np.array([[flat(c) for c in step.predators.values()]], dtype=np.int64).reshape(1, -1)
    prey = np.array([[flat(c) for c in step.prey.values()]], dtype=np.int64).reshape(1, -1)
    pc, qc = occupancy_counts(tables, preds, prey)
    r, c = target
    cell = tables.OFF if not (0 <= r < H and 0 <= c < W) else r * W + c
    asking = flat(step.predators[me]) if me in step.predators else None
    return bool(cell_class_at(meaning, tables, np.array([[cell]]), pc, qc, asking)[0, 0])


def _neighbour_occupants(rules, target, shape, step: StepExplanation, me: str) -> list[str]:
    """Who stands on the neighbour cells of `target` (the ontology's neighbourhood), "off the grid" for those beyond it."""
    H, W = shape
    out = []
    for dr, dc in rules.neighbour_offsets.tolist():
        rc = (target[0] + dr, target[1] + dc)
        if not (0 <= rc[0] < H and 0 <= rc[1] < W):
            continue
        out += [("itself" if n == me else n) for n, cell in step.predators.items() if tuple(cell) == rc]
        out += [n for n, cell in step.prey.items() if tuple(cell) == rc]
    return out


def _reason(view: OntologyView, rule_iri: str, target, delta, shape, step: StepExplanation, me: str) -> Reason:
    H, W = shape
    off = not (0 <= target[0] < H and 0 <= target[1] < W)
    preds_there = [n for n, cell in step.predators.items() if tuple(cell) == tuple(target)]
    prey_there = [n for n, cell in step.prey.items() if tuple(cell) == tuple(target)]
    cls = view.rule_cell(rule_iri)
    inferred = cls is None
    if inferred:  # rules unknown: infer the class from what is there (so it holds, by construction)
        cls = "OffGridCell" if off else ("ConflictCell" if preds_there else ("PreyCell" if prey_there else None))
    # what the class means: compiled from its class expression, as the game evaluates it
    known = view.rules.cell_classes if view.rules is not None else {}
    meaning = known.get(cls) if cls else None
    occupants = [("itself" if n == me else n) for n in preds_there] + prey_there
    holds = True if inferred and cls is not None else None
    around = ""
    if meaning is not None and not meaning.local:  # it looks at the neighbours, or at the asking predator
        holds = _holds_on_grid(view.rules, meaning, target, shape, step, me)
        occupants = [("itself" if n == me else n) for n in preds_there] if meaning.needs_predators else []
        occupants += prey_there if meaning.needs_prey else []
        if meaning.neighbours:
            near = _neighbour_occupants(view.rules, target, shape, step, me)
            around = f"{' and '.join(near) or 'nobody'} on its neighbours"
    elif meaning is not None:
        holds = bool(meaning.holds(off, len(preds_there), len(prey_there)))
        occupants = [("itself" if n == me else n) for n in preds_there] if meaning.needs_predators else []
        occupants += prey_there if meaning.needs_prey else []
    wh = where(delta) if delta is not None else "the target cell"
    cell_term = view.term(ST + cls) if cls else None
    tgt = f"({target[0]}, {target[1]})"
    if cls is None:
        fact = f"{wh} {tgt} is blocked (the rule's cell class is not known)"
    elif not holds:
        fact = (
            f"{wh} {tgt} would have to be {_article(cls)} {cls}, but the recorded positions do not show it "
            "(were the ontologies edited since the run?)"
        )
    elif off and (meaning is None or meaning.off_grid):
        fact = f"{wh} {tgt} is an OffGridCell: {_boundary_text(target, shape)}"
    else:
        who = " and ".join(occupants) or "nobody"
        verb = "occupy" if len(occupants) > 1 else "occupies"
        # a class the shipped ontologies do not have: say what it means, as compiled from its definition
        means = f" ({meaning.definition})" if meaning is not None and cls not in CELL_PREDICATES else ""
        because = f"{who} {verb} it" + (f", with {around}" if around else "")
        if around and not occupants:
            because = around.replace(" on its", " stand on its" if " and " in around else " stands on its", 1)
        fact = f"{wh} {tgt} is {_article(cls)} {cls}{means} because {because}"
    return Reason(
        rule=view.term(rule_iri),
        cell_class=cell_term,
        target=tuple(target),
        where=wh,
        off_grid=off,
        occupants=occupants,
        fact=fact,
        holds=holds,
    )


def _decision(view: OntologyView, shape, step: StepExplanation, i: int, d: dict) -> DecisionExplanation:
    me = d["name"]
    cell = d["from"]
    de = DecisionExplanation(
        agent=me,
        index=i,
        cell=cell,
        to_cell=d["to"],
        edges=_edges(cell, shape),
        explored=d["explored"],
        drawn=d["drawn"],
        reward=d["reward"],
    )
    # observations, in the order self, prey, other predators, salient cells
    for o in sorted(
        d["obs"],
        key=lambda o: (
            ENTITY_ORDER.get(local_name(o["cls"]), 9),
            o["agent_index"] if o["agent_index"] is not None else 0,
            o["iri"],
        ),
    ):
        cname = local_name(o["cls"])
        if cname == "SelfLocation":
            name = "self"
        elif cname in ("PreyNeighbourCellLocation", "FreeNeighbourCellLocation"):
            # "prey_0 neighbour 2" / "prey_0 free neighbour" (the slug of .../prey0nb2, .../prey0free)
            slug = local_name(o["iri"]).rsplit("/", 1)[-1]
            who = o["agent"] or slug
            name = f"{who} neighbour {slug.rsplit('nb', 1)[-1]}" if "nb" in slug else f"{who} free neighbour"
            at = step.prey.get(who) if o["agent"] else None
            if "nb" in slug and at is not None and o["cell"] is not None:  # "prey_1 north cell"
                _, label = view.direction(o["cell"][0] - at[0], o["cell"][1] - at[1])
                name = f"{who} {label} cell"
        elif o["agent"]:
            name = o["agent"]
        elif cname == "SalientCellLocation":
            name = "salient_" + o["iri"].rsplit("salient", 1)[-1] if "salient" in o["iri"] else "salient"
        else:
            name = local_name(o["iri"])
        ob = Observation(
            name=name, entity_class=view.term(o["cls"]), cell=o["cell"], agent=o["agent"], attention=o["w"]
        )
        if o["cell"] is not None:
            ob.d_rows, ob.d_cols = o["cell"][0] - cell[0], o["cell"][1] - cell[1]
            ob.distance = _moves_between(view, shape, cell, o["cell"])
            ob.direction, ob.direction_label = view.direction(ob.d_rows, ob.d_cols)
        de.observations.append(ob)
    # options in the action ontology's index order
    order = view.action_names()
    names = sorted(
        d["options"], key=lambda iri: (order.index(local_name(iri)) if local_name(iri) in order else len(order), iri)
    )
    for iri in names:
        od = d["options"][iri]
        aname = local_name(iri)
        delta = view.action_delta(aname)
        target = (cell[0] + delta[0], cell[1] + delta[1]) if delta is not None else None
        op = Option(action=view.term(iri), legal=od["legal"], q=od["q"], target=target)
        if not od["legal"]:
            for rule in od["rules"]:
                op.reasons.append(_reason(view, rule, target if target is not None else cell, delta, shape, step, me))
        de.options.append(op)
    # the choice
    de.chosen = view.term(d["act_iri"])
    chosen = next((o for o in de.options if o.action.name == de.chosen.name), None)
    de.chosen_legal = chosen.legal if chosen is not None else True
    de.q = chosen.q if chosen is not None else None
    legal_q = [(o.q, o.action.name) for o in de.options if o.legal and o.q is not None]
    if legal_q:
        de.greedy = max(legal_q)[1]
        qs = [q for q, _ in legal_q]
        de.importance = max(qs) - min(qs)
        others = [(q, n) for q, n in legal_q if n != de.chosen.name]
        if others:
            best = max(others)
            de.runner_up, de.runner_up_q = best[1], best[0]
            if de.q is not None:
                de.margin = de.q - best[0]
    de.attention = sorted([o for o in de.observations if o.attention is not None], key=lambda o: -o.attention)
    # guidance: the salient cells of the step
    for g in step.salient:
        before, after = _moves_between(view, shape, cell, g), _moves_between(view, shape, d["to"], g)
        who, latency, _ = step.marked_by.get(tuple(g), ("", None, None))
        de.guidance.append(
            Guidance(
                cell=tuple(g),
                distance_before=before,
                distance_after=after,
                toward=after < before,
                by=who,
                latency_ms=latency,
            )
        )
    toward = [g for g in de.guidance if g.toward]
    if toward:
        de.toward = min(toward, key=lambda g: (g.distance_after, g.cell)).cell
    # the move
    delta = view.action_delta(de.chosen.name)
    to = d["to"]
    if tuple(to) != tuple(cell):
        de.moved = f"moved {de.chosen.name} from ({cell[0]}, {cell[1]}) to ({to[0]}, {to[1]})"
    elif delta == (0, 0):
        de.moved = f"stayed on ({cell[0]}, {cell[1]})"
    elif not de.chosen_legal:
        boxed = " (no legal action was left)" if not any(o.legal for o in de.options) else ""
        de.moved = (
            f"stayed on ({cell[0]}, {cell[1]}): {de.chosen.name} was illegal{boxed}, "
            "so the game carried it out as a stay"
        )
    else:
        tgt = f" to ({cell[0] + delta[0]}, {cell[1] + delta[1]})" if delta is not None else ""
        de.moved = (
            f"did not move: its move {de.chosen.name}{tgt} was cancelled by a conflict "
            "(another predator chose the same cell)"
        )
    de.reward_parts = [
        RewardPart(component=view.term(c), value=v)
        for c, v in sorted(d["parts"], key=lambda cv: (local_name(cv[0]) != "step_cost", cv[0]))
    ]
    de.captures = list(step.captures)
    return de
