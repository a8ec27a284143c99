"""The one typed configuration of a training run (`kbs train --help` is generated from it).

Values come, in order of precedence, from the command line, a TOML file (`--config
examples/paper.toml`), and the defaults below, which are the paper's (Table I and II).
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import os
import tomllib
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from kbs.errors import ResourceLimitError, UsageError
from kbs.paths import check_name, child_dir


class ConfigError(UsageError):
    """A bad configuration: unknown key, wrong type, impossible setting (exit code 2)."""


#: Upper bounds of the sizes a config may ask for; the memory estimate (`check_memory`) bounds
#: their product. Each is far above any run this project makes, and below what breaks a table.
LIMITS = {
    "grid_size": 1000,  # rows (and grid_width columns): the core's per-cell tables are O(H * W)
    "grid_width": 1000,
    "n_predators": 64,
    "n_prey": 64,
    "parallel_envs": 4096,  # grids stepped together; each holds per-cell arrays
    "n_step": 100,  # gamma ** 100 is ~0 for any gamma this game uses
    "replay_size": 10**10,  # per predator; check_memory is the real bound
    "batch_size": 1 << 20,
    "hidden_layers": 16,
    "hidden_units": 16384,
    "threads": 256,
}


@dataclass
class TrainConfig:
    """Train independent DQN predators on the pursuit game under the paper's protocol."""

    # --- run
    name: str = ""
    """Run name: its directory is runs_dir/name. Empty: derived from preset, mode and seed."""
    seed: int = 0
    """Seed of everything random (placement, prey, exploration, network initialisation)."""
    runs_dir: str = "runs"
    """Directory that holds one sub-directory per run."""
    ontologies: str = ""
    """Directory of the .owl files (empty: ./ontologies)."""
    preset: str = "defaults"
    """Name of the preset this configuration started from, recorded with the run and in its default
    name: "defaults" for these (Table II to the letter), "paper" or "strong" from their TOML files. A
    label only: start from a preset with ``--config NAME``."""
    threads: int = 1
    """Torch threads of this run (intra-op; inter-op too where torch still allows it), set before any work.
    1 by default: on a 2-core machine torch's default (one thread a core) oversubscribes the cores as soon as
    another process runs (the recorder, another run), and a paper run then took over 180 s for its first epoch
    instead of 96 s. Each `kbs experiment` worker applies it too."""

    # --- task
    grid_size: int = 10
    """Grid height (rows)."""
    grid_width: int = 0
    """Grid width (columns); 0 means square (grid_size)."""
    n_predators: int = 3
    """Number of learning predators."""
    n_prey: int = 1
    """Number of prey."""
    prey_mode: str = "R"
    """Prey mode, a code of the ontology's prey modes: F (fixed) or R (random escape)."""
    max_steps: int = 0
    """Step limit of an episode; 0 takes the ontology's pu:stepLimit (100)."""
    prey_neighbours: bool = False
    """Observe, for each prey, which of its neighbour cells already block its capture (off the grid or
    holding a predator; one 0/1 field per neighbour) and the offset to the nearest one this predator could
    still fill, so predators see which cells a capture still needs (rl/core.py's observation table)."""
    fixed_start: bool = False
    """Start every episode from one fixed placement (the paper's convergence test) instead of random."""

    # --- protocol (Table I)
    epochs: int = 10
    """Number of epochs."""
    episodes_per_epoch: int = 50
    """Episodes per epoch."""
    train_episodes: int = 10
    """The first this-many episodes of each epoch train; the rest test greedily without learning."""
    parallel_envs: int = 1
    """Grids stepped together during a training episode (1 = the paper's single grid)."""
    test_epsilon: float = 0.0
    """Exploration epsilon in test episodes: 0 is greedy (the paper's protocol); 0.05 is DQN's (Mnih et al. 2015)
    evaluation setting, which keeps a deterministic policy from freezing in a fixed point."""

    # --- agent (Table II)
    agent: Literal["independent", "joint"] = "independent"
    """independent: one DQN per predator (the paper's); joint: one DQN over all joint actions (baseline)."""
    network: Literal["mlp", "attention"] = "mlp"
    """Q-network: a plain MLP, or the knowledge attention network over state-ontology entities."""
    hidden: tuple[int, ...] = (64, 64)
    """Hidden layer sizes of the MLP (and the attention network's head)."""
    optimizer: Literal["adam", "rmsprop"] = "adam"
    """Optimizer: Adam (lr 6.25e-5) or RMSProp (lr 5e-5)."""
    lr: float = 0.0
    """Learning rate; 0 takes the optimizer's value of Table II (Adam 6.25e-5, RMSProp 5e-5)."""
    eps_start: float = 1.0
    """Initial exploration epsilon."""
    eps_end: float = 0.01
    """Final exploration epsilon."""
    eps_steps: int = 100
    """Number of exploration steps over which epsilon decays linearly."""
    target_update: int = 1000
    """Gradient steps between target network updates."""
    replay: Literal["uniform", "per", "aper"] = "per"
    """Experience replay: uniform (UER), prioritized (PER) or augmented PER (aPER, guided)."""
    replay_size: int = 1_000_000
    """Replay memory capacity per predator."""
    batch_size: int = 64
    """Minibatch size."""
    gamma: float = 0.95
    """Discount factor."""
    omega: float = 0.5
    """Prioritization exponent."""
    beta_start: float = 0.4
    """Importance-sampling exponent at the start; annealed linearly to beta_end over the run."""
    beta_end: float = 1.0
    """Importance-sampling exponent at the end of training."""
    learning_starts: int = 64
    """Transitions stored before the first gradient step."""
    train_freq: int = 1
    """Environment steps between gradient steps."""
    gradient_steps: int = 1
    """Gradient steps each time training happens."""
    double: bool = False
    """Double DQN targets."""
    loss: Literal["huber", "mse"] = "huber"
    """TD loss: Huber (smooth L1, delta 1; DQN's) or squared error (learns large TD errors, e.g. a capture's, faster)."""
    n_step: int = 1
    """n-step returns."""
    guidance: str = "none"
    """Who marks salient cells in training episodes: none, oracle (a scripted guide), replay:PATH (a guidance
    log) or web (a person at the guidance page, while the predators train); exploration is steered toward them and aPER boosts guided transitions (rl/guidance.py)."""
    guidance_rate: float = 1.0
    """The oracle's probability of marking cells at a step (a person does not click every step)."""
    guidance_boost: float = 2.0
    """aPER: the factor on a guided transition's priority (aper_variant = "boost")."""
    aper_variant: Literal["boost", "rank"] = "boost"
    """aPER's reading of the paper: boost (a guided transition's priority times guidance_boost) or rank (rank-based
    priorities, 1/rank by TD error, with guided transitions filtered to the top of the ranking; rl/replay.py)."""
    # --- the augmentation, part by part (each acts only when guidance is not none; `kbs experiment --ablation`)
    guided_exploration: bool = True
    """Guided exploration: an exploring predator (an epsilon draw) takes a legal action toward its salient cell
    when one gets closer, and on its own schedule (guide_explore_*) a predator steers so even after epsilon has
    decayed. Off: exploration is plain epsilon-greedy, whatever the guide marks."""
    guide_explore_start: float = 0.5
    """Guided exploration: the probability that a predator with a salient cell steers toward it, at the start."""
    guide_explore_end: float = 0.05
    """Guided exploration: that probability at the end of its schedule."""
    guide_explore_steps: int = 0
    """Guided exploration: training steps over which the probability decays linearly; 0 = all training steps."""
    shaping: bool = False
    """Potential-based shaping toward salient cells (Ng, Harada & Russell 1999, which keeps the optimal policy):
    the learning reward gets gamma * phi(s') - phi(s), phi = -shaping_scale * moves to the predator's salient cell
    / (H + W - 2) (0 with no salient cell or at a terminal state). Learning only: scores and metrics are the game's."""
    shaping_scale: float = 1.0
    """Potential-based shaping: the potential's scale, in reward units."""
    salient_tokens: bool = False
    """The network sees the step's salient cells: salient_slots (drow, dcol, present) fields, nearest first, are
    appended to each predator's observation (salient-cell tokens of the knowledge attention network; extra inputs
    of the MLP). Training episodes only carry them: a test episode has no guide, so its slots are empty."""
    salient_slots: int = 4
    """salient_tokens: how many salient cells a predator sees (the nearest; the rest are left out)."""
    guide_host: str = ""
    """guidance = "web": the address the guidance page listens on; empty is 127.0.0.1 (this machine only).
    Any other address is reachable from elsewhere (a warning is printed; the token still guards it)."""
    guide_port: int = 0
    """guidance = "web": the guidance page's port; 0 takes a free one (the address is printed)."""
    share_experience: bool = False
    """Predators share experience (every predator learns from every predator's transitions)."""
    init_from: str = ""
    """Start from the final model of this run (a run name under runs_dir, or the path of a .pt file; loaded
    weights-only, so a file that holds anything but tensors is refused): transfer to a new task."""

    # --- output
    record: bool = True
    """Record every episode (each step's state, legal actions, Q-values, choice, reward) as RDF."""
    store: str = ""
    """Where to record: empty = an embedded Oxigraph store in the run directory; a URL = a SPARQL 1.1 endpoint."""
    tensorboard: bool = True
    """Write TensorBoard scalars (charts/, losses/, predator_k/) under the run directory."""
    progress: bool = True
    """Show a progress bar."""

    @property
    def shape(self) -> tuple[int, int]:
        return (self.grid_size, self.grid_width or self.grid_size)

    @property
    def salient_inputs(self) -> int:
        """Salient-cell slots appended to each observation: salient_slots when salient_tokens acts (a guided run), else 0."""
        return self.salient_slots if self.salient_tokens and self.guidance != "none" and self.agent != "joint" else 0

    @property
    def test_episodes(self) -> int:
        return self.episodes_per_epoch - self.train_episodes

    def run_name(self) -> str:
        return self.name or f"{self.preset}-{self.prey_mode}-{self.network}-s{self.seed}"

    def validate(self) -> TrainConfig:
        """Raise ConfigError on an impossible setting (before any work starts), BadNameError or
        PathEscapeError on a run name that is not one directory name."""
        check_name(self.run_name(), "run name")
        H, W = self.shape
        problems = []
        where = Path(self.runs_dir)
        try:
            while not where.exists() and where != where.parent:  # the nearest part of runs_dir that exists
                where = where.parent
            if where.exists() and not where.is_dir():
                problems.append(f"runs_dir {self.runs_dir} cannot be a directory: {where} is a file")
        except OSError as e:  # (a directory on the way that may not be searched)
            problems.append(f"runs_dir {self.runs_dir} cannot be used: {e.strerror or e}")
        if not 0 <= self.seed < 2**63:
            problems.append(f"seed must be a whole number in 0..2**63-1, got {self.seed}")
        for key, hint in _HINTS.items():
            if hint is float and not math.isfinite(getattr(self, key)):
                problems.append(f"{key} must be a finite number, got {getattr(self, key)}")
        if H < 1 or W < 1:
            problems.append(f"the grid must have at least one row and column, got {H}x{W}")
        if self.n_predators < 1:
            problems.append(f"n_predators must be at least 1, got {self.n_predators}")
        if self.n_prey < 1:
            problems.append(f"n_prey must be at least 1, got {self.n_prey}")
        if self.n_predators + self.n_prey > H * W:
            problems.append(
                f"{self.n_predators} predators and {self.n_prey} prey do not fit on the "
                f"{H * W} cells of a {H}x{W} grid (one agent a cell at the start)"
            )
        if not (0 < self.train_episodes <= self.episodes_per_epoch):
            problems.append(
                f"train_episodes must be in 1..episodes_per_epoch ({self.episodes_per_epoch}), "
                f"got {self.train_episodes}"
            )
        for key in (
            "epochs",
            "batch_size",
            "replay_size",
            "target_update",
            "train_freq",
            "parallel_envs",
            "n_step",
            "gradient_steps",
            "threads",
        ):
            if getattr(self, key) < 1:
                problems.append(f"{key} must be at least 1, got {getattr(self, key)}")
        for key in LIMITS.keys() - {"hidden_layers", "hidden_units"}:
            if getattr(self, key) > LIMITS[key]:
                problems.append(f"{key} must be at most {LIMITS[key]:,}, got {getattr(self, key):,}")
        if len(self.hidden) > LIMITS["hidden_layers"] or any(not 1 <= h <= LIMITS["hidden_units"] for h in self.hidden):
            problems.append(
                f"hidden must be at most {LIMITS['hidden_layers']} layers of 1..{LIMITS['hidden_units']} units, "
                f"got {list(self.hidden)}"
            )
        if self.max_steps < 0 or self.eps_steps < 0 or self.learning_starts < 0:
            problems.append("max_steps, eps_steps and learning_starts must not be negative")
        if not (0.0 <= self.eps_end <= 1.0 and 0.0 <= self.eps_start <= 1.0 and 0.0 <= self.test_epsilon <= 1.0):
            problems.append("eps_start, eps_end and test_epsilon must be in [0, 1]")
        if not (0.0 < self.gamma <= 1.0):
            problems.append(f"gamma must be in (0, 1], got {self.gamma}")
        if self.lr < 0:
            problems.append(f"lr must be positive (or 0 for the optimizer's default), got {self.lr}")
        if self.batch_size > self.replay_size:
            problems.append(f"batch_size {self.batch_size} exceeds replay_size {self.replay_size}")
        if self.agent == "joint" and self.network != "mlp":
            problems.append('the joint-policy baseline uses the MLP network (network = "mlp")')
        g = self.guidance.partition(":")
        if (
            g[0] not in ("none", "oracle", "replay", "web")
            or (g[0] == "replay" and not g[2])
            or (g[0] != "replay" and g[2])
        ):
            problems.append(f"guidance must be none, oracle, replay:PATH or web, got {self.guidance!r}")
        elif g[0] == "replay" and not os.path.isabs(g[2]):
            # the log the run replays, for good: its config.toml says where, and `--resume NAME --runs-dir DIR`
            # continues it from any directory (a relative path would name another file there, or none)
            self.guidance = "replay:" + os.path.abspath(g[2])
        if not 0 <= self.guide_port <= 65535:
            problems.append(f"guide_port must be in 0..65535, got {self.guide_port}")
        if not 0.0 <= self.guidance_rate <= 1.0:
            problems.append(f"guidance_rate must be in [0, 1], got {self.guidance_rate}")
        if not self.guidance_boost > 0:
            problems.append(f"guidance_boost must be positive, got {self.guidance_boost}")
        for key in ("guide_explore_start", "guide_explore_end"):
            if not 0.0 <= getattr(self, key) <= 1.0:
                problems.append(f"{key} must be in [0, 1], got {getattr(self, key)}")
        if self.guide_explore_steps < 0:
            problems.append(f"guide_explore_steps must not be negative, got {self.guide_explore_steps}")
        if not 0 <= self.salient_slots <= 64:
            problems.append(f"salient_slots must be in 0..64, got {self.salient_slots}")
        if self.guidance != "none" and self.agent == "joint":
            problems.append("guidance steers each predator's exploration: use the independent agents")
        if problems:
            raise ConfigError("bad configuration:\n  - " + "\n  - ".join(problems))
        return self


def memory_total() -> int:
    """Bytes of memory this process may use: MemTotal of /proc/meminfo (else the physical pages),
    lowered to the cgroup's memory.max when one is set."""
    total = 0
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemTotal:"):
                    total = int(line.split()[1]) * 1024
                    break
    except (OSError, ValueError):
        pass
    if not total:
        try:
            total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
        except (OSError, ValueError, AttributeError):
            total = 0
    try:
        limit = Path("/sys/fs/cgroup/memory.max").read_text().strip()
        if limit.isdigit() and (not total or int(limit) < total):
            total = int(limit)
    except OSError:
        pass
    return total


def _next_pow2(n: int) -> int:
    return 1 << max(0, int(n) - 1).bit_length()


def memory_estimate(cfg: TrainConfig, n_actions: int = 5, n_neighbours: int = 4) -> dict[str, int]:
    """Bytes the big allocations of a run need, by what needs them (rl/replay.py, rl/segtree.py,
    rl/networks.py, rl/core.py), without allocating anything. ``n_actions`` and ``n_neighbours``
    come from the compiled rules (the paper's game: 5 and 4)."""
    P, Q, A, K = cfg.n_predators, cfg.n_prey, n_actions, n_neighbours
    H, W = cfg.shape
    D = 2 + 3 * Q + 2 * (P - 1) + ((K + 2) * Q if cfg.prey_neighbours else 0) + 3 * cfg.salient_inputs
    joint = cfg.agent == "joint"
    agents, out = (1, A**P) if joint else (P, A)
    slots = agents * cfg.replay_size  # shared or not, the rings hold replay_size transitions a predator
    per_slot = 2 * 4 * D + 8 + 4 + 4 + out + 1  # obs, next_obs float32; action int64; reward, discount; mask; guided
    replay = slots * per_slot
    leaves = cfg.replay_size * (P if cfg.share_experience and not joint else 1)  # leaves of each predator's tree
    tree = 0 if cfg.replay == "uniform" else 2 * _next_pow2(agents) * _next_pow2(leaves) * 8
    sizes = (D, *cfg.hidden, out)
    params = agents * sum(a * b + b for a, b in zip(sizes, sizes[1:]))
    # online + target + gradients + two Adam moments, and the checkpoint's clones of online and target
    networks = 7 * 4 * params
    grids = cfg.parallel_envs + max(1, cfg.test_episodes)
    core = grids * H * W * 8 * 3 + 2 * H * W * (A + K + 1) * 8 + (2 * H - 1) * (2 * W - 1) * 8
    windows = cfg.n_step * cfg.parallel_envs * agents * (4 * D + 8 + 8 + 1)
    # a checkpoint copies the filled part of the replay (and its priorities) before saving it
    return {
        "replay": replay,
        "priority tree": tree,
        "checkpoint copy": replay + tree // 2,
        "networks": networks,
        "grids": core + windows,
    }


def _gib(n: float) -> str:
    return f"{n / 2**30:.1f} GiB"


def check_memory(cfg: TrainConfig, n_actions: int = 5, n_neighbours: int = 4, total: int | None = None) -> int:
    """Refuse (ResourceLimitError) a run whose estimated memory exceeds this machine's; the estimate in bytes."""
    need = memory_estimate(cfg, n_actions, n_neighbours)
    n = sum(need.values())
    total = memory_total() if total is None else total
    if total and n > total:
        blame = {
            "replay": "replay_size",
            "checkpoint copy": "replay_size",
            "priority tree": "replay_size",
            "networks": "hidden",
            "grids": "parallel_envs, grid_size",
        }
        big = max(need, key=need.get)
        key = blame[big]
        value = {"replay_size": f"{cfg.replay_size:,}", "hidden": str(list(cfg.hidden))}.get(
            key, f"{cfg.parallel_envs} x {cfg.shape[0]}x{cfg.shape[1]}"
        )
        parts = ", ".join(f"{k} {_gib(v)}" for k, v in need.items() if v >= 2**20)
        raise ResourceLimitError(
            f"{key} {value} needs {_gib(n)} of memory ({parts}), this machine has {_gib(total)}: lower {key}"
        )
    return n


def check_disk(
    cfg: TrainConfig, n_actions: int = 5, n_neighbours: int = 4, step_limit: int = 100, run_dir: Path | None = None
) -> int:
    """Refuse (DiskFullError, exit 7) a run whose checkpoints the disk under runs_dir has no room for:
    at the end of an epoch the new checkpoint is written beside the last one, each about the size of
    the filled replay and the networks (`memory_estimate`); a resumed run's last checkpoint is already
    there, a finished run (its summary.json) writes none. The store and journal grow by ~150 KB an
    episode (paper preset) and are checked as they are written (`kbs.records.local`). The bytes needed."""
    from kbs.diskspace import check_free_space

    if run_dir is not None and (run_dir / "summary.json").exists():
        return 0
    est = memory_estimate(cfg, n_actions, n_neighbours)
    # a checkpoint holds the filled part of the replay: at most every transition the run will play
    played = cfg.epochs * cfg.train_episodes * cfg.parallel_envs * (cfg.max_steps or step_limit)
    filled = min(1.0, played / max(1, cfg.replay_size))
    checkpoint = int((est["replay"] + est["priority tree"] // 2) * filled) + est["networks"] * 4 // 7
    ck = run_dir / "checkpoint.pt" if run_dir is not None else None
    need = 2 * checkpoint - (ck.stat().st_size if ck is not None and ck.exists() else 0)
    check_free_space(
        cfg.runs_dir,
        need,
        f"this run's checkpoints (two side by side, replay_size {cfg.replay_size:,})",
        "nothing was written",
    )
    return need


FIELDS = {f.name: f for f in dataclasses.fields(TrainConfig)}
_HINTS = typing.get_type_hints(TrainConfig)


def _coerce(key: str, value, source: str):
    """Check a TOML value against the field's type; return it in the field's type."""
    hint = _HINTS[key]
    origin = typing.get_origin(hint)
    ok = True
    if hint is bool:
        ok = isinstance(value, bool)
    elif hint is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif hint is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        value = float(value) if ok else value
    elif hint is str:
        ok = isinstance(value, str)
    elif origin is Literal:
        allowed = typing.get_args(hint)
        if value not in allowed:
            raise ConfigError(f"{source}: {key} = {value!r} is not one of {list(allowed)}")
    elif origin is tuple:
        ok = isinstance(value, (list, tuple)) and all(isinstance(v, int) and not isinstance(v, bool) for v in value)
        value = tuple(value) if ok else value
    if not ok:
        name = getattr(hint, "__name__", str(hint))
        raise ConfigError(f"{source}: {key} = {value!r} has the wrong type: expected {name}")
    return value


def resume_command(cfg: TrainConfig) -> str:
    """The command that continues this run, as a user would type it (its runs directory included)."""
    import shlex

    where = "" if os.path.normpath(cfg.runs_dir) == "runs" else f" --runs-dir {shlex.quote(str(cfg.runs_dir))}"
    return f"kbs train --resume {shlex.quote(cfg.run_name())}{where}"


def refuse_existing_run(cfg: TrainConfig) -> None:
    """A new run under the name of one that trained already (a checkpoint or metrics there) is refused,
    saying how to continue it. Here, not in rl.train, so the command line can ask before torch loads."""
    d = child_dir(cfg.runs_dir, cfg.run_name(), "run name")
    if (d / "checkpoint.pt").exists() or (d / "metrics.jsonl").exists():
        raise ConfigError(
            f"run {cfg.run_name()!r} already exists in {d.parent}: continue it with "
            f"`{resume_command(cfg)}` or choose another --name"
        )


TABLES = ("run", "task", "protocol", "agent", "augmentation", "output")
"""The TOML tables a config may group its keys in (the sections of TrainConfig; any key in any of them)."""


def from_mapping(data: dict, source: str, base: TrainConfig | None = None) -> TrainConfig:
    """A config from a flat mapping (a TOML file's tables are flattened), unknown and repeated keys refused."""
    flat: dict = {}
    where: dict[str, str] = {}
    for k, v in data.items():
        items = v.items() if isinstance(v, dict) else [(k, v)]  # [task], [agent] ... tables only group keys
        table = f"[{k}]" if isinstance(v, dict) else "the top level"
        if isinstance(v, dict) and k not in TABLES:
            close = difflib.get_close_matches(k, TABLES, n=1)
            raise ConfigError(
                f"{source}: unknown table [{k}]"
                + (f" (did you mean [{close[0]}]?)" if close else "")
                + f"; the tables that group keys are {', '.join(f'[{t}]' for t in TABLES)}, or none"
            )
        for key, value in items:
            if key in flat:
                raise ConfigError(
                    f"{source}: key {key!r} is set twice, in {where[key]} and in {table}; "
                    "keep one (tables only group keys, so the last would silently win)"
                )
            flat[key], where[key] = value, table
    values = dataclasses.asdict(base) if base else {}
    for k, v in flat.items():
        if k not in FIELDS:
            close = difflib.get_close_matches(k, FIELDS, n=1)
            raise ConfigError(
                f"{source}: unknown key {k!r}"
                + (f" (did you mean {close[0]!r}?)" if close else "")
                + "; `kbs train --help` lists the keys"
            )
        values[k] = _coerce(k, v, source)
    return TrainConfig(**values)


MAX_CONFIG_BYTES = 1 << 20  # a config is a few dozen lines


def load_toml(path: str | Path, base: TrainConfig | None = None) -> TrainConfig:
    p = Path(path)
    if not p.exists():
        from kbs.data import preset_names, preset_path

        preset = preset_path(str(path))
        if preset is None:
            raise ConfigError(f"no config file {path} (and no preset of that name: {', '.join(preset_names())})")
        p = preset
    if p.is_dir():
        raise ConfigError(f"config {p} is a directory: give a TOML file (e.g. examples/paper.toml) or a preset name")
    if not p.is_file():
        raise ConfigError(f"config {p} is not a regular file: give a TOML file (e.g. examples/paper.toml)")
    try:
        size = p.stat().st_size
        if size > MAX_CONFIG_BYTES:
            raise ConfigError(f"config {p} is {size:,} bytes, too big for a config (a TOML file of a few keys)")
        raw = p.read_bytes()
    except OSError as e:
        raise ConfigError(f"cannot read config {p}: {e.strerror}") from None
    binary = ConfigError(f"config {p} is a binary file, not TOML text: give a TOML file of config keys")
    if b"\0" in raw:
        raise binary
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise binary from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: not valid TOML: {e}") from None
    return from_mapping(data, str(p), base)


def to_toml(cfg: TrainConfig) -> str:
    lines = []
    for k, v in dataclasses.asdict(cfg).items():
        if isinstance(v, bool):
            s = "true" if v else "false"
        elif isinstance(v, str):
            s = '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        elif isinstance(v, (tuple, list)):
            s = "[" + ", ".join(str(x) for x in v) + "]"
        else:
            s = repr(v)
        lines.append(f"{k} = {s}")
    return "\n".join(lines) + "\n"
