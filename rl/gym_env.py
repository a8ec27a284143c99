"""A Gymnasium single-agent view of the pursuit game: predator_0 learns, its teammates are scripted.

``import rl`` registers it as ``"kbs/Pursuit-v0"``::

    import gymnasium as gym
    import rl
    env = gym.make("kbs/Pursuit-v0", grid_size=10, prey_mode="R", teammates="greedy")
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(info["action_mask"].argmax())

The observation and the action space are predator_0's in :mod:`rl.pursuit` (see
:mod:`rl.core` for the layout); the reward is predator_0's. ``info["action_mask"]`` (np.int8)
holds the legal actions of the next decision; ``info["reward_parts"]`` the reward components.
The teammates (predators 1..P-1) follow ``teammates``: ``"greedy"`` (:func:`rl.policies.greedy_chase`,
which also keeps clear of the cell predator_0 is entering), ``"random"``
(:func:`rl.policies.random_policy`) or any ``policy(core, rng) -> (1, P) actions``. All randomness
(placement, prey moves, random teammates) comes from ``env.np_random``, seeded by ``reset(seed=...)``.
With no stay action in the action ontology the scripted teammates never choose to stay (they keep
their cell only when boxed in, as the game carries out an illegal action; see the policies).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from . import policies
from . import render as _render
from .core import _DEFAULT, PursuitCore


class PursuitGymEnv(gym.Env):
    """predator_0's view of the pursuit game (see the module docstring)."""

    metadata = {"render_modes": list(_render.RENDER_MODES), "render_fps": 5}

    def __init__(
        self,
        grid_size=10,
        n_predators: int = 3,
        n_prey: int = 1,
        prey_mode: str = "R",
        max_steps=_DEFAULT,
        teammates="greedy",
        render_mode: str | None = None,
        rules=None,
        cell_size: int = 24,
        prey_neighbours: bool = False,
    ):
        _render.check_render_mode(render_mode)
        self.core = PursuitCore(
            rules,
            grid_size=grid_size,
            n_predators=n_predators,
            n_prey=n_prey,
            prey_mode=prey_mode,
            batch_size=1,
            max_steps=max_steps,
            prey_neighbours=prey_neighbours,
        )
        self.rules = self.core.rules
        self.render_mode = render_mode
        self.cell_size = int(cell_size)
        self.action_names = list(self.core.action_names)
        self.obs_layout = self.core.obs_layout
        if teammates == "greedy":
            self._teammates, self._greedy = policies.greedy_chase, True
        elif teammates == "random":
            self._teammates, self._greedy = policies.random_policy, False
        elif callable(teammates):
            self._teammates, self._greedy = teammates, False
        else:
            raise ValueError(f"teammates must be 'greedy', 'random' or a policy(core, rng), got {teammates!r}")
        self.observation_space = spaces.Box(*self.core.observation_bounds(), dtype=np.float32)
        self.action_space = spaces.Discrete(self.core.A)
        self._given = np.full((1, self.core.P), -1, dtype=np.int64)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.core.rng = self.np_random  # one stream for placement, prey and teammates
        obs, info = self.core.reset(options=options)
        zero = {c.name: 0.0 for c in self.rules.rewards}
        return obs[0, 0], {
            "action_mask": info["action_mask"][0, 0].astype(np.int8),
            "reward_parts": zero,
            "illegal": False,
            "conflict": False,
            "captured": [],
        }

    def step(self, action):
        if not self.action_space.contains(action):
            try:
                a = int(action)
            except (TypeError, ValueError):
                raise ValueError(f"action must be an int in [0, {self.core.A}), got {action!r}") from None
            if not 0 <= a < self.core.A or a != action:
                raise ValueError(f"action must be an int in [0, {self.core.A}), got {action!r}")
            action = a
        core = self.core
        if self._greedy:
            self._given[0, 0] = int(action)
            acts = self._teammates(core, self.np_random, given=self._given)
        else:
            acts = np.asarray(self._teammates(core, self.np_random), dtype=np.int64).reshape(1, core.P).copy()
        acts[0, 0] = int(action)
        obs, rew, term, trunc, info = core.step(acts)
        out = {
            "action_mask": info["action_mask"][0, 0].astype(np.int8),
            "reward_parts": {n: float(v[0, 0]) for n, v in info["reward_parts"].items()},
            "illegal": bool(info["illegal"][0, 0]),
            "conflict": bool(info["conflict"][0, 0]),
            "captured": np.flatnonzero(info["captured"][0]).tolist(),
            "teammate_actions": acts[0, 1:].tolist(),
        }
        return obs[0, 0], float(rew[0, 0]), bool(term[0]), bool(trunc[0]), out

    def positions(self) -> dict:
        """{"predator_0": (r, c), ..., "prey_0": (r, c)} (a captured prey keeps its last cell)."""
        return self.core.named_positions(0)

    def render(self):
        return _render.render_grid(self.core, 0, self.render_mode, cell=self.cell_size)
