"""The pursuit game through RLlib's ParallelPettingZooEnv, with the KBS action masks in the observations,
and the masked DQN module of examples/rllib_independent_dqn.py (no training here: that is the example's)."""

import importlib.util
import os

import numpy as np
import pytest

if importlib.util.find_spec("ray") is None:
    if os.environ.get("CI"):
        raise ImportError("CI installs the ray extra (scripts/setup KBS_EXTRAS): Ray is missing")
    pytest.skip("needs the ray extra: pip install -e '.[ray]'", allow_module_level=True)

import torch  # noqa: E402
from ray.rllib.algorithms.dqn import DQNConfig  # noqa: E402
from ray.rllib.algorithms.dqn.default_dqn_rl_module import QF_PREDS  # noqa: E402
from ray.rllib.core.columns import Columns  # noqa: E402
from ray.rllib.core.rl_module.rl_module import RLModuleSpec  # noqa: E402
from ray.rllib.env.multi_agent_env import MultiAgentEnv  # noqa: E402

from rl.rllib_env import MASK, OBS, MaskedDQNTorchRLModule, make_env  # noqa: E402

PREDATORS = ["predator_0", "predator_1", "predator_2"]


def test_rllib_env_steps_with_legal_random_actions_and_masks_that_hold():
    env = make_env({"grid_size": 5, "max_steps": 12, "prey_mode": "R"})
    assert isinstance(env, MultiAgentEnv) and sorted(env.possible_agents) == PREDATORS
    rng = np.random.default_rng(0)
    for episode in range(2):
        obs, infos = env.reset(seed=episode)
        steps = 0
        while True:
            assert sorted(obs) == PREDATORS
            for a, o in obs.items():
                assert env.observation_space[a].contains(o)
                assert o[OBS].shape == (9,) and o[OBS].dtype == np.float32
                assert o[MASK].shape == (5,) and set(np.unique(o[MASK])) <= {0.0, 1.0} and o[MASK].sum() >= 1
                assert np.array_equal(o[MASK], infos[a][MASK])  # the KBS mask, moved into the observation
            # a legal random action for every predator, except predator_0 now and then takes an illegal one
            actions = {a: int(rng.choice(np.flatnonzero(o[MASK]))) for a, o in obs.items()}
            forbidden = np.flatnonzero(obs["predator_0"][MASK] == 0)
            tried_illegal = steps % 3 == 0 and forbidden.size > 0
            if tried_illegal:
                actions["predator_0"] = int(forbidden[0])
            obs, rewards, terms, truncs, infos = env.step(actions)
            steps += 1
            assert sorted(rewards) == PREDATORS and all(isinstance(r, float) for r in rewards.values())
            assert set(terms) == set(truncs) == {*PREDATORS, "__all__"}
            # the env carries out exactly the actions the mask forbids as illegal
            assert [infos[a]["illegal"] for a in PREDATORS] == [tried_illegal, False, False]
            if terms["__all__"] or truncs["__all__"]:
                break
        assert steps <= 12 and (terms["__all__"] or (truncs["__all__"] and steps == 12))


def masked_module():
    env = make_env({"grid_size": 5})
    spec = RLModuleSpec(
        module_class=MaskedDQNTorchRLModule,
        observation_space=env.observation_space["predator_0"],
        action_space=env.action_space["predator_0"],
        model_config=DQNConfig().training(dueling=False, double_q=True).model_config,
    )
    return spec.build()


def test_masked_dqn_module_acts_and_bootstraps_over_legal_actions_only():
    torch.manual_seed(0)
    module = masked_module()
    n = 256
    obs = torch.rand(n, 9) * 2 - 1
    mask = torch.zeros(n, 5)
    mask[:, 2] = 1.0  # one legal action, or two:
    mask[n // 2 :, 4] = 1.0
    batch = {Columns.OBS: {OBS: obs, MASK: mask}}
    with torch.no_grad():
        explored = module.forward_exploration(batch, t=0)[Columns.ACTIONS]  # epsilon 1 at t=0: all random
        greedy = module.forward_inference(batch)[Columns.ACTIONS]
        q = module.compute_q_values(batch)[QF_PREDS]
    assert mask.gather(1, explored[:, None]).all() and mask.gather(1, greedy[:, None]).all()
    assert set(explored[n // 2 :].tolist()) == {2, 4}  # random among the legal ones, each of them drawn
    assert torch.isneginf(q[mask == 0]).all() and torch.isfinite(q[mask == 1]).all()
    with pytest.raises(ValueError, match="make_env"):
        RLModuleSpec(
            module_class=MaskedDQNTorchRLModule,
            observation_space=make_env({"grid_size": 5}).par_env.env.observation_space("predator_0"),
            action_space=make_env({"grid_size": 5}).action_space["predator_0"],
            model_config=DQNConfig().model_config,
        ).build()
