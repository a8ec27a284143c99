"""The Gymnasium single-agent view and its registration."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import rl
from rl.gym_env import PursuitGymEnv


@pytest.mark.parametrize(
    "kw",
    [
        dict(),
        dict(grid_size=(5, 8), teammates="random", prey_mode="F"),
        dict(grid_size=(4, 7), n_prey=2, render_mode="ansi"),
    ],
)
def test_check_env_unwrapped(rules, kw):
    env = gym.make("kbs/Pursuit-v0", rules=rules, **kw)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the checker reports problems as warnings
        check_env(env.unwrapped)


def test_check_env_made_with_default_rules():
    env = gym.make("kbs/Pursuit-v0")  # rules from kbs.load()
    assert rl.ENV_ID == "kbs/Pursuit-v0" and env.spec.id == "kbs/Pursuit-v0"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warnings.filterwarnings("ignore", message=".*different from the unwrapped.*")
        check_env(env)


def test_step_contract(rules):
    env = PursuitGymEnv(rules=rules, grid_size=(5, 8), prey_mode="F")
    opts = {"predators": [(0, 1), (3, 3), (4, 7)], "prey": [(0, 0)]}
    obs, info = env.reset(seed=0, options=opts)
    assert env.positions()["predator_0"] == (0, 1)
    assert info["action_mask"].dtype == np.int8 and info["action_mask"].shape == (rules.n_actions,)
    assert env.observation_space.contains(obs)
    up = rules.action_index("up")
    obs, rew, term, trunc, info = env.step(up)  # off the grid: stays, flagged
    assert info["illegal"] and env.positions()["predator_0"] == (0, 1)
    assert rew == pytest.approx(sum(info["reward_parts"].values()))
    assert len(info["teammate_actions"]) == 2
    with pytest.raises(ValueError):
        env.step(rules.n_actions)


def test_greedy_teammates_capture_with_a_staying_learner(rules):
    """predator_0 stays put on a prey neighbour; the greedy teammates close the corner."""
    env = PursuitGymEnv(rules=rules, grid_size=(5, 8), prey_mode="F", teammates="greedy")
    env.reset(seed=0, options={"predators": [(0, 1), (3, 5), (4, 7)], "prey": [(0, 0)]})
    stay = rules.action_index("stay")
    for _t in range(30):
        obs, rew, term, trunc, info = env.step(stay)
        if term:
            break
    assert term and info["captured"] == [0]
    assert rew == pytest.approx(rules.reward_value("step") + rules.reward_value("capture"))


def test_bad_teammates(rules):
    with pytest.raises(ValueError, match="teammates"):
        PursuitGymEnv(rules=rules, teammates="smart")
