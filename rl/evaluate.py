"""Run a policy for many episodes on the batched core and report the paper's metrics.

- success rate (ASR): the fraction of episodes in which every prey was captured
- mean steps to capture: over the successful episodes
- mean score (ASE): the team's episode return (the rewards of all predators, summed), over all
  episodes; mean success score (ASST): the same over the successful episodes
"""

from __future__ import annotations

import numpy as np

from .core import _DEFAULT, PursuitCore


def run_policy(
    policy,
    n_episodes: int,
    seed: int = 0,
    *,
    rules=None,
    grid_size=10,
    n_predators: int = 3,
    n_prey: int = 1,
    prey_mode: str = "F",
    max_steps=_DEFAULT,
    batch_size: int = 256,
    options: dict | None = None,
) -> dict:
    """Play `n_episodes` episodes of `policy(core, rng) -> (B, P) actions`, `batch_size` at a time.

    Seeded: the core and the policy's Generator derive from `seed`. `options` places agents as in
    ``PursuitCore.reset``. ``max_steps=None`` runs without a step limit (then every episode must
    end by capture; a policy that cannot capture would never return).

    Returns {"episodes", "success_rate", "mean_steps_to_capture", "mean_score",
    "mean_success_score", "steps" (per episode), "success" (per episode), "score" (per episode)}.
    """
    if n_episodes < 1:
        raise ValueError(f"n_episodes must be at least 1, got {n_episodes}")
    seeds = np.random.SeedSequence(seed).spawn(2)
    rng = np.random.default_rng(seeds[1])
    core_rng = np.random.default_rng(seeds[0])  # shared by every batch's core: one stream
    steps, success, score = [], [], []
    remaining = n_episodes
    core = None
    while remaining > 0:
        B = min(batch_size, remaining)
        if core is None or core.B != B:
            core = PursuitCore(
                rules,
                grid_size=grid_size,
                n_predators=n_predators,
                n_prey=n_prey,
                prey_mode=prey_mode,
                batch_size=B,
                max_steps=max_steps,
                seed=core_rng,
            )
        core.reset(options=options)
        ret = np.zeros(B, dtype=np.float64)
        terminated = np.zeros(B, dtype=bool)
        while not core.done.all():
            _, rew, term, _, _ = core.step(policy(core, rng))
            ret += rew.sum(1)
            terminated = term
        steps.append(core.t.copy())
        success.append(terminated.copy())
        score.append(ret)
        remaining -= B
    steps = np.concatenate(steps)
    success = np.concatenate(success)
    score = np.concatenate(score)
    return {
        "episodes": int(n_episodes),
        "success_rate": float(success.mean()),
        "mean_steps_to_capture": float(steps[success].mean()) if success.any() else float("nan"),
        "mean_score": float(score.mean()),
        "mean_success_score": float(score[success].mean()) if success.any() else float("nan"),
        "steps": steps,
        "success": success,
        "score": score,
    }
