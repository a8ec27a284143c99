"""The convergence test of the paper (Fig 6): trained predators, a fixed prey, no step limit.

The paper tests "the 11th episode with a non-limited number of steps" after training, with the
prey standing still (prey mode F), once from a fixed and once from random initial locations, and
reports the steps to capture of both methods: 350 vs 42 (8.33x) from the fixed start, 887 vs 220
(4.03x) from random starts. `kbs experiment --convergence` does this:

- **Which models.** The experiment's own mode-F runs (`baseline-F-sK`, `adaptable-F-sK`), each
  trained under the experiment's protocol (random starts unless the experiment is run with
  ``--fixed-start``); the trained ``model.pt`` of each is loaded weights-only
  (`rl.train.load_safe`), rebuilt with `rl.train.build_agent` and played here. No dedicated runs
  are trained: the paper trains "with the above Configuration settings" for both methods, which
  is what the experiment's runs are, and a second set of 20 runs would double the time.
- **No step limit.** A `rl.core.PursuitCore` with ``max_steps = cap`` (10,000 by default): a
  safety cap, not the game's 100-step limit; an episode that reaches it is counted as *capped*
  and reported as such (its steps enter the mean as the cap, a lower bound of its true length).
- **Fixed start.** A run trained with ``fixed_start`` is tested from its own placement
  (``fixed_start.json``). Otherwise one placement per seed is drawn from
  ``numpy.random.default_rng([seed, 0x6669])``, the same for both methods of a seed: the prey on a
  cell where a fixed prey can be captured at all (`rl.policies.capture_upper_bound`: on a 10x10
  grid with 3 predators, the 36 boundary cells; an interior prey needs 4 blockers, and every
  episode would end at the cap whatever the method), the predators on distinct other cells. The
  placement is stated in the results.
- **Random starts.** Every episode draws a new placement (``default_rng([seed, 0x7261])``, the
  same placements for both methods of a seed): the prey uniformly on a capturable cell, the
  predators uniformly on the other cells.
- **Episodes.** ``episodes`` test episodes per seed and placement (20 by default), played as one
  batch at the run's ``test_epsilon`` (its exploration draws from ``default_rng([seed, 0x6163])``),
  so a test is deterministic. A predator's salient-cell inputs (a model trained with
  ``salient_tokens``) are zeros, as in every test episode: no guide marks cells here.
- **What is reported.** Per run and placement: the mean steps over the episodes (capped ones at the
  cap), the mean over captured episodes only, how many reached the cap. Per method: the mean over
  seeds with a 95% t interval; the ratio baseline / adaptable of the means over seeds, with a
  percentile bootstrap interval (`rl.stats.bootstrap_ratio`: the seeds of each method resampled),
  beside the paper's 8.33x and 4.03x.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from kbs.ontology import ontology_files_in

CAP = 10_000  #: the safety cap on an episode's steps ("no step limit")
EPISODES = 20  #: test episodes per seed and placement
PAPER_FIG6 = {
    "fixed": {"baseline": 350, "adaptable": 42, "ratio": 8.33},
    "random": {"baseline": 887, "adaptable": 220, "ratio": 4.03},
}


def capturable_cells(rules, shape, n_predators: int) -> list[tuple[int, int]]:
    """The cells where a prey that stands still can be captured by n_predators (row-major order)."""
    from .policies import capture_upper_bound

    ok, _ = capture_upper_bound(rules, shape, n_predators, max_steps=0)
    return [(int(r), int(c)) for r, c in np.argwhere(ok)]


def _draw(rng, cells, shape, n_pred: int, n_prey: int):
    """One placement: n_prey distinct prey cells among `cells`, n_pred distinct predator cells among the rest."""
    H, W = shape
    prey = [cells[i] for i in rng.choice(len(cells), size=n_prey, replace=False)]
    taken = {r * W + c for r, c in prey}
    rest = np.array([i for i in range(H * W) if i not in taken])
    pred = [(int(i) // W, int(i) % W) for i in rng.choice(rest, size=n_pred, replace=False)]
    return {"predators": pred, "prey": prey}


def fixed_placement(cfg, rules, d: Path) -> tuple[dict, str]:
    """The fixed start of the test of run directory `d` and where it comes from."""
    f = d / "fixed_start.json"
    if cfg.fixed_start and f.exists():
        p = json.loads(f.read_text())
        return {k: [tuple(c) for c in p[k]] for k in ("predators", "prey")}, "the run's own fixed_start.json"
    cells = capturable_cells(rules, cfg.shape, cfg.n_predators)
    rng = np.random.default_rng([cfg.seed, 0x6669])
    return (
        _draw(rng, cells, cfg.shape, cfg.n_predators, cfg.n_prey),
        f"drawn for seed {cfg.seed} (default_rng([seed, 0x6669]); prey on a capturable cell)",
    )


def load_model(d: Path):
    """(cfg, rules, agent) of the finished run in directory d: its config.toml, the rules it trained on (the
    configured ontologies if their hash is the run's, else the run's own copy) and its model.pt, loaded weights-only."""
    import kbs

    from .config import ConfigError, load_toml
    from .train import build_agent, load_safe

    cfg = load_toml(d / "config.toml")
    if not (d / "model.pt").is_file():
        raise ConfigError(f"{d}: no trained model.pt (the run has not finished)")
    # the configured ontologies (compiled once, cached) when they are the ones the run trained on, else its copy
    rules = kbs.load(cfg.ontologies or None).rules
    meta = d / "ontology.json"
    trained_on = json.loads(meta.read_text()).get("hash") if meta.exists() else rules.ontology_hash
    copies = d / "ontologies"
    if trained_on != rules.ontology_hash and ontology_files_in(copies):
        rules = kbs.load(copies).rules
    agent = build_agent(cfg, _fixed_prey_core(cfg, rules))
    agent.load_state_dict(load_safe(d / "model.pt", "model")["agent"])
    return cfg, rules, agent


def _fixed_prey_core(cfg, rules, **kw):
    """The run's task with the prey fixed (mode F), as a PursuitCore."""
    from .core import PursuitCore

    return PursuitCore(
        rules,
        grid_size=cfg.shape,
        n_predators=cfg.n_predators,
        n_prey=cfg.n_prey,
        prey_mode="F",
        prey_neighbours=cfg.prey_neighbours,
        **kw,
    )


def play(cfg, rules, agent, options, n: int, cap: int, place_seed, act_seed) -> dict:
    """n test episodes of `agent` at once (prey mode F, step cap `cap`, the run's test_epsilon), placed by
    `options` (as PursuitCore.reset takes them). Per episode: steps, captured (bool), capped (bool)."""

    core = _fixed_prey_core(cfg, rules, batch_size=n, max_steps=cap, seed=np.random.default_rng(place_seed))
    rng = np.random.default_rng(act_seed)
    obs, info = core.reset(options=options)
    mask = info["action_mask"]
    S = cfg.salient_inputs
    while not core.done.all():
        x = obs if not S else np.concatenate([obs, np.zeros(obs.shape[:2] + (3 * S,), obs.dtype)], axis=-1)
        actions, _, _ = agent.act(x, mask, cfg.test_epsilon, rng)
        obs, _, _, _, info = core.step(actions)
        mask = info["action_mask"]
    captured = ~core.prey_alive.any(1)
    steps = core.t.copy()
    return {
        "steps": [int(s) for s in steps],
        "captured": [bool(c) for c in captured],
        "capped": [bool(not c and s >= cap) for c, s in zip(captured, steps)],
    }


def _per_placement(res: dict, cap: int) -> dict:
    steps, cap_ = np.array(res["steps"]), np.array(res["captured"])
    return {
        **res,
        "mean_steps": float(steps.mean()),  # capped episodes count as the cap: a lower bound
        "mean_steps_captured": float(steps[cap_].mean()) if cap_.any() else None,
        "n_capped": int(np.sum(res["capped"])),
        "n_captured": int(cap_.sum()),
        "episodes": len(steps),
    }


def evaluate_run(d: Path, episodes: int = EPISODES, cap: int = CAP) -> dict:
    """The convergence test of one finished run (see the module docstring)."""
    cfg, rules, agent = load_model(d)
    fixed, source = fixed_placement(cfg, rules, d)
    cells = capturable_cells(rules, cfg.shape, cfg.n_predators)
    rng = np.random.default_rng([cfg.seed, 0x7261])
    prey = np.array([[cells[i] for i in rng.choice(len(cells), cfg.n_prey, replace=False)] for _ in range(episodes)])
    out = {"run": d.name, "seed": cfg.seed, "cap": cap, "test_epsilon": cfg.test_epsilon}
    out["fixed"] = _per_placement(
        play(cfg, rules, agent, fixed, episodes, cap, [cfg.seed, 0x6670], [cfg.seed, 0x6163]), cap
    )
    out["fixed"]["placement"] = {k: [list(c) for c in v] for k, v in fixed.items()}
    out["fixed"]["placement_source"] = source
    out["random"] = _per_placement(
        play(cfg, rules, agent, {"prey": prey}, episodes, cap, [cfg.seed, 0x7261], [cfg.seed, 0x6163]), cap
    )
    out["random"]["placement_source"] = (
        "every episode its own: prey on a capturable cell, predators at random (default_rng([seed, 0x7261]))"
    )
    return out


def summarize(per_run: list[dict], methods=("baseline", "adaptable"), mode: str = "F") -> dict:
    """Per placement: each method's per-seed mean steps, their mean with a 95% t interval, the capped
    episodes, and the ratio baseline / adaptable with its bootstrap interval, beside the paper's."""
    from .stats import bootstrap_ratio, mean_ci

    out: dict = {}
    for place in ("fixed", "random"):
        row: dict = {"paper": PAPER_FIG6[place]}
        for m in methods:
            mine = sorted((r for r in per_run if r["run"].startswith(f"{m}-{mode}-")), key=lambda r: r["seed"])
            vals = [r[place]["mean_steps"] for r in mine]
            row[m] = {
                "per_seed": {str(r["seed"]): r[place]["mean_steps"] for r in mine},
                "steps": mean_ci(vals),
                "capped": sum(r[place]["n_capped"] for r in mine),
                "episodes": sum(r[place]["episodes"] for r in mine),
            }
        if "baseline" in row and "adaptable" in row:
            row["ratio"] = bootstrap_ratio(
                row["baseline"]["per_seed"].values(), row["adaptable"]["per_seed"].values(), seed=0x6236
            )
        out[place] = row
    return out
