"""The pursuit game in RLlib: a multi-agent env with the knowledge base's action masks, and a DQN
module that honours them (needs the ray extra: ``pip install -e '.[ray]'``; examples/rllib_independent_dqn.py).

The game (`rl.pursuit`) gives each predator's action mask in its ``infos`` (PettingZoo's
convention); RLlib's modules see only observations, so :class:`MaskedObservations` moves the mask
into them: ``{"observations": the game's vector, "action_mask": 1.0 legal / 0.0 illegal}`` (the
layout of RLlib's action-masking examples). :func:`make_env` wraps that in RLlib's
``ParallelPettingZooEnv``. :class:`MaskedDQNTorchRLModule` is RLlib's DQN module with the illegal
actions' Q-values at -inf: the greedy action, the exploring (uniform among the legal) action and the
bootstrap target's max are over the legal actions only, as in `rl.agents`.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch
from pettingzoo import ParallelEnv
from ray.rllib.algorithms.dqn.default_dqn_rl_module import QF_PREDS
from ray.rllib.algorithms.dqn.torch.default_dqn_torch_rl_module import DefaultDQNTorchRLModule
from ray.rllib.core.columns import Columns
from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv

from .pursuit import PursuitParallelEnv

OBS, MASK = "observations", "action_mask"


class MaskedObservations(ParallelEnv):
    """A pursuit ParallelEnv whose observations carry each predator's action mask (module docstring)."""

    def __init__(self, env: PursuitParallelEnv):
        self.env = env
        self.metadata = env.metadata
        self.possible_agents = env.possible_agents
        self.agents: list[str] = []
        self.render_mode = env.render_mode
        self._spaces = {
            a: gym.spaces.Dict(
                {
                    OBS: env.observation_space(a),
                    MASK: gym.spaces.Box(0.0, 1.0, (env.action_space(a).n,), dtype=np.float32),
                }
            )
            for a in env.possible_agents
        }

    def observation_space(self, agent):
        return self._spaces[agent]

    def action_space(self, agent):
        return self.env.action_space(agent)

    def _with_masks(self, observations: dict, infos: dict) -> dict:
        return {a: {OBS: o, MASK: infos[a][MASK].astype(np.float32)} for a, o in observations.items()}

    def reset(self, seed=None, options=None):
        observations, infos = self.env.reset(seed=seed, options=options)
        self.agents = list(self.env.agents)
        return self._with_masks(observations, infos), infos

    def step(self, actions):
        observations, rewards, terminations, truncations, infos = self.env.step(actions)
        self.agents = list(self.env.agents)
        return self._with_masks(observations, infos), rewards, terminations, truncations, infos

    def state(self):
        return self.env.state()

    def render(self):
        return self.env.render()

    def close(self):
        self.env.close()


def make_env(env_config: dict | None = None) -> ParallelPettingZooEnv:
    """The RLlib env (for ``ray.tune.registry.register_env``): ``env_config`` are the arguments of
    `rl.pursuit.parallel_env` (grid_size, n_predators, prey_mode, max_steps, ...)."""
    return ParallelPettingZooEnv(MaskedObservations(PursuitParallelEnv(**dict(env_config or {}))))


class MaskedDQNTorchRLModule(DefaultDQNTorchRLModule):
    """RLlib's DQN module (torch) for the masked observations: its networks read ``observations``,
    and the actions the mask forbids get Q = -inf (RLlib's DQN loss reads -inf as "not an action")."""

    def __init__(self, *, observation_space=None, **kwargs):
        if not isinstance(observation_space, gym.spaces.Dict) or set(observation_space.spaces) != {OBS, MASK}:
            raise ValueError(
                f"MaskedDQNTorchRLModule needs the observations of rl.rllib_env.make_env, got {observation_space}"
            )
        self.observation_space_with_mask = observation_space
        super().__init__(observation_space=observation_space[OBS], **kwargs)

    def setup(self):
        super().setup()  # networks built for the game's vector alone
        self.observation_space = self.observation_space_with_mask

    def _qf_forward_helper(self, batch, encoder, head):
        mask = batch[Columns.OBS][MASK]
        out = super()._qf_forward_helper({**batch, Columns.OBS: batch[Columns.OBS][OBS]}, encoder, head)
        out[QF_PREDS] = out[QF_PREDS].masked_fill(mask == 0, float("-inf"))
        return out

    def _forward_exploration(self, batch, t):
        # epsilon-greedy as RLlib's, but the random action drawn among the legal ones (RLlib's draws
        # among the actions whose Q is not -inf and not exactly 0)
        mask = batch[Columns.OBS][MASK]
        qf_outs = self.compute_q_values(batch)
        greedy = qf_outs[QF_PREDS].argmax(dim=-1)
        self.epsilon_schedule.update(t)
        epsilon = self.epsilon_schedule.get_current_value()
        legal_random = torch.multinomial(mask.float(), num_samples=1).squeeze(1)
        explore = torch.rand(greedy.shape, device=greedy.device) < epsilon
        out = {Columns.ACTIONS: torch.where(explore, legal_random, greedy)}
        if Columns.STATE_OUT in qf_outs:
            out[Columns.STATE_OUT] = qf_outs[Columns.STATE_OUT]
        return out
