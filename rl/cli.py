"""The `kbs train` and `kbs experiment` commands: rl registers them (entry-point group kbs.commands).

Nothing heavy is imported at module level: `kbs --help` loads this module to list the commands.
"""

from __future__ import annotations

import argparse
import os
import sys

from kbs.commands import Command
from kbs.errors import KbsError, exit_code_of

TRAIN_USAGE = """usage: kbs train [--config FILE|PRESET] [--resume NAME] [--seeds N ...] [--KEY VALUE ...]

  --config FILE|PRESET  a TOML file of config keys (examples/paper.toml, examples/strong.toml) or a
                        preset's name (paper, strong); the command line overrides it
  --resume NAME         continue the run RUNS_DIR/NAME from its last checkpoint (its own config)
  --seeds N ...         one run per seed (NAME-sN with --name), trained at once in this process with
                        their gradient steps stacked; each run's numbers are those it trains alone
  --runs-dir DIR        the directory of runs (default: runs); a run's name is one directory name in it

exit codes: 0 ok, 2 bad argument or config, 4 the ontologies are malformed, inconsistent or miss a
term, 5 damaged run or checkpoint, 6 refused (a name or link outside --runs-dir, a model or
checkpoint file that is not weights-only), 7 too big for this machine, 8 something outside kbs is
down (Java for HermiT, a --store endpoint), 9 another process is training the run (or holds
--guide-port), 130 interrupted (a killed run resumes: --resume NAME)
"""


def train_command(argv: list[str], prog: str = "kbs train") -> int:
    # The run's config is a typed dataclass: tyro makes its flags and --help from the docstrings.
    # rl.train imports torch: only when a run starts, so `kbs --help` stays fast.
    import tyro

    from kbs.paths import check_name
    from rl.config import ConfigError, TrainConfig, load_toml, refuse_existing_run

    pre = argparse.ArgumentParser(add_help=False, allow_abbrev=False)  # --seed is a config key, not --seeds
    pre.add_argument("--config")
    pre.add_argument("--resume")
    pre.add_argument("--runs-dir", dest="runs_dir")
    pre.add_argument("--name")
    pre.add_argument("--seeds", type=int, nargs="+")
    known, rest = pre.parse_known_args(argv)
    if "-h" in rest or "--help" in rest:
        print(TRAIN_USAGE)
        tyro.cli(TrainConfig, args=["--help"], prog="kbs train")
        return 0
    cfg = None
    try:
        _refuse_preset_flag(rest)
        _check_seeds(known.seeds)
        if known.seeds and _has_flag(rest, "--seed"):
            raise ConfigError("give --seed N (one run) or --seeds N ... (one run each), not both")
        if known.resume is not None:
            from rl.train import resume_config

            cfg = resume_config(known.resume, known.runs_dir or "runs")
            extra = [a for a in rest if a not in ("--no-progress", "--progress")]
            if known.name is not None:
                extra = ["--name", known.name, *extra]
            if extra:
                raise ConfigError(f"--resume continues a run with its own config; drop {' '.join(extra)}")
            if "--no-progress" in rest:
                cfg.progress = False
        else:
            base = load_toml(known.config) if known.config else TrainConfig()
            if known.runs_dir:
                base.runs_dir = known.runs_dir
            if known.name is not None:  # given, even empty: it must be a directory name
                base.name = check_name(known.name, "run name")
            cfg = tyro.cli(TrainConfig, default=base, args=rest, prog="kbs train")
            if not known.seeds:
                refuse_existing_run(cfg)  # (before rl.train's imports: torch, the kernels, the ontologies)
        from rl.train import format_summary, train

        if known.seeds:
            if known.resume is not None:
                raise ConfigError("--seeds starts new runs; continue each with `kbs train --resume NAME`")
            runs = _train_seeds(cfg, known.seeds)
        else:
            runs = [train(cfg, resume=known.resume is not None)]
    except KbsError as e:
        print(f"error: {e}", file=sys.stderr)
        return exit_code_of(e)
    except KeyboardInterrupt:  # (exit 130) how to go on, for each run that has a directory to go on from
        from rl.config import resume_command
        from rl.train import run_dir

        started = [] if cfg is None else _seed_configs(cfg, known.seeds) if known.seeds else [cfg]
        todo = [resume_command(c) for c in started if (run_dir(c) / "config.toml").exists()]
        if todo:
            print(f"interrupted: continue with `{'`, `'.join(todo)}`", file=sys.stderr)
        return exit_code_of(KeyboardInterrupt())
    print("\n\n".join(format_summary(run) for run in runs))
    return 0


def _refuse_preset_flag(args: list[str]) -> None:
    """``--preset NAME`` would only relabel the run (the config's ``preset`` key records where it came
    from): refused, naming the flag that starts from a preset."""
    from rl.config import ConfigError

    for k, a in enumerate(args):
        if a == "--preset" or a.startswith("--preset="):
            name = a.partition("=")[2] or (
                args[k + 1] if k + 1 < len(args) and not args[k + 1].startswith("-") else "NAME"
            )
            raise ConfigError(
                f"--preset only labels a run; to start from the {name} preset use --config {name} "
                "(its keys, then the command line's)"
            )


def _has_flag(args: list[str], flag: str) -> bool:
    return any(a == flag or a.startswith(flag + "=") for a in args)


def _check_seeds(seeds: list[int] | None) -> None:
    """--seeds: whole numbers >= 0, each once (one run a seed)."""
    from rl.config import ConfigError

    if not seeds:
        return
    bad = [s for s in seeds if s < 0]
    if bad:
        raise ConfigError(f"--seeds must be whole numbers >= 0, got {' '.join(map(str, bad))}")
    if len(set(seeds)) != len(seeds):
        raise ConfigError(f"--seeds lists a seed twice: {' '.join(map(str, seeds))}")


def _seed_configs(cfg, seeds: list[int]) -> list:
    """One config per seed: NAME-sSEED with --name, else each its derived name."""
    import dataclasses

    return [dataclasses.replace(cfg, seed=s, name=f"{cfg.name}-s{s}" if cfg.name else "") for s in seeds]


def _train_seeds(cfg, seeds: list[int]):
    """One run per seed (named NAME-sSEED, or each its derived name), trained at once in this process:
    their gradient steps stacked (rl.train.train_together), each run's numbers those it trains alone.
    The seeds were checked (`_check_seeds`)."""

    from rl.config import refuse_existing_run
    from rl.train import Trainer, preflight, train_together

    cfgs = _seed_configs(cfg, seeds)
    kb = None
    for c in cfgs:  # every run is checked before any is created
        kb = preflight(c, kb)
        refuse_existing_run(c)
    trainers: list = []
    try:
        for c in cfgs:
            trainers.append(Trainer(c))
    except BaseException:  # one failed to start: those built let go of their runs' locks and recorders
        for t in trainers:
            t.close()
        raise
    return train_together(trainers)


EXPERIMENT_USAGE = """usage: kbs experiment [--config FILE|PRESET] [--name NAME] [--seeds N ...] [--modes F R]
                      [--methods baseline adaptable] [--workers N] [--together N] [--runs-dir DIR]
                      [--ray [--address ADDR]]
                      [--convergence [--convergence-episodes N] [--cap STEPS]] [--threshold ASR]
                      [--ablation [--variants V ...]] [TRAIN OVERRIDES ...]

The paper's protocol (default config: the paper preset, examples/paper.toml) with both
methods side by side: baseline (MADRL: PER, no guidance) and
adaptable (Adaptable MADRL: aPER, guided training episodes; the scripted oracle unless
--guidance names another source), for every prey mode (default F and R) and seed (default
0-9). Each run is a recorded `kbs train` run under RUNS_DIR/NAME/; running the same command
again continues a killed experiment. Prints Table III (mean ± 95% CI over seeds, the paper's
figures beside; Welch's t and Mann-Whitney U p-values of adaptable vs baseline per mode; the
adaptable interface's sample-efficiency measures) and writes RUNS_DIR/NAME/results.md,
results.json, report.md, asr.png and steps.png. Any `kbs train` key overrides every run
(`kbs train --help` lists them).

  --config FILE|PRESET  the runs' config: a TOML file or a preset's name (default: paper)
  --name NAME           the experiment's directory under RUNS_DIR (default: experiment; with
                        --ablation: ablation); one directory name
  --seeds N ...         the seeds, one run each per method and mode (default 0-9; --ablation 0-4)
  --modes F R           the prey modes (F: the prey stands still, R: it escapes at random)
  --methods M ...       baseline, adaptable or both (default both)
  --runs-dir DIR        the directory of runs (default: runs)
  --workers N           processes training at once (default: one a core)
  --together N          runs a process trains at once, their gradient steps stacked into one
                        (default 10; each run's numbers are those it trains alone; 1: one by one)
  --ray                 run the groups of runs (one a process above) as Ray tasks: on a local Ray
                        of --workers CPUs, loopback only (needs pip install -e '.[ray]'); the same
                        results as without, and resumable the same way
  --address ADDR        with --ray: join the Ray cluster at ADDR (auto: the one `ray start` made
                        on this machine) instead; --workers then caps the tasks at once (default:
                        every CPU of the cluster). Every node must see RUNS_DIR at the same path
                        (a shared directory) and have kbs installed (README: "On a Ray
                        cluster"); exit code 8 when no cluster answers there
  --convergence         and the convergence test of Fig 6: the trained mode-F models, prey fixed,
                        no step limit (a safety cap), from a fixed and from random starts
                        (convergence.json, convergence.png); mode F is added if missing
  --convergence-episodes N   test episodes per seed and start (default 20)
  --cap STEPS           the convergence test's safety cap on an episode (default 10000)
  --threshold ASR       the test ASR the sample-efficiency measures wait for (default 0.1)
  --ablation            instead: each part of the augmentation alone and the other baselines
                        (rl/experiment.py ABLATION) vs the baseline; default name "ablation",
                        seeds 0-4, the config's prey mode; ablation.md, ablation.json, ablation.png
  --variants V ...      the ablation's variants (default: all of them)

exit codes: 0 ok, 2 bad argument or config, 4 ontologies, 5 a damaged run, 6 refused (a name outside
--runs-dir), 7 too big for this machine, 8 no Ray cluster at --address, 9 another process is
training one of its runs (or holds --guide-port), 130 interrupted (running the same command again continues)"""


def experiment_command(argv: list[str], prog: str = "kbs experiment") -> int:
    import tyro

    from rl.config import ConfigError, TrainConfig, load_toml
    from rl.experiment import (
        ABLATION_SEEDS,
        DEFAULT_MODES,
        DEFAULT_SEEDS,
        METHODS,
        TOGETHER,
        run_ablation,
        run_experiment,
    )

    pre = argparse.ArgumentParser(prog="kbs experiment", add_help=False, allow_abbrev=False)
    pre.add_argument("--config")
    pre.add_argument("--name")
    pre.add_argument("--seeds", type=int, nargs="+")
    pre.add_argument("--modes", nargs="+", default=None)
    pre.add_argument("--methods", nargs="+", default=None)
    pre.add_argument("--workers", type=int, default=None)
    pre.add_argument("--together", type=int, default=None)
    pre.add_argument("--runs-dir", dest="runs_dir")
    pre.add_argument("--convergence", action="store_true")
    pre.add_argument("--convergence-episodes", dest="conv_episodes", type=int, default=None)
    pre.add_argument("--cap", type=int, default=None)
    pre.add_argument("--threshold", type=float, default=None)
    pre.add_argument("--ablation", action="store_true")
    pre.add_argument("--variants", nargs="+", default=None)
    pre.add_argument("--ray", action="store_true")
    pre.add_argument("--address", default=None)
    pre.add_argument("-h", "--help", action="store_true")
    try:
        known, rest = pre.parse_known_args(argv)
    except SystemExit:
        print(EXPERIMENT_USAGE, file=sys.stderr)
        return 2
    if known.help:
        print(EXPERIMENT_USAGE)
        return 0
    try:
        _refuse_preset_flag(rest)
        if _has_flag(rest, "--seed"):
            raise ConfigError(
                "kbs experiment trains one run a seed: give them as --seeds N ... (--seed is kbs train's)"
            )
        base = load_toml(known.config or "paper")  # the paper preset unless --config names another
        if known.runs_dir:
            base.runs_dir = known.runs_dir
        if rest:
            base = tyro.cli(TrainConfig, default=base, args=rest, prog="kbs experiment")
        _check_seeds(known.seeds)
        if known.workers is not None and known.workers < 1:
            raise ConfigError(f"--workers must be at least 1, got {known.workers}")
        workers = known.workers or os.cpu_count() or 1
        if known.address is not None and not known.ray:
            raise ConfigError(f"--address {known.address} joins a Ray cluster: add --ray")
        if known.address is not None and not known.address.strip():
            raise ConfigError("--address needs an address: auto, HOST:PORT or ray://HOST:PORT")
        ray = None
        if known.ray:
            from rl.cluster import RayOptions, import_ray

            import_ray(local=known.address is None)  # before any work: Ray missing is a config error
            ray = RayOptions(known.address, known.workers)
        if known.together is not None and known.together < 1:
            raise ConfigError(f"--together must be at least 1, got {known.together}")
        together = TOGETHER if known.together is None else known.together
        if known.conv_episodes is not None and known.conv_episodes < 1:
            raise ConfigError(f"--convergence-episodes must be at least 1, got {known.conv_episodes}")
        if known.cap is not None and known.cap < 1:
            raise ConfigError(f"--cap must be at least 1 step, got {known.cap}")
        if known.threshold is not None and not 0.0 < known.threshold <= 1.0:
            raise ConfigError(f"--threshold must be in (0, 1], got {known.threshold}")
        if known.ablation and known.convergence:
            raise ConfigError("--ablation and --convergence are separate experiments: run them one at a time")
        # a flag of the other kind of experiment would be ignored, the runs not what was asked (as --address
        # without --ray above)
        ignored = (
            ("--variants", known.variants, not known.ablation, "is the ablation's: add --ablation"),
            (
                "--convergence-episodes",
                known.conv_episodes,
                not known.convergence,
                "is the convergence test's: add --convergence",
            ),
            ("--cap", known.cap, not known.convergence, "is the convergence test's: add --convergence"),
            ("--methods", known.methods, known.ablation, "is not the ablation's: its variants are --variants"),
            (
                "--threshold",
                known.threshold,
                known.ablation,
                "is not the ablation's: it has no sample efficiency",
            ),
        )
        for flag, value, idle, why in ignored:
            if value is not None and idle:
                raise ConfigError(f"{flag} {why} (it would be ignored here)")
        if known.ablation:
            out = run_ablation(
                base,
                "ablation" if known.name is None else known.name,  # given, even empty: a directory name
                known.seeds or ABLATION_SEEDS,
                known.modes or [base.prey_mode],
                known.variants,
                workers=workers,
                together=together,
                ray=ray,
            )
        else:
            out = run_experiment(
                base,
                "experiment" if known.name is None else known.name,
                known.seeds or DEFAULT_SEEDS,
                known.modes or DEFAULT_MODES,
                known.methods or list(METHODS),
                workers=workers,
                convergence=known.convergence,
                convergence_episodes=known.conv_episodes,
                cap=known.cap,
                threshold=known.threshold,
                together=together,
                ray=ray,
            )
    except KbsError as e:
        print(f"error: {e}", file=sys.stderr)
        return exit_code_of(e)
    print()
    print(out["text"])
    files = ["results.md", "results.json"] if not known.ablation else ["ablation.md", "ablation.json"]
    files += ["report.md"] + [p.name for p in out.get("images", [out["plot"]]) if p]
    print(f"written to {out['dir']}/: {', '.join(files)}")
    return 0


TRAIN = Command("train", "train predators under the paper's protocol", train_command)
EXPERIMENT = Command("experiment", "both methods side by side over seeds and modes", experiment_command)
