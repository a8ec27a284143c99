"""The scripted baselines on the default task, with the rules compiled from the ontologies.

    python examples/baselines.py [--episodes 1000] [--grid 10] [--predators 3]

Prints success rate (ASR), steps to capture, and score for the random policy and the greedy
chase in prey modes F and R, beside the upper bound on what any policy can capture in mode F.
"""

import argparse

import kbs
from rl.evaluate import run_policy
from rl.policies import capture_upper_bound, greedy_chase, random_policy


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--grid", type=int, default=10)
    ap.add_argument("--predators", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rules = kbs.load().rules
    shape = (args.grid, args.grid)
    _, bound = capture_upper_bound(rules, shape, args.predators)
    print(
        f"{args.grid}x{args.grid}, {args.predators} predators, 1 prey, {args.episodes} episodes, "
        f"step limit {rules.step_limit}, actions {list(rules.action_names)}\n"
    )
    print(f"{'policy':<14}{'mode':<6}{'ASR':>8}{'steps to capture':>18}{'ASE (score)':>13}")
    for mode in ("F", "R"):
        for name, pol in (("random", random_policy), ("greedy chase", greedy_chase)):
            m = run_policy(
                pol,
                args.episodes,
                seed=args.seed,
                rules=rules,
                grid_size=shape,
                n_predators=args.predators,
                prey_mode=mode,
            )
            print(
                f"{name:<14}{mode:<6}{m['success_rate']:>8.1%}{m['mean_steps_to_capture']:>18.1f}"
                f"{m['mean_score']:>13.1f}"
            )
        if mode == "F":
            print(f"{'upper bound':<14}{'F':<6}{bound:>8.1%}{'':>18}{'':>13}")


if __name__ == "__main__":
    main()
