"""A deterministic synthetic run for the recorder, store and query tests (and the benchmark).

Episodes are played on a small grid with the real compiled rules and the real legality of
`kbs.inquiry` (legal_action_mask, illegality_reasons, capture_mask); predators follow a simple
seeded policy (mostly toward the prey, sometimes random, sometimes an illegal pick that counts
as a stay). Nothing here imports rl: the records have the format `kbs.records.quads` documents, and the
tests check query answers against values computed from these records in Python.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from kbs import inquiry

ENTITY_TYPES_1PREY_3PRED = [
    "SelfLocation",
    "PreyLocation",
    "OtherPredatorLocation",
    "OtherPredatorLocation",
    "SalientCellLocation",
]


def generate_episodes(
    rules,
    *,
    n_epochs: int = 3,
    episodes_per_epoch: int = 6,
    train_per_epoch: int = 2,
    shape=(5, 5),
    n_predators: int = 3,
    n_prey: int = 1,
    max_steps: int = 25,
    seed: int = 0,
    with_q: bool = True,
    with_attention: bool = True,
    fixed_steps: bool = False,
):
    """Episode records (dicts, `kbs.records.quads` format), numbered 1.. over all epochs.

    `fixed_steps`: every episode lasts exactly `max_steps` steps (a capture does not end it;
    captured prey stay captured) — the benchmark's 50-step episodes.
    """
    rng = np.random.default_rng(seed)
    H, W = shape
    A = rules.n_actions
    delta = rules.action_delta
    names = {r.event: r.name for r in rules.rewards}
    value = {r.name: r.value for r in rules.rewards}
    stay = int(np.flatnonzero(rules.is_stay)[0])
    P, Q = n_predators, n_prey
    entity_types = (
        (["SelfLocation"] + ["PreyLocation"] * Q + ["OtherPredatorLocation"] * (P - 1) + ["SalientCellLocation"])
        if with_attention
        else None
    )
    E = len(entity_types) if entity_types else 0
    episodes = []
    n = 0
    for epoch in range(1, n_epochs + 1):
        for k in range(episodes_per_epoch):
            n += 1
            kind = "train" if k < train_per_epoch else "test"
            cells = rng.permutation(H * W)[: P + Q]
            preds = np.array([divmod(int(c), W) for c in cells[:P]], dtype=np.int64)
            prey = np.array([divmod(int(c), W) for c in cells[P:]], dtype=np.int64)
            alive = np.ones(Q, dtype=bool)
            steps = []
            score = 0.0
            for t in range(max_steps):
                legal = inquiry.legal_action_mask(rules, shape, preds, prey, alive)[0]
                blocked = inquiry.illegality_reasons(rules, shape, preds, prey, alive)[0]
                q = rng.normal(size=(P, A)).astype(np.float32) if with_q else None
                explored = rng.random(P) < 0.25
                action = np.empty(P, dtype=np.int64)
                target_prey = prey[int(np.flatnonzero(alive)[0])] if alive.any() else prey[0]
                for p in range(P):
                    u = rng.random()
                    if explored[p]:
                        action[p] = rng.integers(A)  # may be illegal: counts as a stay
                    elif u < 0.7:  # toward the prey, among legal moves
                        d = np.abs(preds[p] + delta - target_prey).sum(axis=1).astype(float)
                        d[~legal[p]] = np.inf
                        best = np.flatnonzero(d == d.min())
                        action[p] = best[rng.integers(len(best))]
                    else:
                        action[p] = rng.choice(np.flatnonzero(legal[p]))
                    if q is not None and not explored[p]:
                        q[p, action[p]] = q[p].max() + 0.5  # the greedy pick has the top Q-value
                att = None
                if with_attention:
                    z = rng.normal(size=(P, E))
                    att = (np.exp(z) / np.exp(z).sum(axis=1, keepdims=True)).astype(np.float32)
                guidance = []
                if kind == "train" and t % 2 == 0 and alive.any():
                    r, c = target_prey + delta[rng.integers(A)]
                    guidance = [(int(np.clip(r, 0, H - 1)), int(np.clip(c, 0, W - 1)))]
                # predators move (an illegal action is a stay), conflicts: all contenders stay
                chosen_legal = legal[np.arange(P), action]
                eff = np.where(chosen_legal, action, stay)
                target = preds + delta[eff]
                conflict = np.zeros(P, dtype=bool)
                for p in range(P):
                    if eff[p] != stay:
                        same = [j for j in range(P) if j != p and eff[j] != stay and (target[j] == target[p]).all()]
                        conflict[p] = bool(same)
                nxt = np.where(conflict[:, None], preds, target)
                captured = inquiry.capture_mask(rules, shape, nxt, prey, alive)[0]
                parts = {
                    names["step"]: np.full(P, value[names["step"]]),
                    names["capture"]: np.full(P, value[names["capture"]] * int(captured.sum())),
                    names["conflict"]: np.where(conflict, value[names["conflict"]], 0.0),
                }
                reward = sum(parts.values())
                score += float(reward.sum())
                steps.append(
                    {
                        "t": t,
                        "predators": preds.copy(),
                        "prey": prey.copy(),
                        "prey_alive": alive.copy(),
                        "legal": legal,
                        "blocked_by": blocked,
                        "action": action,
                        "explored": explored,
                        "q": q,
                        "attention": att,
                        "guidance": guidance,
                        "reward": reward,
                        "reward_parts": parts,
                        "captured": captured,
                        "next_predators": nxt.copy(),
                    }
                )
                alive = alive & ~captured
                preds = nxt
                if not alive.any() and not fixed_steps:
                    break
            episodes.append(
                {
                    "epoch": epoch,
                    "episode": n,
                    "kind": kind,
                    "shape": shape,
                    "success": bool(not alive.any()),
                    "score": score,
                    "steps_taken": len(steps),
                    "entity_types": entity_types,
                    "steps": steps,
                }
            )
    return episodes


FIXTURE_CONFIG = {"preset": "fixture", "grid_size": 5, "n_predators": 3, "n_prey": 1, "seed": 0, "lr": 6.25e-5}


def record_fixture(kb, run_dir: Path, name: str | None = None, **kw):
    """Record the fixture episodes into ``run_dir`` (an embedded store); returns the episodes."""
    from kbs.records.quads import RunRecorder
    from kbs.records.stores import open_store

    episodes = generate_episodes(kb.rules, **kw)
    store = open_store(run_dir)
    rec = RunRecorder(
        store, name or Path(run_dir).name, kb.rules, FIXTURE_CONFIG, [str(f) for f in kb.files], kb.rules.ontology_hash
    )
    rec.start()
    for ep in episodes:
        rec.record_episode(ep)
    rec.close()
    store.close()
    return episodes


# ---------------------------------------------------------------------------- pytest fixtures
import pytest  # noqa: E402

FIXTURE_RUN = "fixture"


@pytest.fixture(scope="session")
def fixture_run(kb, tmp_path_factory):
    """(runs_dir, episodes): the fixture run recorded once into ``runs_dir/fixture``."""
    runs_dir = tmp_path_factory.mktemp("runs")
    episodes = record_fixture(kb, runs_dir / FIXTURE_RUN)
    return runs_dir, episodes
