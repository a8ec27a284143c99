"""rl: the pursuit game (batched core, PettingZoo and Gymnasium adapters) and its agents.

Importing ``rl`` registers the Gymnasium environment ``"kbs/Pursuit-v0"`` (:mod:`rl.gym_env`).
The game rules come from the knowledge base (``kbs.load().rules``) unless ``rules=`` is given.
"""

import gymnasium as _gym

from .core import PursuitCore

ENV_ID = "kbs/Pursuit-v0"

if ENV_ID not in _gym.registry:
    _gym.register(id=ENV_ID, entry_point="rl.gym_env:PursuitGymEnv")

__all__ = ["PursuitCore", "ENV_ID"]
