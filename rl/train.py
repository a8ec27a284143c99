"""Training under the paper's protocol: `kbs train` runs `train(config)`.

Reads top to bottom: the knowledge base compiles the rules, the environments, the agent and the
replay are built, then for every epoch the first `train_episodes` episodes train (epsilon-greedy
over the KBS's legal actions, one gradient step per environment step) and the rest test greedily
without learning, as one batch of grids. Every epoch ends with its metrics and a checkpoint, so
`kbs train --resume NAME` after a kill continues where the last epoch ended and finishes with the
same numbers as a run that was never interrupted.

Metrics (paper, section V), over the test episodes of an epoch:
- ASR: the fraction of test episodes in which every prey was captured;
- ASST: the mean score of the successful test episodes;
- ASE: the mean score of all test episodes;
where an episode's score is the team's return (the rewards of all predators, summed), plus the
steps to capture and the mean of each named reward component.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
import math
import os
import pickle
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

import kbs
from kbs.errors import DamagedRunError, RefusedError
from kbs.paths import child_dir

from .config import (
    ConfigError,
    TrainConfig,
    check_disk,
    check_memory,
    load_toml,
    refuse_existing_run,
    resume_command,
    to_toml,
)
from .core import PursuitCore

if TYPE_CHECKING:
    from kbs.records.runlock import RunLock

PAPER_TABLE_III = {
    "MADRL (baseline)": {"ASR": 0.179, "ASST": -321.77, "ASE": -1043.84},
    "Adaptable MADRL": {"ASR": 0.3035, "ASST": -353.732, "ASE": -840.10},
}


@dataclass
class Run:
    """Where a run lives and what it produced."""

    dir: Path
    config: TrainConfig
    epochs: list[dict]  #: one metrics row per finished epoch
    summary: dict  #: the overall metrics


def run_dir(cfg: TrainConfig) -> Path:
    """runs_dir/NAME, refused (kbs.paths.child_dir) unless NAME is one directory name that resolves inside runs_dir."""
    return child_dir(cfg.runs_dir, cfg.run_name(), "run name")


def set_threads(n: int) -> None:
    """Torch's intra-op threads, and its inter-op threads while torch still allows setting them (only
    before its first inter-op parallel work, once a process)."""
    torch.set_num_threads(int(n))
    try:
        torch.set_num_interop_threads(int(n))
    except RuntimeError:
        pass


def model_path(cfg: TrainConfig) -> Path:
    """The model `init_from` names: runs_dir/NAME/model.pt of a run NAME, or the path of a .pt file."""
    source = cfg.init_from
    p = Path(source)
    if source.endswith(".pt") and p.is_file():
        return p
    if source.endswith(".pt") and not (Path(cfg.runs_dir) / source / "model.pt").is_file():  # a model's path
        raise ConfigError(
            f"--init-from {source}: no such model file (give the path of a model.pt file, or the name of a "
            f"finished run in {cfg.runs_dir})"
        )
    d = child_dir(cfg.runs_dir, source, "--init-from run name")
    if not (d / "model.pt").is_file():
        raise ConfigError(
            f"--init-from {source}: no trained model {d / 'model.pt'} (give the name of a finished run "
            f"in {cfg.runs_dir}, or the path of a model.pt file)"
        )
    return d / "model.pt"


def preflight(cfg: TrainConfig, kb=None):
    """Every check a run's start makes before it allocates or writes anything: the config, the run's
    directory name, the rules it needs, its memory estimate, the model it starts from. Returns the kb."""
    cfg.validate()
    run_dir(cfg)
    kb = kb or kbs.load(cfg.ontologies or None)
    rules = kb.rules
    if cfg.prey_mode not in rules.prey_modes:
        raise ConfigError(
            f"prey_mode {cfg.prey_mode!r} is not a prey mode of the ontologies ({sorted(rules.prey_modes)})"
        )
    if rules.n_actions < 1:
        raise ConfigError("the ontologies define no actions: a predator could not act")
    if cfg.agent == "joint" and rules.n_actions**cfg.n_predators > 4096:
        raise ConfigError(
            f"the joint-policy baseline has {rules.n_actions}^{cfg.n_predators} joint actions; "
            "it is meant for small n (at most 4096 joint actions)"
        )
    check_memory(cfg, rules.n_actions, len(rules.neighbour_offsets))
    check_disk(cfg, rules.n_actions, len(rules.neighbour_offsets), rules.step_limit, run_dir(cfg))
    if cfg.init_from:
        model_path(cfg)
    return kb


# --- checkpoint.pt and model.pt hold only tensors and plain containers, so they load with
# torch.load(weights_only=True): nothing in a file a user is handed can run code. numpy arrays and
# scalars (the replay, RNG-free buffers) are stored as tensors in a one-key dict and restored bit for bit.
_NDARRAY, _NPSCALAR = "__ndarray__", "__numpy_scalar__"


def _to_safe(obj):
    if isinstance(obj, np.ndarray):
        return {_NDARRAY: torch.from_numpy(np.array(obj, copy=True, order="C"))}
    if isinstance(obj, np.generic):
        return {_NPSCALAR: torch.from_numpy(np.array(obj))}
    if isinstance(obj, dict):
        return {k: _to_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_to_safe(v) for v in obj)
    if obj is None or isinstance(obj, (bool, int, float, str, torch.Tensor)):
        return obj
    raise TypeError(f"cannot store a {type(obj).__name__} in a weights-only file")


def _from_safe(obj):
    if isinstance(obj, dict):
        if len(obj) == 1 and _NDARRAY in obj:
            return obj[_NDARRAY].numpy()
        if len(obj) == 1 and _NPSCALAR in obj:
            return obj[_NPSCALAR].numpy()[()]
        return {k: _from_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_from_safe(v) for v in obj)
    return obj


def load_safe(path: Path, what: str) -> dict:
    """A checkpoint.pt or model.pt, loaded with weights_only=True. RefusedError when the file holds
    anything but tensors and plain containers (a pickle that could run code), DamagedRunError when it
    is truncated or unreadable; both name the file."""
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        first = str(e).strip().splitlines()[-1] if str(e).strip() else ""
        raise RefusedError(
            f"{path}: refused to load this {what}: it is not a weights-only torch file (it holds Python objects "
            f"that loading would have to construct, which can run code; {first[:160]}). kbs writes and loads only "
            "tensors and plain containers: use a file kbs wrote, or retrain"
        ) from None
    except (RuntimeError, EOFError, OSError, ValueError) as e:
        raise DamagedRunError(
            f"{path}: cannot read this {what}, it is damaged or truncated ({str(e).splitlines()[0][:160] if str(e) else type(e).__name__}); "
            "a checkpoint is rewritten every epoch: start the run again, or restore the file; "
            f"`kbs runs check {Path(path).parent.name} --runs-dir {Path(path).parent.parent}` shows what else the run holds"
        ) from None
    if not isinstance(obj, dict):
        raise DamagedRunError(f"{path}: not a kbs {what} (it holds a {type(obj).__name__}, not a dict)")
    return _from_safe(obj)


def _rng_states(rngs: dict[str, np.random.Generator]) -> dict:
    return {k: g.bit_generator.state for k, g in rngs.items()}


def _set_rng_states(rngs: dict[str, np.random.Generator], states: dict) -> None:
    for k, g in rngs.items():
        g.bit_generator.state = states[k]


def _atomic_save(obj, path: Path, what: str = "", intact: str = "") -> None:
    """Write `obj` to `path` through a temporary file renamed over it: a kill during the save leaves the
    previous file intact. A save the disk has no room for leaves no half-written temporary behind and
    raises DiskFullError (``what``/``intact`` word it), not torch's zip writer's 'unexpected pos'."""
    from kbs.diskspace import DiskFullError, disk_full_message, is_disk_full

    tmp = path.with_suffix(path.suffix + ".tmp")
    try:
        torch.save(_to_safe(obj), tmp)  # weights-only: see _to_safe
        os.replace(tmp, path)
    except (OSError, RuntimeError) as e:
        full = is_disk_full(e, path)  # before the temporary goes: its bytes are what filled the disk
        tmp.unlink(missing_ok=True)
        if full:
            raise DiskFullError(disk_full_message(path.parent, what or path.name, intact)) from None
        raise
    except BaseException:  # Ctrl-C during the save
        tmp.unlink(missing_ok=True)
        raise


def _json_line(row: dict) -> str:
    """One JSONL line of a metrics row. A measure with nothing to measure (ASST and steps to capture
    of an epoch without a success, the loss before learning starts) is NaN in memory and null in
    the file: NaN is not JSON, and other JSON readers refuse it."""
    clean = {k: None if isinstance(v, float) and math.isnan(v) else v for k, v in row.items()}
    return json.dumps(clean, allow_nan=False) + "\n"


class _Writer:
    """Metrics files (CSV + JSONL per epoch, JSONL per episode) and TensorBoard scalars."""

    def __init__(self, d: Path, tensorboard: bool):
        self.d = d
        self.tb = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.tb = SummaryWriter(str(d / "tb"))
            except ImportError:  # tensorboard is optional; the CSV/JSONL metrics are always written
                self.tb = None

    def rewrite(self, epochs: list[dict], episodes: list[dict]) -> None:
        """Files hold exactly what the checkpoint holds (a resumed run drops a half-written epoch)."""
        with open(self.d / "metrics.jsonl", "w") as f:
            for row in epochs:
                f.write(_json_line(row))
        self._csv(epochs)
        with open(self.d / "episodes.jsonl", "w") as f:
            for row in episodes:
                f.write(_json_line(row))

    def _csv(self, epochs):
        if not epochs:
            return
        keys = list(epochs[0].keys())
        with open(self.d / "metrics.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=keys)
            w.writeheader()
            for row in epochs:
                w.writerow(row)

    def epoch(self, row: dict, epochs: list[dict]) -> None:
        with open(self.d / "metrics.jsonl", "a") as f:
            f.write(_json_line(row))
        self._csv(epochs)
        if self.tb:
            e = row["epoch"]
            for k in ("ASR", "ASST", "ASE", "steps_to_capture", "train_score", "epsilon", "steps_per_s"):
                v = row.get(k)
                if v is not None and not (isinstance(v, float) and math.isnan(v)):
                    self.tb.add_scalar(f"charts/{k}", v, e)
            for k, v in row.items():
                if k.startswith("part_"):
                    self.tb.add_scalar(f"charts/{k}", v, e)
            if row.get("loss") is not None and not math.isnan(row["loss"]):
                self.tb.add_scalar("losses/td_loss", row["loss"], e)
                self.tb.add_scalar("losses/q_mean", row["q_mean"], e)
            for i, s in enumerate(row.get("predator_train_return", [])):
                self.tb.add_scalar(f"predator_{i}/train_return", s, e)
            self.tb.flush()

    def episodes(self, rows: list[dict]) -> None:
        with open(self.d / "episodes.jsonl", "a") as f:
            for row in rows:
                f.write(_json_line(row))

    def close(self):
        if self.tb:
            self.tb.close()


def build_agent(cfg: TrainConfig, core: PursuitCore):
    from .agents import IndependentDQN, JointDQN
    from .tokens import TokenLayout

    common = dict(
        lr=cfg.lr or None,
        optimizer=cfg.optimizer,
        target_update=cfg.target_update,
        double=cfg.double,
        loss=cfg.loss,
        seed=cfg.seed,
    )
    if cfg.agent == "joint":
        return JointDQN(core.P, core.obs_dim, core.A, hidden=cfg.hidden, **common)
    S = cfg.salient_inputs  # salient-cell slots appended by the trainer (Trainer._observe)
    layout = TokenLayout.for_core(core, n_salient=S) if cfg.network == "attention" else None
    return IndependentDQN(
        core.P, core.obs_dim + 3 * S, core.A, network=cfg.network, layout=layout, hidden=cfg.hidden, **common
    )


def build_replay(cfg: TrainConfig, core: PursuitCore, seed):
    from .replay import MultiAgentReplay

    per_episode = cfg.max_steps or core.max_steps or 100
    total_updates = max(1, cfg.epochs * cfg.train_episodes * per_episode * cfg.gradient_steps // cfg.train_freq)
    joint = cfg.agent == "joint"
    return MultiAgentReplay(
        1 if joint else core.P,
        cfg.replay_size,
        core.obs_dim + 3 * cfg.salient_inputs,
        core.A**core.P if joint else core.A,
        kind=cfg.replay,
        omega=cfg.omega,
        beta_start=cfg.beta_start,
        beta_end=cfg.beta_end,
        beta_steps=total_updates,
        n_step=cfg.n_step,
        gamma=cfg.gamma,
        shared=cfg.share_experience,
        seed=seed,
        guidance_boost=cfg.guidance_boost,
        **({"aper_variant": cfg.aper_variant} if cfg.replay == "aper" else {}),
    )


def _epsilon(cfg: TrainConfig, step: int) -> float:
    if cfg.eps_steps <= 0:
        return cfg.eps_end
    frac = min(1.0, step / cfg.eps_steps)
    return cfg.eps_start + frac * (cfg.eps_end - cfg.eps_start)


def _training_steps(cfg: TrainConfig, max_steps: int) -> int:
    """The environment steps of a run's training episodes, if every episode ran to its step limit."""
    return max(1, cfg.epochs * cfg.train_episodes * max_steps)


def _guide_explore(cfg: TrainConfig, step: int, max_steps: int) -> float:
    """Guided exploration's probability at a training step (its own linear schedule, independent of epsilon)."""
    if not cfg.guided_exploration:
        return 0.0
    n = cfg.guide_explore_steps or _training_steps(cfg, max_steps)
    frac = min(1.0, step / n)
    return cfg.guide_explore_start + frac * (cfg.guide_explore_end - cfg.guide_explore_start)


@dataclass(frozen=True)
class ActRequest:
    """A trainer's request for its agent's Q-values of observations (B, P, D) (:meth:`Trainer._act`)."""

    obs: np.ndarray


@dataclass(frozen=True)
class GradientStep:
    """A trainer's request for one gradient step on a batch of ``batch_size`` from its replay (:meth:`Trainer._learn`)."""

    batch_size: int


def gradient_step(agent, replay, batch_size: int) -> dict:
    """One gradient step of a run: a batch sampled from its replay, the agent's update on it, then the
    batch's priorities from the update's TD errors (prioritized replay). The update's result.
    (:func:`train_together` does the same for several runs at once.)"""
    batch = replay.sample(batch_size)
    out = agent.update(batch)
    if replay.kind != "uniform":
        replay.update_priorities(batch["index"], out["td_abs"])
    return out


class Trainer:
    """One run: build everything, then `run()` the epochs; resumable from its checkpoint."""

    def __init__(self, cfg: TrainConfig, *, resume: bool = False, log=print):
        self.cfg = cfg.validate()
        set_threads(cfg.threads)  # before any torch work
        self.log = log
        self.dir = run_dir(cfg)
        self.kb = preflight(cfg)  # nothing is allocated or written before every check passed
        rules = self.kb.rules
        seeds = np.random.SeedSequence(cfg.seed).spawn(6)
        self.rngs = {
            "train_env": np.random.default_rng(seeds[0]),
            "test_env": np.random.default_rng(seeds[1]),
            "act": np.random.default_rng(seeds[2]),
            "start": np.random.default_rng(seeds[4]),
            "test_act": np.random.default_rng(seeds[5]),
            "guide": np.random.default_rng([cfg.seed, 0x6775]),  # the guidance source's own
            "steer": np.random.default_rng([cfg.seed, 0x7374]),
        }  # guided exploration
        max_steps = cfg.max_steps or None
        kw = dict(
            grid_size=cfg.shape,
            n_predators=cfg.n_predators,
            n_prey=cfg.n_prey,
            prey_mode=cfg.prey_mode,
            prey_neighbours=cfg.prey_neighbours,
        )
        if max_steps is not None:
            kw["max_steps"] = max_steps
        self.train_env = PursuitCore(rules, batch_size=cfg.parallel_envs, seed=self.rngs["train_env"], **kw)
        self.test_env = PursuitCore(rules, batch_size=max(1, cfg.test_episodes), seed=self.rngs["test_env"], **kw)
        self.options = self._fixed_start() if cfg.fixed_start else None
        from .guidance import make_source

        try:
            self.guidance = make_source(
                cfg.guidance, rules, cfg.shape, seed=cfg.seed, rate=cfg.guidance_rate, rng=self.rngs["guide"]
            )
        except (ValueError, FileNotFoundError) as e:
            raise ConfigError(f"guidance: {e}") from None
        self.guided = cfg.guidance != "none"
        if self.guided:
            from .guidance import Steering

            self.steering = Steering(rules, cfg.shape)
        # a live source (the guidance page, issue 11) starts with the trainer and hears the loop
        self._guide_hook = getattr(self.guidance, "hook", None)
        if hasattr(self.guidance, "attach"):
            self.guidance.attach(self)
        torch.manual_seed(cfg.seed)
        self.agent = build_agent(cfg, self.train_env)
        self.replay = build_replay(cfg, self.train_env, seeds[3])
        self.joint = cfg.agent == "joint"
        self.epochs: list[dict] = []
        self.episode_rows: list[dict] = []
        self.global_step = 0
        self.start_epoch = 0
        self.recorder = None
        self._recorder_closed = False
        self._lock: RunLock | None = None  # runs/NAME/train.lock, held from before the first write to the end
        self._near, self._epoch_t0 = 0, time.perf_counter()  # this epoch's training steps near a prey, its start
        self.recording: dict = {}  # what recording cost (seconds in the loop, in the recorder, at close)
        self._guidance_rows: list[str] = []  # guidance.jsonl lines not yet written (_log_guidance)
        try:
            if resume:
                self._resume()
            else:
                self._create()
        except BaseException:  # refused or failed after the lock, the recorder or the page were taken
            self.close()
            raise
        self._episodes_begun = len(self.episode_rows)  # episodes are numbered 1.. across the run
        self._epoch = self.start_epoch
        self._checkpointed = self.start_epoch  # the epochs the run's checkpoint.pt holds

    # ------------------------------------------------------------------ run directory
    def _create(self):
        refuse_existing_run(self.cfg)
        if self.cfg.init_from:  # before anything is written: a bad source leaves no half-made run
            self._transfer(self.cfg.init_from)
        from kbs.records.runlock import lock_run  # kbs.records only when a run starts

        self.dir.mkdir(parents=True, exist_ok=True)
        self._lock = lock_run(self.dir)  # one writer a run: a second `kbs train` of it is refused (exit 9)
        refuse_existing_run(self.cfg)  # again, holding the lock: one that started beside us may have finished
        (self.dir / "config.toml").write_text(to_toml(self.cfg))
        # the run keeps its own copy of the ontologies: explanations of it stay right after later edits
        (self.dir / "ontologies").mkdir(exist_ok=True)
        for f in self.kb.files:
            shutil.copy2(f, self.dir / "ontologies" / Path(f).name)
        (self.dir / "ontology.json").write_text(
            json.dumps(
                {
                    "hash": self.kb.rules.ontology_hash,
                    "files": [str(f) for f in self.kb.files],
                    "copies": [str(f) for f in self._ontology_files()],
                },
                indent=1,
            )
        )
        if self.options:
            (self.dir / "fixed_start.json").write_text(json.dumps(self.options))
        self.writer = _Writer(self.dir, self.cfg.tensorboard)
        self.writer.rewrite([], [])
        self._open_recorder(create=True)  # a new run: its store is made (a resumed one's never is)

    def _ontology_files(self) -> list[Path]:
        from kbs.ontology import ontology_files_in

        copies = ontology_files_in(self.dir / "ontologies")  # .owl, .ttl, ... as kbs reads them
        return copies or [Path(f) for f in self.kb.files]

    def _open_recorder(self, create: bool | None = None):
        """Every episode goes to the run's RDF store as it ends (append-only: a kill loses no finished episode)."""
        self.recorder = None
        if not self.cfg.record:
            return
        from kbs.records.recorder import RecorderProcess

        target = self.cfg.store or self.dir
        self.recorder = RecorderProcess(
            target,
            self.cfg.run_name(),
            self.kb.rules,
            dataclasses.asdict(self.cfg),
            [str(f) for f in self._ontology_files()],
            self.kb.rules.ontology_hash,
            run_dir=self.dir,
            create=create,
        )
        self.recorder.start()

    def _resume(self):
        ck = self.dir / "checkpoint.pt"
        if not ck.exists() and not (self.dir / "config.toml").exists():
            raise ConfigError(f"no run {self.cfg.run_name()!r} in {self.dir.parent} to resume")
        from kbs.records.runs import check_resumable

        # Before anything is written: the checkpoint through torch's weights-only loader (a pickle is
        # refused, a truncated file is damaged), then the journal and the store.
        state = load_safe(ck, "checkpoint") if ck.exists() else None
        check_resumable(self.dir, store=self.cfg.store, record=self.cfg.record, checkpoint=False)
        from kbs.records.runlock import lock_run

        # before the first write (a refused checkpoint above leaves the directory as it was); the checkpoint
        # read above is whole either way, as it is only ever replaced by a rename
        self._lock = lock_run(self.dir)
        self.writer = _Writer(self.dir, self.cfg.tensorboard)
        if state is None:
            self.log(f"run {self.cfg.run_name()} has no checkpoint yet: starting it from the beginning")
            if self.cfg.init_from:
                self._transfer(self.cfg.init_from)
            self.writer.rewrite([], [])
            g = self.dir / "guidance.jsonl"
            if g.exists():  # every step is played again: what the killed start logged would count twice
                with open(g, "r+b") as f:
                    f.truncate(0)
            self._open_recorder()
            return
        try:
            self.agent.load_state_dict(state["agent"])
            self.replay.load_state_dict(state["replay"])
            _set_rng_states(self.rngs, state["rng"])
            torch.set_rng_state(state["torch_rng"])
            self.epochs = state["epochs"]
            self.episode_rows = state["episodes"]
            self.global_step = state["global_step"]
            self.start_epoch = state["epoch"] + 1
        except (KeyError, ValueError, TypeError, RuntimeError) as e:
            self.writer.close()
            raise DamagedRunError(
                f"{ck}: this checkpoint does not fit the run's config.toml ({type(e).__name__}: {str(e)[:200]}); "
                "restore the run's files together, or start the run again under another --name"
            ) from None
        g = self.dir / "guidance.jsonl"
        if g.exists():  # the steps after the checkpoint are played again: drop what they logged
            with open(g, "r+b") as f:
                f.truncate(state.get("guidance_log_bytes", 0))
        self._open_recorder()
        self.writer.rewrite(self.epochs, self.episode_rows)
        self.log(f"resuming {self.cfg.run_name()} after epoch {self.start_epoch} of {self.cfg.epochs}")

    def _transfer(self, source: str):
        path = model_path(self.cfg)
        src = load_safe(path, "model")
        try:
            self.agent.load_transfer(src["agent"], src["n_predators"])
        except (ValueError, KeyError, RuntimeError) as e:
            raise ConfigError(
                f"--init-from {source}: cannot start this task from {path} "
                f"(trained with network={src.get('network')!r}, {src['n_predators']} predators, "
                f"grid {src['shape']}): {e}"
            ) from None
        self.log(f"initialised from {path} ({src['n_predators']} predators, grid {src['shape']})")

    def _checkpoint(self, epoch: int):
        from kbs.diskspace import check_free_space

        ck = self.dir / "checkpoint.pt"
        last = ck.stat().st_size if ck.exists() else 0
        # it holds the filled part of the replay, which grows by about an epoch's transitions until it is
        # full: the checkpoint after epoch k is up to (k + 1) / k times the last one
        grown = last * (epoch + 1) // max(1, epoch)
        what, intact = f"the checkpoint of epoch {epoch + 1}", self._intact(epoch)
        check_free_space(self.dir, grown, what, intact)
        _atomic_save(
            {
                "epoch": epoch,
                "global_step": self.global_step,
                "agent": self.agent.state_dict(),
                "replay": self.replay.state_dict(),
                "rng": _rng_states(self.rngs),
                "torch_rng": torch.get_rng_state(),
                "epochs": self.epochs,
                "episodes": self.episode_rows,
                "guidance_log_bytes": self._guidance_log_size(),
            },
            ck,
            what,
            intact,
        )
        self._checkpointed = epoch + 1

    def _intact(self, epoch: int) -> str:
        """What a run stopped in `epoch` (0-based) still has, and how to go on."""
        k = self._checkpointed
        done = f"epoch {k}'s checkpoint is intact" if k else "it has no checkpoint yet"
        when = f"in epoch {epoch + 1}" if epoch + 1 > k else f"after epoch {k}"
        return f"the run stopped {when} ({done}): then `{resume_command(self.cfg)}`"

    def _guidance_log_size(self) -> int:
        self._write_guidance()
        p = self.dir / "guidance.jsonl"
        return p.stat().st_size if p.exists() else 0

    def _log_guidance(self, episode: int, t: np.ndarray, cells: list, active: np.ndarray) -> None:
        """Log the step's salient cells (guided runs) for runs/NAME/guidance.jsonl, replayable; with
        who marked each cell ("by") and the clicks that took effect at this step ("marks"). The lines of an
        episode are appended when it ends (:meth:`_write_guidance`: one file append an episode, not one a
        step); a run killed within an episode plays it again from its checkpoint, which cuts the log there.
        A step with a person's clicks is written at once: what a person did is on disk when the page shows
        it taken (and a live reader of the log, the page's tests among them, sees it)."""
        prov = getattr(self.guidance, "last_provenance", None)
        rows = []
        clicked = False
        for b in range(len(cells)):
            by, clicks = prov[b] if prov else ([], [])
            if active[b] and (cells[b] or clicks):
                row = {"episode": episode + b, "t": int(t[b]), "grid": b, "cells": [list(c) for c in cells[b]]}
                if by:
                    row["by"] = list(by)
                if clicks:
                    row["marks"] = clicks
                    clicked = True
                rows.append(json.dumps(row))
        self._guidance_rows += rows
        if clicked:
            self._write_guidance()

    def _write_guidance(self) -> None:
        """Append the logged lines not yet in runs/NAME/guidance.jsonl."""
        rows = self._guidance_rows
        if rows:
            with open(self.dir / "guidance.jsonl", "a") as f:
                f.write("\n".join(rows) + "\n")
            rows.clear()

    def _guide_marks(self, mine: list, b: int) -> tuple[dict, list]:
        """Who marked each salient cell of grid b's steps (the run store's prov:Agent individuals and
        run:GuidanceMark rows [t, row, col, agent, latency_ms or None, [episode, t] shown on the page
        when the person clicked, or None]); a replay marks on behalf of the log's agents."""
        marks: list = []
        replay_agent = getattr(self.guidance, "agent", None)
        for st in mine:
            prov = st.get("provenance")
            if not prov or not st["guidance"] or not st["guidance"][b]:
                continue
            by, clicks = prov[b]
            t = int(st["t"][b])
            late = {(tuple(c["cell"]), c["agent"]): c for c in clicks if c["kind"] != "off"}
            for k, (r, c) in enumerate(st["guidance"][b]):
                who = replay_agent or (by[k] if k < len(by) else self.guidance.name)
                click = late.get(((r, c), who)) or {}
                shown = click.get("shown") or {}
                seen = [shown["episode"], shown["t"]] if {"episode", "t"} <= set(shown) else None
                marks.append([t, int(r), int(c), who, click.get("latency_ms"), seen])
        return dict(getattr(self.guidance, "agents", {}) or {}), marks

    def _fixed_start(self):
        H, W = self.cfg.shape
        n = self.cfg.n_predators + self.cfg.n_prey
        cells = self.rngs["start"].choice(H * W, size=n, replace=False)
        cells = [(int(c) // W, int(c) % W) for c in cells]
        return {"predators": cells[: self.cfg.n_predators], "prey": cells[self.cfg.n_predators :]}

    # ------------------------------------------------------------------ the loop
    def _steer(self, greedy, mask, eps, predators, cells, targets=None):
        """Guided epsilon-greedy. A predator explores with probability eps; with guided_exploration an exploring
        predator takes a random legal action toward its target salient cell (rl.guidance.Steering) when one gets
        closer, else any random legal action; and, on guided exploration's own schedule, a predator that is not
        exploring also steers toward its target (so guidance still acts after epsilon has decayed). The rest keep
        their greedy action. Which actions were drawn (explored or steered) rather than greedy is left in
        ``self._drawn`` (B, P) bool: what the recorder calls run:explorationDraw."""
        rng = self.rngs["steer"]
        explore = rng.random(greedy.shape) < eps
        steer = rng.random(greedy.shape) < _guide_explore(self.cfg, self.global_step, self.train_env.max_steps or 100)
        self._drawn = explore  # run:explorationDraw (replaced below when guided exploration adds steered draws)
        if not (explore.any() or (self.cfg.guided_exploration and steer.any())):
            return greedy
        legal = mask | ~mask.any(-1, keepdims=True)  # boxed in: any action (carried out as a stay)
        if self.cfg.guided_exploration:
            ok = self.steering.toward(predators, cells, mask, targets)
            has = ok.any(-1)
            choose = np.where(has[..., None], ok, legal)
            explore = explore | (steer & has)
        else:
            choose = legal
        pick = np.where(choose, rng.random(choose.shape), -1.0).argmax(-1)
        self._drawn = explore
        return np.where(explore, pick, greedy)

    def _observe(self, obs, predators, cells):
        """The network's input: the core's observation, then (salient_tokens) the salient-cell slots of the step."""
        S = self.cfg.salient_inputs
        if not S:
            return obs
        from .tokens import salient_fields

        extra = (
            salient_fields(predators, cells, self.cfg.shape, S, rules=self.kb.rules)
            if cells is not None
            else np.zeros(obs.shape[:2] + (3 * S,), np.float32)
        )
        return np.concatenate([obs, extra], axis=-1)

    def _ask(self, episode, env, predators=None):
        """The guide's salient cells of the grids' current state (logged), and who marked them; ``predators``:
        ``env.predators`` when the caller has them already."""
        active = ~env.done
        if not active.any():
            return [[] for _ in range(env.B)], None
        if predators is None:
            predators = env.predators
        cells = self.guidance.salient(episode, int(env.t[active][0]), predators, env.prey, env.prey_alive)
        self._log_guidance(episode, env.t, cells, active)
        return cells, getattr(self.guidance, "last_provenance", None)

    def _store(self, obs, actions, rew, next_obs, term, trunc, next_mask, active, guided=None):
        grids = np.flatnonzero(active)  # which grid each row is: n-step windows are per grid
        if len(grids) == len(active):  # every grid: views, not copies (the arrays are this step's own)
            active = slice(None)
        if self.joint:
            A = self.train_env.A
            joint = np.zeros(actions.shape[0], dtype=np.int64)
            for i in range(actions.shape[1]):
                joint = joint * A + actions[:, i]
            jm = self.agent.joint_mask(next_mask)
            self.replay.add(
                obs[active, :1],
                joint[active, None],
                rew[active].sum(1, keepdims=True),
                next_obs[active, :1],
                term[active],
                jm[active, None],
                episode_end=(term | trunc)[active],
                grids=grids,
            )
        else:
            self.replay.add(
                obs[active],
                actions[active],
                rew[active],
                next_obs[active],
                term[active],
                next_mask[active],
                guided=None if guided is None else guided[active],
                episode_end=(term | trunc)[active],
                grids=grids,
            )

    def _act(self, x, mask, eps, rng):
        """The agent's epsilon-greedy actions, as a generator: the observations are yielded (an
        :class:`ActRequest`) to whoever drives the trainer, which sends back their Q-values (:meth:`_drive`:
        this agent's own forward pass; :func:`train_together`: one forward pass of several runs'
        networks at once); the random choice stays here, from this run's own stream. Returns
        ``(actions, q, attention, drawn)`` as ``agent.act(..., draws=True)``."""
        if self.joint:  # the joint-policy network chooses among joint actions: its own act
            return self.agent.act(x, mask, eps, rng, draws=True)
        q, att = yield ActRequest(x)
        actions, drawn = self.agent.choose(q, mask, eps, rng)
        return actions, q, att, drawn

    def _learn(self):
        """This step's gradient steps, as a generator: each is yielded (a :class:`GradientStep`) to
        whoever drives the trainer, which samples the replay, updates the agent and the priorities and
        sends back the update's result (:meth:`_drive`: :func:`gradient_step`, this run alone;
        :func:`train_together`: the same for several runs at once). Returns the last result."""
        cfg = self.cfg
        if len(self.replay) < max(cfg.learning_starts, cfg.batch_size) or self.global_step % cfg.train_freq:
            return None
        out = None
        for _ in range(cfg.gradient_steps):
            out = yield GradientStep(cfg.batch_size)
        return out

    def _drive(self, steps):
        """Run a generator of this trainer alone: every yielded request is answered by this agent
        (an :class:`ActRequest` by its Q-values, a replay batch by its update)."""
        agent = self.agent
        try:
            req = next(steps)
            while True:
                if type(req) is ActRequest:
                    req = steps.send(agent.q_values(req.obs))
                else:
                    req = steps.send(gradient_step(agent, self.replay, req.batch_size))
        except StopIteration as stop:
            return stop.value
        finally:  # an error or Ctrl-C in the update: the generator's clean-up (files, recorder, lock) runs now
            steps.close()

    def train_episode(self) -> list[dict]:
        """One training episode (of each of the parallel grids): its rows."""
        return self._drive(self._train_episode())

    def _train_episode(self):
        env, cfg = self.train_env, self.cfg
        obs, info = env.reset(options=self.options)
        mask = info["action_mask"]
        B, P = env.B, env.P
        ret = np.zeros((B, P))
        losses, qs = [], []
        trace = []
        episode = self._episodes_begun + 1  # grid b plays episode number episode + b
        self._episodes_begun += B
        # the guide marks the cells of each state once: before the first step, then after every step (the
        # next state's cells belong to the stored transition's next observation and shaping potential)
        # the state's predator cells (env.predators) are read once a state, by everything below that needs them
        pred = env.predators
        cells, prov = self._ask(episode, env, pred) if self.guided else (None, None)
        tgt = phi = None  # each predator's salient cell of the state and its potential, once known (Steering)
        x = self._observe(obs, pred, cells)
        while not env.done.all():
            active = ~env.done
            eps = _epsilon(cfg, self.global_step)
            before = self._before(env, mask) if self.recorder else None
            guided = None
            self._near += int(
                (env.prey_within(1) & active).sum()
            )  # some predator one move from a live prey (PursuitCore.prey_within)
            if not self.guided:
                actions, q, att, drawn = yield from self._act(x, mask, eps, self.rngs["act"])
            else:
                greedy, q, att, _ = yield from self._act(x, mask, 0.0, self.rngs["act"])  # exploration below
                if tgt is None:  # each predator's salient cell: steering, flags, shaping
                    tgt = self.steering.targets(pred, cells)
                actions = self._steer(greedy, mask, eps, pred, cells, tgt)
                drawn = self._drawn
            next_obs, rew, term, trunc, info = env.step(actions)
            next_mask = info["action_mask"]
            next_pred = env.predators
            if self._guide_hook is not None:
                self._guide_hook("step", self, actions=actions, rewards=rew, done=env.done)
            learn_rew = rew
            next_cells, next_prov, next_tgt, next_phi = cells, prov, None, None
            if self.guided:
                # guided: the step got the predator closer to its salient cell and is not what its greedy
                # policy chose: information the agent did not already act on (what aPER raises)
                guided = self.steering.closer(pred, next_pred, cells, tgt) & (actions != greedy)
                next_cells, next_prov = self._ask(episode, env, next_pred)
                if cfg.shaping:  # potential-based: gamma * phi(s') - phi(s), phi(terminal) = 0
                    next_tgt = self.steering.targets(next_pred, next_cells)  # also the next step's targets
                    if phi is None:
                        phi = self.steering.potential(pred, cells, cfg.shaping_scale, tgt)
                    next_phi = self.steering.potential(next_pred, next_cells, cfg.shaping_scale, next_tgt)
                    phi_next = np.where(term[:, None], 0.0, next_phi)
                    learn_rew = rew + np.where(active[:, None], cfg.gamma * phi_next - phi, 0.0).astype(rew.dtype)
            next_x = self._observe(next_obs, next_pred, next_cells)
            if before is not None:
                trace.append(self._after(before, env, actions, q, att, rew, info, active, cells, drawn))
                trace[-1]["provenance"] = prov if self.guided else None
            self._store(x, actions, learn_rew, next_x, term, trunc, next_mask, active, guided)
            ret += rew
            if before is not None:
                self._record_ended(trace, active & env.done, episode, "train", ret.sum(1), env)
            self.global_step += 1
            out = yield from self._learn()
            if out is not None:
                losses.append(out["loss"])
                qs.append(out["q_mean"])
            x, mask, cells, prov, pred, tgt, phi = (
                next_x,
                next_mask,
                next_cells,
                next_prov,
                next_pred,
                next_tgt,
                next_phi,
            )
        self._write_guidance()
        rows = []
        for b in range(B):
            rows.append(
                {
                    "kind": "train",
                    "score": float(ret[b].sum()),
                    "steps": int(env.t[b]),
                    "success": bool(not env.prey_alive[b].any()),
                    "predator_return": [float(x) for x in ret[b]],
                }
            )
        self._losses = getattr(self, "_losses", []) + losses
        self._qs = getattr(self, "_qs", []) + qs
        return rows

    def test_episodes(self) -> list[dict]:
        env = self.test_env
        if self._guide_hook is not None:
            self._guide_hook("test", self)
        obs, info = env.reset(options=self.options)
        mask = info["action_mask"]
        B = env.B
        first = self._episodes_begun + 1  # grid b plays episode number first + b
        self._episodes_begun += B
        score = np.zeros(B)
        parts = {r.name: np.zeros(B) for r in self.kb.rules.rewards}
        trace = []
        while not env.done.all():
            active = ~env.done
            before = self._before(env, mask) if self.recorder else None
            x = self._observe(obs, None, None)  # no guide in a test episode: the salient slots are empty
            actions, q, att, drawn = self.agent.act(x, mask, self.cfg.test_epsilon, self.rngs["test_act"], draws=True)
            obs, rew, term, trunc, info = env.step(actions)
            if before is not None:
                trace.append(self._after(before, env, actions, q, att, rew, info, active, None, drawn))
            mask = info["action_mask"]
            score += rew.sum(1)
            for k, v in info["reward_parts"].items():
                parts[k] += v.sum(1)
            if before is not None:
                self._record_ended(trace, active & env.done, first, "test", score, env)
        success = ~env.prey_alive.any(1)
        rows = [
            {
                "kind": "test",
                "score": float(score[b]),
                "steps": int(env.t[b]),
                "success": bool(success[b]),
                "parts": {k: float(v[b]) for k, v in parts.items()},
            }
            for b in range(B)
        ]
        return rows

    # ------------------------------------------------------------------ recording
    def _before(self, env, mask):
        # positions only: which rule blocks each action is derived for a whole batch at flush time
        return {
            "predators": env.predators,
            "prey": env.prey,
            "prey_alive": env.prey_alive.copy(),
            "legal": mask.copy(),
            "t": env.t.copy(),
        }

    def _after(self, before, env, actions, q, att, rew, info, active, cells=None, drawn=None):
        greedy = np.where(before["legal"], q, -np.inf).argmax(-1)
        before.update(
            action=actions.copy(),
            explored=actions != greedy,  # the choice differs from the greedy one (run:explored)
            exploration_draw=np.zeros(actions.shape, bool) if drawn is None else np.asarray(drawn, bool).copy(),
            q=q,
            attention=att,
            reward=rew.copy(),
            guidance=cells,
            reward_parts={k: v.copy() for k, v in info["reward_parts"].items()},
            captured=info["captured"].copy(),
            next_predators=env.predators,
            next_prey=env.prey,  # after the step (the prey moved): run:positionAfter of an episode's last step
            active=active,
        )
        return before

    def _record_ended(self, trace, ended, first: int, kind: str, score, env) -> None:
        """Hand each grid whose episode ended at this step to the recorder, at once: a run killed
        later loses none of its finished episodes. Grid b's episode is number ``first + b``."""
        if not ended.any():
            return
        from kbs import inquiry

        if not hasattr(self, "_entity_types"):
            layout = getattr(self.agent, "layout", None)
            names = getattr(layout, "type_names", None) if layout is not None else None
            self._entity_types = list(names) if names is not None else None
        keys = (
            "t",
            "predators",
            "prey",
            "prey_alive",
            "legal",
            "action",
            "explored",
            "exploration_draw",
            "reward",
            "captured",
            "next_predators",
            "next_prey",
            "q",
        )
        for b in np.flatnonzero(ended).tolist():
            mine = [st for st in trace if st["active"][b]]
            steps = {k: np.stack([st[k][b] for st in mine]) for k in keys}
            steps["blocked_by"] = inquiry.illegality_reasons(
                self.kb.rules, self.cfg.shape, steps["predators"], steps["prey"], steps["prey_alive"]
            )
            steps["attention"] = None if mine[0]["attention"] is None else np.stack([st["attention"][b] for st in mine])
            steps["guidance"] = [st["guidance"][b] if st["guidance"] is not None else [] for st in mine]
            steps["reward_parts"] = {
                k: np.stack([st["reward_parts"][k][b] for st in mine]) for k in mine[0]["reward_parts"]
            }
            guides, marks = self._guide_marks(mine, b)
            self.recorder.record_episode(
                {
                    "guides": guides,
                    "marks": marks,
                    "epoch": self._epoch + 1,
                    "episode": first + b,
                    "kind": kind,
                    "shape": self.cfg.shape,
                    "success": bool(not env.prey_alive[b].any()),
                    "score": float(score[b]),
                    "steps_taken": int(env.t[b]),
                    "entity_types": self._entity_types,
                    "steps": steps,
                }
            )

    def run(self) -> Run:
        """Train the remaining epochs; the finished run."""
        return self._drive(self._run())

    def _run(self):
        from kbs.diskspace import DiskFullError, disk_full_message, is_disk_full

        try:
            return (yield from self._epochs())
        except OSError as e:  # a metrics, episode, journal or guidance file the disk had no room for
            if not is_disk_full(e, self.dir):
                raise
            raise DiskFullError(disk_full_message(self.dir, "the run's files", self._intact(self._epoch))) from None
        finally:  # however the run ends (finished, interrupted, failed), another process may take it now
            if self._lock is not None:
                self._lock.release()

    def _epochs(self):
        cfg = self.cfg
        bar = None
        done_eps = self.start_epoch * cfg.episodes_per_epoch
        if cfg.progress:
            from tqdm import tqdm

            bar = tqdm(
                total=cfg.epochs * cfg.episodes_per_epoch,
                initial=done_eps,
                unit="ep",
                desc=cfg.run_name(),
                dynamic_ncols=True,
            )
        try:
            for epoch in range(self.start_epoch, cfg.epochs):
                self._epoch = epoch
                t0 = self._epoch_t0 = time.perf_counter()
                step0 = self.global_step
                self._losses, self._qs, self._near = [], [], 0
                train_rows = []
                for _ in range(cfg.train_episodes):
                    train_rows += yield from self._train_episode()
                    if bar:
                        bar.update(1)
                        sps = (self.global_step - step0) / max(1e-9, time.perf_counter() - t0)
                        bar.set_postfix(epoch=epoch + 1, ASR=self._last_asr(), steps_s=f"{sps:,.0f}")
                train_time = time.perf_counter() - t0
                test_rows = self.test_episodes()
                if bar:
                    bar.update(cfg.test_episodes)
                row = self._epoch_row(epoch, train_rows, test_rows, self.global_step - step0, train_time)
                for r in train_rows + test_rows:
                    r["epoch"] = epoch + 1
                self.epochs.append(row)
                self.episode_rows += train_rows + test_rows
                self.writer.episodes(train_rows + test_rows)
                self.writer.epoch(row, self.epochs)
                self._checkpoint(epoch)
                if self._guide_hook is not None:
                    self._guide_hook("epoch", self)
                if bar:
                    bar.set_postfix(epoch=epoch + 1, ASR=f"{row['ASR']:.0%}", steps_s=f"{row['steps_per_s']:,.0f}")
        finally:
            if bar:
                bar.close()
            with self._parts():  # closed even if the guidance log's last rows find the disk full
                self._write_guidance()
        summary = self._summary()
        if self.recording:
            summary["recording"] = self.recording
        (self.dir / "summary.json").write_text(json.dumps(summary, indent=1))
        _atomic_save(
            {
                "agent": self.agent.state_dict(),
                "n_predators": cfg.n_predators,
                "shape": cfg.shape,
                "network": cfg.network,
                "config": dataclasses.asdict(cfg),
            },
            self.dir / "model.pt",
            "the trained model",
            f"every epoch is trained and checkpointed: then `{resume_command(cfg)}` writes it",
        )
        return Run(self.dir, cfg, self.epochs, summary)

    def _close_recorder(self) -> None:
        """Wait for the recorder's last commits (a recorder that stopped does not raise: its backlog stays
        in the journal) and keep what recording cost; a no-op once done or without one."""
        if self.recorder is None or self._recorder_closed:
            return
        self._recorder_closed = True
        t0 = time.perf_counter()
        self.recorder.close()
        self.recording = {
            "send_s": self.recorder.send_seconds,
            "wait_at_close_s": time.perf_counter() - t0,
            **self.recorder.stats,
        }
        if self.recorder.problem:
            self.recording.update(backlog=self.recorder.backlog, problem=self.recorder.problem)
            print(f"warning: {self.recorder.problem}", file=sys.stderr, flush=True)

    def close(self) -> None:
        """Let go of what this trainer holds when it will not run (or run on): its recorder (which
        commits what was journaled), its files, its guidance page and the run's lock. `run` lets go of
        them itself, however it ends; this is for a trainer built and then dropped (a group whose
        next run failed to start). Safe to call more than once."""
        try:
            with contextlib.suppress(Exception), self._parts():
                pass
        finally:
            if self._lock is not None:
                self._lock.release()

    def _parts(self) -> contextlib.ExitStack:
        """What a trainer closes when it ends, each even if one before it fails: its guidance page, its
        files, and last its recorder (which commits what the journal holds)."""
        parts = contextlib.ExitStack()
        parts.callback(self._close_recorder)
        writer = getattr(self, "writer", None)  # (a trainer whose start failed may have none)
        if writer is not None:
            parts.callback(writer.close)
        if hasattr(self.guidance, "close"):
            parts.callback(self.guidance.close)
        return parts

    def _last_asr(self) -> str:
        return f"{self.epochs[-1]['ASR']:.0%}" if self.epochs else "-"

    def _epoch_row(self, epoch, train_rows, test_rows, steps, train_time) -> dict:
        succ = [r for r in test_rows if r["success"]]
        row = {
            "epoch": epoch + 1,
            "ASR": len(succ) / max(1, len(test_rows)),
            "ASST": float(np.mean([r["score"] for r in succ])) if succ else float("nan"),
            "ASE": float(np.mean([r["score"] for r in test_rows])) if test_rows else float("nan"),
            "steps_to_capture": float(np.mean([r["steps"] for r in succ])) if succ else float("nan"),
            "test_steps": float(np.mean([r["steps"] for r in test_rows])) if test_rows else float("nan"),
            "train_score": float(np.mean([r["score"] for r in train_rows])),
            "train_success": float(np.mean([r["success"] for r in train_rows])),
            "loss": float(np.mean(self._losses)) if self._losses else float("nan"),
            "q_mean": float(np.mean(self._qs)) if self._qs else float("nan"),
            "epsilon": _epsilon(self.cfg, self.global_step),
            "train_steps": int(steps),
            "train_prey_near": int(self._near),
            "seconds": time.perf_counter() - self._epoch_t0,
            "steps_per_s": steps / max(1e-9, train_time),
            "predator_train_return": [
                float(np.mean([r["predator_return"][i] for r in train_rows])) for i in range(self.cfg.n_predators)
            ],
        }
        for k in self.kb.rules.rewards:
            row[f"part_{k.name}"] = float(np.mean([r["parts"][k.name] for r in test_rows])) if test_rows else 0.0
        return row

    def _summary(self) -> dict:
        tests = [r for r in self.episode_rows if r["kind"] == "test"]
        succ = [r for r in tests if r["success"]]
        return {
            "run": self.cfg.run_name(),
            "epochs": len(self.epochs),
            "test_episodes": len(tests),
            "ASR": len(succ) / max(1, len(tests)),
            "ASST": float(np.mean([r["score"] for r in succ])) if succ else None,
            "ASE": float(np.mean([r["score"] for r in tests])) if tests else None,
            "steps_to_capture": float(np.mean([r["steps"] for r in succ])) if succ else None,
            "train_steps": self.global_step,
            "seconds": float(sum(r.get("seconds", 0.0) for r in self.epochs)),
            "ontology_hash": self.kb.rules.ontology_hash,
        }


def train_together(trainers: list[Trainer]) -> list[Run]:
    """Train several runs in one process, their acting and gradient steps stacked: each trainer plays
    on alone (its own environments, replay, guide, random streams, files and records) until it needs its
    networks (its next action, or its next gradient step), then the waiting requests of all of them are
    one :func:`rl.agents.q_values_together` and one :func:`rl.agents.update_together` (the seeds of an
    experiment side by side, as one agent's predators are). Each run's numbers are bit for bit those
    it has trained alone (``tests/rl/test_train.py``): nothing but the arithmetic is shared, and the
    stacked arithmetic is the same per network. A run that ends leaves the others to go on; an error in
    one closes all of them (each keeps what it checkpointed) and is raised."""
    from .agents import q_values_together, update_together
    from .replay import ReplayGroup

    steps = [t._run() for t in trainers]
    runs: list = [None] * len(trainers)
    waiting: dict[int, object] = {}
    # the replays that fit one group are sampled together (each still from its own stream); the rest alone
    like = next((t.replay for t in trainers if ReplayGroup.fits(t.replay, t.replay)), None)
    grouped = [i for i, t in enumerate(trainers) if like is not None and ReplayGroup.fits(t.replay, like)]
    group = ReplayGroup([trainers[i].replay for i in grouped]) if len(grouped) > 1 else None
    member = {i: k for k, i in enumerate(grouped)} if group is not None else {}

    def gradient_steps(ids: list[int]) -> list[dict]:
        # gradient_step of every run of ids: the samples, one stacked update, the priorities
        inside = [i for i in ids if i in member]
        size = waiting[inside[0]].batch_size if inside else 0
        inside = [i for i in inside if waiting[i].batch_size == size]
        batches = dict(zip(inside, group.sample([member[i] for i in inside], size))) if inside else {}
        for i in ids:
            if i not in batches:
                batches[i] = trainers[i].replay.sample(waiting[i].batch_size)
        outs = update_together([trainers[i].agent for i in ids], [batches[i] for i in ids])
        if inside:
            group.update_priorities(
                [member[i] for i in inside],
                [batches[i]["index"] for i in inside],
                [outs[ids.index(i)]["td_abs"] for i in inside],
            )
        for i, out in zip(ids, outs):
            rep = trainers[i].replay
            if i not in inside and rep.kind != "uniform":
                rep.update_priorities(batches[i]["index"], out["td_abs"])
        return outs

    def advance(i: int, out) -> None:
        try:
            waiting[i] = next(steps[i]) if out is None else steps[i].send(out)
        except StopIteration as stop:
            waiting.pop(i, None)
            runs[i] = stop.value

    try:
        for i in range(len(trainers)):
            advance(i, None)
        while waiting:
            # the runs waiting to act, then those waiting for a gradient step: each kind answered at once
            acting = [i for i, r in waiting.items() if type(r) is ActRequest]
            learning = [i for i, r in waiting.items() if type(r) is not ActRequest]
            if acting:
                qs = q_values_together([trainers[i].agent for i in acting], [waiting[i].obs for i in acting])
                for i, q in zip(acting, qs):
                    advance(i, q)
            if learning:
                outs = gradient_steps(learning)
                for i, out in zip(learning, outs):
                    advance(i, out)
    finally:
        for g in steps:
            g.close()  # a trainer stopped midway runs its clean-up (files, recorder, guidance page, lock)
        for t in trainers:
            t.close()  # one whose generator never started (its clean-up above did not run); else a no-op
    return runs


def train(cfg: TrainConfig, *, resume: bool = False, log=print) -> Run:
    return Trainer(cfg, resume=resume, log=log).run()


def resume_config(name: str, runs_dir: str = "runs") -> TrainConfig:
    """The config of run runs_dir/NAME, to continue it there: its runs_dir is the one given here (not the
    one saved, which was relative to the directory the run was started from)."""
    p = child_dir(runs_dir, name, "run name") / "config.toml"
    if not p.exists():
        there = (
            sorted(d.name for d in Path(runs_dir).glob("*") if (d / "config.toml").exists())
            if Path(runs_dir).is_dir()
            else []
        )
        raise ConfigError(
            f"no run {name!r} in {runs_dir}/ to resume" + (f"; the runs there are: {', '.join(there)}" if there else "")
        )
    cfg = load_toml(p)
    cfg.runs_dir = str(runs_dir)
    if cfg.run_name() != name:  # a directory renamed since: the run is the one asked for
        cfg.name = name
    return cfg


def format_summary(run: Run) -> str:
    def f(x, pct=False):
        if x is None or (isinstance(x, float) and math.isnan(x)):
            return "-"
        return f"{x:.1%}" if pct else f"{x:.2f}"

    lines = [
        f"run {run.config.run_name()} ({run.dir})",
        "",
        f"{'epoch':>5} {'ASR':>7} {'ASST':>9} {'ASE':>9} {'steps':>7} {'train':>9} {'loss':>8}",
    ]
    for r in run.epochs:
        lines.append(
            f"{r['epoch']:>5} {f(r['ASR'], True):>7} {f(r['ASST']):>9} {f(r['ASE']):>9} "
            f"{f(r['steps_to_capture']):>7} {f(r['train_score']):>9} {f(r['loss']):>8}"
        )
    s = run.summary
    lines.append(f"{'all':>5} {f(s['ASR'], True):>7} {f(s['ASST']):>9} {f(s['ASE']):>9} {f(s['steps_to_capture']):>7}")
    lines.append("")
    lines.append(
        "paper (Table III, its own reward scale): "
        + "; ".join(f"{k}: ASR {v['ASR']:.1%}, ASST {v['ASST']}, ASE {v['ASE']}" for k, v in PAPER_TABLE_III.items())
    )
    return "\n".join(lines)


def clean_run(cfg: TrainConfig) -> None:
    """Remove a run's directory (tests and benchmarks)."""
    shutil.rmtree(run_dir(cfg), ignore_errors=True)
