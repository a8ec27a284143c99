"""Guidance sources and guided training: the oracle's cells, steering, guided transitions, replay."""

import json
import subprocess
import sys

import numpy as np
import pytest

from rl.guidance import ReplayedGuidance, ScriptedOracle, closer, make_source, toward


def test_oracle_marks_the_free_cells_a_capture_still_needs(rules):
    src = ScriptedOracle(rules, (4, 7), seed=0, rate=1.0)  # non-square: catches row/column mix-ups
    pred = np.array([[[0, 1], [3, 3], [2, 6]]])
    prey = np.array([[[0, 0], [3, 6]]])  # a corner and the bottom-right corner
    cells = src.salient(1, 0, pred, prey, np.array([[True, True]]))
    # prey (0, 0): neighbours (1, 0) and (0, 1); (0, 1) is held. prey (3, 6): (2, 6) held, (3, 5) free
    assert sorted(cells[0]) == [(1, 0), (3, 5)]
    dead = src.salient(1, 0, pred, prey, np.array([[True, False]]))
    assert dead == [[(1, 0)]]
    assert ScriptedOracle(rules, (4, 7), rate=0.0).salient(1, 0, pred, prey, np.array([[True, True]])) == [[]]
    half = ScriptedOracle(rules, (4, 7), seed=3, rate=0.5)
    marked = [bool(half.salient(1, t, pred, prey, np.array([[True, True]]))[0]) for t in range(400)]
    assert 150 < sum(marked) < 250


def test_toward_and_closer(rules):
    up, down, left, right, stay = (rules.action_index(n) for n in ("up", "down", "left", "right", "stay"))
    pred = np.array([[[2, 2], [0, 0]]])
    mask = np.ones((1, 2, rules.n_actions), bool)
    ok = toward(rules, pred, [[(2, 5), (0, 3)]], mask)
    assert set(np.flatnonzero(ok[0, 0])) == {right}  # nearest (2, 5): only right gets closer
    assert set(np.flatnonzero(ok[0, 1])) == {right}  # nearest (0, 3)
    mask[0, 0, right] = False
    assert not toward(rules, pred, [[(2, 5), (0, 3)]], mask)[0, 0].any()
    assert not toward(rules, pred, [[]], mask).any()
    nxt = np.array([[[2, 3], [1, 0]]])
    assert closer(rules, pred, nxt, [[(2, 5), (0, 3)]]).tolist() == [[True, False]]
    assert closer(rules, pred, nxt, [[]]).tolist() == [[False, False]]


def test_make_source_and_bad_specs(rules, tmp_path):
    assert make_source("none", rules, (5, 5)).salient(1, 0, np.zeros((2, 3, 2), int), None, None) == [[], []]
    with pytest.raises(ValueError, match="unknown guidance source"):
        make_source("oracel", rules, (5, 5))
    with pytest.raises(FileNotFoundError, match="guidance log"):
        make_source(f"replay:{tmp_path / 'nope.jsonl'}", rules, (5, 5))
    with pytest.raises(
        FileNotFoundError, match=f"{tmp_path} is a directory, not a guidance log .*replay:{tmp_path}/guidance"
    ):
        make_source(f"replay:{tmp_path}", rules, (5, 5))  # a run's directory instead of its log
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"episode": 1, "t": 0, "cells": [[1, 2]]}\n{"episode": "x"}\n')
    with pytest.raises(ValueError, match="line 2"):
        ReplayedGuidance(bad)


def test_a_log_of_another_grid_or_not_a_log_is_refused_naming_the_file_and_line(rules, tmp_path):
    """A replayed cell off the run's grid (a 10x10 run's log replayed on 5x5) would steer predators
    toward a cell that is not there, be recorded as marked, and break `kbs explain` of the episode:
    refused, as are lines that are not records (bytes that are not UTF-8, numbers that are not whole,
    "by" that is not a list of names, which was taken letter by letter for the guides)."""
    ok = '{"episode": 1, "t": 0, "grid": 0, "cells": [[4, 5]], "by": ["person-1"]}\n'
    cases = {
        "other_grid": (
            ok + '{"episode": 1, "t": 1, "cells": [[8, 9]]}\n',
            "line 2: cell \\[8, 9\\] is outside this run's 5x6 grid",
        ),
        "negative": ('{"episode": 1, "t": 1, "cells": [[-1, 2]]}\n', "line 1: cell \\[-1, 2\\] is outside"),
        "binary": (ok + "\udcff\udcfe garbage\n", "line 2: not a guidance record \\('utf-8' codec"),
        "float": ('{"episode": 1.7, "t": 0, "cells": [[1, 2]]}\n', "line 1: .*whole numbers"),
        "bool": ('{"episode": 1, "t": true, "cells": [[1, 2]]}\n', "line 1: .*whole numbers"),
        "twice": (
            ok + '{"episode": 1, "t": 1, "cells": []}\n' + ok,
            "line 3: episode 1 step 0 again \\(first at line 1\\)",
        ),
        "by_text": ('{"episode": 1, "t": 0, "cells": [[1, 2]], "by": "person-1"}\n', 'line 1: .*"by" must be a list'),
    }
    for name, (text, match) in cases.items():
        f = tmp_path / f"{name}.jsonl"
        f.write_bytes(text.encode("utf-8", "surrogateescape"))
        with pytest.raises(ValueError, match=f"{f}, {match}"):
            make_source(f"replay:{f}", rules, (5, 6))
    good = tmp_path / "good.jsonl"
    good.write_text(ok)
    src = make_source(f"replay:{good}", rules, (5, 6))  # (4, 5) is on the 5x6 grid
    assert src.salient(1, 0, np.zeros((1, 3, 2), int), None, None) == [[(4, 5)]]
    assert src.agents[src.agent]["on_behalf_of"] == ["person-1"]
    import hashlib

    assert src.sha256 == hashlib.sha256(good.read_bytes()).hexdigest()


TINY = [
    "--grid-size",
    "5",
    "--grid-width",
    "6",
    "--epochs",
    "2",
    "--episodes-per-epoch",
    "5",
    "--train-episodes",
    "2",
    "--max-steps",
    "30",
    "--no-progress",
    "--no-tensorboard",
    "--replay-size",
    "5000",
    "--batch-size",
    "16",
    "--learning-starts",
    "16",
    "--target-update",
    "50",
    "--seed",
    "5",
    "--no-record",
]


def _train(tmp_path, name, *extra):
    out = subprocess.run(
        [sys.executable, "-m", "kbs", "train", "--name", name, "--runs-dir", str(tmp_path), *TINY, *extra],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    return [json.loads(x) for x in (tmp_path / name / "metrics.jsonl").read_text().splitlines()]


def test_a_guided_run_replays_exactly_from_its_guidance_log(tmp_path):
    """The oracle's run writes guidance.jsonl; a run replaying it (same seed) takes the same steps."""
    a = _train(tmp_path, "oracle", "--replay", "aper", "--guidance", "oracle", "--guidance-rate", "0.7")
    log = (tmp_path / "oracle" / "guidance.jsonl").read_text().splitlines()
    rows = [json.loads(x) for x in log]
    assert rows and all(r["cells"] for r in rows)
    assert {r["episode"] for r in rows} <= {1, 2, 6, 7}  # training episodes only (2 of 5 per epoch)
    b = _train(
        tmp_path, "replayed", "--replay", "aper", "--guidance", f"replay:{tmp_path / 'oracle' / 'guidance.jsonl'}"
    )
    drop = {"steps_per_s", "seconds"}
    assert [{k: v for k, v in r.items() if k not in drop} for r in a] == [
        {k: v for k, v in r.items() if k not in drop} for r in b
    ]
    assert (tmp_path / "replayed" / "guidance.jsonl").read_text().splitlines() == log
    c = _train(tmp_path, "unguided", "--replay", "aper")
    assert [r["train_score"] for r in c] != [r["train_score"] for r in a]


def test_a_replay_run_given_a_relative_log_resumes_from_any_directory(tmp_path, monkeypatch):
    """`--guidance replay:runs/X/guidance.jsonl` (the README's form) was saved as given, relative to the
    directory the run started from: `kbs train --resume NAME --runs-dir DIR` from elsewhere found no log
    there (or another file of that name). The run's config.toml holds the log's absolute path."""
    a = _train(tmp_path, "src", "--replay", "aper", "--guidance", "oracle", "--guidance-rate", "0.7")
    from rl.config import TrainConfig, load_toml
    from rl.train import Trainer

    monkeypatch.chdir(tmp_path)
    import tyro

    # the same run as src's, started here with the log's relative path, and killed before its checkpoint
    args = [*TINY, "--name", "rel", "--runs-dir", str(tmp_path), "--replay", "aper"]
    cfg = tyro.cli(TrainConfig, args=[*args, "--guidance", "replay:src/guidance.jsonl"])
    tr = Trainer(cfg, log=lambda *a: None)
    tr.close()
    saved = load_toml(tmp_path / "rel" / "config.toml").guidance
    assert saved == f"replay:{tmp_path / 'src' / 'guidance.jsonl'}"
    out = subprocess.run(
        [sys.executable, "-m", "kbs", "train", "--resume", "rel", "--runs-dir", str(tmp_path), "--no-progress"],
        cwd="/",
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    b = [json.loads(x) for x in (tmp_path / "rel" / "metrics.jsonl").read_text().splitlines()]
    drop = {"steps_per_s", "seconds"}
    assert [{k: v for k, v in r.items() if k not in drop} for r in a] == [
        {k: v for k, v in r.items() if k not in drop} for r in b
    ]


def test_guided_training_steers_exploration_and_flags_guided_transitions(tmp_path):
    """With epsilon 1 every predator explores: each one that can get closer to a salient cell does,
    and its transition is stored as guided."""
    from rl.config import TrainConfig
    from rl.train import Trainer

    cfg = TrainConfig(
        name="steer",
        runs_dir=str(tmp_path),
        grid_size=6,
        epochs=1,
        episodes_per_epoch=2,
        train_episodes=1,
        max_steps=20,
        eps_start=1.0,
        eps_end=1.0,
        replay="aper",
        guidance="oracle",
        record=False,
        progress=False,
        tensorboard=False,
        learning_starts=10_000,
        replay_size=1000,
        batch_size=16,
    )
    tr = Trainer(cfg, log=lambda *a: None)
    seen = []
    orig = tr._steer

    def spy(greedy, mask, eps, predators, cells, *targets):
        out = orig(greedy, mask, eps, predators, cells, *targets)
        ok = toward(tr.kb.rules, predators, cells, mask)
        seen.append((ok.any(-1), ok[np.arange(ok.shape[0])[:, None], np.arange(ok.shape[1])[None], out]))
        return out

    tr._steer = spy
    tr.train_episode()
    assert seen
    can = np.concatenate([c.ravel() for c, _ in seen])
    did = np.concatenate([d.ravel() for _, d in seen])
    assert can.any() and (did[can]).all()  # every predator that could get closer did
    guided = tr.replay._guided[:, : len(tr.replay)]
    assert guided.any() and guided.mean() > 0.5


def test_config_refuses_bad_guidance(tmp_path):
    from rl.config import ConfigError, TrainConfig

    for bad in ("oracel", "replay", "none:x"):
        with pytest.raises(ConfigError, match="guidance must be"):
            TrainConfig(guidance=bad).validate()
    with pytest.raises(ConfigError, match="guidance_rate"):
        TrainConfig(guidance="oracle", guidance_rate=1.5).validate()


def test_steering_spreads_predators_over_the_cells_in_move_distance(rules):
    from rl.guidance import Steering

    st = Steering(rules, (5, 8))  # non-square
    pred = np.array([[[2, 2], [2, 3], [4, 7]]])
    cells = [[(2, 4), (0, 2)]]
    target, has = st.targets(pred, cells)
    # nearest pair first: predator 1 takes (2, 4) (1 move); predator 0 then takes (0, 2), not the nearer-taken
    # (2, 4); predator 2 is left over and heads for its own nearest cell
    assert target[0].tolist() == [[0, 2], [2, 4], [2, 4]] and has.all()
    assert st.distance(np.array([0, 0]), np.array([4, 7])) == 11  # four-neighbour moves: Manhattan here
    none, has_none = st.targets(pred, [[]])
    assert not has_none.any()
    phi = st.potential(pred, cells, scale=2.0)
    assert np.allclose(phi[0], [-2.0 * 2 / 11, -2.0 * 1 / 11, -2.0 * 5 / 11])
    assert (st.potential(pred, [[]]) == 0).all()


def _with_diagonals(rules):
    import dataclasses

    king = np.array([(-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1), (0, 0)], dtype=np.int64)
    return dataclasses.replace(rules, action_delta=king, is_stay=(king == 0).all(axis=1))


def _targets_reference(st, predators, cells):
    """Steering.targets as one numpy argmin over the (P, G) distances at a time: the plain statement of the rule."""
    B, P, _ = predators.shape
    target, has = np.zeros((B, P, 2), dtype=np.int64), np.zeros((B, P), dtype=bool)
    for b in range(B):
        if not cells[b]:
            continue
        g = np.asarray(cells[b], dtype=np.int64).reshape(-1, 2)
        d = st.distance(predators[b][:, None, :], g[None])
        free = d.copy()
        for _ in range(min(P, len(g))):
            p, k = np.unravel_index(np.argmin(free), free.shape)
            target[b, p], has[b, p] = g[k], True
            free[p, :], free[:, k] = np.inf, np.inf
        for p in np.flatnonzero(~has[b]):
            target[b, p], has[b, p] = g[int(np.argmin(d[p]))], True
    return target, has


@pytest.mark.parametrize("shape", [(5, 8), (3, 3), (1, 6)])
def test_steering_targets_equal_the_argmin_statement_with_ties(rules, shape):
    """Random predators and cells on small grids (many ties, repeated cells, cells beyond the edge, grids
    without cells), with the shipped moves and with diagonals: the same targets as the numpy argmin."""
    from rl.guidance import Steering

    H, W = shape
    rng = np.random.default_rng(3)
    for r in (rules, _with_diagonals(rules)):
        st = Steering(r, shape)
        for _ in range(300):
            B, P = int(rng.integers(1, 4)), int(rng.integers(1, 6))
            pred = np.stack([rng.integers(0, H, (B, P)), rng.integers(0, W, (B, P))], -1)
            cells = [
                [(int(rng.integers(-1, H + 1)), int(rng.integers(-1, W + 1))) for _ in range(rng.integers(0, 6))]
                for _ in range(B)
            ]
            got, want = st.targets(pred, cells), _targets_reference(st, pred, cells)
            assert got[0].dtype == want[0].dtype and got[1].dtype == want[1].dtype
            assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])


def test_salient_fields_nearest_first_and_padded():
    from rl.tokens import salient_fields

    pred = np.array([[[0, 0], [4, 6]]])
    f = salient_fields(pred, [[(4, 5), (1, 1), (0, 3)]], (5, 7), 2).reshape(1, 2, 2, 3)
    assert np.allclose(f[0, 0], [[1 / 4, 1 / 6, 1], [0, 3 / 6, 1]])  # (1, 1) at 2 moves, then (0, 3) at 3
    assert np.allclose(f[0, 1, 0], [0, -1 / 6, 1])  # predator at (4, 6): (4, 5) first
    empty = salient_fields(pred, [[]], (5, 7), 3)
    assert empty.shape == (1, 2, 9) and not empty.any()


def _guided_trainer(tmp_path, **kw):
    from rl.config import TrainConfig
    from rl.train import Trainer

    base = dict(
        runs_dir=str(tmp_path),
        grid_size=6,
        grid_width=7,
        epochs=1,
        episodes_per_epoch=2,
        train_episodes=1,
        max_steps=25,
        replay="aper",
        guidance="oracle",
        record=False,
        progress=False,
        tensorboard=False,
        learning_starts=10_000,
        replay_size=1000,
        batch_size=16,
    )
    base.update(kw)
    return Trainer(TrainConfig(**base), log=lambda *a: None)


def _spy_store(tr):
    stored = []
    orig = tr._store

    def spy(obs, actions, rew, next_obs, term, trunc, next_mask, active, guided=None):
        stored.append(dict(obs=obs.copy(), rew=rew.copy(), next_obs=next_obs.copy(), term=term.copy(), active=active))
        return orig(obs, actions, rew, next_obs, term, trunc, next_mask, active, guided)

    tr._store = spy
    return stored


def test_guided_exploration_acts_after_epsilon_has_decayed(tmp_path):
    """Epsilon 0 (never exploring): with guided exploration at probability 1 every predator that can get closer
    to its salient cell does; switched off, guidance changes no action."""
    on = _guided_trainer(
        tmp_path, name="on", eps_start=0.0, eps_end=0.0, guide_explore_start=1.0, guide_explore_end=1.0
    )
    seen = []
    orig = on._steer

    def spy(greedy, mask, eps, predators, cells, *targets):
        out = orig(greedy, mask, eps, predators, cells, *targets)
        ok = on.steering.toward(predators, cells, mask)
        seen.append((ok.any(-1), np.take_along_axis(ok, out[..., None], -1)[..., 0], out != greedy))
        return out

    on._steer = spy
    on.train_episode()
    can = np.concatenate([c.ravel() for c, _, _ in seen])
    did = np.concatenate([d.ravel() for _, d, _ in seen])
    assert can.any() and did[can].all()
    # guided flags: the step got closer and was not the greedy action, so a steered step that the greedy policy
    # would have taken anyway is not guided
    changed = np.concatenate([x.ravel() for _, _, x in seen])
    guided = on.replay._guided[:, : len(on.replay)]
    assert guided.sum() <= changed.sum() and guided.any()

    off = _guided_trainer(tmp_path, name="off", eps_start=0.0, eps_end=0.0, guided_exploration=False)
    off_seen = []
    orig_off = off._steer
    off._steer = lambda g, m, e, p, c, *t: off_seen.append(g) or orig_off(g, m, e, p, c, *t)
    acts = []
    orig_act = off.agent.act

    def act(x, mask, eps, rng):
        a, q, att = orig_act(x, mask, eps, rng)
        acts.append(a)
        return a, q, att

    off.agent.act = act
    orig_step = off.train_env.step
    taken = []
    off.train_env.step = lambda a: taken.append(a.copy()) or orig_step(a)
    off.train_episode()
    assert all((a == t).all() for a, t in zip(acts, taken))  # epsilon 0, no steering: the greedy actions


def test_shaping_is_potential_based(tmp_path):
    """The learning reward is the game's plus gamma * phi(s') - phi(s) (phi = 0 at a terminal state); the
    episode's scores stay the game's."""
    from rl.guidance import Steering

    gamma = 0.9
    plain = _guided_trainer(tmp_path, name="plain", gamma=gamma, seed=3)
    shaped = _guided_trainer(tmp_path, name="shaped", gamma=gamma, seed=3, shaping=True, shaping_scale=2.0)
    a, b = _spy_store(plain), _spy_store(shaped)
    cells_seen = []
    orig = shaped._steer

    def spy(greedy, mask, eps, predators, cells, *targets):
        cells_seen.append((predators.copy(), [list(c) for c in cells]))
        return orig(greedy, mask, eps, predators, cells, *targets)

    shaped._steer = spy
    ra, rb = plain.train_episode(), shaped.train_episode()
    assert [r["score"] for r in ra] == [r["score"] for r in rb]  # same seed, same game: shaping is learning only
    st = Steering(shaped.kb.rules, shaped.cfg.shape)
    diffs = [y["rew"] - x["rew"] for x, y in zip(a, b)]
    assert any(np.abs(d).max() > 0 for d in diffs)
    for i, d in enumerate(diffs[:-1]):
        pred, cells = cells_seen[i]
        nxt_pred, nxt_cells = cells_seen[i + 1]
        phi, phi_next = st.potential(pred, cells, 2.0), st.potential(nxt_pred, nxt_cells, 2.0)
        phi_next = np.where(b[i]["term"][:, None], 0.0, phi_next)
        assert np.allclose(d, gamma * phi_next - phi, atol=1e-5)


def test_salient_tokens_reach_the_network_in_training_only(tmp_path):
    from rl.tokens import salient_fields

    tr = _guided_trainer(tmp_path, name="tok", salient_tokens=True, salient_slots=3, network="attention")
    stored = _spy_store(tr)
    D = tr.train_env.obs_dim
    assert tr.agent.obs_dim == D + 9 and tr.agent.layout.count("SalientCellLocation") == 3
    cells_seen = []
    orig = tr._steer
    tr._steer = lambda g, m, e, p, c, *t: cells_seen.append((p.copy(), c)) or orig(g, m, e, p, c, *t)
    tr.train_episode()
    for st, (pred, cells) in zip(stored, cells_seen):
        assert np.allclose(st["obs"][..., D:], salient_fields(pred, cells, tr.cfg.shape, 3))
    assert any(st["obs"][..., D + 2].any() for st in stored)  # some step had a salient cell present
    seen = []
    orig_act = tr.agent.act
    tr.agent.act = lambda x, m, e, r, **kw: seen.append(x.copy()) or orig_act(x, m, e, r, **kw)
    tr.test_episodes()
    assert seen and all(x.shape[-1] == D + 9 and not x[..., D:].any() for x in seen)  # no guide in a test episode
    from rl.config import TrainConfig

    assert TrainConfig(salient_tokens=True).salient_inputs == 0  # unguided: nothing appended
