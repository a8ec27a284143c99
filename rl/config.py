"""The one typed configuration of a training run (`kbs train --help` is generated from it).

Values come, in order of precedence, from the command line, a TOML file (`--config
examples/paper.toml`), and the defaults below, which are the paper's (Table I and II).
"""

from __future__ import annotations

import dataclasses
import difflib
import tomllib
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from kbs.errors import KbsError


class ConfigError(KbsError):
    """A bad configuration: unknown key, wrong type, impossible setting."""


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
    preset: str = "paper"
    """Name of the preset this configuration started from (recorded with the run)."""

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
    """aPER: the factor on a guided transition's priority."""
    guide_host: str = ""
    """guidance = "web": the address the guidance page listens on; empty is 127.0.0.1 (this machine only).
    Any other address is reachable from elsewhere (a warning is printed; the token still guards it)."""
    guide_port: int = 0
    """guidance = "web": the guidance page's port; 0 takes a free one (the address is printed)."""
    share_experience: bool = False
    """Predators share experience (every predator learns from every predator's transitions)."""
    init_from: str = ""
    """Start from the final model of this run (name under runs_dir, or a path): transfer to a new task."""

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
    def test_episodes(self) -> int:
        return self.episodes_per_epoch - self.train_episodes

    def run_name(self) -> str:
        return self.name or f"{self.preset}-{self.prey_mode}-{self.network}-s{self.seed}"

    def validate(self) -> TrainConfig:
        """Raise ConfigError on an impossible setting (before any work starts)."""
        H, W = self.shape
        problems = []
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
        ):
            if getattr(self, key) < 1:
                problems.append(f"{key} must be at least 1, got {getattr(self, key)}")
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
        if self.prey_neighbours and self.network == "attention":
            problems.append(
                'prey_neighbours is not an entity token of the attention network yet: use network = "mlp" with it'
            )
        if self.agent == "joint" and self.network != "mlp":
            problems.append('the joint-policy baseline uses the MLP network (network = "mlp")')
        g = self.guidance.partition(":")
        if (
            g[0] not in ("none", "oracle", "replay", "web")
            or (g[0] == "replay" and not g[2])
            or (g[0] != "replay" and g[2])
        ):
            problems.append(f"guidance must be none, oracle, replay:PATH or web, got {self.guidance!r}")
        if not 0 <= self.guide_port <= 65535:
            problems.append(f"guide_port must be in 0..65535, got {self.guide_port}")
        if not 0.0 <= self.guidance_rate <= 1.0:
            problems.append(f"guidance_rate must be in [0, 1], got {self.guidance_rate}")
        if not self.guidance_boost > 0:
            problems.append(f"guidance_boost must be positive, got {self.guidance_boost}")
        if self.guidance != "none" and self.agent == "joint":
            problems.append("guidance steers each predator's exploration: use the independent agents")
        if problems:
            raise ConfigError("bad configuration:\n  - " + "\n  - ".join(problems))
        return self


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


def from_mapping(data: dict, source: str, base: TrainConfig | None = None) -> TrainConfig:
    """A config from a flat mapping (a TOML file's tables are flattened), unknown keys refused."""
    flat = {}
    for k, v in data.items():
        if isinstance(v, dict):  # [task], [agent] ... tables only group keys
            flat.update(v)
        else:
            flat[k] = v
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


def load_toml(path: str | Path, base: TrainConfig | None = None) -> TrainConfig:
    p = Path(path)
    if not p.exists():
        from kbs.data import preset_names, preset_path

        preset = preset_path(str(path))
        if preset is None:
            raise ConfigError(f"no config file {path} (and no preset of that name: {', '.join(preset_names())})")
        p = preset
    try:
        data = tomllib.loads(p.read_text())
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
