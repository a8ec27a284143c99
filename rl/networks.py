"""Q-networks with parameters stacked over predators: all agents' forward/backward in one go.

Every parameter has a leading agent dimension P; agent ``i`` owns slice ``[i]`` and nothing else,
so the networks of P predators are P *independent* networks (the paper's independent policy)
that happen to be evaluated together with batched matrix products (``torch.baddbmm`` /
``torch.einsum``) instead of a Python loop over agents. Inputs are (P, N, D): agent ``i``'s
batch of N observations in row ``i``.

- :class:`StackedMLP` — the plain baseline: (P, N, D) -> Q (P, N, A).
- :class:`KnowledgeAttentionNet` — the knowledge attention network: each observation is split
  into entity tokens typed by their state-ontology class (:mod:`rl.tokens`); the self token
  attends over all present entities; returns Q (P, N, A) and the attention weights (P, N, E)
  (``forward_heads``: per head, (P, N, H, E)). Its parameter shapes do not depend on the number
  of prey, predators, prey-neighbour or salient cells or the grid size (observations are
  normalised coordinates), so one set of weights serves any task. ``reference_forward`` is its
  readable definition; ``forward`` computes the same with fewer ops (and in numpy when acting).

Both initialise deterministically from a torch seed (or a given ``torch.Generator``), with
PyTorch's ``nn.Linear`` default scheme (uniform in +-1/sqrt(fan_in)) drawn agent by agent.
:func:`tile_agents` maps a stacked state dict of ``n_src`` agents to ``n_dst`` agents (agent
``i`` takes source agent ``i % n_src``), which is how a model moves to a task with another
number of predators.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from . import attention_jit as _attention_jit
from .tokens import FEATURE_DIM, N_TYPES, TokenLayout


def _generator(seed, generator):
    if generator is not None:
        return generator
    g = torch.Generator()
    g.manual_seed(int(seed))
    return g


def _uniform(shape, fan_in, g):
    bound = 1.0 / math.sqrt(fan_in) if fan_in > 0 else 0.0
    return nn.Parameter((torch.rand(shape, generator=g) * 2.0 - 1.0) * bound)


class StackedMLP(nn.Module):
    """P independent MLPs ``D -> hidden... -> A`` (ReLU) evaluated with one ``baddbmm`` per layer.

    ``weight{l}`` has shape (P, fan_in, fan_out) and ``bias{l}`` (P, 1, fan_out); agent i's
    network is exactly ``nn.Sequential(nn.Linear, nn.ReLU, ...)`` with ``Linear.weight =
    weight{l}[i].T`` and ``Linear.bias = bias{l}[i, 0]``.
    """

    returns_attention = False

    def __init__(
        self,
        n_agents: int,
        in_dim: int,
        n_actions: int,
        hidden=(64, 64),
        *,
        seed: int = 0,
        generator: torch.Generator | None = None,
    ):
        super().__init__()
        self.n_agents, self.in_dim, self.n_actions = int(n_agents), int(in_dim), int(n_actions)
        self.hidden = tuple(int(h) for h in hidden)
        if self.n_agents < 1 or self.in_dim < 1 or self.n_actions < 1 or any(h < 1 for h in self.hidden):
            raise ValueError(
                f"StackedMLP needs positive sizes, got n_agents={n_agents}, in_dim={in_dim}, "
                f"n_actions={n_actions}, hidden={hidden}"
            )
        g = _generator(seed, generator)
        sizes = (self.in_dim, *self.hidden, self.n_actions)
        self.n_layers = len(sizes) - 1
        P = self.n_agents
        for l, (fi, fo) in enumerate(zip(sizes[:-1], sizes[1:])):
            w = torch.empty(P, fi, fo)
            b = torch.empty(P, 1, fo)
            for i in range(P):  # agent by agent, so agent i's init does not depend on P
                w[i] = _uniform((fo, fi), fi, g).data.T
                b[i, 0] = _uniform((fo,), fi, g).data
            self.register_parameter(f"weight{l}", nn.Parameter(w))
            self.register_parameter(f"bias{l}", nn.Parameter(b))
        self._layers = [(f"weight{l}", f"bias{l}") for l in range(self.n_layers)]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (P, N, D) -> Q (P, N, A)."""
        if x.dim() != 3 or x.shape[0] != self.n_agents or x.shape[2] != self.in_dim:
            raise ValueError(f"StackedMLP expects input (P={self.n_agents}, N, D={self.in_dim}), got {tuple(x.shape)}")
        return self.forward_with(None, x)

    def forward_with(self, params: dict | None, x: torch.Tensor) -> torch.Tensor:
        """:meth:`forward` with other weights of the same names and per-agent shapes, stacked over any
        number of agents (``None``: this module's own): e.g. several seeds' networks concatenated."""
        last = self.n_layers - 1
        params = self._parameters if params is None else params  # (not getattr: nn.Module's is slow)
        for l, (wn, bn) in enumerate(self._layers):
            x = torch.baddbmm(params[bn], x, params[wn])
            if l < last:
                x = x.relu_()  # (in place: the same values, one allocation fewer)
        return x

    def forward_keep(self, params: dict | None, x: torch.Tensor) -> tuple[torch.Tensor, list]:
        """:meth:`forward_with` without autograd, also returning what :meth:`backward_with` needs
        (every layer's input): the training forward of :func:`rl.agents.update_together`, whose
        backward is written out (autograd's graph and engine cost more than the products themselves
        on networks this small). The same kernels on the same tensors, so the same Q-values."""
        inputs = []
        last = self.n_layers - 1
        params = self._parameters if params is None else params
        with torch.no_grad():
            for l, (wn, bn) in enumerate(self._layers):
                inputs.append(x)
                x = torch.baddbmm(params[bn], x, params[wn])
                if l < last:
                    x = x.relu_()  # (in place: the same values, one allocation fewer)
        return x, inputs

    def backward_with(self, params: dict | None, inputs: list, g: torch.Tensor, out: dict | None = None) -> dict:
        """The gradient of ``sum(Q * g)`` w.r.t. every parameter, by name, for the Q-values of
        ``forward_keep(params, x)`` (``inputs`` its second value): what autograd computes, with the
        kernels its backward formulas call, so bit for bit the same: ``baddbmm``'s input and weight
        gradients are ``bmm`` with the other factor transposed, its bias gradient the sum over rows
        (autograd's reduction of a broadcast input), ``relu``'s ``threshold_backward`` on its output.
        ``out``: tensors by name (the parameters' shapes, contiguous) to write the gradients into,
        e.g. views of a flat gradient buffer (the returned dict then holds them)."""
        o = (out or {}).get
        params = self._parameters if params is None else params
        grads: dict = {}
        with torch.no_grad():
            for l in reversed(range(self.n_layers)):
                wn, bn = self._layers[l]
                x = inputs[l]
                grads[bn] = torch.sum(g, 1, keepdim=True, out=o(bn))
                grads[wn] = torch.bmm(x.transpose(1, 2), g, out=o(wn))
                if l:
                    g = _THRESHOLD_BACKWARD(g.bmm(params[wn].transpose(1, 2)), x, 0)
        return grads

    def q_and_attention(self, x):
        return self.forward(x), None

    def extra_repr(self):
        return f"n_agents={self.n_agents}, in_dim={self.in_dim}, hidden={self.hidden}, n_actions={self.n_actions}"


_THRESHOLD_BACKWARD = torch.ops.aten.threshold_backward.default
"""relu's backward kernel (autograd's ReluBackward: the gradient where the output is positive)."""


_NUMPY_ROWS = 1 << 16
#: at most this many rows (agents x observations) go through the compiled whole-network loop
#: (rl.attention_jit.forward_rows) when no gradient is needed: acting; more go through numpy's matmuls
_KERNEL_ROWS = 32
"""Inference on at most this many rows per agent runs in numpy (acting, the DQN target's forward on a
batch of 64: both faster than torch's ops on arrays this small); larger batches in torch."""


class KnowledgeAttentionNet(nn.Module):
    """The knowledge attention Q-network over state-ontology entity tokens, stacked over P agents.

    For each observation: split into tokens (:class:`rl.tokens.TokenLayout`); embed each token
    with a linear map of its features chosen by its ontology class plus a learned embedding of
    that class (``embed = tokens @ W[type] + type_embedding[type]``); the self token's embedding
    is the query of ``n_layers`` rounds of multi-head attention over all tokens (absent entities
    masked out; the self token is always present, so every softmax has support), each round
    ``h <- LayerNorm(h + Wo . attention(h Wq, E Wk, E Wv))``; then an MLP head on ``h`` gives
    the Q-values. The last round's attention is returned per head by :meth:`forward_heads`
    ((P, N, H, E): each head's weights sum to 1 over the present entities and are exactly 0 on
    masked ones) and averaged over heads by :meth:`forward` ((P, N, E): a mean of distributions,
    so it sums to 1 too).

    Parameter shapes: (P, n_types=6, F=3, d), (P, 6, d), (P, d, d) x 4 per round, (P, d, hidden),
    (P, hidden, A) and biases — none depends on the task's E, number of predators, prey, salient
    cells or grid size. ``layout`` fixes only how observations split (it can be swapped with
    :meth:`set_layout`). A state dict saved when there were only the first four entity classes
    loads with the new classes' rows zero (:meth:`upgrade_state_dict`).
    """

    returns_attention = True

    def __init__(
        self,
        n_agents: int,
        layout: TokenLayout,
        n_actions: int,
        d_model: int = 32,
        n_heads: int = 2,
        *,
        n_layers: int = 1,
        hidden: int = 64,
        seed: int = 0,
        generator: torch.Generator | None = None,
    ):
        super().__init__()
        self.n_agents, self.n_actions = int(n_agents), int(n_actions)
        self.d_model, self.n_heads, self.n_layers, self.hidden = int(d_model), int(n_heads), int(n_layers), int(hidden)
        if self.n_agents < 1 or self.n_actions < 1 or self.hidden < 1 or self.n_layers < 1:
            raise ValueError("KnowledgeAttentionNet needs positive n_agents, n_actions, hidden and n_layers")
        if self.n_heads < 1 or self.d_model % self.n_heads:
            raise ValueError(f"d_model ({d_model}) must be a positive multiple of n_heads ({n_heads})")
        self.d_head = self.d_model // self.n_heads
        self.set_layout(layout)
        g = _generator(seed, generator)
        P, d, T, Fd = self.n_agents, self.d_model, N_TYPES, FEATURE_DIM

        def stack(shape, fan_in):
            return nn.Parameter(torch.stack([_uniform(shape, fan_in, g).data for _ in range(P)]))

        self.token_weight = stack((T, Fd, d), Fd)  # per-class linear map of token features
        self.type_embedding = stack((T, d), Fd)  # learned embedding of each ontology class
        self.attn = nn.ParameterList()
        for _ in range(self.n_layers):
            self.attn.append(stack((d, d), d))  # Wq
            self.attn.append(stack((d, d), d))  # Wk
            self.attn.append(stack((d, d), d))  # Wv
            self.attn.append(stack((d, d), d))  # Wo
            self.attn.append(stack((1, d), d))  # bo
        self.head_w0 = stack((d, self.hidden), d)
        self.head_b0 = stack((1, self.hidden), d)
        self.head_w1 = stack((self.hidden, self.n_actions), self.hidden)
        self.head_b1 = stack((1, self.n_actions), self.hidden)

    def set_layout(self, layout: TokenLayout):
        """Use another token layout (another task) with the same weights."""
        if not isinstance(layout, TokenLayout):
            raise TypeError(f"layout must be a rl.tokens.TokenLayout, got {type(layout).__name__}")
        if layout.types[0] != 0:
            raise ValueError("the first token of the layout must be the SelfLocation token")
        self.layout = layout
        E, D, TF = layout.n_entities, layout.obs_dim, N_TYPES * FEATURE_DIM
        self.register_buffer("_types", torch.tensor(layout.types), persistent=False)
        # constant matrices of the fast path (forward): the token embedding of all E tokens is one
        # matmul of the observation with M = select @ token_weight (M[i, e*d:(e+1)*d] the weight row
        # of token e's feature that reads observation entry i) plus a bias, the class embedding and
        # the layout's constants times their weight rows (const_select @ token_weight)
        select = torch.zeros(D, E, TF)
        const_select = torch.zeros(E, TF)
        presence = torch.zeros(D, E)
        threshold = torch.full((E,), 0.5)
        const = layout.const if layout.const is not None else None
        for e in range(E):
            for f in range(FEATURE_DIM):
                col = int(layout.types[e]) * FEATURE_DIM + f
                i = int(layout.gather[e, f])
                if i < D:
                    select[i, e, col] = 1.0
                if const is not None:
                    const_select[e, col] = float(const[e, f])
            if layout.presence[e] >= 0:
                presence[int(layout.presence[e]), e] = 1.0
            else:
                threshold[e] = -1.0  # x @ presence is 0 there: never absent
        self._np_layout = {
            "select": select.reshape(D * E, TF).numpy(),
            "const_select": const_select.numpy() if bool(const_select.any()) else None,
            "presence": presence.numpy(),
            "threshold": threshold.numpy(),
            "types": np.asarray(layout.types),
        }
        # for the hand-written backward: select transposed, and which class each token is (T, E)
        self._np_layout["select_t"] = np.ascontiguousarray(self._np_layout["select"].T)
        onehot = np.zeros((N_TYPES, E), np.float32)
        onehot[np.asarray(layout.types), np.arange(E)] = 1.0
        self._np_layout["type_onehot_t"] = onehot
        self._np_layout["scale"] = np.float32(1.0 / math.sqrt(self.d_head))  # the scores' 1/sqrt(d_head)
        # which head each model coordinate k belongs to, for the compiled forward's weight maps
        # (_forward_coef): mask_qk[k, h] = scale if k is head h's (d, H, 1); mask_vo[h, 0, k] = 1 if so
        of_head = np.arange(self.d_model)[:, None] // self.d_head == np.arange(self.n_heads)[None, :]  # (d, H)
        self._np_layout["mask_qk"] = (of_head * self._np_layout["scale"]).astype(np.float32)[:, :, None]
        self._np_layout["mask_vo"] = np.ascontiguousarray(of_head.T.astype(np.float32)[:, None, :])
        # sums over short last axes as matrix products with a ones column: numpy's reductions over an
        # axis of 4-32 entries cost ~10x a one-column matmul on these arrays
        self._np_layout["ones_d"] = np.ones((self.d_model, 1), np.float32)
        self._np_layout["ones_e"] = np.ones((E, 1), np.float32)
        self.register_buffer("_select", select.reshape(D * E, TF), persistent=False)
        self.register_buffer("_const_select", const_select if bool(const_select.any()) else None, persistent=False)
        self.register_buffer("_presence", presence, persistent=False)
        self.register_buffer("_threshold", threshold, persistent=False)

    @property
    def in_dim(self) -> int:
        return self.layout.obs_dim

    def _check(self, x):
        if x.dim() != 3 or x.shape[0] != self.n_agents:
            raise ValueError(f"KnowledgeAttentionNet expects input (P={self.n_agents}, N, D), got {tuple(x.shape)}")
        if x.shape[2] != self.layout.obs_dim:
            raise ValueError(f"observation width {x.shape[2]} does not match the token layout's {self.layout.obs_dim}")

    def forward_heads(self, x: torch.Tensor):
        """x (P, N, D) -> (Q (P, N, A), per-head attention (P, N, H, E)) of the last round.

        Computes :meth:`reference_forward` with fewer, larger ops: the token split and per-class
        embedding of all tokens are one ``baddbmm`` of the observation with a weight matrix
        assembled from ``token_weight`` (the layout's constants folded into its bias); every
        round's keys and values are one ``bmm`` over all tokens; the presence mask is one matmul
        with a 0/1 selection matrix; scores and context are one broadcast product and sum each,
        over all agents, rows, entities and heads at once (batched matmuls of P*N tiny matrices
        are slower on CPU). Without autograd and on at most ``_NUMPY_ROWS`` rows per agent (acting,
        DQN targets) the same computation runs in numpy (:meth:`_forward_numpy`), whose per-op cost on such
        tiny arrays is a fraction of torch's.
        """
        self._check(x)
        if (
            x.shape[1] <= _NUMPY_ROWS
            and x.device.type == "cpu"
            and x.dtype == torch.float32
            and not (torch.is_grad_enabled() and self._grad_needed(x))
        ):
            q, attn = self._forward_numpy(x.detach().numpy())
            return torch.from_numpy(q), torch.from_numpy(attn)
        P, N, D = x.shape
        E, H, dh, d, L = self.layout.n_entities, self.n_heads, self.d_head, self.d_model, self.n_layers
        TF = N_TYPES * FEATURE_DIM
        tw = self.token_weight.reshape(P, TF, d)
        # weight side (no rows): token embeddings emb = x @ W + bias, W (P, D, E, d) from token_weight,
        # bias (P, E, d) the class embedding (+ the layout's constants times their weight rows)
        W = torch.matmul(self._select, tw)  # (P, D*E, d)
        bias = self.type_embedding.index_select(1, self._types)
        if self._const_select is not None:
            bias = bias + torch.matmul(self._const_select, tw)
        # the self token's embedding, and every round's keys and values, are linear in x: fold Wk and
        # Wv into the embedding matrix (weight side, no rows), then one baddbmm each over the rows
        Wx = W.reshape(P, D, E, d)
        h = torch.baddbmm(bias[:, :1], x, Wx[:, :, 0])  # the self token (P, N, d)
        with torch.no_grad():
            absent = (torch.matmul(x, self._presence) <= self._threshold).reshape(P, N, E, 1)
        scale = 1.0 / math.sqrt(dh)
        attn = None
        for l in range(L):
            wq, wk, wv, wo, bo = self.attn[5 * l : 5 * l + 5]
            keys = torch.baddbmm(torch.bmm(bias, wk).reshape(P, 1, E * d), x, torch.bmm(W, wk).reshape(P, D, E * d))
            values = torch.baddbmm(torch.bmm(bias, wv).reshape(P, 1, E * d), x, torch.bmm(W, wv).reshape(P, D, E * d))
            q = torch.bmm(h, wq).reshape(P, N, 1, H, dh)
            scores = (keys.reshape(P, N, E, H, dh) * q).sum(-1) * scale  # (P, N, E, H)
            attn = torch.softmax(scores.masked_fill(absent, float("-inf")), dim=2)
            ctx = (attn.unsqueeze(-1) * values.reshape(P, N, E, H, dh)).sum(2).reshape(P, N, d)  # (P, N, H*dh)
            h = F.layer_norm(torch.baddbmm(h + bo, ctx, wo), (d,))
        z = torch.relu(torch.baddbmm(self.head_b0, h, self.head_w0))
        q_values = torch.baddbmm(self.head_b1, z, self.head_w1)
        return q_values, attn.transpose(2, 3)

    def _grad_needed(self, x) -> bool:
        return x.requires_grad or any(p.requires_grad for p in self.parameters())

    def _numpy_params(self) -> dict:
        """numpy views of the parameters (they alias the live storage, so in-place updates show),
        rebuilt when a parameter's storage moves (``flatten_parameters``, a deepcopy)."""
        params = self.__dict__.get("_np_params")
        if params is None:  # the Parameter objects never change (load_state_dict copies into them)
            params = self.__dict__["_np_params"] = list(self.named_parameters())
        # the first and last parameters' storage stand for all: every path that moves storage
        # (flatten_parameters, a deepcopy, .to()) moves every parameter
        key = (params[0][1].data_ptr(), params[-1][1].data_ptr())
        cache = self.__dict__.get("_np_cache")
        if cache is None or cache[0] != key:
            cache = (key, {n: p.detach().numpy() for n, p in params})
            self.__dict__["_np_cache"] = cache
        return cache[1]

    def _forward_numpy(self, x: np.ndarray, keep: bool = False, w: dict | None = None, keep_rows: int | None = None):
        """:meth:`forward_heads` in numpy: x (P, N, D) float32 -> (Q, attention (P, N, H, E)).

        Keys and values are never formed: a head's scores are its query through ``Wk`` against the
        token embeddings, and its output the attention-weighted embedding through ``Wv`` and ``Wo``;
        both heads' products are fused on the weight side (:func:`_fused_round_weights`). Compiled
        (:mod:`rl.attention_jit`), the tokens are not formed either: every token's embedding is a
        combination of the K = 24 class weight rows (per class, its embedding and F = 3 feature
        rows) with coefficients 1 and the token's features, so a round is one matmul of the rows
        with the weights (the query through ``Wk`` against every class weight row), a per-row kernel
        on 24-vectors (scores, softmax, the attention-weighted coefficients) and one matmul back
        (through ``Wv`` and ``Wo``) (:meth:`_forward_coef`). In numpy (``USE_JIT = False``) the
        per-row products are tiny stacked matmuls ((H, d) x (d, E) and (H, E) x (E, d)) and sums over
        the model or entity axis are products with a ones column. With ``keep``, also what
        :meth:`backward_numpy` needs (a third value): the training forward of
        :meth:`rl.agents.IndependentDQN.update`, whose backward is written by hand (a few dozen numpy
        ops on these arrays cost a fraction of autograd's per-node overhead); ``keep_rows`` keeps it
        for the first ``keep_rows`` of the P stacked networks only (the update evaluates the online
        network on the batch and the target network on the next states in one stacked call, and
        differentiates the first part)."""
        w = self._numpy_params() if w is None else w
        c = self._np_layout
        P, N, D = x.shape  # P: the rows of x and w, this network's agents or several networks' stacked
        if not keep and P * N <= _KERNEL_ROWS:
            kernel = _jit("forward_rows")
            if kernel is not None:  # a few rows (acting): the whole network as one compiled loop
                return self._forward_rows(kernel, x, w)
        if _jit("attend") is not None:
            return self._forward_coef(x, w, keep, keep_rows)
        E, H, d, L = self.layout.n_entities, self.n_heads, self.d_model, self.n_layers
        M = P * N
        tw = w["token_weight"].reshape(P, -1, d)
        W = np.matmul(c["select"], tw)  # (P, D*E, d)
        bias = w["type_embedding"][:, c["types"]]  # (P, E, d)
        if c["const_select"] is not None:
            bias = bias + np.matmul(c["const_select"], tw)
        emb = np.matmul(x, W.reshape(P, D, E * d)) + bias.reshape(P, 1, E * d)  # (P, N, E*d)
        absent = (np.matmul(x, c["presence"]) <= c["threshold"]).reshape(M, 1, E)
        tokens = emb.reshape(M, E, d)  # every row's token embeddings
        tokens_t = tokens.transpose(0, 2, 1)  # (M, d, E), a view (matmul reads it transposed)
        h = emb.reshape(P, N, E, d)[:, :, 0]  # the self token
        ones_d, ones_e = c["ones_d"], c["ones_e"]
        inv_d = np.float32(1.0 / d)
        rows = np.arange(M * H)
        attn = None
        rounds = []
        for l in range(L):
            wq, wk, wv, wo, bo = (w[f"attn.{5 * l + i}"] for i in range(5))
            w_qk, w_vo = _fused_round_weights(wq, wk, wv, wo, H, c["scale"])
            qk = np.matmul(h, w_qk).reshape(M, H, d)  # each head's scaled query through its Wk: scores = qk . token
            scores = np.where(absent, np.float32(-np.inf), np.matmul(qk, tokens_t)).reshape(M * H, E)
            scores = np.exp(scores - scores[rows, scores.argmax(-1)][:, None])  # the row max (never -inf: self)
            attn = (scores / np.matmul(scores, ones_e)).reshape(M, H, E)
            u = np.matmul(attn, tokens).reshape(P, N, H * d)  # attention-weighted token embedding per head
            z = h + np.matmul(u, w_vo) + bo  # sum over heads of u_h Wv_h Wo_h: the output through Wo
            z -= np.matmul(z, ones_d) * inv_d
            rstd = 1.0 / np.sqrt(np.matmul(z * z, ones_d) * inv_d + np.float32(1e-5))
            h_next = z * rstd
            if keep:
                rounds.append((h, qk, attn, u, h_next, rstd, w_qk, w_vo))
            h = h_next
        z = np.maximum(np.matmul(h, w["head_w0"]) + w["head_b0"], np.float32(0.0))
        q_values = np.ascontiguousarray(np.matmul(z, w["head_w1"]) + w["head_b1"], dtype=np.float32)
        heads = attn.reshape(P, N, H, E)
        if not keep:
            return q_values, heads
        r = P if keep_rows is None else int(keep_rows)
        if r != P:  # the leading networks' part: a view of each array (agent-major rows)
            m = r * N
            x, tokens, h, z = x[:r], tokens[:m], h[:r], z[:r]
            tokens_t = tokens.transpose(0, 2, 1)
            rounds = [
                (hi[:r], qk[:m], at[:m], u[:r], ho[:r], rs[:r], wqk[:r], wvo[:r])
                for hi, qk, at, u, ho, rs, wqk, wvo in rounds
            ]
        return q_values, heads, ("tokens", x, tokens, tokens_t, rounds, h, z)

    def _forward_coef(self, x: np.ndarray, w: dict, keep: bool, keep_rows: int | None):
        """:meth:`_forward_numpy` with the compiled kernels, in the coordinates of the class weights.

        ``wt`` (P, K, d) stacks every class's embedding and feature weight rows (K = T * (F + 1));
        token e's embedding is ``c_e @ wt`` (``c_e`` 1 at its class's embedding row and its features
        at its class's feature rows). A round: ``coef = h @ w_c``, with ``w_c`` (P, d, H*K) the
        queries' map through each head's ``Wk`` onto every row of ``wt`` (head h's score of token e
        is ``c_e . coef[h]``), then ``attend`` (rl.attention_jit: scores, softmax and the
        attention-weighted coefficients ``beta[h] = sum_e attn[h, e] c_e``), then the round's output
        ``beta @ w_bo`` with ``w_bo`` (P, H*K, d) block h ``wt Wv_h Wo_h``. Both weight maps are
        built per call from the weights alone (no rows); the tokens (E x d per row) never exist.
        The kernels' arrays hold the rows on the last axis (``coef`` and ``beta`` (P, H*K, N), the
        attention (P, H, E, N), the observations transposed (P, D, N)): their SIMD lanes."""
        c = self._np_layout
        P, N, _ = x.shape
        E, H, d, L = self.layout.n_entities, self.n_heads, self.d_model, self.n_layers
        K = N_TYPES * (FEATURE_DIM + 1)
        _, gather, const, types, presence = self._kernel_layout()
        tw, temb = w["token_weight"], w["type_embedding"]
        wt = np.concatenate([temb[:, :, None, :], tw], axis=2).reshape(P, K, d)  # class t's rows: t*(F+1)...
        h = np.empty((P, N, d), np.float32)
        _jit("embed_self")(x, gather, const, types, presence, tw, temb, h)  # the self token, the first query
        xt = np.ascontiguousarray(_t(x))  # (P, D, N)
        attend, norm = _jit("attend"), _jit("residual_norm")
        mask_qk, mask_vo = c["mask_qk"], c["mask_vo"]
        attn = None
        rounds = []
        for l in range(L):
            wq, wk, wv, wo, bo = (w[f"attn.{5 * l + i}"] for i in range(5))
            # z_bd (P, d, H*K): row k, block h: (Wk^T wt^T)[k] * scale if coordinate k is head h's, else 0
            z_bd = (np.matmul(wt, wk).transpose(0, 2, 1)[:, :, None, :] * mask_qk).reshape(P, d, H * K)
            w_c = np.matmul(wq, z_bd)
            # y_bd (P, H*K, d): block h, column k: (wt Wv)[:, k] if coordinate k is head h's, else 0
            y_bd = (np.matmul(wt, wv)[:, None] * mask_vo).reshape(P, H * K, d)
            w_bo = np.matmul(y_bd, wo)
            coef = np.matmul(_t(w_c), _t(h))  # (P, H*K, N): rows last, the kernel's SIMD lanes
            attn, beta = np.empty((P, H, E, N), np.float32), np.empty((P, H * K, N), np.float32)
            attend(xt, gather, const, types, presence, coef.reshape(P, H, K, N), attn, beta.reshape(P, H, K, N))
            h_next, rstd = np.empty((P, N, d), np.float32), np.empty((P, N, 1), np.float32)
            norm(h, np.matmul(_t(beta), w_bo), bo, h_next, rstd)
            if keep:
                rounds.append((h, attn, beta, h_next, rstd, w_c, w_bo, z_bd, y_bd))
            h = h_next
        z = np.maximum(np.matmul(h, w["head_w0"]) + w["head_b0"], np.float32(0.0))
        q_values = np.ascontiguousarray(np.matmul(z, w["head_w1"]) + w["head_b1"], dtype=np.float32)
        heads = attn.transpose(0, 3, 1, 2)  # (P, N, H, E)
        if not keep:
            return q_values, np.ascontiguousarray(heads)
        r = P if keep_rows is None else int(keep_rows)
        if r != P:  # the leading networks' part: a view of each array (agent-major rows)
            x, xt, wt, h, z = x[:r], xt[:r], wt[:r], h[:r], z[:r]
            rounds = [tuple(a[:r] for a in rd) for rd in rounds]
        return q_values, heads, ("coef", x, xt, wt, rounds, h, z)

    def _kernel_layout(self) -> tuple:
        """``(layout, gather, const, types, presence)``: the layout's arrays as the compiled kernels take
        them (contiguous int64 / float32; const 0 for a layout without constants), cached per layout."""
        lay = self.layout
        fixed = self.__dict__.get("_rows_layout")
        if fixed is None or fixed[0] is not lay:
            const = lay.const if lay.const is not None else np.zeros(lay.gather.shape, np.float32)
            fixed = (
                lay,
                np.ascontiguousarray(lay.gather, np.int64),
                np.ascontiguousarray(const, np.float32),
                np.ascontiguousarray(lay.types, np.int64),
                np.ascontiguousarray(lay.presence, np.int64),
            )
            self.__dict__["_rows_layout"] = fixed
        return fixed

    def _forward_rows(self, kernel, x: np.ndarray, w: dict):
        """:meth:`_forward_numpy` on a few rows with :mod:`rl.attention_jit`'s ``forward_rows``."""
        lay = self.layout
        fixed = self._kernel_layout()
        P, N, _ = x.shape
        E, H = lay.n_entities, self.n_heads
        tw = w["token_weight"]
        rounds = tuple(tuple(w[f"attn.{5 * l + i}"] for i in range(5)) for l in range(self.n_layers))
        q = np.empty((P, N, self.n_actions), np.float32)
        attn = np.empty((P, N, H, E), np.float32)
        kernel(
            np.ascontiguousarray(x, np.float32), *fixed[1:], tw, w["type_embedding"], rounds,
            w["head_w0"], w["head_b0"], w["head_w1"], w["head_b1"], H, q, attn,
        )  # fmt: skip
        return q, attn

    def backward_numpy(
        self, cache, g_q: np.ndarray, w: dict | None = None, out: dict | None = None
    ) -> dict[str, np.ndarray]:
        """The gradient of ``sum(Q * g_q)`` w.r.t. every parameter, by name (shapes as the
        parameters), for the Q-values of ``_forward_numpy(x, keep=True)`` (``cache`` its third
        value). The chain rule of that forward written out: the head MLP, each attention round
        (layer norm, output projection, values, softmax, scores, queries, in reverse), and the
        token embedding. ``tests/rl/test_tokens.py`` compares it with autograd on
        :meth:`reference_forward`. ``out``: float32 C-contiguous arrays by name (the parameters'
        shapes) to write the compiled path's gradients into, e.g. views of an optimizer's gradient
        buffer (the returned dict then holds them)."""
        w = self._numpy_params() if w is None else w
        kind, x, *rest, h, z1 = cache
        N = x.shape[1]
        ones_n = np.ones((1, N), np.float32)
        o = (out or {}).get if kind == "coef" else {}.get
        g: dict[str, np.ndarray] = {}
        g["head_w1"] = np.matmul(_t(z1), g_q, out=o("head_w1"))
        g["head_b1"] = np.matmul(ones_n, g_q, out=o("head_b1"))  # the sum over rows
        g_z1 = np.matmul(g_q, _t(w["head_w1"]))
        g_z1 *= z1 > 0
        g["head_w0"] = np.matmul(_t(h), g_z1, out=o("head_w0"))
        g["head_b0"] = np.matmul(ones_n, g_z1, out=o("head_b0"))
        g_h = np.matmul(g_z1, _t(w["head_w0"]))
        if kind == "coef":
            self._backward_coef(x, *rest, g_h, w, g, o)
        else:
            self._backward_tokens(x, *rest, g_h, w, g)
            for name, a in (out or {}).items():
                np.copyto(a, g[name])
                g[name] = a
        return g

    def _backward_coef(self, x, xt, wt, rounds, g_h, w, g, o):
        """:meth:`backward_numpy` through :meth:`_forward_coef`'s rounds and the class weights ``wt``."""
        c = self._np_layout
        P, N, _ = x.shape
        H, d = self.n_heads, self.d_model
        K = N_TYPES * (FEATURE_DIM + 1)
        ones_n = np.ones((1, N), np.float32)
        _, gather, const, types, presence = self._kernel_layout()
        attend_backward, norm_backward = _jit("attend_backward"), _jit("residual_norm_backward")
        mask_qk, mask_vo = c["mask_qk"], c["mask_vo"]
        g_wt = np.zeros((P, K, d), np.float32)
        for l in reversed(range(len(rounds))):
            h_in, attn, beta, h_out, rstd, w_c, w_bo, z_bd, y_bd = rounds[l]
            wq, wk, wv, wo = (w[f"attn.{5 * l + i}"] for i in range(4))
            g_z = np.empty((P, N, d), np.float32)
            norm_backward(np.ascontiguousarray(g_h), h_out, rstd, g_z)  # the layer norm
            g[f"attn.{5 * l + 4}"] = np.matmul(ones_n, g_z, out=o(f"attn.{5 * l + 4}"))
            g_w_bo = np.matmul(beta, g_z)  # (P, H*K, d)
            g_beta = np.matmul(w_bo, _t(g_z))  # (P, H*K, N), as beta
            g_coef = np.empty((P, H * K, N), np.float32)
            attend_backward(xt, gather, const, types, presence, attn, g_beta.reshape(P, H, K, N),
                            g_coef.reshape(P, H, K, N))  # fmt: skip
            g_w_c = np.matmul(_t(h_in), _t(g_coef))  # (P, d, H*K)
            g_h = g_z + np.matmul(_t(g_coef), _t(w_c))
            # the weight side: w_bo = y_bd Wo, y_bd = blocks of wt Wv; w_c = Wq z_bd, z_bd = blocks of (wt Wk)^T
            name_q, name_k, name_v, name_o = (f"attn.{5 * l + i}" for i in range(4))
            g[name_o] = np.matmul(_t(y_bd), g_w_bo, out=o(name_o))
            g_y = (np.matmul(g_w_bo, _t(wo)).reshape(P, H, K, d) * mask_vo).sum(axis=1)  # (P, K, d)
            g[name_v] = np.matmul(_t(wt), g_y, out=o(name_v))
            g_wt += np.matmul(g_y, _t(wv))
            g[name_q] = np.matmul(g_w_c, _t(z_bd), out=o(name_q))
            g_zt = _t((np.matmul(_t(wq), g_w_c).reshape(P, d, H, K) * mask_qk).sum(axis=2))  # (P, K, d)
            g[name_k] = np.matmul(_t(wt), g_zt, out=o(name_k))
            g_wt += np.matmul(g_zt, _t(wk))
        g_wt4 = g_wt.reshape(P, N_TYPES, FEATURE_DIM + 1, d)
        g_tw, g_temb = o("token_weight"), o("type_embedding")
        if g_tw is None:
            g_tw = np.empty((P, N_TYPES, FEATURE_DIM, d), np.float32)
        if g_temb is None:
            g_temb = np.empty((P, N_TYPES, d), np.float32)
        np.copyto(g_tw, g_wt4[:, :, 1:])
        np.copyto(g_temb, g_wt4[:, :, 0])
        _jit("embed_self_backward")(x, gather, const, types, np.ascontiguousarray(g_h), g_tw, g_temb)
        g["token_weight"], g["type_embedding"] = g_tw, g_temb

    def _backward_tokens(self, x, tokens, tokens_t, rounds, g_h, w, g):
        """:meth:`backward_numpy` through the numpy forward's rounds and token embeddings."""
        c = self._np_layout
        P, N, D = x.shape
        E, H, d = self.layout.n_entities, self.n_heads, self.d_model
        M = P * N
        ones_d, ones_e, ones_n = c["ones_d"], c["ones_e"], np.ones((1, N), np.float32)
        inv_d = np.float32(1.0 / d)
        g_tokens = None  # (M, E, d)
        for l in reversed(range(len(rounds))):
            h_in, qk, attn, u, h_out, rstd, w_qk, w_vo = rounds[l]
            # layer norm (no affine): dz = rstd * (dy - mean(dy) - y * mean(dy * y))
            mean_g = np.matmul(g_h, ones_d) * inv_d
            mean_gy = np.matmul(g_h * h_out, ones_d) * inv_d
            g_z = rstd * (g_h - mean_g - h_out * mean_gy)
            g[f"attn.{5 * l + 4}"] = np.matmul(ones_n, g_z)
            g_vo = np.matmul(_t(u), g_z)  # (P, H*d, d)
            g_u = np.matmul(g_z, _t(w_vo)).reshape(M, H, d)
            g_attn = np.matmul(g_u, tokens_t)  # (M, H, E)
            dot = np.matmul((g_attn * attn).reshape(M * H, E), ones_e).reshape(M, H, 1)
            g_scores = attn * (g_attn - dot)  # the softmax's backward; 0 where masked
            g_qk = np.matmul(g_scores, tokens).reshape(P, N, H * d)
            # the tokens' gradient from the values and the scores, in one stacked matmul
            g_l = np.matmul(_t(np.concatenate([attn, g_scores], axis=1)), np.concatenate([g_u, qk], axis=1))
            g_tokens = g_l if g_tokens is None else g_tokens + g_l
            g_w_qk = np.matmul(_t(h_in), g_qk)  # (P, d, H*d)
            g_h = g_z + np.matmul(g_qk, _t(w_qk))
            wq, wk, wv, wo = (w[f"attn.{5 * l + i}"] for i in range(4))
            for i, gi in enumerate(_fused_round_backward(wq, wk, wv, wo, H, c["scale"], g_w_qk, g_vo)):
                g[f"attn.{5 * l + i}"] = gi
        g_emb = g_tokens.reshape(P, N, E, d)
        g_emb[:, :, 0] += g_h  # the self token's embedding is the first query
        g_emb = g_emb.reshape(P, N, E * d)
        g_W = np.matmul(_t(x), g_emb).reshape(P, D * E, d)
        g_bias = np.matmul(ones_n, g_emb).reshape(P, E, d)
        g_tw = np.matmul(c["select_t"], g_W)  # (P, TF, d)
        if c["const_select"] is not None:
            g_tw += np.matmul(c["const_select"].T, g_bias)
        g["token_weight"] = g_tw.reshape((P,) + tuple(self.token_weight.shape[1:]))
        g["type_embedding"] = np.matmul(c["type_onehot_t"], g_bias)

    def forward(self, x: torch.Tensor):
        """x (P, N, D) -> (Q (P, N, A), attention (P, N, E)): :meth:`forward_heads` with the
        attention averaged over heads (it sums to 1 over the present entities, 0 on masked ones)."""
        q, attn = self.forward_heads(x)
        return q, attn.mean(dim=2)

    def reference_forward(self, x: torch.Tensor, heads: bool = False):
        """The same function as :meth:`forward` (``heads=True``: :meth:`forward_heads`), written
        plainly (token split, per-head q/k/v).

        Slower; kept as the readable definition the fast path is tested against.
        """
        self._check(x)
        P, N = x.shape[0], x.shape[1]
        tokens, _, mask = self.layout.split(x)  # (P,N,E,F) (gathered features + the layout's constants), (P,N,E)
        E = tokens.shape[2]
        H, dh, d = self.n_heads, self.d_head, self.d_model
        types = self._types
        w = self.token_weight[:, types]  # (P,E,F,d)
        emb = torch.einsum("pnef,pefd->pned", tokens, w) + self.type_embedding[:, types].unsqueeze(1)
        emb_flat = emb.reshape(P, N * E, d)
        h = emb[:, :, 0]  # the self token, (P,N,d)
        neg = (~mask).unsqueeze(2)  # (P,N,1,E)
        scale = 1.0 / math.sqrt(dh)
        attn = None
        for l in range(self.n_layers):
            wq, wk, wv, wo, bo = self.attn[5 * l : 5 * l + 5]
            q = torch.bmm(h, wq).reshape(P, N, H, dh)
            k = torch.bmm(emb_flat, wk).reshape(P, N, E, H, dh)
            v = torch.bmm(emb_flat, wv).reshape(P, N, E, H, dh)
            scores = torch.einsum("pnhk,pnehk->pnhe", q, k) * scale
            attn = torch.softmax(scores.masked_fill(neg, float("-inf")), dim=-1)  # (P,N,H,E)
            ctx = torch.einsum("pnhe,pnehk->pnhk", attn, v).reshape(P, N, d)
            h = F.layer_norm(h + torch.baddbmm(bo, ctx, wo), (d,))
        z = torch.relu(torch.baddbmm(self.head_b0, h, self.head_w0))
        q_values = torch.baddbmm(self.head_b1, z, self.head_w1)
        return q_values, (attn if heads else attn.mean(dim=2))

    def q_and_attention(self, x):
        return self.forward(x)

    @staticmethod
    def upgrade_state_dict(state_dict: dict) -> dict:
        """A state dict saved with fewer entity classes (``token_weight`` (P, T<6, F, d)) with zero
        rows for the classes added since (their tokens then embed to 0 until trained); others as is."""
        out = dict(state_dict)
        for name in ("token_weight", "type_embedding"):
            t = out.get(name)
            if t is not None and t.dim() >= 2 and t.shape[1] < N_TYPES:
                pad = t.new_zeros((t.shape[0], N_TYPES - t.shape[1]) + tuple(t.shape[2:]))
                out[name] = torch.cat([t, pad], dim=1)
        return out

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        for name in ("token_weight", "type_embedding"):
            key = prefix + name
            t = state_dict.get(key)
            if t is not None and t.dim() >= 2 and t.shape[1] < N_TYPES:
                state_dict[key] = self.upgrade_state_dict({name: t})[name]
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def extra_repr(self):
        return (
            f"n_agents={self.n_agents}, d_model={self.d_model}, n_heads={self.n_heads}, "
            f"n_layers={self.n_layers}, hidden={self.hidden}, n_actions={self.n_actions}, layout={self.layout!r}"
        )


def _jit(name: str):
    """The compiled kernel ``name`` of :mod:`rl.attention_jit`, or None when that is switched off."""
    return _attention_jit.kernels()[name] if _attention_jit.USE_JIT else None


def _t(a: np.ndarray) -> np.ndarray:
    """Batched transpose of the last two axes (a view)."""
    return a.transpose(0, 2, 1)


def _fused_round_weights(wq, wk, wv, wo, H: int, scale) -> tuple[np.ndarray, np.ndarray]:
    """An attention round's per-head products on the weight side (no rows), all heads side by side:
    ``w_qk`` (P, d, H*d), block h ``scale * Wq_h Wk_h^T`` (a row's ``h @ w_qk`` is each head's scaled
    query through its key map, whose dot with a token is the head's score), and ``w_vo`` (P, H*d, d),
    block h ``Wv_h Wo_h`` (``u @ w_vo`` is the round's output through ``Wo`` of the attention-weighted
    token embeddings u (P, N, H*d)); ``Wq_h`` is head h's columns of ``Wq`` (d, d_head), ``Wo_h`` its rows
    of ``Wo``. One matmul per round and side then covers every head."""
    P, d, _ = wq.shape
    dh = d // H
    w_qk = np.empty((P, d, H, d), np.float32)
    np.multiply(np.matmul(_heads(wq, H), _heads(wk, H).transpose(0, 1, 3, 2)).transpose(0, 2, 1, 3), scale, out=w_qk)
    w_vo = np.matmul(_heads(wv, H), wo.reshape(P, H, dh, d))  # (P, H, d, d): contiguous as (P, H*d, d)
    return w_qk.reshape(P, d, H * d), w_vo.reshape(P, H * d, d)


def _fused_round_backward(wq, wk, wv, wo, H: int, scale, g_w_qk, g_w_vo) -> tuple:
    """The gradients of ``Wq, Wk, Wv, Wo`` (each (P, d, d)) from those of :func:`_fused_round_weights`'
    ``w_qk`` (P, d, H*d) and ``w_vo`` (P, H*d, d)."""
    P, d, _ = wq.shape
    dh = d // H
    g_qk4 = g_w_qk.reshape(P, d, H, d).transpose(0, 2, 1, 3)  # (P, H, d, d): block h
    wq_h, wk_h, wv_h = _heads(wq, H), _heads(wk, H), _heads(wv, H)  # (P, H, d, dh)
    g_wq = np.matmul(g_qk4, wk_h)  # (P, H, d, dh), times scale below
    g_wk = np.matmul(g_qk4.transpose(0, 1, 3, 2), wq_h)
    g_vo4 = g_w_vo.reshape(P, H, d, d)
    g_wv = np.matmul(g_vo4, wo.reshape(P, H, dh, d).transpose(0, 1, 3, 2))  # (P, H, d, dh)
    g_wo = np.matmul(wv_h.transpose(0, 1, 3, 2), g_vo4)  # (P, H, dh, d): Wo's rows, head-major
    out_q, out_k, out_v = (np.empty((P, d, H, dh), np.float32) for _ in range(3))
    np.multiply(g_wq.transpose(0, 2, 1, 3), scale, out=out_q)
    np.multiply(g_wk.transpose(0, 2, 1, 3), scale, out=out_k)
    out_v[...] = g_wv.transpose(0, 2, 1, 3)
    return out_q.reshape(P, d, d), out_k.reshape(P, d, d), out_v.reshape(P, d, d), g_wo.reshape(P, d, d)


def _heads(w: np.ndarray, H: int) -> np.ndarray:
    """(P, d, d) -> (P, H, d, d_head): head h's columns, a view."""
    P, d, _ = w.shape
    return w.reshape(P, d, H, d // H).transpose(0, 2, 1, 3)


def tile_agents(state_dict: dict, n_src: int, n_dst: int) -> dict:
    """A stacked state dict of ``n_src`` agents as one of ``n_dst``: agent i takes agent i % n_src."""
    idx = torch.arange(int(n_dst)) % int(n_src)
    out = {}
    for name, t in state_dict.items():
        if t.dim() == 0 or t.shape[0] != n_src:
            raise ValueError(f"parameter {name!r} of shape {tuple(t.shape)} is not stacked over {n_src} agents")
        out[name] = t.index_select(0, idx).clone()
    return out


def flatten_parameters(module: nn.Module, n_agents: int):
    """Store all of ``module``'s stacked parameters in one flat buffer (and their grads in another).

    Every parameter (leading dim P) becomes a contiguous view into the buffer and its ``.grad`` a
    view into a matching gradient buffer, so whole-model operations — an optimizer step,
    per-agent gradient norms, a target-network copy — are one op each instead of one per tensor.
    The module keeps its named parameters (``state_dict``/``load_state_dict`` work as before and
    write through). Returns ``(flat, agent_of, link_grads)``: ``flat`` is a leaf
    ``nn.Parameter`` (K,) whose ``.grad`` (K,) receives the gradients of backward passes;
    ``agent_of`` (K,) int64 is the agent each entry belongs to; call ``link_grads()`` before a
    backward pass (it zeroes ``flat.grad`` and re-attaches any gradient view something reset;
    ``link_grads(zero=False)`` only re-attaches, for a gradient about to be written whole). ``flat.grad``
    may be replaced by another contiguous (K,) tensor (e.g. a row of a buffer shared with other
    networks): ``link_grads`` then attaches views of that.
    """
    params = list(module.parameters())
    P = int(n_agents)
    for p in params:
        if p.dim() == 0 or p.shape[0] != P:
            raise ValueError(f"parameter of shape {tuple(p.shape)} is not stacked over {P} agents")
    K = sum(p.numel() for p in params)
    flat = nn.Parameter(torch.empty(K, dtype=params[0].dtype))
    flat.grad = torch.zeros_like(flat)
    agent_of = torch.empty(K, dtype=torch.int64)
    o = 0
    with torch.no_grad():
        for p in params:
            n = p.numel()
            v = flat.data[o : o + n].view(p.shape)
            v.copy_(p.data)
            p.data = v
            agent_of[o : o + n] = torch.arange(P).repeat_interleave(n // P)
            o += n

    def views_of(grad):
        out, o = [], 0
        for p in params:
            out.append(grad[o : o + p.numel()].view(p.shape))
            o += p.numel()
        return out

    linked = [flat.grad, views_of(flat.grad)]  # the gradient buffer and its views

    def link_grads(zero: bool = True):
        grad = flat.grad
        if grad is not linked[0]:  # another (K,) buffer was put in (rl.agents' stacked updates share one)
            linked[:] = grad, views_of(grad)
        if zero:
            grad.zero_()
        for p, g in zip(params, linked[1]):
            if p.grad is not g:
                p.grad = g

    return flat, agent_of, link_grads
