"""Deleting `stay` from the action ontology (a README example), as Protégé would: every part of rl still plays.

One semantics: with no stay action a predator cannot choose to stay; it keeps its cell only when
the game makes it (an illegal action, which is how a boxed-in predator plays; a conflict; or a
PettingZoo ``step()`` that leaves it out, the core's `hold`).
"""

import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import kbs
import rl  # noqa: F401  (registers kbs/Pursuit-v0)
from rl import pursuit
from rl.core import PursuitCore
from rl.policies import greedy_chase, random_policy
from tests.kbs.conftest import protege_edit
from tests.kbs.test_edits import edit_no_stay

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def no_stay(tmp_path_factory):
    d = protege_edit(tmp_path_factory.mktemp("nostay") / "ontologies", edit_no_stay)
    kb = kbs.load(d)
    assert kb.rules.action_names == ("up", "down", "left", "right") and not kb.rules.is_stay.any()
    return d, kb.rules


def test_pettingzoo_agent_left_out_makes_no_move_without_stay(no_stay):
    """The safety bug: a left-out agent's action came from uninitialised memory. Now it keeps its cell."""
    _, rules = no_stay
    env = pursuit.parallel_env(grid_size=6, n_predators=3, prey_mode="F", rules=rules)
    env.reset(seed=0, options={"predators": [(2, 2), (4, 4), (0, 5)], "prey": [(5, 0)]})
    right = env.action_names.index("right")
    for t in range(3):
        _, _, _, _, infos = env.step({"predator_0": right})  # predator_1 and predator_2 left out
        pos = env.positions()
        assert pos["predator_0"] == (2, 3 + t)
        assert pos["predator_1"] == (4, 4) and pos["predator_2"] == (0, 5)  # every action of predator_1 is legal
        assert infos["predator_1"]["action_mask"].all()
        assert not infos["predator_1"]["illegal"] and not infos["predator_1"]["conflict"]
        assert infos["predator_1"]["reward_parts"]["step_cost"] == -1.0
    with pytest.raises(ValueError, match=r"must be an int in \[0, 4\)"):
        env.step({"predator_0": 4})


def test_pettingzoo_agent_left_out_plays_stay_when_there_is_one(rules):
    env = pursuit.parallel_env(grid_size=6, n_predators=3, prey_mode="F", rules=rules)
    env.reset(seed=0, options={"predators": [(2, 2), (4, 4), (0, 5)], "prey": [(5, 0)]})
    _, _, _, _, infos = env.step({"predator_0": env.action_names.index("right")})
    assert env.positions()["predator_1"] == (4, 4) and not infos["predator_1"]["illegal"]


def test_core_hold_is_the_illegal_actions_no_move(no_stay):
    """`hold` keeps the cell exactly like an illegal action does (same cells, rewards), without the illegal flag."""
    _, rules = no_stay
    up = rules.action_index("up")
    out = []
    for kw in ({}, {"hold": [[False, True, False]]}):
        c = PursuitCore(rules, grid_size=5, n_predators=3, prey_mode="F")
        c.reset(options={"predators": [(2, 2), (0, 3), (4, 4)], "prey": [(4, 0)]})
        _, rew, _, _, info = c.step(np.array([[up, up, up]]), **kw)  # predator_1's up is off the grid
        out.append((c.predators.tolist(), rew.tolist(), info["illegal"].tolist()))
    assert out[0][0] == out[1][0] == [[[1, 2], [0, 3], [3, 4]]]
    assert out[0][1] == out[1][1]
    assert out[0][2] == [[False, True, False]] and out[1][2] == [[False, False, False]]
    with pytest.raises(ValueError, match="hold must have shape"):
        c.step(np.array([[up, up, up]]), hold=[True, False])


def test_gymnasium_env_plays_whole_episodes_without_stay(no_stay):
    _, rules = no_stay
    for teammates in ("greedy", "random"):
        env = gym.make("kbs/Pursuit-v0", rules=rules, grid_size=6, teammates=teammates)
        assert env.action_space.n == 4
        obs, info = env.reset(seed=1)
        for _ in range(200):
            obs, rew, term, trunc, info = env.step(int(np.flatnonzero(info["action_mask"])[0]))
            assert all(0 <= a < 4 for a in info["teammate_actions"])
            if term or trunc:
                break
        assert term or trunc


def test_policies_never_stay_and_boxed_in_keeps_its_cell(no_stay):
    _, rules = no_stay
    c = PursuitCore(rules, grid_size=5, n_predators=3, n_prey=1, prey_mode="F", batch_size=64, seed=0)
    c.reset(seed=0)
    for policy in (random_policy, greedy_chase):
        a = policy(c, np.random.default_rng(0))
        assert a.shape == (64, 3) and np.take_along_axis(c.action_mask, a[..., None], -1).all()
    # predator_0 boxed in at the corner (0, 0): up and left off the grid, down and right into predators
    c = PursuitCore(rules, grid_size=5, n_predators=3, n_prey=1, prey_mode="F")
    c.reset(options={"predators": [(0, 0), (1, 0), (0, 1)], "prey": [(4, 4)]})
    assert not c.action_mask[0, 0].any()
    for policy in (random_policy, greedy_chase):
        a = policy(c, np.random.default_rng(0))
        assert a[0, 0] == 0
    _, _, _, _, info = c.step(random_policy(c, np.random.default_rng(0)))
    assert c.predators[0, 0].tolist() == [0, 0] and info["illegal"][0, 0]


def test_greedy_predator_on_its_cell_moves_when_there_is_no_stay(no_stay, rules):
    """With stay, a greedy predator on its blocking cell stays; without, it takes a legal move."""
    opts = {"predators": [(0, 1), (3, 3), (4, 4)], "prey": [(0, 0)]}
    for r, stays in ((rules, True), (no_stay[1], False)):
        c = PursuitCore(r, grid_size=5, n_predators=3, n_prey=1, prey_mode="F")
        c.reset(options=opts)
        a = greedy_chase(c)[0, 0]
        assert bool(r.is_stay[a]) is stays
        assert c.action_mask[0, 0, a]


def test_baselines_script_runs_without_stay(no_stay):
    d, _ = no_stay
    env = dict(os.environ, KBS_ONTOLOGIES=str(d), PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    out = subprocess.run(
        [sys.executable, str(REPO / "examples" / "baselines.py"), "--episodes", "20"],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    assert "actions ['up', 'down', 'left', 'right']" in out.stdout
    assert out.stdout.count("greedy chase") == 2 and "Traceback" not in out.stderr
