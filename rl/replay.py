"""Replay for all predators at once: uniform (UER), prioritized (PER) and augmented PER (aPER).

:class:`MultiAgentReplay` keeps every predator's ring buffer in ONE stacked structure, so one
call adds B parallel grids' transitions for all predators, one call samples every predator's
batch and one call updates every predator's priorities. Prioritization is a thin layer over the
plain stacked buffer (the model is Tianshou's ``data/buffer/prio.py``): a stacked
:class:`rl.segtree.SumTree` holds one tree per predator, searched and updated for all predators in
one vectorized descent.

Storage
-------
numpy arrays of shape ``(S, C, ...)`` (obs and next_obs float32, action int64, reward and
discount float32, next_mask and guided bool). Without sharing ``S = n_agents`` and ``C =
capacity``: predator ``p``'s ring is row ``p``; all rings advance together (every stored row
holds one transition of every predator). The arrays are allocated once with ``np.zeros``, whose
pages the OS commits only when written, so a large, mostly empty buffer costs little memory; and
:meth:`MultiAgentReplay.state_dict` saves only the filled part.

Knowledge sharing (``shared=True``): ONE pooled ring of ``n_agents * capacity`` rows (``S = 1``,
the same memory and the same time span as the separate buffers) receives every predator's
transitions, and every predator samples its batch from the whole pool. The pooled observations
are agent-centric (each is the observation of the predator that lived it), so they are valid
inputs for any predator's network. Each predator still has its own priorities over the pool
(its own tree: the TD error depends on whose network evaluates the transition); a new pooled
transition enters every predator's tree at that predator's current maximum priority.

Prioritization (Schaul et al. 2016, proportional variant)
-------------------------------------------------------
``P(i) = p_i**omega / sum_k p_k**omega`` with ``p_i = |delta_i| + eps``; the trees store
``p_i**omega``. Importance-sampling weights ``w_i = (N * P(i))**(-beta)`` are normalised by the
**maximum weight within the sampled batch** of that predator (as Dopamine does; OpenAI baselines
and cpprb divide by the buffer-wide maximum weight instead, i.e. by the smallest stored
priority), so ``max(w) == 1`` in every predator's batch; ``N`` is the filled size.
``beta`` goes linearly from ``beta_start`` to ``beta_end`` over ``beta_steps`` calls of
:meth:`~MultiAgentReplay.sample` (the first call uses ``beta_start``), unless fixed with
``sample(..., beta=)`` or driven by :meth:`~MultiAgentReplay.set_progress`. Draws are i.i.d.
with replacement (no stratification). New transitions enter at the current maximum priority,
a running maximum (starting at 1) of the unboosted ``p**omega`` values seen so far, per predator.

aPER (``kind="aper"``): the person's guidance raises the priority of guided transitions. A
transition stored with ``guided=True`` enters at ``max priority * guidance_boost`` and each
priority update stores ``(|delta| + eps)**omega * guidance_boost`` for it (the running maximum
stays unboosted, so boosts never compound). :meth:`~MultiAgentReplay.boost` multiplies the
priorities of given stored transitions directly (with ``mark_guided=True`` it also flags them
guided, so later priority updates keep the boost).

Rank-based aPER (``kind="aper", aper_variant="rank"``)
------------------------------------------------------
The paper ranks guided samples "in the priority list by filtering the error samples". This
variant is the rank-based prioritization of Schaul et al. (2016), ``P(i) = p_i**omega / sum_k
p_k**omega`` with ``p_i = 1 / rank(i)``, over a ranking in which **every guided transition comes
before every unguided one** (the filter), each of the two groups ordered by ``|delta|``, largest
first (ties: lower slot first). A new transition has not been replayed: it ranks first of its
group (its key is ``+inf``, as Schaul's new transitions enter at the top).

The ranking is kept lazily (the approximation; Schaul et al. re-sort periodically too): every
``rank_every`` calls of :meth:`~MultiAgentReplay.update_priorities` (and at the first one) the
whole filled buffer is re-ranked exactly (one ``lexsort`` per predator's keys, the tree leaves
rewritten as ``rank**-omega`` in O(n)), and a sorted snapshot of the keys is kept. Between
re-ranks, a transition whose ``|delta|`` is updated gets the rank its key would have in that
snapshot (``1 + #guided keys greater``, or ``1 + #guided + #unguided keys greater``; a binary
search), and a new one the first rank of its group in it. So right after a re-rank the sampling
distribution is exactly ``rank**-omega / sum_r r**-omega`` (``r = 1..N``); between re-ranks ranks
may tie or lag by the transitions added or updated since. ``guidance_boost`` plays no part in
this variant (:meth:`~MultiAgentReplay.boost` still multiplies leaves, until the next re-rank;
with ``mark_guided=True`` the transitions join the guided group from the next re-rank on).
Importance weights are as above. ``aper_variant="boost"`` (the default) is the multiplier
scheme of the previous paragraph.

n-step returns (``n_step > 1``)
-------------------------------
Each grid keeps a window of its last ``n`` steps. A stored transition is ``(obs_t, action_t,
R = sum_k gamma**k r_{t+k}, next_obs/next_mask after n steps, discount = gamma**n)``. When a
grid's episode ends (any ``done`` for that grid, or ``episode_end``, which also covers
truncation at the step limit) its window is flushed: every pending start yields a shorter
transition with ``discount = gamma**n_actual``, or ``0.0`` for predators whose ``done``
(terminated) is set. A truncated transition still bootstraps: pass the true final observation
as ``next_obs`` (not the reset observation). With ``n_step == 1``: ``discount =
gamma * (1 - done)``. Rows of ``add`` are grids ``0..B-1`` unless ``grids=`` names the windows
they continue (to add only the still-running grids of a batch).
"""

from __future__ import annotations

import copy

import numpy as np

from .segtree import SumTree

__all__ = ["MultiAgentReplay"]

#: Sample, update priorities and add through the compiled loops of :mod:`rl.replay_jit` (one call per
#: batch, per update and per add, for every run of a :class:`ReplayGroup` at once) instead of a few
#: dozen numpy calls each: the same float64 operations and casts in the same order and the same
#: random draws, so the same results bit for bit (tests/rl/test_replay.py runs both). False: numpy.
USE_JIT = True
_MEMBER0 = np.zeros(1, np.int64)  # a single replay is member 0 of its own arrays
_NO_TREE = np.zeros(0, np.float64)  # rl.replay_jit.store_rows of a uniform replay: no tree, no priorities
_NO_PRIO = (_NO_TREE, _NO_TREE, 0.0, np.zeros((0, 0), np.int64), np.zeros((0, 0), np.float64))


def _sample_rows(trees, members, heights, tree0: SumTree, u, prow, stores, betas):
    """rl.replay_jit.sample_rows of the m = len(members) runs of ``trees``/``stores`` (their storage as
    ``(rings, slots, ...)``) with draws ``u`` (m, P, b) and exponents ``betas`` (m,): the batches'
    fields stacked ``(m * P, b, ...)``, the indices (m, P, b) and the importance weights (m, P, b)."""
    from .replay_jit import sample_rows

    m, P, b = u.shape
    outs = tuple(np.empty((m * P, b) + a.shape[2:], a.dtype) for a in stores)
    index = np.empty((m, P, b), np.int64)
    weight = np.empty((m, P, b), np.float32)
    sample_rows(
        trees, members, heights, tree0._depth, tree0._TP, tree0._base, tree0._L, u, prow, *stores, *outs,
        betas, index, np.empty((m, P, b), np.float64), weight,
    )  # fmt: skip
    return outs, index, weight


def _first_empty(trees, members, tree0: SumTree) -> int:
    """The first of ``members`` with a tree whose total is 0 (it cannot be sampled), or -1."""
    from .replay_jit import first_empty

    return first_empty(trees, members, tree0._TP, tree0._T)


def _update_rows(trees, members, his, tree0: SumTree, index, td, settings, guided, prow, max_prio, tree_max, new_hi):
    """rl.replay_jit.update_rows (the priority updates of runs ``members``, in order): the first member
    whose TD errors are not all finite (nothing of it written), or -1."""
    from .replay_jit import update_rows

    return update_rows(
        trees, members, his, tree0._depth, tree0._TP, tree0._base, tree0._L, index, td, settings, guided, prow,
        max_prio, tree_max, new_hi, np.empty(index.shape[1:], np.float64),
    )  # fmt: skip


KINDS = ("uniform", "per", "aper")
APER_VARIANTS = ("boost", "rank")

_FIELDS = ("obs", "action", "reward", "next_obs", "discount", "next_mask", "guided")


class MultiAgentReplay:
    """Stacked replay of ``n_agents`` predators; see the module docstring for the semantics.

    Sampled batches are dicts of numpy arrays with leading axes ``(n_agents, batch)``: ``obs``
    (P,B,D) float32, ``action`` (P,B) int64, ``reward`` (P,B) float32, ``next_obs`` (P,B,D)
    float32, ``discount`` (P,B) float32, ``next_mask`` (P,B,A) bool, ``guided`` (P,B) bool,
    ``index`` (P,B) int64 (slot in that predator's ring, or in the pool when shared; pass it back
    to :meth:`update_priorities`) and ``weight`` (P,B) float32 importance-sampling weights (1 for
    uniform replay).
    """

    def __init__(
        self,
        n_agents: int,
        capacity: int,
        obs_dim: int,
        n_actions: int,
        *,
        kind: str = "per",
        omega: float = 0.5,
        beta_start: float = 0.4,
        beta_end: float = 1.0,
        beta_steps: int = 100_000,
        eps: float = 1e-6,
        guidance_boost: float = 2.0,
        n_step: int = 1,
        gamma: float = 0.95,
        shared: bool = False,
        seed=None,
        aper_variant: str = "boost",
        rank_every: int = 100,
    ):
        for name, v in (
            ("n_agents", n_agents),
            ("capacity", capacity),
            ("obs_dim", obs_dim),
            ("n_actions", n_actions),
            ("beta_steps", beta_steps),
            ("n_step", n_step),
            ("rank_every", rank_every),
        ):
            if isinstance(v, bool) or int(v) != v or v < 1:
                raise ValueError(f"{name} must be a positive int, got {v!r}")
        if kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
        if aper_variant not in APER_VARIANTS:
            raise ValueError(f"aper_variant must be one of {APER_VARIANTS}, got {aper_variant!r}")
        if aper_variant != "boost" and kind != "aper":
            raise ValueError(f"aper_variant={aper_variant!r} needs kind='aper', got kind={kind!r}")
        if not omega >= 0:
            raise ValueError(f"omega must be >= 0, got {omega!r}")
        if not eps > 0:
            raise ValueError(f"eps must be > 0, got {eps!r}")
        if not guidance_boost > 0:
            raise ValueError(f"guidance_boost must be > 0, got {guidance_boost!r}")
        if not 0 <= gamma <= 1:
            raise ValueError(f"gamma must be in [0, 1], got {gamma!r}")
        self.n_agents = P = int(n_agents)
        self.capacity = int(capacity)
        self.obs_dim = D = int(obs_dim)
        self.n_actions = A = int(n_actions)
        self.kind = kind
        self.omega = float(omega)
        self.beta_start = float(beta_start)
        self.beta_end = float(beta_end)
        self.beta_steps = int(beta_steps)
        self.eps = float(eps)
        self.guidance_boost = float(guidance_boost)
        self.n_step = int(n_step)
        self.gamma = float(gamma)
        self.shared = bool(shared)
        self.aper_variant = aper_variant
        self.rank_every = int(rank_every)
        self._rank = kind == "aper" and aper_variant == "rank"

        S = 1 if self.shared else P
        C = self.capacity * P if self.shared else self.capacity
        self._S, self._C = S, C
        self._obs = np.zeros((S, C, D), np.float32)
        self._next_obs = np.zeros((S, C, D), np.float32)
        self._action = np.zeros((S, C), np.int64)
        self._reward = np.zeros((S, C), np.float32)
        self._discount = np.zeros((S, C), np.float32)
        self._next_mask = np.zeros((S, C, A), bool)
        self._guided = np.zeros((S, C), bool)
        # flat row of predator p's slot i is _row0[p] + i (its own ring, or the pool)
        self._row0 = (np.zeros(P, np.int64) if self.shared else np.arange(P, dtype=np.int64) * C)[:, None]
        self._prow = np.zeros(P, np.int64) if self.shared else np.arange(P, dtype=np.int64)  # ring of predator p
        self._ptr = 0
        self._size = 0
        self._tree = None if kind == "uniform" else SumTree(C, n_trees=P)
        self._max_prio = np.ones(P, np.float64)  # running max of unboosted p**omega, per predator
        self._rng = np.random.default_rng(seed)
        self._sample_calls = 0
        self._progress = None
        self._gpow = self.gamma ** np.arange(self.n_step + 1)
        self._win = None  # n-step windows (n, G, P, ...), at the first add
        self._wlen = None  # (G,) pending steps in each window
        self._wt = None  # (G,) steps each window has seen (ring slot)
        # rank variant: |delta| of every slot per predator (+inf: not replayed yet), the sorted
        # snapshot of the last re-rank (row p: unguided keys ascending, then guided ascending),
        # its guided counts, and the priority updates since that re-rank
        self._key = np.zeros((P, C), np.float64) if self._rank else None
        self._snap = None
        self._snap_ng = None
        self._since_rank = 0

    # ------------------------------------------------------------------ info
    def __len__(self) -> int:
        """Filled size of each predator's ring (of the pool when shared)."""
        return self._size

    @property
    def slots(self) -> int:
        """Ring length: ``capacity``, or ``n_agents * capacity`` for the shared pool."""
        return self._C

    @property
    def beta(self) -> float:
        """The importance-sampling exponent the next :meth:`sample` will use."""
        frac = self._progress if self._progress is not None else min(1.0, self._sample_calls / self.beta_steps)
        return self.beta_start + (self.beta_end - self.beta_start) * frac

    def set_progress(self, fraction: float | None) -> None:
        """Anneal beta by training progress in [0, 1] instead of by sample calls (None: by calls)."""
        self._progress = None if fraction is None else min(1.0, max(0.0, float(fraction)))

    @property
    def priorities(self) -> np.ndarray | None:
        """Stored priorities ``(n_agents, slots)`` (``p**omega``, boosts included), read-only."""
        return None if self._tree is None else self._tree.leaves

    @property
    def max_priority(self) -> np.ndarray:
        return self._max_prio.copy()

    # ------------------------------------------------------------------ add
    def add(self, obs, action, reward, next_obs, done, next_mask, guided=None, episode_end=None, grids=None) -> None:
        """Store one step of ``B`` parallel grids for every predator.

        obs, next_obs (B,P,D); action, reward (B,P); done (B,) or (B,P) bool = terminated (not
        truncated); next_mask (B,P,A) bool (legal actions at next_obs); guided (B,P) bool or
        None; episode_end (B,) bool or None (the grid's episode ends here for any reason, e.g.
        the step limit; only matters for n-step windows).

        grids (B,) distinct ints or None, n-step only: which grid's window each row continues.
        None means rows are grids ``0..B-1`` every call (B may then change only when no window
        holds an unfinished episode); pass ids to add a changing subset of grids, e.g.
        ``grids=np.flatnonzero(active)`` when finished grids are left out.
        """
        P, D, A = self.n_agents, self.obs_dim, self.n_actions
        obs = np.asarray(obs, np.float32)
        if obs.ndim != 3 or obs.shape[1:] != (P, D):
            raise ValueError(f"obs must have shape (B, {P}, {D}), got {obs.shape}")
        B = obs.shape[0]
        action = np.asarray(action)
        if action.dtype.kind not in "iu":
            if action.size and not np.array_equal(action, np.round(action)):
                raise ValueError("action must hold integers")
        action = action.astype(np.int64, copy=False)
        reward = np.asarray(reward, np.float64)
        next_obs = np.asarray(next_obs, np.float32)
        done = np.asarray(done, bool)
        if done.shape == (B,):
            done = np.broadcast_to(done[:, None], (B, P))
        next_mask = np.asarray(next_mask, bool)
        guided = np.zeros((B, P), bool) if guided is None else np.asarray(guided, bool)
        episode_end = np.zeros(B, bool) if episode_end is None else np.asarray(episode_end, bool)
        for name, arr, shape in (
            ("action", action, (B, P)),
            ("reward", reward, (B, P)),
            ("next_obs", next_obs, (B, P, D)),
            ("done", done, (B, P)),
            ("next_mask", next_mask, (B, P, A)),
            ("guided", guided, (B, P)),
            ("episode_end", episode_end, (B,)),
        ):
            if arr.shape != shape:
                raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
        if action.size and (action.min() < 0 or action.max() >= A):
            raise ValueError(f"action out of range [0, {A})")
        if not np.isfinite(reward).all():
            raise ValueError("reward must be finite")
        if self.n_step == 1:
            discount = self.gamma * (1.0 - done)
            self._store(obs, action, reward, next_obs, discount, next_mask, guided)
        else:
            self._add_nstep(obs, action, reward, next_obs, done, next_mask, guided, episode_end, grids)

    def _windows(self, B: int, grids):
        """Window ids of the B rows; allocates or grows the n-step windows as needed."""
        if grids is None:
            g = np.arange(B, dtype=np.int64)
            if self._win is not None and self._wlen.shape[0] != B:
                if self._wlen.any():
                    raise ValueError(
                        f"the number of grids changed from {self._wlen.shape[0]} to {B} while "
                        "n-step windows hold unfinished episodes (pass grids= to add a subset)"
                    )
                self._win = None
            need = B
        else:
            g = np.asarray(grids)
            if g.shape != (B,) or g.dtype.kind not in "iu":
                raise ValueError(f"grids must be {B} integer window ids, got shape {g.shape} dtype {g.dtype}")
            g = g.astype(np.int64, copy=False)
            if B and (g.min() < 0 or np.unique(g).size != B):
                raise ValueError("grids must be distinct non-negative ids")
            need = int(g.max()) + 1 if B else 0
        have = 0 if self._win is None else self._wlen.shape[0]
        if need > have:  # allocate, or grow keeping open windows
            n, P, D = self.n_step, self.n_agents, self.obs_dim
            win = {
                "obs": np.zeros((n, need, P, D), np.float32),
                "action": np.zeros((n, need, P), np.int64),
                "reward": np.zeros((n, need, P), np.float64),
                "guided": np.zeros((n, need, P), bool),
            }
            wlen, wt = np.zeros(need, np.int64), np.zeros(need, np.int64)
            if have:
                for k in win:
                    win[k][:, :have] = self._win[k]
                wlen[:have], wt[:have] = self._wlen, self._wt
            self._win, self._wlen, self._wt = win, wlen, wt
        return g

    def _add_nstep(self, obs, action, reward, next_obs, done, next_mask, guided, episode_end, grids):
        n, B = self.n_step, obs.shape[0]
        g = self._windows(B, grids)
        w = self._win
        wt = self._wt[g]  # steps seen by each window so far
        slot = wt % n
        w["obs"][slot, g], w["action"][slot, g], w["reward"][slot, g], w["guided"][slot, g] = (
            obs,
            action,
            reward,
            guided,
        )
        wlen = np.minimum(self._wlen[g] + 1, n)
        end = done.any(axis=1) | episode_end
        fb = np.flatnonzero((wlen == n) & ~end)  # full window: emit its oldest start
        eb = np.flatnonzero(end)  # episode over: emit every pending start
        ecount = wlen[eb]
        eb_rep = np.repeat(eb, ecount)
        ej = np.arange(eb_rep.size) - np.repeat(np.cumsum(ecount) - ecount, ecount)
        b = np.concatenate([fb, eb_rep])  # rows of this call
        j = np.concatenate([np.zeros(fb.size, np.int64), ej])
        length = wlen[b] - j
        start = (wt[b] - wlen[b] + 1 + j) % n
        gb = g[b]
        ret = np.zeros((b.size, self.n_agents), np.float64)
        for k in range(n):
            ret += (self._gpow[k] * (k < length))[:, None] * w["reward"][(start + k) % n, gb]
        discount = self._gpow[length][:, None] * (1.0 - done[b])
        wlen[eb] = 0
        self._wlen[g] = wlen
        self._wt[g] = wt + 1
        self._store(
            w["obs"][start, gb],
            w["action"][start, gb],
            ret,
            next_obs[b],
            discount,
            next_mask[b],
            w["guided"][start, gb],
        )

    def _store(self, obs, action, reward, next_obs, discount, next_mask, guided):
        """Write m rows (arrays with leading axes (m, P)) into the ring(s) and the trees."""
        m = obs.shape[0]
        if m == 0:
            return
        C = self._C
        if USE_JIT and not self.shared and not self._rank and m <= C:
            self._store_jit(obs, action, reward, next_obs, discount, next_mask, guided)
            return
        if self.shared:  # (m, P, ...) -> pooled rows (m*P, ...)
            data = [
                x.reshape((m * self.n_agents,) + x.shape[2:])
                for x in (obs, action, reward, next_obs, discount, next_mask, guided)
            ]
            rows = m * self.n_agents
        else:  # (m, P, ...) -> (P, m, ...)
            data = [np.swapaxes(x, 0, 1) for x in (obs, action, reward, next_obs, discount, next_mask, guided)]
            rows = m
        if rows > C:  # more rows than the ring holds: keep the newest
            data = [x[-C:] if self.shared else x[:, -C:] for x in data]
            self._ptr = (self._ptr + rows - C) % C
            rows = C
        pos = (self._ptr + np.arange(rows)) % C
        # a run of slots without wrap-around is written through a slice (cheaper than fancy indexing)
        at = slice(self._ptr, self._ptr + rows) if self._ptr + rows <= C else pos
        stores = (self._obs, self._action, self._reward, self._next_obs, self._discount, self._next_mask, self._guided)
        for arr, x in zip(stores, data):
            if self.shared:
                arr[0, at] = x
            else:
                arr[:, at] = x
        self._ptr = (self._ptr + rows) % C
        self._size = min(self._size + rows, C)
        if self._tree is not None:
            g = data[-1]  # (rows,) pooled or (P, rows)
            if self._rank:
                self._key[:, pos] = np.inf
                prio = self._rank_values(
                    np.full((self.n_agents, rows), np.inf), np.broadcast_to(g, (self.n_agents, rows))
                )
                self._tree.update(np.broadcast_to(pos, prio.shape), prio, validate=False)
                return
            prio = np.repeat(self._max_prio[:, None], rows, axis=1)  # (P, rows), finite and > 0
            if self.kind == "aper":
                prio = prio * np.where(g, self.guidance_boost, 1.0)
            # slots in range and values finite > 0 by construction: the unchecked path
            self._tree.update(np.broadcast_to(pos, prio.shape), prio, validate=False)

    def _store_jit(self, obs, action, reward, next_obs, discount, next_mask, guided):
        """:meth:`_store` of m <= capacity rows without sharing, in one compiled loop (rl.replay_jit)."""
        from .replay_jit import store_rows

        m, P, c = obs.shape[0], self.n_agents, np.ascontiguousarray
        rows = (c(obs), c(action), c(reward), c(next_obs), c(discount), c(next_mask), c(guided))
        tree = self._tree
        if tree is None:  # no tree to write (an empty one, never touched)
            store_rows(self._ptr, *rows, *self._arrays(), _NO_TREE, -1, 0, 1, 0, 1, *_NO_PRIO)
        else:
            boost = self.guidance_boost if self.kind == "aper" else 0.0
            tree._hi = store_rows(
                self._ptr, *rows, *self._arrays(), tree._flat, tree._hi, tree._depth, tree._TP, tree._base, tree._L,
                self._max_prio, tree._max, boost, np.empty((P, m), np.int64), np.empty((P, m), np.float64),
            )  # fmt: skip
        self._ptr = (self._ptr + m) % self._C
        self._size = min(self._size + m, self._C)

    # ------------------------------------------------------------------ sample
    def sample(self, batch_size: int, beta: float | None = None) -> dict:
        """Sample ``batch_size`` transitions for every predator (i.i.d., with replacement).

        PER/aPER: ``weight = (N P(i))**-beta / max over this predator's batch``, with ``beta`` the
        annealed value (:attr:`beta`) unless given; counts one call for the annealing.
        """
        if self._size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        batch_size = int(batch_size)
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        P = self.n_agents
        if self._tree is None:
            index = self._rng.integers(0, self._size, (P, batch_size))
            weight = np.ones((P, batch_size), np.float32)
        else:
            b = self.beta if beta is None else float(beta)
            tree = self._tree
            if USE_JIT:  # the descents and the gathers in one compiled loop
                u = self._rng.random((P, batch_size))
                if (tree._flat[tree._roots] <= 0.0).any():
                    raise ValueError("cannot search an empty sum tree (total is 0)")
                outs, index, weight = _sample_rows(
                    tree._flat[None], _MEMBER0, np.array([tree._height]), tree, u[None], self._prow, self._arrays(),
                    np.array([b]),
                )  # fmt: skip
                self._sample_calls += 1
                out = dict(zip(_FIELDS, outs))
                out["index"] = index[0]
                out["weight"] = weight[0]
                return out
            total = tree._flat[tree._roots][:, None]
            index, prio = tree.find_prefixsum_idx(self._rng.random((P, batch_size)) * total, return_values=True)
            # w_i / max_j w_j = (N P(i))^-b / (N min_j P(j))^-b = (min_j p_j / p_i)^b
            weight = (prio.min(axis=1, keepdims=True) / prio) ** b
            weight = weight.astype(np.float32)
        self._sample_calls += 1
        out = self._gather(index)
        out["index"] = index
        out["weight"] = weight
        return out

    def _gather(self, index: np.ndarray) -> dict:
        row = self._row0 + index
        S, C, D, A = self._S, self._C, self.obs_dim, self.n_actions
        return {
            "obs": self._obs.reshape(S * C, D).take(row, axis=0),
            "action": self._action.reshape(S * C).take(row),
            "reward": self._reward.reshape(S * C).take(row),
            "next_obs": self._next_obs.reshape(S * C, D).take(row, axis=0),
            "discount": self._discount.reshape(S * C).take(row),
            "next_mask": self._next_mask.reshape(S * C, A).take(row, axis=0),
            "guided": self._guided.reshape(S * C).take(row),
        }

    def get(self, index) -> dict:
        """The stored transitions at ``index`` (P, k) (no priorities, no RNG use)."""
        index = self._check_index(np.asarray(index))
        return self._gather(index)

    # ------------------------------------------------------------------ priorities
    def _check_index(self, index: np.ndarray) -> np.ndarray:
        if index.ndim != 2 or index.shape[0] != self.n_agents:
            raise ValueError(f"index must have shape ({self.n_agents}, k), got {index.shape}")
        if index.dtype.kind not in "iu":
            raise TypeError(f"index must be integers, got dtype {index.dtype}")
        if index.size and (index.min() < 0 or index.max() >= self._size):
            raise IndexError(f"index out of the filled range [0, {self._size})")
        return index

    def update_priorities(self, index, td_abs) -> None:
        """Set priorities from absolute TD errors: ``(|td| + eps)**omega`` (x guidance_boost for
        guided transitions in aPER). ``index`` and ``td_abs`` are (P, k). No-op for uniform replay
        (shapes are still checked)."""
        index = self._check_index(np.asarray(index))
        td = np.asarray(td_abs, np.float64)
        if td.shape != index.shape:
            raise ValueError(f"td_abs must have shape {index.shape}, got {td.shape}")
        if self._tree is None:
            return
        if not index.shape[1]:
            return
        if USE_JIT and not self._rank:
            tree = self._tree
            hi = np.empty(1, np.int64)
            bad = _update_rows(
                tree._flat[None], _MEMBER0, np.array([tree._hi]), tree, index.astype(np.int64, copy=False)[None], td[None],
                self._settings, self._guided, self._prow, self._max_prio[None], tree._max[None], hi,
            )  # fmt: skip
            if bad >= 0:
                raise ValueError("td_abs must be finite")
            tree._hi = int(hi[0])
            return
        prio = self._priorities(td)
        if self._rank:
            self._rank_update(index, np.abs(td))
            return
        self._tree.update(index, self._boosted(index, prio), validate=False)  # index and values checked above

    @property
    def _settings(self) -> np.ndarray:
        """(3, 1): eps, omega and the guided transitions' boost (0: none) of rl.replay_jit.update_rows."""
        return np.array([[self.eps], [self.omega], [self.guidance_boost if self.kind == "aper" else 0.0]])

    def _priorities(self, td: np.ndarray) -> np.ndarray:
        """``(|td| + eps)**omega`` of (P, k) TD errors, which must be finite; raises the running maximum
        (a new transition's priority). The one formula, for this replay and for a ReplayGroup's members."""
        prio = (np.abs(td) + self.eps) ** self.omega
        row_max = prio.max(axis=1)
        if not (row_max < np.inf).all():  # NaN or inf TD errors
            raise ValueError("td_abs must be finite")
        np.maximum(self._max_prio, row_max, out=self._max_prio)
        return prio

    def _boosted(self, index: np.ndarray, prio: np.ndarray) -> np.ndarray:
        """``prio`` x guidance_boost where the transition at ``index`` is guided (aPER); as is otherwise."""
        if self.kind == "aper":
            g = self._guided.reshape(-1).take(self._row0 + index)
            prio = np.where(g, prio * self.guidance_boost, prio)
        return prio

    # ------------------------------------------------------------------ rank variant
    def _guided_of(self, index: np.ndarray) -> np.ndarray:
        return self._guided.reshape(-1).take(self._row0 + index)

    def _rank_values(self, key: np.ndarray, guided: np.ndarray) -> np.ndarray:
        """``rank**-omega`` of keys (P, k) in the last snapshot (before the first re-rank: rank 1)."""
        if self._snap is None:
            return np.ones(key.shape, np.float64)
        n = self._snap.shape[1]
        rank = np.empty(key.shape, np.float64)
        for p in range(self.n_agents):
            ng = int(self._snap_ng[p])
            nu = n - ng
            row = self._snap[p]
            g = guided[p]
            # keys greater than k in a sorted run: len - searchsorted(run, k, "right")
            above_g = ng - np.searchsorted(row[nu:], key[p], side="right")
            above_u = nu - np.searchsorted(row[:nu], key[p], side="right")
            rank[p] = 1.0 + np.where(g, above_g, ng + above_u)
        return rank ** (-self.omega)

    def _rank_update(self, index: np.ndarray, td: np.ndarray) -> None:
        rows = np.arange(self.n_agents)[:, None]
        self._key[rows, index] = td  # repeated slots: the last one stays, as in the tree
        self._since_rank += 1
        if self._snap is None or self._since_rank >= self.rank_every:
            self.rerank()
            return
        vals = self._rank_values(td, self._guided_of(index))
        self._tree.update(index, vals, validate=False)

    def rerank(self) -> None:
        """Rank variant: rank the whole filled buffer exactly now (guided first, then by |delta|)."""
        if not self._rank:
            raise ValueError("rerank needs kind='aper', aper_variant='rank'")
        n, P = self._size, self.n_agents
        self._since_rank = 0
        if n == 0:
            return
        key = self._key[:, :n]
        g = np.broadcast_to(self._guided[:, :n], (P, n))
        order = np.lexsort((-key, ~g), axis=-1)  # guided first, then the largest |delta|; stable
        rank = np.empty((P, n), np.float64)
        np.put_along_axis(rank, order, np.arange(1, n + 1, dtype=np.float64)[None, :], axis=1)
        self._tree.write_prefix(rank ** (-self.omega))
        self._snap = np.ascontiguousarray(np.take_along_axis(key, order, axis=1)[:, ::-1])
        self._snap_ng = g.sum(axis=1).astype(np.int64)

    def boost(self, index, factor: float, mark_guided: bool = False) -> None:
        """Multiply the priorities of stored transitions by ``factor`` (> 0).

        ``index``: (P, k) array (row p = slots of predator p's tree) or a length-P sequence of 1-D
        arrays (ragged). Repeated slots are boosted once. The multiplier holds until that
        transition's next :meth:`update_priorities`, which recomputes it from |delta|; with
        ``mark_guided=True`` the transitions are also flagged guided, so in aPER later updates keep
        the ``guidance_boost`` (in shared mode the flag is on the pooled row, for every predator).
        """
        if self._tree is None:
            raise ValueError("boost needs prioritized replay (kind 'per' or 'aper')")
        factor = float(factor)
        if not (0 < factor < np.inf):
            raise ValueError(f"factor must be finite and > 0, got {factor!r}")
        P = self.n_agents
        if isinstance(index, np.ndarray) and index.ndim == 2:
            parts = list(index)
        else:
            parts = [np.asarray(x).reshape(-1) for x in index]
        if len(parts) != P:
            raise ValueError(f"index must address {P} predators, got {len(parts)}")
        tree_id = np.concatenate([np.full(len(x), p, np.int64) for p, x in enumerate(parts)])
        slot = np.concatenate([np.asarray(x, np.int64) for x in parts]) if tree_id.size else tree_id
        if not slot.size:
            return
        if slot.min() < 0 or slot.max() >= self._size:
            raise IndexError(f"index out of the filled range [0, {self._size})")
        leaves = self._tree._flat[self._tree._base :].reshape(-1, self._tree._L)
        self._tree.update_flat(tree_id, slot, leaves[tree_id, slot] * factor)
        if mark_guided:
            self._guided.reshape(-1)[self._row0[tree_id, 0] + slot] = True

    # ------------------------------------------------------------------ checkpoint
    def _config(self) -> dict:
        return dict(
            n_agents=self.n_agents,
            capacity=self.capacity,
            obs_dim=self.obs_dim,
            n_actions=self.n_actions,
            kind=self.kind,
            omega=self.omega,
            beta_start=self.beta_start,
            beta_end=self.beta_end,
            beta_steps=self.beta_steps,
            eps=self.eps,
            guidance_boost=self.guidance_boost,
            n_step=self.n_step,
            gamma=self.gamma,
            shared=self.shared,
            **({"aper_variant": self.aper_variant, "rank_every": self.rank_every} if self._rank else {}),
        )

    def state_dict(self) -> dict:
        """Everything needed to resume bit-exactly, holding only the filled part of the rings.

        Plain Python scalars, dicts and numpy arrays (picklable; ``torch.save`` works too).
        """
        n = self._size
        state = {
            "config": self._config(),
            "ptr": self._ptr,
            "size": n,
            "sample_calls": self._sample_calls,
            "progress": self._progress,
            "max_prio": self._max_prio.copy(),
            "rng": copy.deepcopy(self._rng.bit_generator.state),
            "data": {f: arr[:, :n].copy() for f, arr in zip(_FIELDS, self._arrays())},
            "priorities": None if self._tree is None else self._tree.leaves[:, :n].copy(),
            "tree_max": None if self._tree is None else self._tree._max.copy(),
            "window": None if self._win is None else {k: v.copy() for k, v in self._win.items()},
            "wlen": None if self._wlen is None else self._wlen.copy(),
            "wt": None if self._wt is None else self._wt.copy(),
        }
        if self._rank:
            state["rank"] = {
                "key": self._key[:, :n].copy(),
                "snap": None if self._snap is None else self._snap.copy(),
                "snap_ng": None if self._snap_ng is None else self._snap_ng.copy(),
                "since": self._since_rank,
            }
        return state

    def _arrays(self):
        return (self._obs, self._action, self._reward, self._next_obs, self._discount, self._next_mask, self._guided)

    def load_state_dict(self, state: dict) -> None:
        """Restore a :meth:`state_dict` into a buffer constructed with the same arguments."""
        cfg = self._config()
        if state.get("config") != cfg:
            diff = {
                k: (state.get("config", {}).get(k), v) for k, v in cfg.items() if state.get("config", {}).get(k) != v
            }
            raise ValueError(f"replay state was saved with other arguments (saved, here): {diff}")
        n, old = int(state["size"]), self._size
        for f, arr in zip(_FIELDS, self._arrays()):
            src = state["data"][f]
            if src.shape != (self._S, n) + arr.shape[2:]:
                raise ValueError(f"replay state field {f!r} has shape {src.shape}")
            arr[:, :n] = src
            if old > n:  # only touch pages that were written
                arr[:, n:old] = 0
        self._ptr, self._size = int(state["ptr"]), n
        self._sample_calls = int(state["sample_calls"])
        self._progress = state["progress"]
        self._max_prio[:] = state["max_prio"]  # in place: a ReplayGroup holds a view of it
        self._rng.bit_generator.state = copy.deepcopy(state["rng"])
        if self._tree is not None:
            self._tree.set_leaves(state["priorities"], max_value=state["tree_max"])
        self._win = None if state["window"] is None else {k: v.copy() for k, v in state["window"].items()}
        self._wlen = None if state["wlen"] is None else np.array(state["wlen"], np.int64)
        self._wt = None if state["wt"] is None else np.array(state["wt"], np.int64)
        if self._rank:
            r = state["rank"]
            self._key[:, :n] = r["key"]
            if old > n:
                self._key[:, n:old] = 0
            self._snap = None if r["snap"] is None else np.array(r["snap"], np.float64)
            self._snap_ng = None if r["snap_ng"] is None else np.array(r["snap_ng"], np.int64)
            self._since_rank = int(r["since"])

    def __repr__(self) -> str:
        return (
            f"MultiAgentReplay(kind={self.kind!r}, n_agents={self.n_agents}, size={self._size}/{self._C}, "
            f"n_step={self.n_step}, shared={self.shared}"
            + (f", aper_variant={self.aper_variant!r}" if self._rank else "")
            + ")"
        )


class ReplayGroup:
    """The prioritized replays of several runs (one per seed, :func:`rl.train.train_together`) sampled
    in one call and their priorities updated in one call, as one replay's predators already are.

    The group takes over its replays' storage: each replay's arrays and its sum tree's nodes become
    its row of the group's arrays (their contents copied once; every :class:`MultiAgentReplay` method
    keeps working on them), so one compiled loop samples every member's batch. Each replay keeps its
    own random stream, beta schedule, running maximum priority and tree (height, running max): a
    member's batches and priorities are the same, bit for bit, as its own :meth:`MultiAgentReplay.sample`
    and :meth:`MultiAgentReplay.update_priorities` calls in the same order (``tests/rl/test_replay.py``).
    Groups hold proportional PER / aPER replays of equal shapes without sharing (:meth:`fits`; each member's
    own priority settings are read at every update); others sample on their own."""

    def __init__(self, replays: list):
        if not replays or not all(self.fits(r, replays[0]) for r in replays):
            raise ValueError("a replay group needs replays of equal shapes and settings (ReplayGroup.fits)")
        self.replays = list(replays)
        r0, S = replays[0], len(replays)
        self._stores = tuple(np.zeros((S,) + a.shape, a.dtype) for a in r0._arrays())
        self._trees = np.zeros((S, r0._tree._flat.size), np.float64)
        for k, r in enumerate(replays):
            n = r._size
            for store, a in zip(self._stores, r._arrays()):
                store[k][:, :n] = a[:, :n]  # slots >= size were never written: zeros in both
            r._obs, r._action, r._reward, r._next_obs, r._discount, r._next_mask, r._guided = (
                store[k] for store in self._stores
            )
            tree = r._tree
            if tree._hi >= 0:  # an empty tree is all zeros: nothing to copy (no page of the group's touched)
                self._trees[k] = tree._flat
            tree._flat = self._trees[k]
            tree._pairs = tree._flat.reshape(-1, 2)
        # the running maxima too (written in place by every method), and each member's settings
        self._max_prio = np.array([r._max_prio for r in replays], np.float64)
        self._tree_max = np.array([r._tree._max for r in replays], np.float64)
        for k, r in enumerate(replays):
            r._max_prio, r._tree._max = self._max_prio[k], self._tree_max[k]
        P = r0.n_agents
        self._prow = np.arange(P, dtype=np.int64)
        self._rings = tuple(a.reshape((S * P,) + a.shape[2:]) for a in self._stores)  # (runs * P, slots, ...)
        self._last: tuple | None = None  # the last sample's members, indices (m, P, b) and their rows

    @staticmethod
    def fits(replay, like) -> bool:
        """Whether ``replay`` can join a group with ``like``."""
        return (
            replay._tree is not None
            and not replay._rank
            and not replay.shared
            and (replay.n_agents, replay._C, replay.obs_dim, replay.n_actions)
            == (like.n_agents, like._C, like.obs_dim, like.n_actions)
        )

    def sample(self, members: list[int], batch_size: int) -> list[dict]:
        """``self.replays[i].sample(batch_size)`` for each i of ``members`` (each drawing from its own
        stream and counting its own call for beta's annealing), in one compiled loop."""
        batch_size = int(batch_size)
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if not USE_JIT:
            return [self.replays[i].sample(batch_size) for i in members]
        self._check_members(members)
        r0 = self.replays[0]
        P, m, tree0 = r0.n_agents, len(members), r0._tree
        mem = np.asarray(members, np.int64)
        u = np.empty((m, P, batch_size), np.float64)
        heights = np.empty(m, np.int64)
        betas = np.empty(m, np.float64)
        stop = _first_empty(self._trees, mem, tree0)
        if stop >= 0:  # a member that cannot be sampled raises where its own sample would: after the draws before it
            for r in range(stop):
                self.replays[members[r]]._rng.random(out=u[r])
            if self.replays[members[stop]]._size == 0:
                raise ValueError("cannot sample from an empty replay buffer")
            raise ValueError("cannot search an empty sum tree (total is 0)")
        self._check_links(members)
        for r, i in enumerate(members):
            rep = self.replays[i]
            rep._rng.random(out=u[r])  # the draws of its sample, in order
            heights[r] = rep._tree._height
            betas[r] = rep.beta
            rep._sample_calls += 1
        outs, index, weight = _sample_rows(self._trees, mem, heights, tree0, u, self._prow, self._rings, betas)
        outs = [o.reshape((m, P) + o.shape[1:]) for o in outs]
        batches = []
        for r in range(m):
            batch = dict(zip(_FIELDS, (o[r] for o in outs)))
            batch["index"] = index[r]
            batch["weight"] = weight[r]
            batches.append(batch)
        self._last = (
            tuple(map(int, members)),
            index,
            [b["index"] for b in batches],
        )  # (update_priorities takes them back)
        return batches

    def update_priorities(self, members: list[int], indices: list, td_abs: list) -> None:
        """``self.replays[i].update_priorities(index, td)`` for each i of ``members`` with the
        indices of this group's :meth:`sample` (so not checked again)."""
        shape = np.shape(indices[0]) if len(indices) else ()
        if not (
            USE_JIT
            and len(shape) == 2
            and shape[1]
            and len(members) == len(indices) == len(td_abs)
            and all(np.shape(x) == shape for x in indices)
            and all(np.shape(t) == shape for t in td_abs)
        ):  # (what the group's samples give, else one at a time: the errors where each would raise)
            self._update_each(members, indices, td_abs)
            return
        m, (P, b) = len(members), shape
        self._check_members(members)
        if P != self.replays[0].n_agents:
            raise ValueError(f"indices must have shape ({self.replays[0].n_agents}, batch), got {shape}")
        last = self._last
        if last is not None and last[0] == tuple(map(int, members)) and all(x is y for x, y in zip(indices, last[2])):
            index = last[1]  # this group's last batches' indices, as they are
        else:  # (indices from elsewhere: checked, since the compiled loop writes where they point)
            index = np.concatenate(indices).reshape(m, P, b)
            if index.size and (index.min() < 0 or index.max() >= self.replays[0]._C):
                raise ValueError(
                    f"indices must be slots in [0, {self.replays[0]._C}), got {index.min()}..{index.max()}"
                )
        self._check_links(members)
        td = np.concatenate(td_abs).reshape(m, P, b)
        if td.dtype != np.float32:
            td = td.astype(np.float64, copy=False)
        for k in members:  # the running maxima must still be the group's (see __init__)
            rep = self.replays[k]
            if rep._max_prio.base is not self._max_prio or rep._tree._max.base is not self._tree_max:
                self._max_prio[k], self._tree_max[k] = rep._max_prio, rep._tree._max
                rep._max_prio, rep._tree._max = self._max_prio[k], self._tree_max[k]
        trees = [self.replays[i]._tree for i in members]
        his = np.array([t._hi for t in trees], np.int64)
        new_hi = his.copy()
        settings = np.concatenate([r._settings for r in self.replays], axis=1)  # (read now: eps, omega, boost)
        bad = _update_rows(
            self._trees, np.asarray(members, np.int64), his, trees[0], index.astype(np.int64, copy=False), td,
            settings, self._rings[-1], self._prow, self._max_prio, self._tree_max, new_hi,
        )  # fmt: skip
        for t, hi in zip(trees, new_hi.tolist()):
            t._hi = hi
        if bad >= 0:
            raise ValueError("td_abs must be finite")

    def _check_links(self, members) -> None:
        """Refuse to go on when a member's storage or sum tree is no longer its row of the group's (an
        array rebound after it joined, not written in place): the compiled loops read the group's rows,
        the member's own methods its arrays, and the two would part silently."""
        for k in members:
            rep = self.replays[k]
            if rep._tree._flat.base is not self._trees or any(
                a.base is not store for a, store in zip(rep._arrays(), self._stores)
            ):
                raise RuntimeError(
                    f"replay group member {int(k)}: its storage or sum tree was replaced after it joined the group "
                    "(MultiAgentReplay writes them in place; a group cannot follow a new array)"
                )

    def _check_members(self, members) -> None:
        """Refuse member numbers that are not this group's (the compiled loops index with them unchecked)."""
        n = len(self.replays)
        if any(not 0 <= int(i) < n for i in members):
            raise IndexError(f"replay group members must be in [0, {n}), got {list(map(int, members))}")

    def _update_each(self, members: list[int], indices: list, td_abs: list) -> None:
        """:meth:`update_priorities` one member at a time, in numpy."""
        for i, index, td in zip(members, indices, td_abs):
            rep = self.replays[i]
            td = np.asarray(td, np.float64)
            if td.shape != index.shape:
                raise ValueError(f"td_abs must have shape {index.shape}, got {td.shape}")
            if not index.shape[1]:
                continue
            rep._tree.update(index, rep._boosted(index, rep._priorities(td)), validate=False)
