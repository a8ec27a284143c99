"""Independent DQN in RLlib on the kbs pursuit game: one RLlib DQN module per predator.

    pip install -e '.[ray]'
    python examples/rllib_independent_dqn.py --iterations 2           # a quick look (about a minute)
    python examples/rllib_independent_dqn.py --iterations 60 --grid-size 5 --prey-mode F

What it shows: the game plugs into RLlib as it is. The env is `rl.pursuit`'s PettingZoo
ParallelEnv (every rule from the knowledge base) behind RLlib's ``ParallelPettingZooEnv``, each
predator's KBS action mask moved into its observation (`rl.rllib_env.make_env`); each predator
is its own RLlib module (``predator_0`` -> module ``predator_0``: independent learners, as
`kbs train`'s IDQN), a DQN whose illegal actions get Q = -inf (`rl.rllib_env.MaskedDQNTorchRLModule`).
Per training iteration it prints the environment steps so far, the mean episode return of the
predators and the mean episode length (an episode shorter than --max-steps ended in a capture);
after training, N greedy test episodes: the capture rate, and the illegal actions the modules chose
(0: the masks are honoured). This is RLlib's DQN (its replay, its schedules), not a reproduction of
`kbs train`'s numbers.

Ray runs locally (loopback only, no dashboard) on --num-cpus CPUs; its files go to /tmp/ray.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--iterations", type=int, default=20, help="RLlib training iterations (default 20)")
    p.add_argument("--grid-size", type=int, default=5)
    p.add_argument("--predators", type=int, default=3)
    p.add_argument("--prey-mode", default="R", help="F (fixed) or R (random escape)")
    p.add_argument("--max-steps", type=int, default=50)
    p.add_argument("--steps-per-iteration", type=int, default=500, help="env steps sampled per iteration")
    p.add_argument("--test-episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--num-cpus", type=int, default=2)
    args = p.parse_args(argv)

    import torch

    from rl.cluster import LOCAL_OBJECT_STORE_BYTES, import_ray
    from rl.config import ConfigError

    torch.set_num_threads(1)
    try:
        ray = import_ray(local=True)  # the Ray started below listens on the loopback address only
    except ConfigError:
        print("error: examples/rllib_independent_dqn.py needs Ray: pip install -e '.[ray]'", file=sys.stderr)
        return 2
    from ray.rllib.algorithms.dqn import DQNConfig
    from ray.rllib.core.columns import Columns
    from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec
    from ray.tune.registry import register_env

    from rl.pursuit import PursuitParallelEnv
    from rl.rllib_env import MASK, OBS, MaskedDQNTorchRLModule, MaskedObservations, make_env

    env_config = {
        "grid_size": args.grid_size,
        "n_predators": args.predators,
        "prey_mode": args.prey_mode,
        "max_steps": args.max_steps,
    }
    ray.init(num_cpus=args.num_cpus, include_dashboard=False, object_store_memory=LOCAL_OBJECT_STORE_BYTES)
    register_env("kbs_pursuit", make_env)
    predators = [f"predator_{i}" for i in range(args.predators)]
    config = (
        DQNConfig()
        .environment("kbs_pursuit", env_config=env_config)
        .env_runners(num_env_runners=0)  # sample in the driver: the game is cheap, processes are not
        .multi_agent(policies=set(predators), policy_mapping_fn=lambda agent_id, *a, **kw: agent_id)
        .rl_module(
            rl_module_spec=MultiRLModuleSpec(
                rl_module_specs={a: RLModuleSpec(module_class=MaskedDQNTorchRLModule) for a in predators}
            ),
        )
        .training(
            lr=5e-4,
            train_batch_size=64,
            replay_buffer_config={"type": "MultiAgentEpisodeReplayBuffer", "capacity": 50_000},
            num_steps_sampled_before_learning_starts=500,
            target_network_update_freq=500,
            epsilon=[(0, 1.0), (args.iterations * args.steps_per_iteration // 2, 0.05)],
            double_q=True,
            dueling=False,
            n_step=1,
        )
        .reporting(min_sample_timesteps_per_iteration=args.steps_per_iteration)
        .debugging(seed=args.seed)
    )
    algo = config.build_algo()
    try:
        for i in range(1, args.iterations + 1):
            result = algo.train()
            runners = result.get("env_runners", {})
            print(
                f"iteration {i}: {result.get('num_env_steps_sampled_lifetime', '?')} env steps, "
                f"mean episode return {runners.get('episode_return_mean', float('nan')):.2f}, "
                f"mean episode length {runners.get('episode_len_mean', float('nan')):.1f}"
            )
        modules = {a: algo.get_module(a) for a in predators}
        env = MaskedObservations(PursuitParallelEnv(**env_config))
        captures = illegal = 0
        for episode in range(args.test_episodes):
            obs, _ = env.reset(seed=10_000 + episode)
            done = False
            while not done:
                actions = {}
                for a, o in obs.items():
                    batch = {Columns.OBS: {k: torch.as_tensor(np.asarray(o[k]))[None] for k in (OBS, MASK)}}
                    with torch.no_grad():
                        actions[a] = int(modules[a].forward_inference(batch)[Columns.ACTIONS][0])
                obs, _, terms, truncs, infos = env.step(actions)
                illegal += sum(bool(info["illegal"]) for info in infos.values())
                done = all(terms.values()) or all(truncs.values())
                captures += int(all(terms.values()) and bool(terms))
        print(
            f"test: {args.test_episodes} greedy episodes, {captures} captures "
            f"({captures / args.test_episodes:.0%}), {illegal} illegal actions chosen"
        )
    finally:
        algo.stop()
        ray.shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
