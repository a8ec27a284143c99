"""DQN agents for the pursuit game: independent DQN per predator, and the joint-policy baseline.

:class:`IndependentDQN` is the paper's *independent policy*: every predator has its own
Q-network, target network and optimizer state. They are stored stacked (every parameter has a
leading predator dimension, :mod:`rl.networks`) so that all predators' forward and backward passes
run as one batched computation, and one torch optimizer steps them all. That is exactly the same
as P separate optimizers because Adam and RMSProp are elementwise: each parameter entry's update
depends only on that entry's gradient history (the shared step counter is the same for all
predators, who are updated together). Gradient clipping is per predator (each predator's own
gradient norm), the loss is the sum of the predators' own mean losses (so predator i's gradient
is the gradient of its own loss alone), and nothing couples slice i to slice j:
``tests/rl/test_agents.py`` trains stacked, as P one-predator agents, and as P plain
``nn.Sequential`` networks with P ``torch.optim.Adam`` and gets the same parameters.

Each network's parameters live in one flat buffer (:func:`rl.networks.flatten_parameters`; the
named parameters are views into it), so the optimizer step (``Adam(fused=True)`` on one tensor),
the per-predator gradient norms (one matrix-vector product) and the target sync are one op each.

:class:`JointDQN` is the contrasting baseline: one network over the joint action space ``A**P``.

Batches are the replay's dict of numpy arrays with leading axes (P, b) (``rl.replay``):
``obs`` (P,b,D) float32, ``action`` (P,b) int64, ``reward`` (P,b) float32, ``next_obs`` (P,b,D),
``discount`` (P,b) float32 (gamma**n, or 0 if the episode terminated; the target is
``reward + discount * max_legal Q_target(next_obs)``), ``next_mask`` (P,b,A) bool, ``weight``
(P,b) float32 (importance-sampling weights; 1 for uniform replay), ``index`` (P,b).

Deterministic on CPU: networks initialise from ``torch.Generator(seed)``, updates use no random
numbers, exploration draws from the numpy Generator the caller passes to ``act``. The ops used are
deterministic on CPU, so ``torch.use_deterministic_algorithms(True)`` is not needed (the test
suite checks bit-for-bit reproducibility with and without it).
"""

from __future__ import annotations

import copy
import itertools

import numpy as np
import torch
from torch.nn import functional as F

from .networks import KnowledgeAttentionNet, StackedMLP, flatten_parameters, tile_agents
from .tokens import TokenLayout

__all__ = [
    "IndependentDQN",
    "JointDQN",
    "default_lr",
    "DEFAULT_LR",
    "MAX_JOINT_ACTIONS",
    "q_values_together",
    "update_together",
]

DEFAULT_LR = {"adam": 6.25e-5, "rmsprop": 5e-5}
"""Table II of the paper: Adam 0.0000625, RMSProp 0.00005."""
ADAM_EPS = 1.5e-4
"""Adam's epsilon: lr 6.25e-5 is Rainbow's Adam setting, which pairs it with eps 1.5e-4."""
RMSPROP = dict(alpha=0.95, eps=1e-6)
"""RMSProp's decay and epsilon (the DQN-family defaults, e.g. Dopamine's)."""
MAX_JOINT_ACTIONS = 4096
_KINDS = ("mlp", "attention")


def default_lr(optimizer: str) -> float:
    """The paper's learning rate for ``optimizer`` ("adam" 6.25e-5, "rmsprop" 5e-5)."""
    try:
        return DEFAULT_LR[optimizer]
    except KeyError:
        raise ValueError(f"unknown optimizer {optimizer!r}; choose one of {sorted(DEFAULT_LR)}") from None


# the loss kernels F.smooth_l1_loss / F.mse_loss call and autograd's formulas for them, as the
# dispatcher's public aten operators (no Python wrapper: its shape checks and broadcasts cost more
# than the kernels on a batch of 64)
_SMOOTH_L1, _MSE = torch.ops.aten.smooth_l1_loss.default, torch.ops.aten.mse_loss.default
_SMOOTH_L1_BACKWARD = torch.ops.aten.smooth_l1_loss_backward.default
_MSE_BACKWARD = torch.ops.aten.mse_loss_backward.default
_TINY, _HALF = np.float32(np.finfo(np.float32).tiny), np.float32(0.5)


def _fused_adam_steps(steps: list) -> None:
    """Adam steps of several flat parameters, ``[(flat, state, group), ...]``, as few
    ``torch._fused_adam_`` calls as their settings allow (one per (lr, eps, betas)): the kernel
    updates each tensor of its lists on its own, elementwise, so each parameter's step is the same,
    bit for bit, as its own call, and as ``Adam(fused=True).step()``.

    Denormals are flushed to zero during these calls only (``torch.set_flush_denormal``, undone
    after unless it was already on): an input that never receives gradient lets its ``exp_avg``
    decay by 0.9 a step through the denormal range, and arithmetic on denormals is ~100x slower on
    x86 (a few % of the entries made Adam's step 3x slower in a paper run). What changes is only
    entries of ``exp_avg``/``exp_avg_sq`` below 1.2e-38, which become 0: their contribution to a
    parameter (``lr * m / (sqrt(v) + eps)``, ~1e-39) is far below one ulp of any parameter, so the
    parameters, and everything trained, stay bit for bit the same (``tests/rl/test_agents.py``
    compares with the plain autograd + ``step()`` update)."""
    by_settings: dict = {}
    for flat, st, group in steps:
        by_settings.setdefault((group["lr"], group["eps"], *group["betas"]), []).append((flat, st))
    ftz = _TINY * _HALF != 0  # denormals are on (the default): flush them for these steps
    if ftz:
        torch.set_flush_denormal(True)
    try:
        for (lr, eps, beta1, beta2), items in by_settings.items():
            counts = [st["step"] for _, st in items]
            torch._foreach_add_(counts, 1)
            torch._fused_adam_(
                [f for f, _ in items],
                [f.grad for f, _ in items],
                [st["exp_avg"] for _, st in items],
                [st["exp_avg_sq"] for _, st in items],
                [],
                counts,
                amsgrad=False,
                lr=lr,
                beta1=beta1,
                beta2=beta2,
                weight_decay=0.0,
                eps=eps,
                maximize=False,
                grad_scale=None,
                found_inf=None,
            )
    finally:
        if ftz:
            torch.set_flush_denormal(False)


def _np(x, dtype, name, shape=None) -> np.ndarray:
    """The batch field as a C-contiguous numpy array of ``dtype`` (checked ``shape``)."""
    if type(x) is np.ndarray and x.dtype == dtype and x.flags.c_contiguous:
        a = x  # as the replay gives them (asarray and ascontiguousarray would return x itself)
    elif x is None:
        raise KeyError(f"the batch has no {name!r}")
    else:
        a = np.ascontiguousarray(np.asarray(x).astype(dtype, copy=False))
    if shape is not None and a.shape != shape:
        raise ValueError(f"batch[{name!r}] has shape {a.shape}, expected {shape}")
    return a


def _masked_argmax(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    return np.where(mask, values, -np.inf).argmax(axis=-1)


class IndependentDQN:
    """One DQN per predator (Q-network, target network, optimizer state), stacked and batched.

    Parameters
    ----------
    n_agents, obs_dim, n_actions: P, D, A.
    network: "mlp" (:class:`rl.networks.StackedMLP`) or "attention"
        (:class:`rl.networks.KnowledgeAttentionNet`).
    layout: the :class:`rl.tokens.TokenLayout` of the observation (attention only; if omitted it
        is the pursuit core's layout for P predators, inferred from ``obs_dim``).
    hidden: MLP hidden sizes; for the attention network, ``hidden[0]`` is its head's width.
    d_model, n_heads, n_layers: the attention network's width, heads and attention rounds.
    lr: learning rate; ``None`` = :func:`default_lr` of the optimizer (Table II).
    optimizer: "adam" (eps :data:`ADAM_EPS`) or "rmsprop" (:data:`RMSPROP`).
    target_update: gradient steps between copies of the online networks to the targets.
    double: Double DQN targets (online argmax among legal next actions, target evaluates).
    grad_clip: max gradient norm, per predator (``None`` or 0: no clipping).
    loss: "huber" (smooth L1, delta 1) or "mse".
    seed: torch seed of the network initialisation.
    """

    kind = "IndependentDQN"

    def __init__(
        self,
        n_agents: int,
        obs_dim: int,
        n_actions: int,
        *,
        network: str = "mlp",
        layout: TokenLayout | None = None,
        hidden=(64, 64),
        d_model: int = 32,
        n_heads: int = 2,
        n_layers: int = 1,
        lr: float | None = None,
        optimizer: str = "adam",
        target_update: int = 1000,
        double: bool = False,
        grad_clip: float | None = 10.0,
        loss: str = "huber",
        seed: int = 0,
    ):
        self.n_agents, self.obs_dim, self.n_actions = int(n_agents), int(obs_dim), int(n_actions)
        if self.n_agents < 1 or self.obs_dim < 1 or self.n_actions < 1:
            raise ValueError(
                f"n_agents, obs_dim and n_actions must be positive, got {n_agents}, {obs_dim}, {n_actions}"
            )
        if network not in _KINDS:
            raise ValueError(f"unknown network {network!r}; choose one of {_KINDS}")
        if loss not in ("huber", "mse"):
            raise ValueError(f"unknown loss {loss!r}; choose 'huber' or 'mse'")
        lr = default_lr(optimizer) if lr is None else float(lr)
        if not lr > 0:
            raise ValueError(f"lr must be positive, got {lr}")
        if int(target_update) < 1:
            raise ValueError(f"target_update must be at least 1, got {target_update}")
        self.network_kind = network
        self.hidden = tuple(int(h) for h in hidden)
        self.lr, self.optimizer_name = lr, optimizer
        self.target_update = int(target_update)
        self.double = bool(double)
        self.grad_clip = float(grad_clip) if grad_clip else None
        self.loss_name = loss
        self.seed = int(seed)
        self.d_model, self.n_heads, self.n_layers = int(d_model), int(n_heads), int(n_layers)
        if network == "attention":
            if layout is None:
                layout = self._infer_layout()
            if layout.obs_dim != self.obs_dim:
                raise ValueError(
                    f"the token layout expects observations of width {layout.obs_dim}, but obs_dim is {self.obs_dim}"
                )
        self.layout = layout
        self.online = self._make_network(self.n_agents)
        self.target = copy.deepcopy(self.online)
        for p in self.target.parameters():
            p.requires_grad_(False)
        # one flat buffer per network: the optimizer step, per-agent clipping and the target sync are
        # then one op each (rl.networks.flatten_parameters); the named parameters are views into it
        self._flat, self._agent_of, self._link_grads = flatten_parameters(self.online, self.n_agents)
        self._target_flat, _, _ = flatten_parameters(self.target, self.n_agents)
        self._agent_rows = F.one_hot(self._agent_of, self.n_agents).T.to(self._flat.dtype).contiguous()  # (P, K)
        self._named_params = list(self.online.named_parameters())
        self._target_named = list(self.target.named_parameters())
        self._target_version = next(_VERSIONS)  # renewed whenever the target network changes (update_together)
        self.optimizer = self._make_optimizer()
        self.updates = 0
        self._mean_grads: dict = {}

    @property
    def _numpy_forward(self) -> bool:
        """Acting runs the network's numpy forward directly (the attention network has one)."""
        return isinstance(self.online, KnowledgeAttentionNet)

    # ------------------------------------------------------------------ construction
    def _infer_layout(self) -> TokenLayout:
        return _infer_layout(self.n_agents, self.obs_dim)

    def _make_network(self, n_agents):
        g = torch.Generator()
        g.manual_seed(self.seed)
        if self.network_kind == "mlp":
            return StackedMLP(n_agents, self.obs_dim, self.n_actions, self.hidden, generator=g)
        return KnowledgeAttentionNet(
            n_agents,
            self.layout,
            self.n_actions,
            self.d_model,
            self.n_heads,
            n_layers=self.n_layers,
            hidden=self.hidden[0] if self.hidden else 64,
            generator=g,
        )

    def _make_optimizer(self):
        if self.optimizer_name == "adam":
            return torch.optim.Adam([self._flat], lr=self.lr, eps=ADAM_EPS, fused=True)
        if self.optimizer_name == "rmsprop":
            return torch.optim.RMSprop([self._flat], lr=self.lr, **RMSPROP)
        raise ValueError(f"unknown optimizer {self.optimizer_name!r}; choose one of {sorted(DEFAULT_LR)}")

    @property
    def config(self) -> dict:
        """The constructor arguments (without ``layout``), as stored in ``state_dict``."""
        return dict(
            n_agents=self.n_agents,
            obs_dim=self.obs_dim,
            n_actions=self.n_actions,
            network=self.network_kind,
            hidden=self.hidden,
            d_model=self.d_model,
            n_heads=self.n_heads,
            n_layers=self.n_layers,
            lr=self.lr,
            optimizer=self.optimizer_name,
            target_update=self.target_update,
            double=self.double,
            grad_clip=self.grad_clip,
            loss=self.loss_name,
            seed=self.seed,
        )

    @property
    def n_entities(self) -> int | None:
        return self.layout.n_entities if self.layout is not None else None

    # ------------------------------------------------------------------ acting
    def q_values(self, obs: np.ndarray):
        """Q-values and attention of observations (B, P, D): (B, P, A) float32, (B, P, E) or None."""
        obs = np.asarray(obs, dtype=np.float32)
        if obs.ndim != 3 or obs.shape[1:] != (self.n_agents, self.obs_dim):
            raise ValueError(f"obs must have shape (B, {self.n_agents}, {self.obs_dim}), got {obs.shape}")
        x = np.ascontiguousarray(obs.transpose(1, 0, 2))
        if self._numpy_forward:  # the attention network's numpy forward, without torch's wrappers
            q, heads = self.online._forward_numpy(x)
            attn = heads.sum(axis=2) * np.float32(1.0 / heads.shape[2])  # the mean over heads
            return q.transpose(1, 0, 2), attn.transpose(1, 0, 2)
        with torch.no_grad():
            q, attn = self.online.q_and_attention(torch.from_numpy(x))
        q = q.numpy().transpose(1, 0, 2)
        return q, (attn.numpy().transpose(1, 0, 2) if attn is not None else None)

    def act(self, obs: np.ndarray, mask: np.ndarray, epsilon: float, rng: np.random.Generator, draws: bool = False):
        """Epsilon-greedy over legal actions.

        obs (B, P, D) float32, mask (B, P, A) bool (legal actions). With probability ``epsilon``
        (per predator and grid) a uniformly random legal action, else the argmax of Q over legal
        actions (illegal ones count as -inf; ties go to the lowest index). Returns
        ``(actions (B, P) int64, q (B, P, A) float32, attention (B, P, E) float32 or None)``;
        ``q`` is the raw Q of every action. A row with no legal action (a predator boxed in by an
        ontology without a stay) picks by Q among all actions; the environment carries it out as a stay.
        ``draws=True`` appends a fourth value, the exploration draws (B, P) bool: which actions were
        drawn at random (the draw may land on the greedy action); the same random numbers either way.
        """
        q, attn = self.q_values(obs)
        actions, drawn = self.choose(q, mask, epsilon, rng)
        return (actions, q, attn, drawn) if draws else (actions, q, attn)

    @staticmethod
    def choose(q: np.ndarray, mask: np.ndarray, epsilon: float, rng: np.random.Generator):
        """The epsilon-greedy choice of :meth:`act` from Q-values already computed (``q_values``, or
        :func:`q_values_together` for several agents at once): ``(actions (B, P) int64, drawn (B, P) bool)``,
        the same random numbers drawn from ``rng`` as ``act``."""
        return _epsilon_greedy(q, mask, epsilon, rng, with_draws=True)

    # ------------------------------------------------------------------ learning
    def _forward(self, net, x):
        q, _ = net.q_and_attention(x)
        return q

    def update(self, batch: dict) -> dict:
        """One gradient step of every predator on its rows of ``batch`` (module docstring).

        Target ``y = reward + discount * V(next)``, with ``V(next)`` the target network's max over
        legal next actions (``next_mask``), or with ``double`` the target network's value of the
        online network's legal argmax; a next state without any legal action has ``V = 0``. Loss
        per predator: mean over its rows of ``weight * huber(Q(obs, action) - y)``. Returns
        ``{"loss": float (mean over predators), "td_abs": (P, b) float32 |y - Q|, "q_mean": float}``.
        The target networks are synced every ``target_update`` calls.

        Speed (the computation is the same, bit for bit): the shape/range checks, the mask
        bookkeeping and the exact elementwise steps of the loss head (indexing, maxima, products)
        run in numpy on the batch (a numpy op on a few hundred entries costs ~1 us, a torch op
        ~5-10 us), masking is skipped when every action is legal, the MLP's backward is written out
        with autograd's kernels (:meth:`rl.networks.StackedMLP.backward_with`), per-predator
        clipping is skipped when a cheap bound shows no predator's norm reaches ``grad_clip``, and
        Adam steps through ``torch._fused_adam_`` directly (:meth:`_step`).
        """
        return update_together([self], [batch])[0]

    def _checked(self, batch: dict) -> dict:
        """The batch's fields as C-contiguous numpy arrays of the right dtypes, shapes and ranges."""
        P, D, A = self.n_agents, self.obs_dim, self.n_actions
        obs = _np(batch.get("obs"), np.float32, "obs")
        if obs.ndim != 3 or obs.shape[0] != P or obs.shape[2] != D:
            raise ValueError(f"batch['obs'] has shape {obs.shape}, expected ({P}, b, {D})")
        b = obs.shape[1]
        out = {
            "obs": obs,
            "action": _np(batch.get("action"), np.int64, "action", (P, b)),
            "reward": _np(batch.get("reward"), np.float32, "reward", (P, b)),
            "next_obs": _np(batch.get("next_obs"), np.float32, "next_obs", (P, b, D)),
            "discount": _np(batch.get("discount"), np.float32, "discount", (P, b)),
            "next_mask": _np(batch.get("next_mask"), np.bool_, "next_mask", (P, b, A)),
            "weight": None if batch.get("weight") is None else _np(batch["weight"], np.float32, "weight", (P, b)),
        }
        action = out["action"]
        # one reduction: as unsigned, a negative action is larger than any A
        if action.size and int(action.view(np.uint64).max()) >= A:
            lo, hi = int(action.min()), int(action.max())
            raise ValueError(f"batch['action'] must be in [0, {A}), got [{lo}, {hi}]")
        return out

    def _stack_key(self):
        """Agents with equal keys can update stacked (:func:`update_together`)."""
        return (
            type(self),
            self.network_kind,
            self.n_agents,
            self.obs_dim,
            self.n_actions,
            self.hidden,
            self.d_model,
            self.n_heads,
            self.n_layers,
            self.double,
            self.loss_name,
            self.online.__dict__.get("layout"),  # (the attention network's; nn.Module's getattr is slow)
        )

    def _finish(self, loss: float, td: np.ndarray, q_mean: float) -> dict:
        """After the optimizer step (:func:`_step_together`): count, sync; this agent's outputs (its
        mean loss, its rows of the absolute TD errors, its mean Q)."""
        self.updates += 1
        if self.updates % self.target_update == 0:
            self.sync_target()
        return {"loss": loss, "td_abs": td, "q_mean": q_mean}

    def _mean_grad(self, P: int, b: int) -> torch.Tensor:
        """``ones(P, b) / b``: the gradient MeanBackward passes on (cached per shape; never written)."""
        g = self._mean_grads.get((P, b))
        if g is None:
            g = self._mean_grads[(P, b)] = torch.ones(P, b) / b
        return g

    def _loss_fwd(self, q, target):
        """``F.smooth_l1_loss`` / ``F.mse_loss`` (reduction none) of tensors of the same shape: the
        kernel those call, without their Python wrapper (its shape check and broadcast)."""
        if self.loss_name == "huber":
            return _SMOOTH_L1(q, target, 0, 1.0)  # reduction none, beta 1
        return _MSE(q, target, 0)

    def _loss_bwd(self, grad, q, target):
        """The backward kernel autograd runs for :meth:`_loss_fwd` (reduction none)."""
        if self.loss_name == "huber":
            return _SMOOTH_L1_BACKWARD(grad, q, target, 0, 1.0)  # reduction none, beta 1
        return _MSE_BACKWARD(grad, q, target, 0)

    def _step(self):
        """``self.optimizer.step()``; for plain Adam, the same ``torch._fused_adam_`` call that
        ``Adam(fused=True).step()`` makes, without its per-call Python machinery (~150 us, most of
        a small network's optimizer step; denormals flushed during it, see :func:`_fused_adam_steps`).
        Falls back to ``step()`` for anything else (RMSProp, the first step, which creates the
        state, or options this path does not carry)."""
        fast = self._fast_adam()
        if fast is None:
            self.optimizer.step()
        else:
            _fused_adam_steps([(self._flat, *fast)])

    def _fast_adam(self):
        """``(state, group)`` when this agent's optimizer step can be the bare ``torch._fused_adam_``
        call (plain fused Adam, its state created, one flat parameter), else None."""
        opt = self.optimizer
        if type(opt) is not torch.optim.Adam or opt._optimizer_step_pre_hooks or opt._optimizer_step_post_hooks:
            return None
        group = opt.param_groups[0]
        st = opt.state.get(self._flat)
        if (
            st
            and group["fused"]
            and not (group["amsgrad"] or group["maximize"] or group["capturable"] or group["differentiable"])
            and not group["weight_decay"]
            and not torch.is_tensor(group["lr"])
            and len(opt.param_groups) == 1
            and len(group["params"]) == 1
            and self._flat.grad is not None
        ):
            return st, group
        return None

    def _clip_per_agent(self, max_norm: float):
        """``clip_grad_norm_`` applied to each predator's own gradient (slice i of every parameter).

        Every predator's norm is at most the norm of the whole gradient: when that (one float32 dot
        product, with a 2 % margin for its rounding) is below ``max_norm``, no predator clips and
        nothing is done (the exact test would scale by 1.0, a no-op). Otherwise, and for NaN/inf
        gradients, the exact per-predator computation runs."""
        g = self._flat.grad
        gn = g.numpy()
        if float(np.dot(gn, gn)) < (0.98 * max_norm) ** 2:
            return
        norm = torch.mv(self._agent_rows, g.square()).sqrt_()  # (P,) each predator's gradient norm
        coef = (max_norm / (norm + 1e-6)).clamp_(max=1.0)  # as torch.nn.utils.clip_grad_norm_
        if bool((coef < 1.0).any()):  # (scaling by 1.0 would change nothing)
            g.mul_(coef.index_select(0, self._agent_of))

    def _grad_arrays(self) -> dict:
        """numpy views of the parameters' gradients by name (views of the flat gradient buffer, which
        :meth:`_link_grads` zeroes in place and keeps attached), rebuilt if that buffer moves."""
        key = self._flat.grad.data_ptr()
        cached = self.__dict__.get("_grad_np")
        if cached is None or cached[0] != key:
            cached = self.__dict__["_grad_np"] = (key, {n: p.grad.numpy() for n, p in self._named_params})
        return cached[1]

    def sync_target(self):
        """Copy the online networks' parameters to the target networks."""
        with torch.no_grad():
            self._target_flat.copy_(self._flat)
        self._target_version = next(_VERSIONS)

    # ------------------------------------------------------------------ persistence
    def state_dict(self) -> dict:
        """Everything needed to resume: config, online/target networks, optimizer state, update count."""
        return {
            "kind": self.kind,
            "config": self.config,
            "online": _clone(self.online.state_dict()),
            "target": _clone(self.target.state_dict()),
            "optimizer": copy.deepcopy(self.optimizer.state_dict()),
            "updates": self.updates,
        }

    def __getstate__(self):
        # pickling / copy.deepcopy rebuild the agent, so the parameters stay views of the flat buffers
        return {"config": self.config, "layout": self.layout, "state": self.state_dict()}

    def __setstate__(self, st):
        cfg = dict(st["config"])
        args = cfg.pop("n_agents"), cfg.pop("obs_dim"), cfg.pop("n_actions")
        self.__init__(*args, layout=st["layout"], **cfg)
        self.load_state_dict(st["state"])

    def load_state_dict(self, state: dict):
        """Restore a :meth:`state_dict` of an agent with the same shapes (predators, obs, actions, network)."""
        if state.get("kind") != self.kind:
            raise ValueError(f"this is a {self.kind} state dict? got kind {state.get('kind')!r}")
        cfg = state["config"]
        for key in (
            "n_agents",
            "obs_dim",
            "n_actions",
            "network",
            "hidden",
            "d_model",
            "n_heads",
            "n_layers",
            "optimizer",
        ):
            mine = self.config[key]
            theirs = tuple(cfg[key]) if isinstance(mine, tuple) else cfg[key]
            if theirs != mine:
                raise ValueError(
                    f"cannot load: the saved agent has {key}={cfg[key]!r}, this one {mine!r}"
                    + ("; use load_transfer() for another task" if key in ("n_agents", "obs_dim") else "")
                )
        self.online.load_state_dict(state["online"])
        self.target.load_state_dict(state["target"])
        self._target_version = next(_VERSIONS)
        self.optimizer.load_state_dict(state["optimizer"])
        self.updates = int(state["updates"])

    def load_transfer(self, state_dict: dict, n_agents_src: int | None = None):
        """Start this task from a model trained on another (grid size, number of predators or prey).

        ``state_dict`` is an agent :meth:`state_dict` (or a bare stacked network state dict) of
        ``n_agents_src`` predators; predator i takes the weights of source predator
        ``i % n_agents_src``. Online and target networks both get them; the optimizer state and the
        update counter start fresh. The attention network transfers between any tasks; the MLP only
        between tasks with the same observation width (its input layer depends on the number of
        predators and prey) — otherwise a ``ValueError`` says to use ``network="attention"``.
        """
        if "online" in state_dict:
            cfg = state_dict.get("config", {})
            if cfg.get("network", self.network_kind) != self.network_kind:
                raise ValueError(f"cannot transfer a {cfg['network']!r} network into a {self.network_kind!r} one")
            if self.network_kind == "mlp" and cfg.get("obs_dim", self.obs_dim) != self.obs_dim:
                raise ValueError(self._mlp_transfer_error(cfg["obs_dim"]))
            if n_agents_src is None:
                n_agents_src = cfg.get("n_agents")
            src = state_dict["online"]
        else:
            src = state_dict
        if n_agents_src is None:
            n_agents_src = next(iter(src.values())).shape[0]
        n_src = int(n_agents_src)
        if self.network_kind == "attention":  # saved before the prey-neighbour classes: zero rows for them
            src = KnowledgeAttentionNet.upgrade_state_dict(src)
        mine = self.online.state_dict()
        if set(src) != set(mine):
            raise ValueError(
                f"cannot transfer: parameter names differ ({sorted(set(src) ^ set(mine))}); "
                f"is the source a {self.network_kind!r} network?"
            )
        for name, t in src.items():
            if t.shape[1:] != mine[name].shape[1:]:
                if self.network_kind == "mlp" and name == "weight0":
                    raise ValueError(self._mlp_transfer_error(t.shape[1]))
                raise ValueError(
                    f"cannot transfer: parameter {name!r} has per-agent shape {tuple(t.shape[1:])} in "
                    f"the source, {tuple(mine[name].shape[1:])} here (different hidden sizes, "
                    f"d_model, heads or actions)"
                )
        tiled = tile_agents(src, n_src, self.n_agents)
        self.online.load_state_dict(tiled)
        self.target.load_state_dict(tiled)
        self._target_version = next(_VERSIONS)
        self.optimizer = self._make_optimizer()
        self.updates = 0

    def _mlp_transfer_error(self, src_dim):
        return (
            f"cannot transfer an MLP trained on observations of width {src_dim} to width {self.obs_dim}: "
            f"the MLP's input layer depends on the number of predators and prey, on prey_neighbours (the prey's "
            f"neighbour cells as inputs) and on salient_inputs; train both with the same, or "
            f"use network='attention', whose weights fit any task"
        )


def _epsilon_greedy(q, mask, epsilon, rng, with_draws: bool = False):
    """The epsilon-greedy actions; ``with_draws``: and which of them were exploration draws (bool)."""
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != q.shape:
        raise ValueError(f"mask must have shape {q.shape}, got {mask.shape}")
    legal_any = mask.any(axis=-1)
    if not legal_any.all():
        # Boxed in with no legal action (possible when the ontology defines no stay): any choice is
        # carried out as a stay by the environment, so choose by Q among all actions.
        mask = mask | ~legal_any[..., None]
    actions = _masked_argmax(q, mask)
    explore = None
    if epsilon > 0:
        explore = rng.random(actions.shape) < epsilon
        if explore.any():
            u = np.where(mask, rng.random(q.shape), -1.0)
            actions = np.where(explore, u.argmax(axis=-1), actions)
    if not with_draws:
        return actions.astype(np.int64)
    return actions.astype(np.int64), (explore if explore is not None else np.zeros(actions.shape, bool))


def _clone(sd):
    return {k: v.detach().clone() for k, v in sd.items()}


def update_together(agents: list, batches: list[dict]) -> list[dict]:
    """One gradient step of each agent on its own batch (:meth:`IndependentDQN.update`), the forward
    and backward passes of all of them stacked: several seeds' networks side by side, as one agent's
    predators already are, so the per-op cost of these tiny networks is paid once per step rather
    than once per seed (:func:`rl.train.train_together`). Every agent's numbers are the same, bit for
    bit, as its own update alone (each predator's network is a separate slice of every batched
    product and reduction; ``tests/rl/test_agents.py``); each agent keeps its own clipping, Adam state,
    update count and target sync. Agents that cannot be stacked (another kind or shape, or a batch
    with importance weights beside one without) update one by one.

    Target ``y = reward + discount * V(next)``, with ``V(next)`` the target network's max over legal
    next actions (``next_mask``), or with ``double`` the target network's value of the online
    network's legal argmax; a next state without any legal action has ``V = 0``. Loss per predator:
    mean over its rows of ``weight * huber(Q(obs, action) - y)``. Returns, per agent, ``{"loss":
    float (mean over its predators), "td_abs": (P, b) float32 |y - Q|, "q_mean": float}``. The
    target networks are synced every ``target_update`` calls.

    Speed (the computation is the same, bit for bit, as the plain autograd formulation, except the
    attention network's hand-written backward, which agrees to float tolerance): the shape/range
    checks and the mask bookkeeping run in numpy on the batch (a numpy op on a few hundred entries
    costs ~1 us, a torch op ~5-10 us), masking is skipped when every action is legal, the loss
    head's backward is done by hand, and so is the MLP's (:meth:`rl.networks.StackedMLP.backward_with`:
    the kernels of autograd's formulas without its graph and engine, which cost ~0.15 ms of a 1 ms
    step), the agents' mean losses and Q-values are one reduction each for all of them,
    per-predator clipping is skipped when a cheap bound shows no predator's norm reaches
    ``grad_clip``, and Adam steps through ``torch._fused_adam_`` directly (:meth:`IndependentDQN._step`).
    """
    if len(agents) != len(batches):
        raise ValueError(f"{len(agents)} agents but {len(batches)} batches")
    if len(agents) == 1 and isinstance(agents[0], IndependentDQN):  # one agent (IndependentDQN.update)
        return _update_stack(agents, [agents[0]._checked(batches[0])])
    out: list = [None] * len(agents)
    fields: list = [None] * len(agents)
    groups: dict = {}
    for i, (a, b) in enumerate(zip(agents, batches)):
        if not isinstance(a, IndependentDQN):  # the joint-policy DQN: its own update
            out[i] = a.update(b)
            continue
        f = fields[i] = a._checked(b)
        key = (a._stack_key(), f["obs"].shape[1], f["weight"] is None)
        groups.setdefault(key if _stacks_exactly(a.n_agents, f["obs"].shape[1]) else (key, i), []).append(i)
    for idx in groups.values():
        for i, r in zip(idx, _update_stack([agents[i] for i in idx], [fields[i] for i in idx])):
            out[i] = r
    return out


def _stacks_exactly(n_agents: int, rows: int) -> bool:
    """Whether agents of ``n_agents`` predators with batches of ``rows`` rows can share stacked products
    and keep their numbers bit for bit. Stacked, agent k's blocks start at ``k * n_agents * rows * d``
    floats of each (agents * n_agents, rows, d) operand; alone, at 0, on a 64-byte boundary. MKL's
    batched products sum a block of several rows in an order that depends on its alignment, so the
    blocks must start on 64-byte boundaries as well: ``n_agents * rows`` a multiple of 16 (the paper's
    3 x 64). One row (acting in one environment) is a vector-matrix product, summed in the same order
    at any alignment (checked by tests/rl/test_agents.py, and by every bench_seeds run). Other agents
    update one by one: the same numbers, without the stacking's speed."""
    return rows == 1 or (n_agents * rows) % _ALIGN_FLOATS == 0


def q_values_together(agents: list, observations: list) -> list:
    """Each agent's :meth:`IndependentDQN.q_values` of its observations (B, P, D), the forward passes of
    the MLP agents of equal shapes and batch sizes stacked into one (several seeds' acting at once,
    :func:`rl.train.train_together`; as :func:`update_together` stacks their updates). Each agent's
    Q-values are the same, bit for bit, as its own call: its networks are their own slices of every
    batched product. The attention network acts through its numpy forward, agent by agent."""
    if len(agents) != len(observations):
        raise ValueError(f"{len(agents)} agents but {len(observations)} observation batches")
    out: list = [None] * len(agents)
    groups: dict = {}
    for i, (a, obs) in enumerate(zip(agents, observations)):
        if len(agents) == 1 or not isinstance(a, IndependentDQN) or a._numpy_forward:
            out[i] = a.q_values(obs)
            continue
        shape = np.shape(obs)
        key = (a._stack_key(), shape)  # (a malformed shape is refused below, with the group's shape check)
        groups.setdefault(
            key if _stacks_exactly(a.n_agents, shape[0] if len(shape) == 3 else 1) else (key, i), []
        ).append(i)
    for idx in groups.values():
        if len(idx) == 1:
            out[idx[0]] = agents[idx[0]].q_values(observations[idx[0]])
            continue
        group = [agents[i] for i in idx]
        a0, P = group[0], group[0].n_agents
        obs = np.asarray(observations[idx[0]]).shape
        if len(obs) != 3 or obs[1:] != (P, a0.obs_dim):
            raise ValueError(f"obs must have shape (B, {P}, {a0.obs_dim}), got {obs}")
        x = np.concatenate([np.asarray(observations[i], np.float32).transpose(1, 0, 2) for i in idx])  # (S*P, B, D)
        with torch.no_grad():
            q = a0.online.forward_with(_stacked_params(group, "online"), torch.from_numpy(x)).numpy()
        for k, i in enumerate(idx):
            out[i] = (q[k * P : (k + 1) * P].transpose(1, 0, 2), None)
    return out


def _stacked_params(agents, network: str, version: tuple | None = None) -> dict:
    """Each parameter of the agents' ``network`` ("online" or "target"), concatenated over agents
    (agent-major: agent k's predators are rows k*P..k*P+P-1). Target parameters are cached per
    ``version`` (they change only when an agent syncs or loads)."""
    if version is not None:
        hit = _TARGET_CACHE.get(version)
        if hit is not None:
            return hit
    lists = [a._named_params if network == "online" else a._target_named for a in agents]
    with torch.no_grad():
        params = {n: torch.cat([named[i][1] for named in lists]) for i, (n, _) in enumerate(lists[0])}
    if version is not None:
        _TARGET_CACHE.clear()  # one stack at a time: the versions of the last one
        _TARGET_CACHE[version] = params
    return params


_TARGET_CACHE: dict = {}
_VERSIONS = itertools.count(1)  # target-network versions, unique over every agent of the process


def _update_stack(agents: list, fields: list[dict]) -> list[dict]:
    a0 = agents[0]
    S, P = len(agents), a0.n_agents
    one = S == 1

    def cat(k):
        return fields[0][k] if one else np.concatenate([f[k] for f in fields])

    obs_np, action_np, mask_np = cat("obs"), cat("action"), cat("next_mask")
    reward, next_obs, discount = (torch.from_numpy(cat(k)) for k in ("reward", "next_obs", "discount"))
    weight = None if fields[0]["weight"] is None else torch.from_numpy(cat("weight"))
    R, b = obs_np.shape[0], obs_np.shape[1]  # R = S * P stacked predators
    obs = torch.from_numpy(obs_np)
    all_legal = np.count_nonzero(mask_np) == mask_np.size  # (counting is the cheapest reduction of a bool array)
    if not all_legal:
        any_legal_np = mask_np.any(axis=-1)
        every_row = np.count_nonzero(any_legal_np) == any_legal_np.size  # every next state has a legal action
    # (asked of the class: nn.Module's attribute lookup of a missing name costs microseconds)
    manual = hasattr(type(a0.online), "backward_numpy")  # the attention network: its backward is hand-written
    by_hand = not manual and hasattr(type(a0.online), "backward_with")  # the MLP: its backward written out in torch
    if one:
        on_params = tg_params = None
    else:
        on_params = _stacked_params(agents, "online")
        tg_params = _stacked_params(agents, "target", tuple(a._target_version for a in agents))

    if manual:
        # the attention network, all in numpy: the online network on the batch, the target network
        # (and with Double DQN the online one) on the next states, as one stacked forward pass of
        # 2 (3) x R networks; the backward then runs on the first R (each network's rows are their
        # own slice of every stacked product, so this is the same as separate passes)
        w = a0.online._numpy_params() if one else _np_views(on_params)  # the online weights, for both passes
        w_tg = a0.target._numpy_params() if one else _np_views(tg_params)
        version = a0._target_version if one else tuple(a._target_version for a in agents)
        w_all = _stacked_weights(agents, w, w_tg, a0.double, version)
        nx = next_obs.numpy()
        x_all = np.concatenate([obs_np, nx, nx] if a0.double else [obs_np, nx])
        q_np, _, cache = a0.online._forward_numpy(x_all, keep=True, w=w_all, keep_rows=R)
        q_stacked = torch.from_numpy(q_np)
        q_all, next_q, online_next = q_stacked[:R], q_stacked[R : 2 * R], q_stacked[2 * R :]
    else:
        with torch.no_grad():
            if by_hand:  # (the shapes were checked with the batch)
                net = a0.target if one else a0.online
                next_q = net.forward_with(None if one else tg_params, next_obs)
                online_next = a0.online.forward_with(on_params, next_obs) if a0.double else None
            elif one:
                next_q = a0._forward(a0.target, next_obs)
                online_next = a0._forward(a0.online, next_obs) if a0.double else None
            else:
                next_q = a0.online.forward_with(tg_params, next_obs)
                online_next = a0.online.forward_with(on_params, next_obs) if a0.double else None
    with torch.no_grad():
        if a0.double:
            if not all_legal:
                online_next = online_next.masked_fill(torch.from_numpy(~mask_np), float("-inf"))
            best = online_next.argmax(dim=-1, keepdim=True)
            next_v = next_q.gather(-1, best).squeeze(-1)
            if not (all_legal or every_row):  # where(True, v, 0) is v: skipped when all rows have one
                next_v = torch.where(torch.from_numpy(any_legal_np), next_v, torch.zeros(()))
        else:  # the max over legal actions in numpy (a max is exact: the same value whoever takes it)
            nq = next_q.numpy()
            v = _row_max(nq if all_legal else np.where(mask_np, nq, np.float32(-np.inf)))
            if not (all_legal or every_row):
                v = np.where(any_legal_np, v, np.float32(0.0))
            next_v = torch.from_numpy(v)
        target = torch.addcmul(reward, discount, next_v)

    # The loss head's backward is done by hand with the very kernels autograd would call
    # (the graph is sum -> mean -> * weight -> smooth_l1/mse -> gather): autograd then starts at
    # the network's output, which saves six graph nodes per step and gives the same gradients; the
    # MLP's backward is written out too (StackedMLP.backward_with, the kernels of autograd's formulas),
    # so its update records no graph at all. (The attention network's q_all and its backward's cache
    # came from the stacked forward above.)
    if by_hand:
        q_all, inputs = a0.online.forward_keep(on_params, obs)  # (R, b, A), and what its backward needs
    elif not manual and one:
        q_all = a0._forward(a0.online, obs)  # (P, b, A), records the graph of the network
    elif not manual:
        for t in on_params.values():
            t.requires_grad_(True)
        q_all = a0.online.forward_with(on_params, obs)
    with torch.no_grad():
        # Q of the actions taken, and below the gradient of Q that has it at those actions, 0 elsewhere
        # (gather and its backward, a scatter_add into zeros), by indexing numpy arrays: exact copies
        taken = _taken_index(R, b, a0.n_actions, action_np)  # flat indices into (R, b, A)
        q_np = q_all.detach().numpy().reshape(-1)[taken].reshape(R, b)
        q = torch.from_numpy(q_np)  # (R, b)
        per_sample = a0._loss_fwd(q, target)  # (R, b)
        g_out = a0._mean_grad(R, b)  # d(sum_p mean_b)/d(per-sample loss): 1/b, as MeanBackward
        if weight is not None:  # (elementwise float32 products: numpy's are torch's, and cheaper)
            w_np = weight.numpy()
            per_sample = torch.from_numpy(per_sample.numpy() * w_np)
            g_out = torch.from_numpy(g_out.numpy() * w_np)  # MulBackward: grad * weight
        per_agent = per_sample.mean(dim=1)  # (R,): each predator's own loss
        g_q = a0._loss_bwd(g_out, q, target)
        g_all = torch.zeros(q_all.shape, dtype=q_all.dtype)  # (torch's allocation, as the backward's input was)
        g_all.numpy().reshape(-1)[taken] = g_q.numpy().reshape(-1) + np.float32(0.0)  # scatter_add's 0 + g
    if by_hand and one:  # the gradients written straight into the flat gradient buffer
        a0._link_grads(zero=False)  # (every entry is written)
        a0.online.backward_with(None, inputs, g_all, out={n: p.grad for n, p in a0._named_params})
        a0._flat.grad.add_(0.0)  # autograd accumulates into the zeroed buffer: 0 + g (so -0 becomes +0)
    elif by_hand:
        grads = a0.online.backward_with(on_params, inputs, g_all)
    elif manual and one:  # the gradients written straight into the flat gradient buffer
        a0._link_grads()
        a0.online.backward_numpy(cache, g_all.numpy(), w=w, out=a0._grad_arrays())
    elif manual:
        grads = a0.online.backward_numpy(cache, g_all.numpy(), w=w)
    elif one:
        a0._link_grads()  # zero the flat gradient buffer
        q_all.backward(g_all)  # grad of slice i = grad of predator i's loss
    else:
        q_all.backward(g_all)
        grads = {n: t.grad for n, t in on_params.items()}
    if not (manual or one):
        # agent k's rows of every parameter's gradient, in the order of its flat buffer (its parameters'
        # order, each (P, ...) block row-major): row k of one (S, K) tensor, whose rows are the agents'
        # gradient buffers, written with one op
        buf = _shared_grads(agents)
        pieces = [grads[name].reshape(S, -1) for name, _ in a0._named_params]
        if buf.shape[1] > a0._flat.numel():  # each row padded to 64 bytes: the pad's zeros complete it
            pieces.append(_zeros(S, buf.shape[1] - a0._flat.numel(), buf.dtype))
        torch.cat(pieces, dim=1, out=buf)
    for k, a in enumerate(agents):
        rows = slice(k * P, (k + 1) * P)
        if manual and not one:
            a._link_grads()
            for name, p in a._named_params:
                p.grad.numpy()[...] = grads[name][rows]  # p.grad is a view of the flat gradient buffer
        elif not one:
            a._link_grads(zero=False)  # (the parameters' .grad views of the shared rows)
    _step_together(agents)
    # the outputs of all agents at once: |y - Q| elementwise in numpy (the same float32 subtraction);
    # each agent's mean loss and mean Q as one reduction per row of the (S, ...) stack, which reduces
    # each row as the reduction of that agent's slice alone would (the same inner reduction, of the
    # same length), and one conversion to Python floats
    td = np.abs(target.numpy() - q_np)
    losses = per_agent.reshape(S, P).mean(dim=1).tolist()
    q_means = q.reshape(S, P * b).mean(dim=1).tolist()
    return [a._finish(losses[k], td[k * P : (k + 1) * P], q_means[k]) for k, a in enumerate(agents)]


def _row_max(a: np.ndarray) -> np.ndarray:
    """``a.max(axis=-1)``; over a few actions as elementwise maxima of the columns (numpy's reduction
    over a short last axis costs several times that)."""
    A = a.shape[-1]
    if A > 8 or A < 2:
        return a.max(axis=-1)
    v = np.maximum(a[..., 0], a[..., 1])
    for i in range(2, A):
        np.maximum(v, a[..., i], out=v)
    return v


_SHARED_GRADS: dict = {}


def _shared_grads(agents: list) -> torch.Tensor:
    """An (S, K') buffer whose row k begins with agent k's flat gradient buffer (``agents[k]._flat.grad``
    is ``buf[k, :K]``, put in on the first stacked update of this group, its current contents copied):
    the stacked update then writes every agent's gradient with one op. Kept per group of agents.

    Each row is padded to a multiple of 64 bytes (K' >= K), so every agent's gradient starts on a
    64-byte boundary, as a buffer of its own does (torch's CPU allocator aligns to 64 bytes): the
    kernels that read it (clipping's ``mv``, Adam's fused step) take the same paths as when the agent
    updates alone. Unpadded, row k began at k * K * 4 bytes, and MKL's matrix-vector product summed a
    misaligned gradient in another order: the clipped gradients differed in their last bits
    (2 of the default experiment's 40 runs diverged from their runs alone, in epoch 10)."""
    key = tuple(id(a) for a in agents)
    K = agents[0]._flat.numel()
    width = -(-K // _ALIGN_FLOATS) * _ALIGN_FLOATS
    buf = _SHARED_GRADS.get(key)
    if buf is None or buf.shape[1] != width:
        if len(_SHARED_GRADS) > 16:  # a few groups live at once; agents that are gone leave theirs behind
            _SHARED_GRADS.clear()
        buf = _SHARED_GRADS[key] = torch.zeros(len(agents), width, dtype=agents[0]._flat.dtype)
    for k, a in enumerate(agents):
        row = buf[k, :K]
        if a._flat.grad is None or a._flat.grad.data_ptr() != row.data_ptr():
            if a._flat.grad is not None:
                row.copy_(a._flat.grad)
            a._flat.grad = row
    return buf


_ALIGN_FLOATS = 16  # 64 bytes of float32: torch's CPU allocation alignment (c10 gAlignment)
_ZEROS: dict = {}


def _zeros(rows: int, cols: int, dtype) -> torch.Tensor:
    """A cached (rows, cols) tensor of zeros (never written)."""
    z = _ZEROS.get((rows, cols, dtype))
    if z is None:
        if len(_ZEROS) > 16:
            _ZEROS.clear()
        z = _ZEROS[(rows, cols, dtype)] = torch.zeros(rows, cols, dtype=dtype)
    return z


_ROW_OFFSETS: dict = {}


def _taken_index(R: int, b: int, A: int, action: np.ndarray) -> np.ndarray:
    """The flat indices into a C-contiguous (R, b, A) array of each row's ``action`` (R, b)."""
    offsets = _ROW_OFFSETS.get((R * b, A))
    if offsets is None:  # row i starts at i * A (a few shapes live at once)
        if len(_ROW_OFFSETS) > 16:
            _ROW_OFFSETS.clear()
        offsets = _ROW_OFFSETS[(R * b, A)] = np.arange(0, R * b * A, A, dtype=np.int64)
    return offsets + action.reshape(-1)


def _step_together(agents: list) -> None:
    """Each agent's gradient clipping and optimizer step, the plain-Adam ones in one fused call
    (:func:`_fused_adam_steps`: each agent's parameters step as they would alone, bit for bit)."""
    fast = []
    for a in agents:
        if a.grad_clip:
            a._clip_per_agent(a.grad_clip)
        st = a._fast_adam()
        if st is None:
            a.optimizer.step()
        else:
            fast.append((a._flat, *st))
    if fast:
        _fused_adam_steps(fast)


_WEIGHTS_CACHE: dict = {}


def _stacked_weights(agents: list, w: dict, w_tg: dict, double: bool, version) -> dict:
    """The attention update's stacked weights: per parameter, the online networks' rows, the target
    networks' rows, and (Double DQN) the online rows again, as :func:`numpy.concatenate` of the three
    would give, in buffers kept per group of agents: the online rows are copied in every update, the
    target rows only when ``version`` (the agents' target versions, renewed whenever a target network
    changes) differs from the last time."""
    key = (tuple(id(a) for a in agents), bool(double))
    ent = _WEIGHTS_CACHE.get(key)
    parts = 3 if double else 2
    if ent is None or any(
        b.shape[1:] != w[n].shape[1:] or b.shape[0] != parts * w[n].shape[0] for n, b in ent[1].items()
    ):
        if len(_WEIGHTS_CACHE) > 16:  # a few groups live at once; agents that are gone leave theirs behind
            _WEIGHTS_CACHE.clear()
        ent = _WEIGHTS_CACHE[key] = [
            None,
            {n: np.empty((parts * a.shape[0],) + a.shape[1:], a.dtype) for n, a in w.items()},
        ]
    bufs = ent[1]
    for n, b in bufs.items():
        r = w[n].shape[0]
        b[:r] = w[n]
        if double:
            b[2 * r :] = w[n]
    if ent[0] != version:
        for n, b in bufs.items():
            r = w[n].shape[0]
            b[r : 2 * r] = w_tg[n]
        ent[0] = version
    return bufs


def _np_views(params: dict) -> dict:
    return {n: t.detach().numpy() for n, t in params.items()}


class JointDQN:
    """The joint-policy baseline: one DQN over the joint action space ``A**P`` (paper IV.B).

    The network sees predator 0's observation (which locates everyone) and outputs one Q-value per
    joint action; joint index ``j = sum_p a_p * A**(P-1-p)`` (predator 0 most significant, the
    order of ``itertools.product``; :meth:`encode` / :meth:`decode`). A joint action is legal when
    every predator's part is (the product of the per-agent masks, :meth:`joint_mask`). Raises
    ``ValueError`` when ``A**P`` exceeds :data:`MAX_JOINT_ACTIONS` (4096).

    ``update`` takes either batch form:

    - the per-agent replay batch (leading axes (P, b), the same transitions in every row, as with
      uniform shared sampling; if ``index`` differs between rows it raises): it uses predator 0's
      ``obs``/``next_obs``, the agents' actions encoded, the *team reward* (sum of the agents'
      rewards), predator 0's ``discount`` and ``weight``, and the joint ``next_mask``; ``td_abs``
      comes back (P, b), the joint TD error repeated for every predator;
    - a joint batch (leading axis 1: ``action`` joint indices (1, b), ``reward`` the team reward,
      ``next_mask`` (1, b, A**P)), as a single-agent replay of joint transitions stores it;
      ``td_abs`` comes back (1, b).

    Other arguments as :class:`IndependentDQN`; ``act`` returns per-predator actions (decoded) and,
    as ``q``, the max-marginals ``q[b, p, a] = max over joint actions with a_p = a of Q``.
    """

    kind = "JointDQN"

    def __init__(
        self,
        n_agents: int,
        obs_dim: int,
        n_actions: int,
        *,
        network: str = "mlp",
        layout: TokenLayout | None = None,
        hidden=(64, 64),
        lr: float | None = None,
        optimizer: str = "adam",
        target_update: int = 1000,
        double: bool = False,
        grad_clip: float | None = 10.0,
        loss: str = "huber",
        seed: int = 0,
        **network_kwargs,
    ):
        self.n_agents, self.obs_dim, self.n_actions = int(n_agents), int(obs_dim), int(n_actions)
        if self.n_agents < 1 or self.n_actions < 1:
            raise ValueError(f"n_agents and n_actions must be positive, got {n_agents}, {n_actions}")
        J = self.n_actions**self.n_agents
        if J > MAX_JOINT_ACTIONS:
            raise ValueError(
                f"the joint action space of {self.n_agents} predators with {self.n_actions} actions has "
                f"{self.n_actions}**{self.n_agents} = {J} actions, more than {MAX_JOINT_ACTIONS}: "
                f"use IndependentDQN (the independent policy) for this many predators"
            )
        self.n_joint = J
        if network == "attention" and layout is None:
            layout = _infer_layout(self.n_agents, self.obs_dim)
        self.core = IndependentDQN(
            1,
            obs_dim,
            J,
            network=network,
            layout=layout,
            hidden=hidden,
            lr=lr,
            optimizer=optimizer,
            target_update=target_update,
            double=double,
            grad_clip=grad_clip,
            loss=loss,
            seed=seed,
            **network_kwargs,
        )
        self.table = np.stack(np.unravel_index(np.arange(J), (self.n_actions,) * self.n_agents), axis=-1)  # (J, P)
        self.radix = self.n_actions ** np.arange(self.n_agents - 1, -1, -1, dtype=np.int64)  # (P,)

    # ------------------------------------------------------------------ joint actions
    def encode(self, actions) -> np.ndarray:
        """Per-agent actions (..., P) -> joint indices (...)."""
        actions = np.asarray(actions, dtype=np.int64)
        if actions.shape[-1:] != (self.n_agents,):
            raise ValueError(f"actions must end in an axis of {self.n_agents} predators, got {actions.shape}")
        return actions @ self.radix

    def decode(self, joint) -> np.ndarray:
        """Joint indices (...) -> per-agent actions (..., P)."""
        return self.table[np.asarray(joint, dtype=np.int64)]

    def joint_mask(self, mask) -> np.ndarray:
        """Per-agent legal masks (..., P, A) -> joint legal mask (..., A**P) (all parts legal)."""
        mask = np.asarray(mask, dtype=bool)
        if mask.shape[-2:] != (self.n_agents, self.n_actions):
            raise ValueError(f"mask must end in ({self.n_agents}, {self.n_actions}), got {mask.shape}")
        parts = mask[..., np.arange(self.n_agents), self.table]  # (..., J, P)
        return parts.all(axis=-1)

    # ------------------------------------------------------------------ acting
    @property
    def lr(self):
        return self.core.lr

    @property
    def updates(self):
        return self.core.updates

    @property
    def online(self):
        return self.core.online

    def act(self, obs: np.ndarray, mask: np.ndarray, epsilon: float, rng: np.random.Generator, draws: bool = False):
        """Epsilon-greedy over legal joint actions; obs (B, P, D), mask (B, P, A).

        Returns ``(actions (B, P) int64, q (B, P, A) max-marginals, attention (B, P, E) or None)``
        (the attention, of the one network, is repeated for every predator).
        """
        obs = np.asarray(obs, dtype=np.float32)
        if obs.ndim != 3 or obs.shape[1:] != (self.n_agents, self.obs_dim):
            raise ValueError(f"obs must have shape (B, {self.n_agents}, {self.obs_dim}), got {obs.shape}")
        B = obs.shape[0]
        jm = self.joint_mask(mask)[:, None]  # (B, 1, J)
        qj, attn = self.core.q_values(obs[:, :1])  # (B, 1, J)
        joint, drawn = _epsilon_greedy(qj, jm, epsilon, rng, with_draws=True)  # uniform over legal joint actions
        joint = joint[:, 0]
        grid = qj[:, 0].reshape((B,) + (self.n_actions,) * self.n_agents)
        marg = np.stack(
            [
                grid.max(axis=tuple(ax for ax in range(1, self.n_agents + 1) if ax != p + 1))
                for p in range(self.n_agents)
            ],
            axis=1,
        )
        if attn is not None:
            attn = np.repeat(attn, self.n_agents, axis=1)
        if draws:  # one draw for the joint action: every predator's action was drawn with it
            return self.decode(joint), marg.astype(np.float32), attn, np.repeat(drawn, self.n_agents, axis=1)
        return self.decode(joint), marg.astype(np.float32), attn

    # ------------------------------------------------------------------ learning
    def joint_batch(self, batch: dict) -> dict:
        """The single-network batch (leading axis 1) of a per-agent (P, b) or joint (1, b) batch."""
        P, J = self.n_agents, self.n_joint
        next_mask = np.asarray(batch["next_mask"])
        if next_mask.shape[0] == 1 and next_mask.shape[-1] == J:
            return batch  # already joint
        if next_mask.ndim != 3 or next_mask.shape[0] != P or next_mask.shape[-1] != self.n_actions:
            raise ValueError(
                f"batch['next_mask'] has shape {next_mask.shape}: expected a per-agent batch "
                f"({P}, b, {self.n_actions}) or a joint batch (1, b, {J})"
            )
        if "index" in batch:
            index = np.asarray(batch["index"])
            if index.ndim == 2 and not (index == index[:1]).all():
                raise ValueError(
                    "JointDQN needs the same transitions in every predator's rows (batch['index'] "
                    "differs between predators): sample the replay with shared indices"
                )
        out = {
            "obs": np.asarray(batch["obs"])[:1],
            "action": self.encode(np.asarray(batch["action"]).T)[None],
            "reward": np.asarray(batch["reward"], dtype=np.float32).sum(axis=0, keepdims=True),
            "next_obs": np.asarray(batch["next_obs"])[:1],
            "discount": np.asarray(batch["discount"])[:1],
            "next_mask": self.joint_mask(next_mask.transpose(1, 0, 2))[None],
        }
        if batch.get("weight") is not None:
            out["weight"] = np.asarray(batch["weight"])[:1]
        return out

    def update(self, batch: dict) -> dict:
        """One gradient step on the team transition (see the class docstring for the batch forms)."""
        jb = self.joint_batch(batch)
        out = self.core.update(jb)
        if jb is not batch:
            out["td_abs"] = np.repeat(out["td_abs"], self.n_agents, axis=0)
        return out

    def sync_target(self):
        self.core.sync_target()

    # ------------------------------------------------------------------ persistence
    def state_dict(self) -> dict:
        return {
            "kind": self.kind,
            "n_agents": self.n_agents,
            "n_actions": self.n_actions,
            "core": self.core.state_dict(),
        }

    def load_state_dict(self, state: dict):
        if state.get("kind") != self.kind:
            raise ValueError(f"this is a {self.kind} state dict? got kind {state.get('kind')!r}")
        if (state["n_agents"], state["n_actions"]) != (self.n_agents, self.n_actions):
            raise ValueError(
                f"cannot load: the saved joint agent has {state['n_agents']} predators x "
                f"{state['n_actions']} actions, this one {self.n_agents} x {self.n_actions}"
            )
        self.core.load_state_dict(state["core"])

    def load_transfer(self, state_dict: dict, n_agents_src: int | None = None):
        """Transfer needs the same joint action space (same predators and actions): a plain load."""
        n_src = state_dict.get("n_agents", n_agents_src)
        if n_src != self.n_agents:
            raise ValueError(
                f"a joint-policy network cannot move from {n_src} to {self.n_agents} predators (its "
                f"output is the joint action space); use IndependentDQN with network='attention'"
            )
        self.core.load_transfer(state_dict["core"], 1)


def _infer_layout(n_agents, obs_dim):
    rest = obs_dim - 2 - 2 * (n_agents - 1)
    if rest < 0 or rest % 3:
        raise ValueError(
            f"cannot infer the token layout of obs_dim={obs_dim} for {n_agents} predators; "
            f"pass layout=TokenLayout.from_obs_layout(core.obs_layout)"
        )
    return TokenLayout.for_task(n_agents, rest // 3)
