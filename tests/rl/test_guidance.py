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
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"episode": 1, "t": 0, "cells": [[1, 2]]}\n{"episode": "x"}\n')
    with pytest.raises(ValueError, match="line 2"):
        ReplayedGuidance(bad)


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
    drop = {"steps_per_s"}
    assert [{k: v for k, v in r.items() if k not in drop} for r in a] == [
        {k: v for k, v in r.items() if k not in drop} for r in b
    ]
    assert (tmp_path / "replayed" / "guidance.jsonl").read_text().splitlines() == log
    c = _train(tmp_path, "unguided", "--replay", "aper")
    assert [r["train_score"] for r in c] != [r["train_score"] for r in a]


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

    def spy(greedy, mask, eps, predators, cells):
        out = orig(greedy, mask, eps, predators, cells)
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
