# noqa: D212, D415
"""
# Pursuit (kbs)

The predator-prey pursuit game of Ho & Wang, with every rule read from the knowledge base
(``kbs.load().rules``): the actions, the neighbourhood, who may share a cell, the capture rule,
the prey modes, the rewards and the step limit. Built on the batched core
:class:`rl.core.PursuitCore` with one grid.

| Creation             | `from rl import pursuit; pursuit.parallel_env()` (AEC: `pursuit.env()`) |
|----------------------|--------------------------------------------------------------------------|
| Actions              | Discrete                                                                 |
| Parallel API         | Yes                                                                      |
| Manual Control       | No                                                                       |
| Agents               | `agents= ['predator_0', 'predator_1', 'predator_2']`                    |
| Agents               | `n_predators` (3)                                                        |
| Action Shape         | (1,)                                                                     |
| Action Values        | Discrete(A), A = number of actions of the action ontology (5)           |
| Observation Shape    | (2 + 3 * n_prey + 2 * (n_predators - 1),) = (9,)                         |
| Observation Values   | [-1, 1] (float32)                                                        |
| State Shape          | (2 * n_predators + 3 * n_prey,) = (9,)                                   |
| State Values         | [0, 1] (float32)                                                         |
| Render modes         | `"ansi"` (text grid), `"rgb_array"` (H x W x 3 uint8)                    |

An H x W grid (row 0 on top, ``up`` decreases the row) with `n_predators` learning predators
and `n_prey` prey. A cell holds at most one agent, except that one prey and one single
predator may share it. Each step: the predators move (an illegal action is carried out as stay:
the predator keeps its cell; so is a live agent left out of ``step()``'s actions, which plays the
ontology's stay action, or makes no move when the action ontology has none),
conflicts resolve (by default two predators aiming at one cell both stay and get the conflict
penalty), captured prey are removed (a prey is captured when every neighbouring cell is off the
grid or holds a predator), then the live prey move (mode `"F"` stands still, mode `"R"` moves to
a random empty neighbouring cell or stays). The episode ends when every prey is captured
(terminated) or at the step limit (truncated, 100 by default).

### Observation

One float32 vector per predator: its own (row, col) divided by (H-1, W-1); for each prey the
(row, col) offset from the predator, divided the same way, and 1 if alive (0, 0, 0 once
captured); for each other predator in index order its (row, col) offset. With
``prey_neighbours=True``, then for each prey: one 0/1 flag per neighbour cell (in the order of the
neighbourhood's offsets) saying whether it already blocks the capture (off the grid, or holds a
predator), and the (row, col) offset to the nearest of its neighbour cells this predator could still
fill (on the grid, held by no other predator; (0, 0) on one); (K + 2) more entries per prey.
``env.obs_layout`` names every entry.

### Infos

``infos[agent]``: ``action_mask`` (np.int8, 1 = legal, the PettingZoo convention), ``reward_parts``
({reward component: value} this step, summing to the reward), ``illegal`` (the last action was
illegal and carried out as stay), ``conflict`` (a conflict cancelled the last move) and
``captured`` (prey captured this step, by index).

### Arguments

```python
pursuit.parallel_env(grid_size=10, n_predators=3, n_prey=1, prey_mode="R", max_steps=100,
                     render_mode=None, rules=None, cell_size=24, prey_neighbours=False)
```

`grid_size`: N for an N x N grid, or (H, W)

`n_predators`, `n_prey`: the numbers of agents

`prey_mode`: a prey mode of the ontology, `"F"` (fixed) or `"R"` (random escape)

`max_steps`: step limit; default: the ontology's (100); `None` or 0: no limit

`render_mode`: `None`, `"ansi"` or `"rgb_array"`

`rules`: compiled rules (`kbs.rules.Rules`); default `kbs.load().rules`

`cell_size`: pixels per cell in `"rgb_array"` images

`prey_neighbours`: add each prey's neighbour-cell fields to the observation (see Observation)

``reset(seed=..., options={"predators": [(r, c), ...], "prey": [(r, c), ...]})`` places the
agents exactly (the fixed start of the paper's convergence test).
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec

from . import render as _render
from .core import _DEFAULT, PursuitCore

__all__ = ["env", "parallel_env", "raw_env", "PursuitParallelEnv"]


class PursuitParallelEnv(ParallelEnv):
    """The PettingZoo ParallelEnv of the pursuit game (see the module docstring)."""

    metadata = {
        "render_modes": list(_render.RENDER_MODES),
        "name": "kbs_pursuit_v0",
        "is_parallelizable": True,
        "render_fps": 5,
    }

    def __init__(
        self,
        grid_size=10,
        n_predators: int = 3,
        n_prey: int = 1,
        prey_mode: str = "R",
        max_steps=_DEFAULT,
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
        self.shape = self.core.shape
        self.max_steps = self.core.max_steps
        self.action_names = list(self.core.action_names)
        self.obs_layout = self.core.obs_layout
        self.possible_agents = [f"predator_{i}" for i in range(self.core.P)]
        self.prey_names = [f"prey_{q}" for q in range(self.core.Q)]
        self.agents = []
        low, high = self.core.observation_bounds()
        self._observation_spaces = {a: spaces.Box(low, high, dtype=np.float32) for a in self.possible_agents}
        self._action_spaces = {a: spaces.Discrete(self.core.A) for a in self.possible_agents}
        self.state_space = spaces.Box(0.0, 1.0, (2 * self.core.P + 3 * self.core.Q,), dtype=np.float32)
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        self._stay = int(np.flatnonzero(self.core._is_stay)[0]) if self.core._is_stay.any() else None
        self._obs = None

    # ---------------------------------------------------------------- spaces
    def observation_space(self, agent):
        return self._observation_spaces[agent]

    def action_space(self, agent):
        return self._action_spaces[agent]

    # ---------------------------------------------------------------- episode
    def reset(self, seed=None, options=None):
        obs, info = self.core.reset(seed=seed, options=options)
        self.agents = self.possible_agents[:]
        self._obs = obs
        masks = info["action_mask"][0].astype(np.int8)
        zero = {c.name: 0.0 for c in self.rules.rewards}
        observations = {a: obs[0, i] for i, a in enumerate(self.agents)}
        infos = {
            a: {
                "action_mask": masks[i],
                "reward_parts": dict(zero),
                "illegal": False,
                "conflict": False,
                "captured": [],
            }
            for i, a in enumerate(self.agents)
        }
        return observations, infos

    def step(self, actions):
        if not self.agents:
            raise RuntimeError("step() called on an ended episode; call reset() first")
        # a live agent left out of `actions` keeps its cell: it plays the ontology's stay, or, when the
        # action ontology has none, makes no move (the core's `hold`: carried out as an illegal action is)
        P = self.core.P
        acts = np.full(P, self._stay if self._stay is not None else 0, dtype=np.int64)
        given = np.zeros(P, dtype=bool)
        index = self._index
        for agent, a in actions.items():
            i = index.get(agent)
            if i is None:
                raise ValueError(f"unknown agent {agent!r}; live agents: {self.agents}")
            acts[i] = _action(agent, a, self.core.A)
            given[i] = True
        hold = None if self._stay is not None or given.all() else ~given
        obs, rew, term, trunc, info = self.core.step(acts[None], hold=None if hold is None else hold[None])
        self._obs = obs
        agents = self.agents
        term0, trunc0 = bool(term[0]), bool(trunc[0])
        masks = info["action_mask"][0].astype(np.int8)
        parts = {name: v[0].tolist() for name, v in info["reward_parts"].items()}
        illegal = info["illegal"][0].tolist()
        conflict = info["conflict"][0].tolist()
        captured = np.flatnonzero(info["captured"][0]).tolist()
        rewards = rew[0].tolist()
        observations, rewards_d, terms, truncs, infos = {}, {}, {}, {}, {}
        for agent in agents:
            i = index[agent]
            observations[agent] = obs[0, i]
            rewards_d[agent] = rewards[i]
            terms[agent] = term0
            truncs[agent] = trunc0
            infos[agent] = {
                "action_mask": masks[i],
                "reward_parts": {n: v[i] for n, v in parts.items()},
                "illegal": illegal[i],
                "conflict": conflict[i],
                "captured": captured,
            }
        if term0 or trunc0:
            self.agents = []
        return observations, rewards_d, terms, truncs, infos

    # ---------------------------------------------------------------- views
    def positions(self) -> dict:
        """{"predator_0": (r, c), ..., "prey_0": (r, c)}; a captured prey keeps its last cell
        (``prey_alive`` says which are live)."""
        return self.core.named_positions(0)

    @property
    def prey_alive(self) -> dict:
        return {n: bool(a) for n, a in zip(self.prey_names, self.core.prey_alive[0])}

    def state(self) -> np.ndarray:
        """Global state: every predator's (row, col), then every prey's (row, col, alive), normalized."""
        c = self.core
        pred = c._rc_norm[c._pred[0]].ravel()
        prey = np.concatenate([c._rc_norm[c._prey[0]], c.prey_alive[0, :, None].astype(np.float32)], axis=1)
        prey[~c.prey_alive[0], :2] = 0.0
        return np.concatenate([pred, prey.ravel()]).astype(np.float32)

    def render(self):
        return _render.render_grid(self.core, 0, self.render_mode, cell=self.cell_size)

    def close(self):
        pass


def _action(agent: str, a, n: int) -> int:
    """`a` as an action index of Discrete(n): an int or numpy integer (or a 0-d or one-element array of one, as a
    policy's output may be), refused otherwise naming the agent (2.5 was played as 2, a list failed in numpy)."""
    arr = np.asarray(a)
    if arr.size == 1 and arr.ndim <= 1 and arr.dtype.kind in "iu":
        v = int(arr.reshape(()))
        if 0 <= v < n:
            return v
    raise ValueError(f"the action of {agent} must be an int in [0, {n}) (Discrete({n})), got {a!r}")


def raw_env(**kwargs) -> PursuitParallelEnv:
    """The unwrapped ParallelEnv (arguments in the module docstring)."""
    return PursuitParallelEnv(**kwargs)


def parallel_env(**kwargs) -> PursuitParallelEnv:
    """The ParallelEnv (arguments in the module docstring)."""
    return PursuitParallelEnv(**kwargs)


def env(**kwargs):
    """The AEC env: ``parallel_to_aec(parallel_env(**kwargs))``."""
    return parallel_to_aec(parallel_env(**kwargs))
