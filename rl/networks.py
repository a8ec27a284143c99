"""Q-networks with parameters stacked over predators: all agents' forward/backward in one go.

Every parameter has a leading agent dimension P; agent ``i`` owns slice ``[i]`` and nothing else,
so the networks of P predators are P *independent* networks (the paper's independent policy)
that happen to be evaluated together with batched matrix products (``torch.baddbmm`` /
``torch.einsum``) instead of a Python loop over agents. Inputs are (P, N, D): agent ``i``'s
batch of N observations in row ``i``.

- :class:`StackedMLP` — the plain baseline: (P, N, D) -> Q (P, N, A).
- :class:`KnowledgeAttentionNet` — the knowledge attention network: each observation is split
  into entity tokens typed by their state-ontology class (:mod:`rl.tokens`); the self token
  attends over all present entities; returns Q (P, N, A) and the attention weights (P, N, E).
  Its parameter shapes do not depend on the number of prey, predators, salient cells or the
  grid size (observations are normalised coordinates), so one set of weights serves any task.

Both initialise deterministically from a torch seed (or a given ``torch.Generator``), with
PyTorch's ``nn.Linear`` default scheme (uniform in +-1/sqrt(fan_in)) drawn agent by agent.
:func:`tile_agents` maps a stacked state dict of ``n_src`` agents to ``n_dst`` agents (agent
``i`` takes source agent ``i % n_src``), which is how a model moves to a task with another
number of predators.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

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
        last = self.n_layers - 1
        for l, (wn, bn) in enumerate(self._layers):
            x = torch.baddbmm(getattr(self, bn), x, getattr(self, wn))
            if l < last:
                x = torch.relu(x)
        return x

    def q_and_attention(self, x):
        return self.forward(x), None

    def extra_repr(self):
        return f"n_agents={self.n_agents}, in_dim={self.in_dim}, hidden={self.hidden}, n_actions={self.n_actions}"


class KnowledgeAttentionNet(nn.Module):
    """The knowledge attention Q-network over state-ontology entity tokens, stacked over P agents.

    For each observation: split into tokens (:class:`rl.tokens.TokenLayout`); embed each token
    with a linear map of its features chosen by its ontology class plus a learned embedding of
    that class (``embed = tokens @ W[type] + type_embedding[type]``); the self token's embedding
    is the query of ``n_layers`` rounds of multi-head attention over all tokens (absent entities
    masked out; the self token is always present, so every softmax has support), each round
    ``h <- LayerNorm(h + Wo . attention(h Wq, E Wk, E Wv))``; then an MLP head on ``h`` gives
    the Q-values. The returned attention (P, N, E) is the last round's, averaged over heads: it
    sums to 1 over present entities and is exactly 0 on masked ones.

    Parameter shapes: (P, n_types=4, F=3, d), (P, 4, d), (P, d, d) x 4 per round, (P, d, hidden),
    (P, hidden, A) and biases — none depends on the task's E, number of predators or grid size.
    ``layout`` fixes only how observations split (it can be swapped with :meth:`set_layout`).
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
        # constant selection matrices of the fast path (forward): the token embedding of all E tokens
        # is one matmul of the observation with M = select @ token_weight, M[i, e*d:(e+1)*d] the
        # weight row of token e's feature that reads observation entry i
        select = torch.zeros(D, E, TF)
        presence = torch.zeros(D, E)
        always = torch.zeros(E)
        for e in range(E):
            for f in range(FEATURE_DIM):
                i = int(layout.gather[e, f])
                if i < D:
                    select[i, e, int(layout.types[e]) * FEATURE_DIM + f] = 1.0
            if layout.presence[e] >= 0:
                presence[int(layout.presence[e]), e] = 1.0
            else:
                always[e] = 1.0
        self.register_buffer("_select", select.reshape(D * E, TF), persistent=False)
        self.register_buffer("_presence", presence, persistent=False)
        self.register_buffer("_always", always, persistent=False)

    @property
    def in_dim(self) -> int:
        return self.layout.obs_dim

    def forward(self, x: torch.Tensor):
        """x (P, N, D) -> (Q (P, N, A), attention (P, N, E)).

        Computes :meth:`reference_forward` with fewer, larger ops: the token split and per-class
        embedding are one matmul with a weight matrix assembled from ``token_weight``; the
        presence mask is a matmul with a 0/1 selection matrix; per head, ``Wq_h Wk_h^T`` and
        ``Wv_h Wo_h`` are folded so that scores and context are two broadcast products over tokens.
        """
        if x.dim() != 3 or x.shape[0] != self.n_agents:
            raise ValueError(f"KnowledgeAttentionNet expects input (P={self.n_agents}, N, D), got {tuple(x.shape)}")
        P, N, D = x.shape
        if D != self.layout.obs_dim:
            raise ValueError(f"observation width {D} does not match the token layout's {self.layout.obs_dim}")
        E, H, dh, d = self.layout.n_entities, self.n_heads, self.d_head, self.d_model
        # token embeddings (P, N, E, d): tokens @ W[type] + type_embedding[type], as one matmul
        W = torch.matmul(self._select, self.token_weight.reshape(P, N_TYPES * FEATURE_DIM, d))  # (P, D*E, d)
        bias = self.type_embedding.index_select(1, self._types).reshape(P, 1, E * d)
        emb = torch.baddbmm(bias, x, W.reshape(P, D, E * d)).reshape(P, N, E, d)
        absent = (torch.matmul(x, self._presence) + self._always <= 0.5).unsqueeze(-1)  # (P, N, E, 1)
        h = emb[:, :, 0]  # the self token (P, N, d)
        scale = 1.0 / math.sqrt(dh)
        attn = None
        for l in range(self.n_layers):
            wq, wk, wv, wo, bo = self.attn[5 * l : 5 * l + 5]
            # scores[p,n,e,h] = (h Wq_h) . (emb_e Wk_h) = h (Wq_h Wk_h^T) . emb_e
            qk = torch.matmul(
                wq.reshape(P, d, H, dh).permute(0, 2, 1, 3), wk.reshape(P, d, H, dh).permute(0, 2, 3, 1)
            )  # (P, H, d, d)
            u = torch.bmm(h, qk.permute(0, 2, 1, 3).reshape(P, d, H * d)).reshape(P, N, H, d)
            scores = (emb.unsqueeze(-2) * u.unsqueeze(-3)).sum(-1) * scale  # (P, N, E, H)
            attn = torch.softmax(scores.masked_fill(absent, float("-inf")), dim=-2)
            # context_h = sum_e a_e emb_e Wv_h, projected by Wo_h: fold Wv_h Wo_h
            vo = torch.matmul(wv.reshape(P, d, H, dh).permute(0, 2, 1, 3), wo.reshape(P, H, dh, d))  # (P, H, d, d)
            pooled = (attn.unsqueeze(-1) * emb.unsqueeze(-2)).sum(-3)  # (P, N, H, d)
            out = torch.baddbmm(bo, pooled.reshape(P, N, H * d), vo.reshape(P, H * d, d))
            h = F.layer_norm(h + out, (d,))
        z = torch.relu(torch.baddbmm(self.head_b0, h, self.head_w0))
        q_values = torch.baddbmm(self.head_b1, z, self.head_w1)
        return q_values, attn.mean(dim=-1)

    def reference_forward(self, x: torch.Tensor):
        """The same function as :meth:`forward`, written plainly (token split, per-head q/k/v).

        Slower; kept as the readable definition the fast path is tested against.
        """
        if x.dim() != 3 or x.shape[0] != self.n_agents:
            raise ValueError(f"KnowledgeAttentionNet expects input (P={self.n_agents}, N, D), got {tuple(x.shape)}")
        P, N = x.shape[0], x.shape[1]
        tokens, _, mask = self.layout.split(x)  # (P,N,E,F), (P,N,E)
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
        return q_values, attn.mean(dim=2)

    def q_and_attention(self, x):
        return self.forward(x)

    def extra_repr(self):
        return (
            f"n_agents={self.n_agents}, d_model={self.d_model}, n_heads={self.n_heads}, "
            f"n_layers={self.n_layers}, hidden={self.hidden}, n_actions={self.n_actions}, layout={self.layout!r}"
        )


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
    backward pass (it zeroes ``flat.grad`` and re-attaches any gradient view something reset).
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
    grad_views = []
    o = 0
    with torch.no_grad():
        for p in params:
            n = p.numel()
            v = flat.data[o : o + n].view(p.shape)
            v.copy_(p.data)
            p.data = v
            grad_views.append(flat.grad[o : o + n].view(p.shape))
            agent_of[o : o + n] = torch.arange(P).repeat_interleave(n // P)
            o += n

    def link_grads():
        flat.grad.zero_()
        for p, g in zip(params, grad_views):
            if p.grad is not g:
                p.grad = g

    return flat, agent_of, link_grads
