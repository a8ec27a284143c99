"""A real attention network over every token kind (prey neighbour cells, free cells, salient cells),
its weights recorded as RDF (kbs.records.quads) and shown by `kbs explain`, checked against the
network's own output and an independent SPARQL query of the store."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import explain
from kbs import inquiry

torch.set_num_threads(1)

S = 2  # salient slots; each step has three guidance cells, so the farthest never has a slot
NAME = "tokens"


def _diagonal(rules):
    """The rules with the four diagonal moves added (what an edited action ontology compiles to)."""
    import dataclasses

    king = [(-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1), (0, 0)]
    delta = np.array(king, dtype=np.int64)
    names = (*rules.action_names[:4], "up-left", "up-right", "down-left", "down-right", "stay")
    iris = (*rules.action_iris[:4], *(rules.action_iris[0] + f"_diag{i}" for i in range(4)), rules.action_iris[4])
    classes = (*rules.action_classes[:4], *(rules.action_classes[0],) * 4, rules.action_classes[4])
    applies = [
        dataclasses.replace(r, applies_to=np.r_[r.applies_to[:4], [True] * 4, r.applies_to[4:]])
        for r in rules.illegality_rules
    ]
    return dataclasses.replace(
        rules,
        action_delta=delta,
        is_stay=(delta == 0).all(axis=1),
        action_names=names,
        action_iris=iris,
        action_classes=classes,
        illegality_rules=tuple(applies),
    )


def _play(kb, seed=0, steps=6, rules=None):
    """One recorded-format episode of 3 predators, 2 prey on a 6x7 grid, decisions by an attention
    network; prey 0 starts in a corner with two predators beside it, who stay: captured at step 0.
    The salient slots are ordered by the rules' moves (``rules``: kb's, or other moves)."""
    from rl.agents import IndependentDQN
    from rl.core import PursuitCore
    from rl.tokens import TokenLayout, salient_fields

    rules = kb.rules if rules is None else rules
    core = PursuitCore(rules, grid_size=(6, 7), n_predators=3, n_prey=2, prey_mode="F", prey_neighbours=True, seed=seed)
    layout = TokenLayout.for_core(core, n_salient=S)
    agent = IndependentDQN(3, layout.obs_dim, rules.n_actions, network="attention", layout=layout, seed=seed)
    obs, info = core.reset(seed=seed, options={"predators": [(0, 1), (1, 0), (4, 4)], "prey": [(0, 0), (3, 5)]})
    stay = int(np.flatnonzero(rules.is_stay)[0])
    mask = info["action_mask"]
    rng = np.random.default_rng(seed)
    trace, observed = [], []
    for t in range(steps):
        # from (4, 4): (5, 6) is nearest either way; then (4, 0) by Manhattan (4 vs 6), (1, 1) by diagonal moves (3 vs 4)
        guidance = [(1, 1), (4, 0), (5, 6)]
        pred, prey, alive = core.predators[0].copy(), core.prey[0].copy(), core.prey_alive[0].copy()
        x = np.concatenate([obs, salient_fields(core.predators, [guidance], core.shape, S, rules=rules)], axis=-1)
        actions, q, att = agent.act(x, mask, 0.3, rng)
        if t == 0:
            actions[0, :2] = stay
        observed.append(x[0])
        obs, rew, term, trunc, info = core.step(actions)
        trace.append(
            {
                "t": t,
                "predators": pred,
                "prey": prey,
                "prey_alive": alive,
                "legal": mask[0].copy(),
                "blocked_by": inquiry.illegality_reasons(rules, core.shape, pred[None], prey[None], alive[None])[0],
                "action": actions[0],
                "explored": np.zeros(3, bool),
                "q": q[0],
                "attention": att[0],
                "guidance": guidance,
                "reward": rew[0],
                "reward_parts": {k: v[0] for k, v in info["reward_parts"].items()},
                "captured": info["captured"][0],
                "next_predators": core.predators[0].copy(),
            }
        )
        mask = info["action_mask"]
        if term[0] or trunc[0]:
            break
    ep = {
        "epoch": 1,
        "episode": 1,
        "kind": "train",
        "shape": core.shape,
        "success": False,
        "score": 0.0,
        "steps_taken": len(trace),
        "entity_types": list(layout.type_names),
        "steps": trace,
    }
    return ep, layout, agent, np.stack(observed)


@pytest.fixture(scope="module", params=["shipped", "diagonal"])
def recorded(kb, tmp_path_factory, request):
    from kbs.records.quads import RunRecorder
    from kbs.records.stores import open_store

    rules = kb.rules if request.param == "shipped" else _diagonal(kb.rules)
    ep, layout, agent, observed = _play(kb, rules=rules)
    ep["rules"] = rules
    run_dir = tmp_path_factory.mktemp("att-runs") / NAME
    store = open_store(run_dir)
    rec = RunRecorder(store, NAME, rules, {"network": "attention"}, [], kb.rules.ontology_hash, background=False)
    rec.start()
    rec.record_episode(ep)
    rec.close()
    store.close()
    return run_dir, ep, layout, agent, observed


def _weights(run_dir, t, p):
    """{(class, slug, agent, (row, col) or None): weight} of decision t/p, straight from the store."""
    from kbs.records.directory import open_runs

    runs = open_runs(run_dir.parent)
    try:
        rows = runs.query(
            f"""SELECT ?n ?cls ?w ?agent ?r ?c WHERE {{
              ?e run:episodeNumber 1 . ?s run:inEpisode ?e ; run:stepIndex {t} .
              ?d run:inStep ?s ; run:choice/run:decidedBy/run:agentIndex {p} ; run:observes ?n .
              ?n a ?cls ; run:attentionWeight ?w .
              OPTIONAL {{ ?n run:observedAgent/rdfs:label ?agent }}
              OPTIONAL {{ ?n run:atCell [ st:row ?r ; st:col ?c ] }} }}""",
            runs=[NAME],
        ).values()
    finally:
        runs.close()
    return {
        (cls.rsplit("#", 1)[1], n.rsplit("/", 1)[1], agent, None if r is None else (int(r), int(c))): float(w)
        for n, cls, w, agent, r, c in rows
    }


def test_every_token_is_recorded_with_its_weight(kb, recorded):
    from rl.tokens import salient_order

    run_dir, ep, layout, agent, observed = recorded
    offsets = np.asarray(kb.rules.neighbour_offsets).tolist()
    H, W = ep["shape"]
    K = len(offsets)
    for st in ep["steps"]:
        t = st["t"]
        for p in range(3):
            got = _weights(run_dir, t, p)
            att = st["attention"][p]
            assert sum(got.values()) == pytest.approx(1.0, abs=1e-5)  # the mean of per-head softmaxes
            want = {}
            others = [j for j in range(3) if j != p]
            for e, name in enumerate(layout.names):
                cls = layout.type_names[e]
                if name == "self":
                    key = (cls, "self", None, None)
                elif name.startswith("other["):
                    j = others[int(name[6:-1])]
                    key = (cls, f"pred{j}", f"predator_{j}", None)
                elif name.startswith("salient["):
                    nearest = salient_order(st["predators"][p], st["guidance"], rules=ep["rules"], shape=(H, W))
                    g = [tuple(c) for c in st["guidance"]].index(nearest[int(name[8:-1])])
                    key = (cls, f"salient{g}", None, tuple(st["guidance"][g]))
                else:
                    q = int(name[5])
                    if not st["prey_alive"][q]:
                        assert att[e] == 0
                        continue
                    if name.endswith(".free"):
                        key = (cls, f"prey{q}free", f"prey_{q}", None)
                    elif ".nb" in name:
                        k = int(name.rsplit("nb", 1)[1])
                        cell = (int(st["prey"][q][0] + offsets[k][0]), int(st["prey"][q][1] + offsets[k][1]))
                        key = (cls, f"prey{q}nb{k}", f"prey_{q}", cell)
                    else:
                        key = (cls, f"prey{q}", f"prey_{q}", None)
                want[key] = float(att[e])
            assert set(got) == set(want), (t, p)
            for key, w in want.items():
                assert got[key] == pytest.approx(w, rel=1e-6, abs=1e-9), key
    assert not ep["steps"][-1]["prey_alive"][0] and ep["steps"][0]["captured"][0]
    assert len(want) == layout.n_entities - (1 + K + 1)  # prey 0, its neighbour cells and free cell: masked
    assert layout.count("PreyNeighbourCellLocation") == 2 * K and (H, W) == (6, 7)


def test_per_head_weights_each_sum_to_one_and_average_to_the_recorded(recorded):
    run_dir, ep, layout, agent, observed = recorded
    x = torch.from_numpy(np.ascontiguousarray(observed.transpose(1, 0, 2)))  # (P, T, D)
    with torch.no_grad():
        _, heads = agent.online.forward_heads(x)  # (P, T, H, E)
    torch.testing.assert_close(heads.sum(-1), torch.ones(heads.shape[:-1]))
    recorded_att = np.stack([st["attention"] for st in ep["steps"]])  # (T, P, E)
    np.testing.assert_allclose(heads.mean(2).numpy().transpose(1, 0, 2), recorded_att, rtol=1e-5, atol=1e-7)


def test_off_grid_neighbour_cells_are_typed_off_grid(recorded):
    from kbs.records.directory import open_runs

    run_dir = recorded[0]
    runs = open_runs(run_dir.parent)
    try:
        rows = runs.query(
            "SELECT DISTINCT ?r ?c ?cls { ?n a st:PreyNeighbourCellLocation ; run:atCell ?x . "
            "?x a ?cls ; st:row ?r ; st:col ?c }",
            runs=[NAME],
        ).values()
    finally:
        runs.close()
    assert rows
    for r, c, cls in rows:
        off = not (0 <= int(r) < 6 and 0 <= int(c) < 7)
        assert cls.rsplit("#", 1)[1] == ("OffGridCell" if off else "GridCell")


def test_explain_shows_every_entity_with_its_weight(recorded):
    from rl.tokens import salient_order

    run_dir, ep, layout, agent, observed = recorded
    ex = explain.load_episode(run_dir, 1)
    for s, st in zip(ex.steps, ep["steps"]):
        for d in s.decisions:
            p = ex.episode.predators.index(d.agent)
            n_live = layout.n_entities - sum(
                1 for n in layout.names if n.startswith("prey[") and not st["prey_alive"][int(n[5])]
            )
            assert len(d.attention) == n_live
            assert sum(o.attention for o in d.attention) == pytest.approx(1.0, abs=1e-5)
            classes = {o.entity_class.qname for o in d.attention}
            assert {"st:PreyNeighbourCellLocation", "st:FreeNeighbourCellLocation", "st:SalientCellLocation"} <= classes
            sal = {tuple(o.cell): o.attention for o in d.attention if o.entity_class.qname == "st:SalientCellLocation"}
            near = salient_order(d.cell, st["guidance"], rules=ep["rules"], shape=(6, 7))  # in the rules' moves
            assert set(sal) == set(near[:S])  # the farthest guidance cell had no slot
            e = layout.names.index("salient[0]")
            assert sal[tuple(near[0])] == pytest.approx(float(st["attention"][p, e]), rel=1e-6)
    text = explain.render(ex, "text")
    assert "prey_1 north cell" in text and "prey_1 west cell" in text and "prey_1 free neighbour" in text
    assert "st:PreyNeighbourCellLocation" in text and "prey_0 north cell" not in text  # prey 0 is captured at step 0
