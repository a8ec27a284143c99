"""The pursuit game as a batched numpy core: B independent grids stepped at once.

Every rule comes from a compiled :class:`kbs.rules.Rules` (actions and their displacements,
the neighbourhood, cell sharing, the illegality rules, conflict resolution, the capture rule,
prey modes, rewards, the step limit); nothing about the game is hard-coded here.

State (batch first; read them through the properties, change them through ``reset`` or
``set_state``):

- ``predators``: (B, P, 2) int64, each predator's (row, col); row 0 is the top row
- ``prey``: (B, Q, 2) int64, each prey's (row, col) (a captured prey keeps its last cell)
- ``prey_alive``: (B, Q) bool, False once captured (a captured prey no longer occupies a cell)
- ``t``: (B,) int64, steps taken in the current episode

Step order (as in the rules): (1) predators move — an action that is illegal at decision time
(``kbs.inquiry.legal_action_mask``) is carried out as stay and flagged in ``info["illegal"]``;
(2) conflicts resolve — two or more predators targeting one cell (more than
``rules.max_predators_per_cell``) either all stay (``AllContendersStay``) or one seeded
random contender moves (``RandomWinner``); predators whose move was cancelled get the
"conflict" reward event; (3) capture — a live prey is captured when every neighbour cell
(``rules.neighbour_offsets``) satisfies one of ``rules.capture_blocking`` (off the grid, holds a
predator, ...); a predator on the prey's own cell does not prevent it; (4) live prey move — mode F
stays, mode R picks uniformly among its empty in-grid neighbour cells (no agent at all) and, if
the mode allows it, staying; prey move one after another so two never pick one cell.

An episode terminates when all prey are captured and is truncated at ``max_steps``
(``rules.step_limit`` by default; ``None`` or ``0`` means no limit).

Rewards, per predator per step, are the sum of ``rules.rewards`` by event: "step" (every predator
every step), "capture" (every predator, once per prey captured this step) and "conflict"
(the predators whose move a conflict cancelled); ``info["reward_parts"]`` holds each component.

Observation (float32, one vector per predator, ``obs_dim = 2 + 3*Q + 2*(P-1)``)::

    [ own_row/(H-1), own_col/(W-1),
      for each prey q in index order:           (prey_row - own_row)/(H-1),
                                                (prey_col - own_col)/(W-1), alive
      for each other predator j != p in index order:  (row_j - own_row)/(H-1),
                                                       (col_j - own_col)/(W-1) ]

A captured prey's entries are (0, 0, 0). A grid one cell high or wide divides by 1 instead of 0.

With ``prey_neighbours=True`` each predator also sees, appended after those fields, for each prey q
(``obs_dim = 2 + 3*Q + 2*(P-1) + (K+2)*Q``, K = ``len(rules.neighbour_offsets)``)::

      for each neighbour k of prey q (rules.neighbour_offsets order):  1 if the cell already blocks
                                                       the capture (rules.capture_blocking: off the grid,
                                                       holds a predator, ...) else 0
      (row - own_row)/(H-1), (col - own_col)/(W-1) of the nearest neighbour cell of prey q that this
                                                       predator could still fill (on the grid, held by no
                                                       other predator; move distance on the empty grid,
                                                       first in neighbour order on ties; (0, 0) when it is
                                                       on one; the prey's own offset when none is left)

so a predator sees which of the cells a capture needs are still free and where the nearest one is
(the reward ``blocking_distance`` event measures the distance to that same cell). A captured prey's
entries are all 0.
``PursuitCore.obs_layout`` lists the fields as ``(label, index)`` pairs.

Auto-reset (``auto_reset=True``, for training) follows Gymnasium's vector-env "same-step"
convention: a grid whose episode ended in this step is reset at once, the returned observation
and action mask are those of the new episode, and the last observation of the ended episode
is in ``info["final_obs"]`` (B, P, D), valid where the mask ``info["_final_obs"]`` (B,) is True;
``info["final_info"]`` holds ``t`` and ``prey_alive`` of the ended episodes. Rewards,
terminated/truncated, captured, illegal, conflict and reward_parts belong to the step that
ended the episode. Auto-resets reuse the placement ``options`` of the last ``reset``.

Without auto-reset a grid whose episode ended is frozen: further steps leave it unchanged,
give it zero reward and keep reporting it terminated/truncated.
"""

from __future__ import annotations

import warnings

import numpy as np

from kbs.grid import cell_class_at, check_move_distances, grid_tables, move_distance_table, occupancy_counts
from kbs.rules import CONFLICT_ALL_STAY, CONFLICT_RANDOM_WINNER, OUTCOMES, REWARD_EVENTS, Rules

from ._rules import grid_shape, resolve_rules

#: Compute the prey-neighbour observation fields and the blocking-distance reward with the compiled
#: loops of :mod:`rl.core_jit` (the same results bit for bit) rather than numpy's array operations.
USE_JIT = True

_DEFAULT = object()
_KERNELS: dict = {}


def _kernel(name: str):
    """A compiled loop of rl.core_jit (imported on first use: numba loads only for a core that steps)."""
    if not _KERNELS:
        from .core_jit import kernels

        _KERNELS.update(kernels())
    return _KERNELS[name]


_EVENTS = tuple(REWARD_EVENTS.values())  # the built-in kinds; a new event is one of rules.option_events
_OPTION_KEYS = ("predators", "prey")


class PursuitCore:
    """B independent pursuit grids stepped together (see the module docstring).

    Parameters
    ----------
    rules: compiled rules; defaults to ``kbs.load().rules``.
    grid_size: N (an N x N grid) or (H, W).
    n_predators, n_prey: P and Q.
    prey_mode: a code of ``rules.prey_modes`` ("F" fixed, "R" random escape).
    batch_size: B, the number of grids.
    max_steps: step limit; defaults to ``rules.step_limit``; ``None`` or 0 = no limit.
    auto_reset: reset grids whose episode ended in the same step (see module docstring).
    seed: seed of the numpy Generator (``reset(seed=...)`` reseeds).
    """

    def __init__(
        self,
        rules: Rules | None = None,
        grid_size=10,
        n_predators: int = 3,
        n_prey: int = 1,
        prey_mode: str = "R",
        batch_size: int = 1,
        max_steps=_DEFAULT,
        auto_reset: bool = False,
        seed: int | None = None,
        prey_neighbours: bool = False,
    ):
        self.rules = rules = resolve_rules(rules)
        self.shape = (H, W) = grid_shape(grid_size)
        self.H, self.W = H, W
        self.P = P = int(n_predators)
        self.Q = Q = int(n_prey)
        self.B = B = int(batch_size)
        if P < 1:
            raise ValueError(f"n_predators must be at least 1, got {n_predators}")
        if Q < 0:
            raise ValueError(f"n_prey must be non-negative, got {n_prey}")
        if B < 1:
            raise ValueError(f"batch_size must be at least 1, got {batch_size}")
        if P + Q > H * W:
            raise ValueError(f"{P} predators and {Q} prey do not fit on distinct cells of a {H}x{W} grid")
        if prey_mode not in rules.prey_modes:
            raise ValueError(f"unknown prey mode {prey_mode!r}; the ontology defines {sorted(rules.prey_modes)}")
        self.prey_mode = rules.prey_modes[prey_mode]
        if max_steps is _DEFAULT:
            max_steps = rules.step_limit
        self.max_steps = int(max_steps) if max_steps else None
        self.auto_reset = bool(auto_reset)
        self.A = A = rules.n_actions
        self.action_names = tuple(rules.action_names)
        builtin = rules.conflict_resolution in (CONFLICT_ALL_STAY, CONFLICT_RANDOM_WINNER)
        if not builtin and rules.conflict_favours is None:
            raise ValueError(
                f"unknown conflict resolution {rules.conflict_resolution!r}: neither {CONFLICT_ALL_STAY} nor "
                f"{CONFLICT_RANDOM_WINNER}, and the rules give it no favoured contenders (pu:favours)"
            )
        #: a new resolution's favoured contenders (kbs.rules.Rules.conflict_favours); None: a built-in one
        self._favours = None if builtin else rules.conflict_favours
        for comp in rules.rewards:
            if comp.event not in _EVENTS and comp.event not in rules.option_events:
                raise ValueError(
                    f"reward component {comp.name!r} has unknown event {comp.event!r}; known events: "
                    f"{_EVENTS + tuple(rules.option_events)}"
                )
        self._build_tables()
        self.prey_neighbours = bool(prey_neighbours)
        check_move_distances(rules, H, W)  # the one distance table is the true fewest moves on this grid
        self._dist_table = (
            move_distance_table(rules, H, W)
            if self.prey_neighbours or any(c.event in ("distance", "blocking_distance") for c in rules.rewards)
            else None
        )
        self.obs_dim = 2 + 3 * Q + 2 * (P - 1) + ((self.K + 2) * Q if self.prey_neighbours else 0)
        self.obs_layout = self._make_obs_layout()
        self._build_obs_map()
        self.rng = np.random.default_rng(seed)
        self._options = None
        # state (flat cell indices r * W + c)
        self._pred = np.zeros((B, P), dtype=np.int64)
        self._prey = np.zeros((B, Q), dtype=np.int64)
        self.prey_alive = np.zeros((B, Q), dtype=bool)
        self.t = np.zeros(B, dtype=np.int64)
        self.done = np.ones(B, dtype=bool)
        self._any_done = True
        self._mask = np.zeros((B, P, A), dtype=bool)
        self._ok = np.zeros((B, P, A), dtype=bool)
        self._tgt = np.zeros((B, P, A), dtype=np.int64)

    # ------------------------------------------------------------------ tables
    def _build_tables(self):
        H, W, P, Q, B = self.H, self.W, self.P, self.Q, self.B
        rules = self.rules
        HW = H * W
        self.OFF = HW  # flat index of "off the grid"; its occupancy slot is always 0
        self._DUMP = HW + 1  # occupancy slot where captured prey are written (never read)
        self._ow = HW + 2  # occupancy row width
        rows, cols = np.divmod(np.arange(HW), W)
        self._grid = grid = grid_tables(rules, H, W)  # kbs.grid: the one builder of these tables
        self._act_target = grid.act_target  # (HW, A)
        self._is_stay = np.asarray(rules.is_stay, dtype=bool)
        self._nb = grid.nb  # (HW, K)
        self.K = self._nb.shape[1]
        self._nbx = np.concatenate([self._nb, np.arange(HW)[:, None]], axis=1)  # (HW, K+1): + own cell
        sr, sc = max(H - 1, 1), max(W - 1, 1)
        self._rc_norm = np.stack([rows / sr, cols / sc], axis=1).astype(np.float32)  # (HW, 2)
        self._rc = np.stack([rows, cols], axis=1)  # (HW, 2) int64: each flat cell's (row, col)
        # a displacement (drow, dcol) between two cells as one index into the flattened (2H-1, 2W-1) move-distance
        # table (kbs.grid.move_distance_table): code[b] - code[a] + (H-1)(2W-1) + W-1
        self._dcode = rows * (2 * W - 1) + cols
        self._dcode0 = (H - 1) * (2 * W - 1) + W - 1
        self._moves_flat = move_distance_table(rules, H, W).reshape(-1)
        # illegality rules grouped by the cell predicate they test: predicate -> (A,) bool
        illegal = {}
        for rule in rules.illegality_rules:
            applies = np.asarray(rule.applies_to, dtype=bool)
            illegal[rule.cell] = illegal.get(rule.cell, np.zeros(self.A, dtype=bool)) | applies
        # what each cell class a rule names means: compiled from its class expression (Rules.cell_classes)
        self._classes = {c: rules.cell_class(c, "an illegality rule") for c in illegal}
        self._illegal_rules = [(c, a, bool(a.all())) for c, a in illegal.items() if a.any()]
        self._illegal_cells = [c for c, _, _ in self._illegal_rules]
        # the illegality rules for the compiled mask (rl.core_jit.legal_mask), when every class they name is
        # local: per rule its class's table over (predators, live prey), whether off-grid cells are of it, and
        # the actions it applies to; None: the numpy path
        self._mask_rules = None
        if all(self._classes[c].local for c in self._illegal_cells):
            C = max([1] + [self._classes[c].table.shape[0] - 1 for c in self._illegal_cells])
            R = len(self._illegal_rules)
            self._mask_rules = (
                np.array([self._classes[c].upto(C) for c in self._illegal_cells], dtype=np.bool_).reshape(
                    R, C + 1, C + 1
                ),
                np.array([self._classes[c].off_grid for c in self._illegal_cells], dtype=np.bool_).reshape(R),
                np.array([a for _, a, _ in self._illegal_rules], dtype=np.bool_).reshape(R, self.A),
            )
        # does legality alone already keep every move on the grid?
        self._legal_in_grid = any(self._classes[c].off_grid and every for c, _, every in self._illegal_rules)
        self._cap_block = tuple(rules.capture_blocking)
        self._cap_classes = [rules.cell_class(cell, "the capture rule") for cell in self._cap_block]
        self._classes.update(zip(self._cap_block, self._cap_classes))
        # the capture rule for the compiled loops (rl.core_jit): whether off-grid neighbours block, and
        # the union of the blocking classes' tables over (predators, live prey) on a grid cell
        # (a class that looks at neighbours is evaluated by kbs.grid.cell_class_at and handed to the loops)
        self._cap_local = all(c.local for c in self._cap_classes)
        self._no_given = np.zeros((0, Q, self.K), dtype=np.bool_)
        C = max([1] + [c.table.shape[0] - 1 for c in self._cap_classes])
        self._cap_off = any(c.off_grid for c in self._cap_classes)
        self._cap_table = np.zeros((C + 1, C + 1), dtype=np.bool_)
        for c in self._cap_classes:
            if c.local:
                self._cap_table |= c.upto(C)
        # the prey occupancy is kept only when something reads it: a rule on prey cells, or other
        # prey to avoid when prey move
        self._need_prey_occ = Q > 1 or any(c.needs_prey for c in self._classes.values())
        # batch offsets into flattened occupancy arrays
        self._boff1 = (np.arange(B, dtype=np.int64) * self._ow)[:, None]  # (B, 1)
        self._boff2 = self._boff1[:, :, None]  # (B, 1, 1)
        self._pa_base = (np.arange(B * P, dtype=np.int64) * self.A).reshape(B, P)
        self._occ_pred = np.zeros((B, self._ow), dtype=bool)
        self._occ_prey = np.zeros((B, self._ow), dtype=bool)
        if P > 1:
            self._others = np.array([[j for j in range(P) if j != p] for p in range(P)], dtype=np.int64)
        else:
            self._others = np.zeros((1, 0), dtype=np.int64)
        # prey moves choose among K neighbours + staying; per cell, which neighbours are off the grid
        self._nbx_off = np.concatenate([self._nb == HW, np.zeros((HW, 1), dtype=bool)], axis=1)
        self._barange = np.arange(B)
        self._no_active = np.zeros(0, dtype=bool)  # rl.core_jit.move_prey's "every grid is active"
        self._option_events = dict(rules.option_events)  # new reward events: event name -> OptionClass
        #: [(component, (1, P) float32 row of its value)] in the rules' order
        self._reward_rows = [(c, np.full((1, P), c.value, dtype=np.float32)) for c in rules.rewards]
        # what step counts for an event that happened nowhere: False when every value is finite (the component is
        # then 0 everywhere, +0.0 as the product gives); with an infinite value, no shortcut (0 * inf is nan)
        finite = all(np.isfinite(row).all() for _, row in self._reward_rows)
        self._none = False if finite else np.zeros((B, P), dtype=np.float32)

    def observation_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(low, high) float32 of one predator's observation: own cell and alive in [0, 1], offsets in [-1, 1]."""
        low = np.full(self.obs_dim, -1.0, dtype=np.float32)
        for name, i in self.obs_layout:
            if name.startswith("self.") or name.endswith(".alive") or ".nb" in name:
                low[i] = 0.0
        return low, np.ones(self.obs_dim, dtype=np.float32)

    def _make_obs_layout(self):
        layout = [("self.row", 0), ("self.col", 1)]
        i = 2
        for q in range(self.Q):
            layout += [(f"prey[{q}].drow", i), (f"prey[{q}].dcol", i + 1), (f"prey[{q}].alive", i + 2)]
            i += 3
        for k in range(self.P - 1):
            layout += [(f"other[{k}].drow", i), (f"other[{k}].dcol", i + 1)]
            i += 2
        if self.prey_neighbours:
            for q in range(self.Q):
                layout += [(f"prey[{q}].nb{k}", i + k) for k in range(self.K)]
                layout += [(f"prey[{q}].free_drow", i + self.K), (f"prey[{q}].free_dcol", i + self.K + 1)]
                i += self.K + 2
        return tuple(layout)

    # ------------------------------------------------------------------ state views
    @property
    def predators(self) -> np.ndarray:
        """(B, P, 2) int64 (row, col) of every predator (a fresh array)."""
        return self._rc[self._pred]

    @property
    def prey(self) -> np.ndarray:
        """(B, Q, 2) int64 (row, col) of every prey (captured prey: last cell)."""
        return self._rc[self._prey]

    @property
    def action_mask(self) -> np.ndarray:
        """(B, P, A) bool: the legal actions of the next decision."""
        return self._mask.copy()

    def prey_within(self, near: int = 1) -> np.ndarray:
        """(B,) bool: some predator is at most ``near`` of the action ontology's moves (on the empty grid,
        kbs.grid.move_distance_table) from a live prey (rl.train counts the training steps where the agents
        see a prey this near: the paper's third measure of the adaptable interface)."""
        if USE_JIT:
            out = np.empty(self.B, dtype=bool)
            _kernel("prey_within")(
                self._pred, self._prey, self.prey_alive, self._dcode, self._dcode0, self._moves_flat, near, out
            )
            return out
        code = self._dcode
        d = self._moves_flat[code[self._prey][:, None, :] - code[self._pred][:, :, None] + self._dcode0]  # (B, P, Q)
        return ((d <= near) & self.prey_alive[:, None, :]).any(axis=(1, 2))

    def positions(self) -> dict:
        """Copies of the state: {"predators": (B,P,2), "prey": (B,Q,2), "prey_alive": (B,Q), "t": (B,)}."""
        return {
            "predators": self.predators,
            "prey": self.prey,
            "prey_alive": self.prey_alive.copy(),
            "t": self.t.copy(),
        }

    def named_positions(self, b: int = 0) -> dict:
        """Grid b's cells by agent name: {"predator_0": (r, c), ..., "prey_0": (r, c)}."""
        pred, prey = self.predators[b].tolist(), self.prey[b].tolist()
        out = {f"predator_{i}": tuple(rc) for i, rc in enumerate(pred)}
        out.update({f"prey_{q}": tuple(rc) for q, rc in enumerate(prey)})
        return out

    # ------------------------------------------------------------------ occupancy and predicates
    def _rebuild_occupancy(self):
        self._occ_pred.fill(False)
        self._occ_pred.reshape(-1)[self._boff1 + self._pred] = True
        self._occ_prey.fill(False)
        if self.Q and self._need_prey_occ:
            cells = np.where(self.prey_alive, self._prey, self._DUMP)
            self._occ_prey.reshape(-1)[self._boff1 + cells] = True

    def _counts(self, pred, prey, alive):
        """(n, HW + 2) predator and live-prey counts per flat cell (kbs.grid.occupancy_counts) of n grids."""
        return occupancy_counts(self._grid, pred, prey, alive, width=self._ow)

    def _predicates(self, cells, boff, needed, asking=None):
        """Cell classes (compiled: Rules.cell_classes) at flat `cells` (batch-first, OFF = off grid) for the
        names in `needed`; `asking` (broadcast to `cells`) the flat cell of the predator whose option is
        asked about. The occupancy is looked up once per kind (as counts only for a class that tells one
        occupant from two); what each class means is its compiled table. A class that looks at neighbours
        or at the asking predator is evaluated on the grid by kbs.grid.cell_class_at."""
        out = {}
        off = cells == self.OFF
        pred = prey = None
        counted = False
        counts = None
        for name in needed:
            if name in out:
                continue
            cls = self._classes[name]
            if not cls.local:
                if counts is None:
                    counts = self._counts(self._pred, self._prey, self.prey_alive)
                out[name] = cell_class_at(cls, self._grid, cells, counts[0], counts[1], asking)
                continue
            if cls.needs_counts and not counted:  # rare (an edited ontology): count by comparison
                shape = (cells.shape[0],) + (1,) * (cells.ndim - 1) + (-1,)
                pred = (cells[..., None] == self._pred.reshape(shape)).sum(-1)
                live = np.where(self.prey_alive, self._prey, -1)
                prey = (cells[..., None] == live.reshape(shape)).sum(-1)
                counted = True
            if cls.needs_predators and pred is None:
                pred = self._occ_pred.reshape(-1)[boff + cells]
            if cls.needs_prey and prey is None:
                prey = self._occ_prey.reshape(-1)[boff + cells]
            out[name] = cls.holds(off, pred, prey)
        return out

    def _compute_mask(self):
        """Legal actions from the current occupancy: sets self._mask, self._ok (legal and in-grid), self._tgt."""
        if USE_JIT and self._mask_rules is not None:
            tgt = np.empty((self.B, self.P, self.A), dtype=np.int64)  # (B, P, A) flat targets
            legal = np.empty(tgt.shape, dtype=bool)
            _kernel("legal_mask")(
                self._act_target, self._pred, self._prey, self.prey_alive, self.OFF, *self._mask_rules, tgt, legal
            )
        else:
            tgt = self._act_target[self._pred]  # (B, P, A) flat targets
            preds = self._predicates(tgt, self._boff2, self._illegal_cells, asking=self._pred[:, :, None])
            legal = None
            for cell, applies, all_actions in self._illegal_rules:
                blocked = preds[cell] if all_actions else preds[cell] & applies
                legal = ~blocked if legal is None else legal & ~blocked
            if legal is None:
                legal = np.ones(tgt.shape, dtype=bool)
        self._mask = legal
        # boundaries cannot be crossed, whatever the illegality rules say
        self._ok = legal if self._legal_in_grid else legal & (tgt != self.OFF)
        self._tgt = tgt

    # ------------------------------------------------------------------ observation
    def _build_obs_map(self):
        """The observation is linear in the normalized positions: obs = X @ M (see _observe)."""
        P, Q, D = self.P, self.Q, self.obs_dim
        F = 2 * P + 3 * Q  # X = [pred (r, c) x P, prey (r, c) x Q, alive x Q]
        M = np.zeros((F, P, D), dtype=np.float32)  # the prey-neighbour columns (if any) stay 0 here
        for p in range(P):
            for a in range(2):
                M[2 * p + a, p, a] = 1.0
                for q in range(Q):
                    M[2 * P + 2 * q + a, p, 2 + 3 * q + a] = 1.0
                    M[2 * p + a, p, 2 + 3 * q + a] = -1.0
                for k, j in enumerate(self._others[p] if P > 1 else []):
                    M[2 * j + a, p, 2 + 3 * Q + 2 * k + a] = 1.0
                    M[2 * p + a, p, 2 + 3 * Q + 2 * k + a] = -1.0
            for q in range(Q):
                M[2 * P + 2 * Q + q, p, 2 + 3 * q + 2] = 1.0
        self._obs_map = M.reshape(F, P * D)
        self._nb_col0 = 2 + 3 * Q + 2 * (P - 1)
        # which observation entries are a prey's offsets, per prey (zeroed once the prey is captured)
        self._prey_delta_mask = []
        for q in range(Q):
            m = np.zeros((1, P, D), dtype=bool)
            m[..., 2 + 3 * q : 4 + 3 * q] = True
            self._prey_delta_mask.append(m)

    def _observe(self, pred, prey, alive):
        n = pred.shape[0]
        if USE_JIT:
            out = np.empty((n, self.P, self.obs_dim), dtype=np.float32)
            _kernel("observe")(pred, prey, alive, self._rc_norm, out)
            if self.prey_neighbours and self.Q:
                self._prey_neighbour_fields(pred, prey, alive, out[:, :, self._nb_col0 :])
            return out
        x = np.concatenate(
            [self._rc_norm[pred].reshape(n, -1), self._rc_norm[prey].reshape(n, -1), alive.astype(np.float32)], axis=1
        )
        # float32 products with 0 and +-1 and sums of at most two nonzero terms: exact differences
        out = (x @ self._obs_map).reshape(n, self.P, self.obs_dim)
        if self.Q and not alive.all():
            for q in range(self.Q):
                dead = ~alive[:, q]
                if dead.any():
                    out[dead[:, None, None] & self._prey_delta_mask[q]] = 0.0
        if self.prey_neighbours and self.Q:
            out[:, :, self._nb_col0 :] = self._prey_neighbour_fields(pred, prey, alive)
        return out

    def _prey_blocked(self, pred, prey, alive):
        """(n, Q, K) float32: neighbour k of prey q already blocks its capture (``rules.capture_blocking``:
        off the grid, holds a predator, ...); 0 for a captured prey."""
        nb = self._nb[prey]  # (n, Q, K)
        blocked = np.zeros(nb.shape, dtype=bool)
        off = nb == self.OFF
        holds_pred = holds_prey = None
        counts = None
        for cls in self._cap_classes:
            if not cls.local:  # evaluated on the grid (kbs.grid): its neighbours' occupants too
                if counts is None:
                    counts = self._counts(pred, prey, alive)
                blocked |= cell_class_at(cls, self._grid, nb, counts[0], counts[1])
                continue
            if cls.needs_predators and holds_pred is None:
                holds_pred = (nb[..., None] == pred[:, None, None, :]).sum(-1)
            if cls.needs_prey and holds_prey is None:
                live = np.where(alive, prey, -1)
                holds_prey = (nb[..., None] == live[:, None, None, :]).sum(-1)
            blocked |= cls.holds(off, holds_pred, holds_prey)
        blocked &= alive[:, :, None]
        return blocked.astype(np.float32)

    def _prey_neighbour_fields(self, pred, prey, alive, out=None):
        """(n, P, Q * (K + 2)) float32: per prey, its K neighbour cells' blocked flags, then the (row, col) offset
        from the predator to the nearest of them it could still fill (on the grid, held by no other predator;
        (0, 0) on one; the prey's own offset when none is left); all 0 for a captured prey. The compiled loop
        writes them into ``out`` when given (the observation's columns)."""
        n, P, Q, K = pred.shape[0], self.P, self.Q, self.K
        if USE_JIT:
            if out is None:
                out = np.empty((n, P, Q * (K + 2)), dtype=np.float32)
            # the capture rule's classes: the loop looks up the local ones' union; the others are evaluated
            # on the grid here and handed in (empty when every class is local)
            given = self._no_given if self._cap_local else self._prey_blocked(pred, prey, alive).astype(np.bool_)
            _kernel("neighbour_fields")(
                pred,
                prey,
                alive,
                self._nb,
                self.OFF,
                self._dist_table,
                self.H,
                self.W,
                self._cap_off,
                self._cap_table,
                given,
                out,
            )
            return out
        blocked = self._prey_blocked(pred, prey, alive)  # (n, Q, K)
        d, nr, nc = self._free_cells(pred, prey, alive)  # (n, P, Q, K)
        k = d.argmin(-1)  # (n, P, Q)
        has = np.isfinite(np.take_along_axis(d, k[..., None], -1)[..., 0])
        qr, qc = np.divmod(prey, self.W)
        tr = np.where(
            has, np.take_along_axis(np.broadcast_to(nr[:, None], d.shape), k[..., None], -1)[..., 0], qr[:, None, :]
        )
        tc = np.where(
            has, np.take_along_axis(np.broadcast_to(nc[:, None], d.shape), k[..., None], -1)[..., 0], qc[:, None, :]
        )
        pr, pc = np.divmod(pred, self.W)
        sr, sc = max(self.H - 1, 1), max(self.W - 1, 1)
        out = np.empty((n, P, Q, K + 2), dtype=np.float32)
        out[..., :K] = blocked[:, None]
        out[..., K] = (tr - pr[:, :, None]) / sr
        out[..., K + 1] = (tc - pc[:, :, None]) / sc
        out[..., K:] *= alive[:, None, :, None]
        return out.reshape(n, P, Q * (K + 2))

    def observe(self) -> np.ndarray:
        """(B, P, obs_dim) float32 observations of the current state."""
        return self._observe(self._pred, self._prey, self.prey_alive)

    # ------------------------------------------------------------------ reset / placement
    def _cells_from_option(self, value, n, what):
        arr = np.asarray(value)
        if arr.dtype.kind not in "iu":
            if arr.size and not np.all(np.equal(np.mod(arr, 1), 0)):
                raise ValueError(f"{what} cells must be integer (row, col) pairs, got {value!r}")
            arr = arr.astype(np.int64)
        if arr.ndim == 2:
            arr = np.broadcast_to(arr, (self.B,) + arr.shape)
        if arr.ndim != 3 or arr.shape[1:] != (n, 2) or arr.shape[0] != self.B:
            raise ValueError(
                f"expected {n} {what} cells as a ({n}, 2) or ({self.B}, {n}, 2) array of "
                f"(row, col), got shape {np.shape(value)}"
            )
        r, c = arr[..., 0], arr[..., 1]
        bad = (r < 0) | (r >= self.H) | (c < 0) | (c >= self.W)
        if bad.any():
            b, i = np.argwhere(bad)[0]
            raise ValueError(f"{what} {i} at {tuple(int(x) for x in arr[b, i])} is outside the {self.H}x{self.W} grid")
        return (r * self.W + c).astype(np.int64)

    def _validate_cells(self, pred, prey):
        rules = self.rules

        def check_dupes(flat, cap, what):
            if flat.shape[1] < 2:
                return
            same = (flat[:, :, None] == flat[:, None, :]).sum(-1)
            if (same > cap).any():
                b, i = np.argwhere(same > cap)[0]
                cell = divmod(int(flat[b, i]), self.W)
                raise ValueError(f"more than {cap} {what} on cell {cell} (at most {cap} per cell)")

        check_dupes(pred, rules.max_predators_per_cell, "predators")
        check_dupes(prey, rules.max_prey_per_cell, "prey")
        if self.Q:
            share = prey[:, :, None] == pred[:, None, :]
            if share.any():
                b, q, p = np.argwhere(share)[0]
                cell = divmod(int(prey[b, q]), self.W)
                if not rules.prey_may_share_with_predator:
                    raise ValueError(f"prey {q} and predator {p} share cell {cell}, which the rules forbid")
                if share.sum(-1).max() > 1:
                    raise ValueError(f"prey {q} shares cell {cell} with more than one predator")

    def _random_cells(self, n_rows, k, taken):
        """k distinct random cells per row avoiding `taken` (n_rows, m) flat cells."""
        HW = self.H * self.W
        keys = self.rng.random((n_rows, HW))
        if taken is not None and taken.shape[1]:
            np.put_along_axis(keys, taken, 2.0, axis=1)
        if k == 0:
            return np.zeros((n_rows, 0), dtype=np.int64)
        if k < HW:
            part = np.argpartition(keys, k - 1, axis=1)[:, :k]
            # order within the chosen set by key, so the assignment to agents is a random permutation
            sub = np.take_along_axis(keys, part, axis=1)
            part = np.take_along_axis(part, np.argsort(sub, axis=1), axis=1)
        else:
            part = np.argsort(keys, axis=1)[:, :k]
        return part.astype(np.int64)

    def _place(self, rows, options):
        """Place agents of grids `rows` (index array) per `options`; reset their episode."""
        n = len(rows)
        P, Q = self.P, self.Q
        fixed_pred = options.get("predators") if options else None
        fixed_prey = options.get("prey") if options else None
        if fixed_pred is not None:
            pred = self._fixed_pred[rows]
        if fixed_prey is not None:
            prey = self._fixed_prey[rows]
        if fixed_pred is None and fixed_prey is None:
            cells = self._random_cells(n, P + Q, None)
            pred, prey = cells[:, :P], cells[:, P:]
        elif fixed_pred is None:
            pred = self._random_cells(n, P, prey)
        elif fixed_prey is None:
            prey = self._random_cells(n, Q, pred)
        self._pred[rows] = pred
        self._prey[rows] = prey
        self.prey_alive[rows] = True
        self.t[rows] = 0
        self.done[rows] = False
        self._any_done = bool(self.done.any())

    def reset(self, seed: int | None = None, options: dict | None = None):
        """Start a new episode in every grid: returns (obs (B,P,D), info).

        ``options={"predators": [(r, c), ...], "prey": [(r, c), ...]}`` places agents exactly
        (either key alone places that group, the other at random on distinct free cells); cells
        are a (P, 2) list for all grids or a (B, P, 2) array, one per grid.
        """
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        options = dict(options) if options else {}
        unknown = sorted(set(options) - set(_OPTION_KEYS))
        if unknown:
            warnings.warn(
                f"PursuitCore.reset ignores unknown options {unknown}; known: {list(_OPTION_KEYS)}", stacklevel=2
            )
        self._fixed_pred = self._fixed_prey = None
        if options.get("predators") is not None:
            self._fixed_pred = self._cells_from_option(options["predators"], self.P, "predator")
        if options.get("prey") is not None:
            self._fixed_prey = self._cells_from_option(options["prey"], self.Q, "prey")
        if self._fixed_pred is not None and self._fixed_prey is not None:
            self._validate_cells(self._fixed_pred, self._fixed_prey)
        elif self._fixed_pred is not None:
            self._validate_cells(self._fixed_pred, np.zeros((self.B, 0), dtype=np.int64))
        elif self._fixed_prey is not None:
            self._validate_cells(np.zeros((self.B, 0), dtype=np.int64), self._fixed_prey)
        self._options = {k: options[k] for k in _OPTION_KEYS if options.get(k) is not None}
        self._place(self._barange, self._options)
        self._rebuild_occupancy()
        self._compute_mask()
        return self.observe(), {"action_mask": self._mask.copy()}

    def set_state(self, predators, prey, prey_alive=None, t=None):
        """Put every grid in a given state (validated like reset options): returns (obs, info)."""
        pred = self._cells_from_option(predators, self.P, "predator")
        pry = self._cells_from_option(prey, self.Q, "prey")
        alive = (
            np.ones((self.B, self.Q), dtype=bool)
            if prey_alive is None
            else np.broadcast_to(np.asarray(prey_alive, dtype=bool), (self.B, self.Q)).copy()
        )
        self._validate_cells(pred, np.where(alive, pry, -1 - np.arange(self.Q)))
        self._pred[:] = pred
        self._prey[:] = pry
        self.prey_alive[:] = alive
        self.t[:] = 0 if t is None else np.broadcast_to(np.asarray(t, dtype=np.int64), (self.B,))
        self.done[:] = False
        self._any_done = False
        if self._options is None:
            self._options = {}
        self._rebuild_occupancy()
        self._compute_mask()
        return self.observe(), {"action_mask": self._mask.copy()}

    # ------------------------------------------------------------------ step
    def step(self, actions, hold=None):
        """Advance every grid one step with `actions` (B, P) int (a (P,) array when B == 1).

        `hold` (B, P) bool, optional: predators that make no move this step (e.g. an agent a
        PettingZoo ``step()`` left out when the ontology has no stay action): their action is
        ignored and they keep their cell, carried out exactly as an illegal action is (the same
        "no move"), but not flagged illegal.

        Returns (obs (B,P,D) float32, rewards (B,P) float32, terminated (B,), truncated (B,), info)
        with info: action_mask (B,P,A) bool for the next decision, reward_parts {name: (B,P)},
        captured (B,Q) prey captured this step, illegal (B,P), conflict (B,P); with auto-reset
        also final_obs, _final_obs and final_info (module docstring).
        """
        B, P, Q = self.B, self.P, self.Q
        if self._options is None:
            raise RuntimeError("call reset() (or set_state()) before step()")
        actions = np.asarray(actions)
        if actions.shape != (B, P):
            if B == 1 and actions.shape == (P,):
                actions = actions[None]
            else:
                raise ValueError(f"actions must have shape ({B}, {P}), got {actions.shape}")
        if actions.dtype.kind not in "iu":
            if actions.dtype.kind != "f" or not np.array_equal(actions, np.round(actions)):
                raise ValueError(f"actions must be integers, got dtype {actions.dtype}")
            actions = actions.astype(np.int64)
        out_of_range = f"actions must be in [0, {self.A}), got values in [{{}}, {{}}]"
        # one check for both ends: a negative action wraps to a huge unsigned value (with the compiled loop
        # and no hold: there)
        if (hold is not None or not USE_JIT) and actions.astype(np.uint64).max() >= self.A:
            raise ValueError(out_of_range.format(actions.min(), actions.max()))
        if hold is not None:
            hold = np.asarray(hold, dtype=bool)
            if hold.shape != (B, P):
                if B == 1 and hold.shape == (P,):
                    hold = hold[None]
                else:
                    raise ValueError(f"hold must have shape ({B}, {P}), got {hold.shape}")
            if not hold.any():
                hold = None
        any_done = self._any_done
        active = ~self.done if any_done else None

        # (1) predators move: illegal (or off-grid) actions are carried out as stay ("no move": the
        # predator keeps its cell); so are held predators' (`hold`)
        cur = self._pred
        if USE_JIT and hold is None:  # the compiled loop: the same gathers, and whether two end in one cell
            legal = np.empty((B, P), dtype=bool)
            chosen_tgt = np.empty((B, P), dtype=np.int64)
            new = np.empty((B, P), dtype=np.int64)
            shared = _kernel("chosen_moves")(
                actions if actions.dtype == np.int64 else actions.astype(np.int64),
                self.A,
                self._mask,
                self._ok,
                self._tgt,
                cur,
                active if any_done else self._no_active,
                legal,
                chosen_tgt,
                new,
            )
            if shared < 0:
                raise ValueError(out_of_range.format(actions.min(), actions.max()))
            same = None
        else:
            flat_idx = self._pa_base + actions
            legal = self._mask.reshape(-1)[flat_idx]
            ok = legal if self._ok is self._mask else self._ok.reshape(-1)[flat_idx]
            if any_done:
                ok = ok & active[:, None]
            if hold is not None:
                ok = ok & ~hold
                legal = legal | hold  # held, not illegal: info["illegal"] stays False for them
            chosen_tgt = self._tgt.reshape(-1)[flat_idx]
            new = np.where(ok, chosen_tgt, cur)
            same = new[:, :, None] == new[:, None, :]
            shared = P > 1 and same.sum() > B * P
        before = None
        if self._option_events or self._favours is not None:  # what option classes read: the state it was chosen in
            before = self._option_state(actions, legal, chosen_tgt)
        # (2) conflicts: more than max_predators_per_cell predators end in one cell
        conflict = np.zeros((B, P), dtype=bool)
        any_conflict = False
        cap = self.rules.max_predators_per_cell
        n_loops = P if shared else 0  # no two predators aim at one cell: done
        favoured = self._favoured(before) if n_loops and self._favours is not None else None
        moving = new != cur if n_loops else None
        for i in range(n_loops):
            if i or same is None:
                same = new[:, :, None] == new[:, None, :]
            over = same.sum(-1) > cap
            over &= moving
            if not over.any():
                break
            if self.rules.conflict_resolution == CONFLICT_ALL_STAY:
                cancel = over
            elif self._favours is None:  # RandomWinner: stayers keep their cells; movers win in a seeded random order
                prio = np.where(moving, self.rng.random((B, P)), -1.0)
                ahead = same & (prio[:, None, :] < prio[:, :, None])
                cancel = over & (ahead.sum(-1) >= cap)
                if not cancel.any():
                    break
            else:  # a new resolution: the contenders it does not favour stay; the favoured win in a random order
                cancel = over & ~favoured
                fav_over = over & favoured
                if fav_over.any():  # stayers (-1) are ahead of every mover; the cancelled (2) of none
                    prio = np.where(moving & favoured, self.rng.random((B, P)), np.where(cancel, 2.0, -1.0))
                    ahead = same & (prio[:, None, :] < prio[:, :, None])
                    cancel |= fav_over & (ahead.sum(-1) >= cap)
                if not cancel.any():
                    break
            conflict |= cancel
            any_conflict = True
            moving &= ~cancel
            new = np.where(cancel, cur, new)
        self._pred = new
        if USE_JIT:
            _kernel("occupy")(self._occ_pred, new)
        else:
            self._occ_pred.fill(False)
            self._occ_pred.reshape(-1)[self._boff1 + new] = True

        # (3) capture
        captured = None
        any_captured = False
        if Q:
            some = None  # whether any prey is captured, when the compiled loop says
            if USE_JIT and self._cap_local:
                captured = np.empty((B, Q), dtype=bool)
                some = _kernel("captured_prey")(
                    new, self._prey, self.prey_alive, self._nb, self.OFF, self._cap_off, self._cap_table, captured
                )
            else:
                nb = self._nb[self._prey]  # (B, Q, K)
                preds = self._predicates(nb, self._boff2, self._cap_block)
                blocked = None
                for name in self._cap_block:
                    blocked = preds[name] if blocked is None else blocked | preds[name]
                if blocked is None:
                    blocked = np.zeros(nb.shape, dtype=bool)
                captured = blocked.all(-1)
                captured &= self.prey_alive
            if any_done:
                captured &= active[:, None]
                some = None
            any_captured = bool(captured.any()) if some is None else some
            if any_captured:
                self.prey_alive &= ~captured
                if self._need_prey_occ:
                    self._occ_prey.reshape(-1)[self._boff1 + np.where(captured, self._prey, self._DUMP)] = False
            # (4) live prey move
            if self.prey_mode.escapes:
                self._move_prey(active if any_done else None)
        else:
            captured = np.zeros((B, 0), dtype=bool)

        # rewards: every component (in the rules' order) is its value times the count of its event (False: the
        # event happened nowhere, so, every value being finite, the component is 0: zeros, not a product)
        parts = {}
        counts: dict = {}
        for comp, row in self._reward_rows:
            event = comp.event
            if event not in counts:
                if event == "step":
                    counts[event] = active[:, None] if any_done else None  # None: every grid
                elif event == "capture":
                    counts[event] = captured.sum(1, dtype=np.float32)[:, None] if any_captured else self._none
                elif event == "distance":
                    counts[event] = self._distance_counts(active if any_done else None)
                elif event == "blocking_distance":
                    counts[event] = self._blocking_distance_counts(active if any_done else None)
                elif event == "conflict":
                    counts[event] = conflict if any_conflict else self._none
                else:  # a new event: once per predator whose chosen option is in its class
                    counts[event] = self._option_counts(self._option_events[event], before, conflict, active)
            cnt = counts[event]
            if cnt is None:
                parts[comp.name] = row.repeat(B, 0)
            elif cnt is False:
                parts[comp.name] = np.zeros((B, P), dtype=np.float32)
            else:
                v = np.multiply(cnt, row, dtype=np.float32)
                v += 0.0  # no -0.0 where the event did not happen
                parts[comp.name] = v
        rewards = None
        for v in parts.values():
            rewards = v.copy() if rewards is None else np.add(rewards, v, out=rewards)
        if rewards is None:
            rewards = np.zeros((B, P), dtype=np.float32)

        # episode ends
        if USE_JIT:
            terminated, truncated, ended = (np.empty(B, dtype=bool) for _ in range(3))
            any_ended = _kernel("episode_ends")(
                self.t,
                active if any_done else self._no_active,
                self.prey_alive,
                self.max_steps or 0,
                terminated,
                truncated,
                ended,
            )
        else:
            if any_done:
                self.t += active
            else:
                self.t += 1
            terminated = ~self.prey_alive.any(1) if Q else np.ones(B, dtype=bool)
            if self.max_steps:
                truncated = (self.t >= self.max_steps) & ~terminated
            else:
                truncated = np.zeros(B, dtype=bool)
            ended = terminated | truncated
            any_ended = bool(ended.any())
        info = {"reward_parts": parts, "captured": captured, "illegal": ~legal, "conflict": conflict}
        if self.auto_reset and any_ended:
            rows = np.flatnonzero(ended)
            final = np.zeros((B, P, self.obs_dim), dtype=np.float32)
            final[rows] = self._observe(self._pred[rows], self._prey[rows], self.prey_alive[rows])
            info["final_obs"] = final
            info["_final_obs"] = ended
            info["final_info"] = {"t": np.where(ended, self.t, 0), "prey_alive": self.prey_alive & ended[:, None]}
            self._place(rows, self._options)
            self._rebuild_occupancy()
        elif not self.auto_reset:
            self.done = ended
            self._any_done = any_ended
        self._compute_mask()
        info["action_mask"] = self._mask.copy()
        return self.observe(), rewards, terminated, truncated, info

    def _option_state(self, actions, legal, target):
        """What the option classes of new reward events read of the chosen options before the move: the
        actions, legality, contention (a legal move into a cell more legal moves target than it holds:
        pu:ContenderOption) and the target cells' occupancy."""
        off = target == self.OFF
        move = legal & ~self._is_stay[actions] & ~off
        aim = np.where(move, target, -1)
        contender = move & ((aim[:, :, None] == aim[:, None, :]).sum(-1) > self.rules.max_predators_per_cell)
        n_pred = (target[:, :, None] == self._pred[:, None, :]).sum(-1)
        live = np.where(self.prey_alive, self._prey, -1)
        n_prey = (target[:, :, None] == live[:, None, :]).sum(-1)
        return actions, legal, contender, off, n_pred, n_prey

    def _favoured(self, before):
        """(B, P) bool: the chosen options a new conflict resolution favours (``Rules.conflict_favours``), read as
        contenders (the class may not depend on the resolution's own outcome: kbs.compile refuses that)."""
        actions, _legal, _contender, off, n_pred, n_prey = before
        outcome = np.full(actions.shape, OUTCOMES.index("executed_contender"))
        return self._favours.holds(outcome, actions, off, n_pred, n_prey)

    def _option_counts(self, option, before, conflict, active):
        """(B, P) float32: 1 where the predator's chosen option is in ``option`` (kbs.rules.OptionClass)."""
        actions, legal, contender, off, n_pred, n_prey = before
        # kbs.rules.OUTCOMES: illegal, cancelled (contender, cascade), executed (contender, uncontested)
        outcome = np.where(~legal, 0, np.where(conflict, np.where(contender, 1, 2), np.where(contender, 3, 4)))
        hit = option.holds(outcome, actions, off, n_pred, n_prey)
        if active is not None:
            hit = hit & active[:, None]
        return hit.astype(np.float32)

    def _distance_counts(self, active):
        """(B, P) float32: moves from each predator to the nearest live prey (at least 1; 0 when none is left)."""
        H, W = self.H, self.W
        pr, pc = np.divmod(self._pred, W)  # (B, P)
        qr, qc = np.divmod(self._prey, W)  # (B, Q)
        d = self._dist_table[qr[:, None, :] - pr[:, :, None] + H - 1, qc[:, None, :] - pc[:, :, None] + W - 1]
        d = np.where(self.prey_alive[:, None, :], d, np.inf).min(-1) if self.Q else np.full(self._pred.shape, np.inf)
        cnt = np.where(np.isfinite(d), np.maximum(d, 1.0), 0.0).astype(np.float32)
        if active is not None:
            cnt *= active[:, None]
        return cnt

    def _free_cells(self, pred, prey, alive):
        """Moves from each predator to each neighbour cell of each prey that it could still fill.

        Returns (d, nr, nc): d (n, P, Q, K) float, the move distance on the empty grid from predator p to
        neighbour k of prey q, inf where that cell is off the grid or held by another predator, or the prey is
        captured; nr, nc (n, Q, K) the neighbour cells' rows and columns (the prey's own where off the grid).
        """
        H, W, P = self.H, self.W, self.P
        pr, pc = np.divmod(pred, W)  # (n, P)
        nb = self._nb[prey]  # (n, Q, K)
        off = nb == self.OFF
        nr, nc = np.divmod(np.where(off, prey[:, :, None], nb), W)
        d = self._dist_table[
            nr[:, None] - pr[:, :, None, None] + H - 1, nc[:, None] - pc[:, :, None, None] + W - 1
        ]  # (n, P, Q, K)
        held = nb[:, None, :, :, None] == pred[:, None, None, None, :]  # (n, 1, Q, K, P): predator j there
        held = held & ~np.eye(P, dtype=bool)[None, :, None, None, :]  # (n, P, Q, K, P): j != p
        ok = ~off[:, None] & ~held.any(-1) & alive[:, None, :, None]
        return np.where(ok, d, np.inf), nr, nc

    def _blocking_distance_counts(self, active):
        """(B, P) float32: moves from each predator to the nearest in-grid neighbour cell of a live prey that no
        other predator holds (0 on such a cell; the distance to the prey, at least 1, if every such cell of every
        live prey is held by others; 0 when no prey is left)."""
        if self.Q and USE_JIT:
            d = np.empty(self._pred.shape, dtype=np.float64)
            finite = _kernel("nearest_free")(
                self._pred, self._prey, self.prey_alive, self._nb, self.OFF, self._dist_table, self.H, self.W, d
            )
            if finite:  # the common case, without the checks below
                cnt = d.astype(np.float32)
                if active is not None:
                    cnt *= active[:, None]
                return cnt
        elif self.Q:
            d = self._free_cells(self._pred, self._prey, self.prey_alive)[0].min((-1, -2))
        else:
            d = np.full(self._pred.shape, np.inf)
        fallback = ~np.isfinite(d)
        if fallback.any():  # _distance_counts is finite (0 when no prey is left)
            d = np.where(fallback, self._distance_counts(None), d)
        cnt = d.astype(np.float32)
        if active is not None:
            cnt *= active[:, None]
        return cnt

    def _move_prey(self, active):
        """Each live prey in turn moves to a uniformly chosen empty neighbour cell (or stays)."""
        B, K = self.B, self.K
        occ_pred = self._occ_pred.reshape(-1)
        occ_prey = self._occ_prey.reshape(-1) if self._need_prey_occ else None
        boff = self._boff1
        may_stay = bool(self.prey_mode.may_stay)
        b = self._barange
        if USE_JIT:
            move = _kernel("move_prey")
            occ = self._occ_prey if occ_prey is not None else self._occ_pred  # (not read without prey_occ)
            act = self._no_active if active is None else active
            for q in range(self.Q):
                keys = self.rng.random((B, K + 1))  # the same draws, in the same order, as the numpy path
                move(
                    self._prey,
                    self.prey_alive,
                    q,
                    self._nbx,
                    self._nbx_off,
                    self._occ_pred,
                    occ,
                    occ_prey is not None,
                    may_stay,
                    keys,
                    act,
                    self._DUMP,
                )
            return
        for q in range(self.Q):
            cur = self._prey[:, q]
            nbx = self._nbx[cur]  # (B, K+1); last: own cell
            idx = boff + nbx
            blocked = occ_pred[idx]  # a predator there
            if occ_prey is not None:
                blocked |= occ_prey[idx]  # another live prey there
            blocked |= self._nbx_off[cur]  # off the grid
            blocked[:, K] = not may_stay  # staying
            keys = self.rng.random((B, K + 1))
            keys[blocked] = -1.0  # argmax: uniform over the rest
            k = keys.argmax(1)
            pick = keys[b, k] >= 0  # False: no choice at all
            pick &= self.prey_alive[:, q]
            if active is not None:
                pick &= active
            new = np.where(pick, nbx[b, k], cur)
            if occ_prey is not None:
                alive = self.prey_alive[:, q]
                occ_prey[boff[:, 0] + np.where(alive, cur, self._DUMP)] = False
                occ_prey[boff[:, 0] + np.where(alive, new, self._DUMP)] = True
            self._prey[:, q] = new


def verify_answers(rules, state):
    """What this core computes for one concrete state (a kbs.verify.State), for kbs.verify.compare's
    ``engines``: ``((action mask (P, A), captured (Q,)), None)``, or ``(None, why)`` when the core
    refuses the state. The capture is checked on the state as it is (every predator held)."""
    try:
        mode = "F" if "F" in rules.prey_modes else next(iter(rules.prey_modes))
        core = PursuitCore(
            rules, grid_size=state.shape, n_predators=len(state.predators), n_prey=len(state.prey), prey_mode=mode
        )
        _, info = core.set_state(state.predators, state.prey, state.prey_alive)
        mask = info["action_mask"][0].copy()
        P = len(state.predators)
        _, _, _, _, after = core.step(np.zeros(P, np.int64), hold=np.ones(P, bool))
        return (mask, after["captured"][0].copy()), None
    except ValueError as e:
        return None, f"the game core refuses the state: {e}"


def verify_transition(rules, state, actions, draws: int | None = None):
    """What this core does in one state's step under the joint action `actions` (P,), in each of `draws`
    grids (one draw of the core's random choices each, e.g. a RandomWinner's): for kbs.verify.compare,
    ``(kbs.verify.StepAnswer, None)``, or ``(None, why)`` when the core refuses the state. The prey
    mode is one whose prey stay (if the rules have one), so the state after the move is the one the
    capture was checked on."""
    from kbs.verify import DRAWS, StepAnswer

    D = int(draws or DRAWS)
    try:
        still = [code for code, m in rules.prey_modes.items() if not m.escapes]
        mode = still[0] if still else next(iter(rules.prey_modes))
        P, Q = len(state.predators), len(state.prey)
        core = PursuitCore(
            rules,
            grid_size=state.shape,
            n_predators=P,
            n_prey=Q,
            prey_mode=mode,
            batch_size=D,
            max_steps=None,
            seed=0,
        )
        core.set_state(state.predators, state.prey, state.prey_alive)
        acts = np.broadcast_to(np.asarray(actions, dtype=np.int64).reshape(1, P), (D, P)).copy()
        _, _, _, _, info = core.step(acts)
        return (
            StepAnswer(
                cells=core.predators,
                conflict=info["conflict"].copy(),
                illegal=info["illegal"].copy(),
                captured=info["captured"].copy(),
                parts={k: np.asarray(v).copy() for k, v in info["reward_parts"].items()},
            ),
            None,
        )
    except ValueError as e:
        return None, f"the game core refuses the state: {e}"


def _verify_engine():
    from kbs.verify import Engine

    return Engine(name="the game core", answers=verify_answers, transition=verify_transition)


#: this core as a kbs.verify engine (registered under the entry-point group kbs.verify_engines)
VERIFY = _verify_engine()
