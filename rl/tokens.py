"""Entity tokens: a flat predator observation split into the state ontology's observed entities.

The knowledge attention network (:mod:`rl.networks`) does not read the observation as one flat
vector: it reads a set of *entity tokens*, one per thing the predator observes, each typed by its
class in the state ontology (``ontologies/state.owl``, subclasses of ``st:ObservedEntity``):

=============================  ==========================================  ====================================
class (``ENTITY_CLASSES``)     one token per                               features (padded to width F = 3)
=============================  ==========================================  ====================================
``SelfLocation``               the predator itself                         (row, col, 0)
``PreyLocation``               prey q                                      (drow, dcol, alive)
``OtherPredatorLocation``      other predator j                            (drow, dcol, 0)
``PreyNeighbourCellLocation``  neighbour k of prey q (``prey_neighbours``)  (drow, dcol, blocks the capture)
``FreeNeighbourCellLocation``  prey q's nearest fillable neighbour cell    (drow, dcol, 0)
``SalientCellLocation``        salient cell s (appended by guidance)       (drow, dcol, present)
=============================  ==========================================  ====================================

Offsets are in the observation's units ((row - own row)/(H-1), (col - own col)/(W-1)). A neighbour
cell's offset is not in the observation; it is the prey's offset plus the neighbour offset
``rules.neighbour_offsets[k]`` scaled by the grid, ``(prey.drow + dr_k/(H-1), prey.dcol + dc_k/(W-1))``:
a gathered feature plus a constant (:attr:`TokenLayout.const`), so the layout needs the grid shape
and the neighbourhood (``from_obs_layout(..., shape=, neighbour_offsets=)`` or :meth:`TokenLayout.for_core`).
Its third feature is the core's ``prey[q].nb{k}``; the free-cell token reads ``prey[q].free_drow|free_dcol``.

Token order is self, prey in index order, other predators in index order, prey neighbour cells
(prey-major, then neighbour order), free neighbour cells in prey order, salient cells, so token
``e`` of :attr:`TokenLayout.names` names the entity an attention weight belongs to. A token is
*present* unless its presence field is 0: prey ``alive`` for a prey and its neighbour and free
cells, salient ``present``; a captured prey or an absent salient cell is masked out of attention.

Type ids index :data:`ENTITY_CLASSES` (always all six classes, so a network trained without
salient cells or prey neighbours has the same parameter shapes as one with them). Splitting is
vectorized — one gather and one add — and works for numpy arrays and torch tensors of any
leading shape::

    layout = TokenLayout.for_core(core, n_salient=S)   # = from_obs_layout(core.obs_layout, S, shape=, neighbour_offsets=)
    tokens, types, mask = layout.split(obs)   # (..., D) -> (..., E, F), (E,), (..., E)
    ENTITY_CLASSES[types[e]]                  # the ontology class of token e, e.g. "PreyLocation"

:func:`salient_fields` computes the salient-cell fields a guided trainer appends to each
predator's observation (nearest first).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from kbs.grid import move_distances
from kbs.records.iris import ENTITY_CLASSES  # the st: class of each type id: one list, shared with the recorder

SELF, PREY, OTHER, SALIENT, NEIGHBOUR, FREE = range(6)
N_TYPES = len(ENTITY_CLASSES)
FEATURE_DIM = 3
"""F: the common token width (the widest entities have 3 features)."""

_LABEL = re.compile(r"^(self|prey|other|salient)(?:\[(\d+)\])?\.(\w+)$")
_NB = re.compile(r"^nb(\d+)$")
_FIELDS = {
    "self": ("row", "col"),
    "prey": ("drow", "dcol", "alive"),
    "other": ("drow", "dcol"),
    "salient": ("drow", "dcol", "present"),
}
_OPTIONAL = {"prey": ("free_drow", "free_dcol")}  # plus nb{k}
_PRESENCE = {"prey": "alive", "salient": "present"}
_TYPE = {"self": SELF, "prey": PREY, "other": OTHER, "salient": SALIENT}


@dataclass(frozen=True, eq=False)
class TokenLayout:
    """How a flat observation of width ``obs_dim`` splits into E entity tokens of width F.

    Attributes
    ----------
    obs_dim: D, the observation width this layout expects (including appended salient cells).
    gather: (E, F) int64 observation index of each token feature; ``obs_dim`` means padding (0).
    types: (E,) int64 ontology class id of each token (index into ``ENTITY_CLASSES``).
    presence: (E,) int64 observation index of each token's presence field, -1 = always present.
    names: (E,) entity names, e.g. ``("self", "prey[0]", "other[0]", "prey[0].nb0", "prey[0].free",
        "salient[0]")``.
    const: (E, F) float32 added to each gathered feature (a neighbour cell's offset from its prey;
        0 elsewhere).
    """

    obs_dim: int
    gather: np.ndarray
    types: np.ndarray
    presence: np.ndarray
    names: tuple[str, ...]
    const: np.ndarray | None = None

    classes = ENTITY_CLASSES
    feature_dim = FEATURE_DIM

    def __post_init__(self):
        if self.const is None:
            const = np.zeros(self.gather.shape, np.float32)
            const.setflags(write=False)
            object.__setattr__(self, "const", const)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_obs_layout(cls, obs_layout, n_salient: int = 0, *, shape=None, neighbour_offsets=None) -> TokenLayout:
        """Build the layout from ``PursuitCore.obs_layout`` ((label, index) pairs).

        Labels are ``self.row``, ``self.col``, ``prey[q].drow|dcol|alive``, with ``prey_neighbours``
        ``prey[q].nb{k}`` (k = 0..K-1) and ``prey[q].free_drow|free_dcol``, ``other[j].drow|dcol``
        and, if the observation already has them, ``salient[s].drow|dcol|present``. ``n_salient``
        more salient-cell tokens are appended after the last field (three features each: drow,
        dcol, present), where the guidance feature puts them (:func:`salient_fields`).
        Prey-neighbour fields need ``shape`` ((H, W) or N) and ``neighbour_offsets`` ((K, 2),
        ``rules.neighbour_offsets``) to place the neighbour cells. Raises ``ValueError`` on an
        unknown label, a missing or duplicated field.
        """
        n_salient = int(n_salient)
        if n_salient < 0:
            raise ValueError(f"n_salient must be non-negative, got {n_salient}")
        fields: dict[tuple[str, int], dict[str, int]] = {}
        max_index = -1
        seen_index = set()
        for label, index in obs_layout:
            m = _LABEL.match(str(label))
            if m is None:
                raise ValueError(
                    f"unknown observation field {label!r}; expected self.row|col, prey[q].drow|dcol|alive"
                    f"|nb<k>|free_drow|free_dcol, other[j].drow|dcol or salient[s].drow|dcol|present"
                )
            kind, number, field = m.group(1), m.group(2), m.group(3)
            if (kind == "self") != (number is None):
                raise ValueError(f"observation field {label!r}: only 'self' has no [index]")
            if field not in _FIELDS[kind] + _OPTIONAL.get(kind, ()) and not (kind == "prey" and _NB.match(field)):
                raise ValueError(f"observation field {label!r}: {kind} has fields {_FIELDS[kind]}")
            index = int(index)
            if index < 0 or index in seen_index:
                raise ValueError(f"observation field {label!r} has a negative or repeated index {index}")
            seen_index.add(index)
            key = (kind, int(number) if number is not None else 0)
            entity = fields.setdefault(key, {})
            if field in entity:
                raise ValueError(f"observation field {label!r} appears twice")
            entity[field] = index
            max_index = max(max_index, index)
        if ("self", 0) not in fields:
            raise ValueError("the observation layout has no self.row/self.col: the self token is required")
        obs_dim = max_index + 1
        next_index = obs_dim
        n_listed_salient = sum(1 for k in fields if k[0] == "salient")
        for s in range(n_listed_salient, n_listed_salient + n_salient):
            fields[("salient", s)] = {f: next_index + i for i, f in enumerate(_FIELDS["salient"])}
            next_index += 3
        obs_dim = next_index

        order = {"self": 0, "prey": 1, "other": 2, "salient": 3}
        keys = sorted(fields, key=lambda k: (order[k[0]], k[1]))
        for kind in ("prey", "other", "salient"):
            numbers = [n for k, n in keys if k == kind]
            if numbers != list(range(len(numbers))):
                raise ValueError(f"{kind} entities are not numbered 0..{len(numbers) - 1}: {numbers}")
        # prey neighbour cells: which nb{k} and free fields each prey has (all prey alike)
        prey_keys = [k for k in keys if k[0] == "prey"]
        nb_sets = {tuple(sorted(int(_NB.match(f).group(1)) for f in fields[k] if _NB.match(f))) for k in prey_keys}
        free_sets = {tuple(f for f in _OPTIONAL["prey"] if f in fields[k]) for k in prey_keys}
        if len(nb_sets) > 1 or len(free_sets) > 1:
            raise ValueError("every prey must have the same prey-neighbour fields (nb<k>, free_drow, free_dcol)")
        nbs = next(iter(nb_sets), ())
        free = next(iter(free_sets), ())
        if free not in ((), _OPTIONAL["prey"]):
            raise ValueError(f"prey fields free_drow and free_dcol come together, got only {free}")
        K = len(nbs)
        if nbs != tuple(range(K)):
            raise ValueError(f"prey neighbour fields are not numbered nb0..nb{K - 1}: {nbs}")
        offsets = scale = None
        if K:
            if shape is None or neighbour_offsets is None:
                raise ValueError(
                    "the observation has prey neighbour fields (prey[q].nb<k>): pass shape=(H, W) and "
                    "neighbour_offsets=rules.neighbour_offsets (or use TokenLayout.for_core(core))"
                )
            offsets = np.asarray(neighbour_offsets, dtype=np.float64).reshape(-1, 2)
            if offsets.shape[0] != K:
                raise ValueError(f"the observation has {K} neighbour fields per prey but {offsets.shape[0]} offsets")
            H, W = (int(shape), int(shape)) if np.ndim(shape) == 0 else (int(shape[0]), int(shape[1]))
            scale = np.array([max(H - 1, 1), max(W - 1, 1)], dtype=np.float64)

        # rows (name, type, feature indices, presence index, constants), in token order
        main, nb_rows, free_rows, salient_rows = [], [], [], []
        for kind, number in keys:
            entity = fields[(kind, number)]
            missing = [f for f in _FIELDS[kind] if f not in entity]
            if missing:
                raise ValueError(f"entity {kind}[{number}] lacks observation field(s) {missing}")
            pres = entity[_PRESENCE[kind]] if kind in _PRESENCE else -1
            name = "self" if kind == "self" else f"{kind}[{number}]"
            row = (name, _TYPE[kind], [entity[f] for f in _FIELDS[kind]], pres, None)
            (salient_rows if kind == "salient" else main).append(row)
            if kind == "prey":
                for k in range(K):
                    idx = [entity["drow"], entity["dcol"], entity[f"nb{k}"]]
                    nb_rows.append((f"{name}.nb{k}", NEIGHBOUR, idx, pres, offsets[k] / scale))
                if free:
                    idx = [entity["free_drow"], entity["free_dcol"]]
                    free_rows.append((f"{name}.free", FREE, idx, pres, None))
        rows = main + nb_rows + free_rows + salient_rows
        E = len(rows)
        gather = np.full((E, FEATURE_DIM), obs_dim, dtype=np.int64)
        types = np.empty(E, dtype=np.int64)
        presence = np.full(E, -1, dtype=np.int64)
        const = np.zeros((E, FEATURE_DIM), dtype=np.float32)
        names = []
        for e, (name, t, idx, pres, c) in enumerate(rows):
            gather[e, : len(idx)] = idx
            types[e] = t
            presence[e] = pres
            if c is not None:
                const[e, : len(c)] = c
            names.append(name)
        for a in (gather, types, presence, const):
            a.setflags(write=False)
        return cls(obs_dim=obs_dim, gather=gather, types=types, presence=presence, names=tuple(names), const=const)

    @classmethod
    def for_core(cls, core, n_salient: int = 0) -> TokenLayout:
        """The layout of a ``PursuitCore``'s observation (with its grid and neighbourhood), plus
        ``n_salient`` salient-cell tokens."""
        return cls.from_obs_layout(
            core.obs_layout, n_salient, shape=core.shape, neighbour_offsets=core.rules.neighbour_offsets
        )

    @classmethod
    def for_task(
        cls,
        n_predators: int,
        n_prey: int,
        n_salient: int = 0,
        *,
        prey_neighbours: bool = False,
        shape=None,
        neighbour_offsets=None,
    ) -> TokenLayout:
        """The layout of ``PursuitCore``'s observation for P predators and Q prey (no core needed);
        with ``prey_neighbours`` also the core's prey-neighbour fields, which need the grid
        ``shape`` and ``neighbour_offsets`` (``rules.neighbour_offsets``)."""
        layout = [("self.row", 0), ("self.col", 1)]
        i = 2
        for q in range(int(n_prey)):
            layout += [(f"prey[{q}].drow", i), (f"prey[{q}].dcol", i + 1), (f"prey[{q}].alive", i + 2)]
            i += 3
        for k in range(int(n_predators) - 1):
            layout += [(f"other[{k}].drow", i), (f"other[{k}].dcol", i + 1)]
            i += 2
        if not prey_neighbours:
            return cls.from_obs_layout(layout, n_salient=n_salient)
        if shape is None or neighbour_offsets is None:
            raise ValueError("for_task(prey_neighbours=True) needs shape= and neighbour_offsets=")
        K = len(neighbour_offsets)
        for q in range(int(n_prey)):
            layout += [(f"prey[{q}].nb{k}", i + k) for k in range(K)]
            layout += [(f"prey[{q}].free_drow", i + K), (f"prey[{q}].free_dcol", i + K + 1)]
            i += K + 2
        return cls.from_obs_layout(layout, n_salient=n_salient, shape=shape, neighbour_offsets=neighbour_offsets)

    # ------------------------------------------------------------------ views
    @property
    def n_entities(self) -> int:
        """E, the number of tokens."""
        return len(self.names)

    @property
    def type_names(self) -> tuple[str, ...]:
        """The ontology class name of each token, e.g. ``("SelfLocation", "PreyLocation", ...)``."""
        return tuple(ENTITY_CLASSES[t] for t in self.types)

    def count(self, cls_name: str) -> int:
        """How many tokens are of ontology class ``cls_name``."""
        return int(np.sum(self.types == ENTITY_CLASSES.index(cls_name)))

    def __repr__(self):
        return f"TokenLayout(obs_dim={self.obs_dim}, entities={self.n_entities}: {', '.join(self.names)})"

    # ------------------------------------------------------------------ split
    def split(self, obs):
        """Split observations (..., D) into ``(tokens (..., E, F), types (E,), mask (..., E))``.

        ``types`` are int64 ids into :data:`ENTITY_CLASSES` (the same for every observation);
        ``mask`` is False for a token whose presence field is 0 (a captured prey and its cells,
        an absent salient cell). Works for numpy arrays and torch tensors (the results have the
        input's kind, dtype and device). Features are the gathered fields plus :attr:`const`
        (const is 0 on padding features, so those are 0).
        """
        D = obs.shape[-1]
        if D != self.obs_dim:
            raise ValueError(f"observation width {D} does not match the token layout's {self.obs_dim} ({self!r})")
        const = self.const if self.const is not None else np.zeros(self.gather.shape, np.float32)  # old pickles
        if _is_torch(obs):
            import torch

            cache = self.__dict__.setdefault("_torch_cache", {})
            key = (obs.device, obs.dtype)
            if key not in cache:
                cache[key] = (
                    torch.tensor(self.gather.reshape(-1), device=obs.device),
                    torch.tensor(np.where(self.presence < 0, self.obs_dim, self.presence), device=obs.device),
                    torch.tensor(self.types, device=obs.device),
                    torch.tensor(const, device=obs.device, dtype=obs.dtype) if const.any() else None,
                )
            gather, presence, types, c = cache[key]
            # obs_dim indexes a padding column: 0 for features, 1 for "always present"
            padded = torch.cat([obs, obs.new_zeros(obs.shape[:-1] + (1,))], dim=-1)
            tokens = padded.index_select(-1, gather).reshape(obs.shape[:-1] + self.gather.shape)
            if c is not None:
                tokens = tokens + c
            padded_p = torch.cat([obs, obs.new_ones(obs.shape[:-1] + (1,))], dim=-1)
            mask = padded_p.index_select(-1, presence) > 0.5
            return tokens, types, mask
        obs = np.asarray(obs)
        padded = np.concatenate([obs, np.zeros(obs.shape[:-1] + (1,), obs.dtype)], axis=-1)
        tokens = padded[..., self.gather]
        if const.any():
            tokens = tokens + const.astype(tokens.dtype)
        mask = np.ones(obs.shape[:-1] + (self.n_entities,), dtype=bool)
        has = self.presence >= 0
        mask[..., has] = obs[..., self.presence[has]] > 0.5
        return tokens, self.types, mask


def salient_order(predator, cells, rules=None, shape=None) -> list:
    """``cells`` ((row, col) pairs) nearest first from ``predator`` (row, col): by the fewest of the action
    ontology's moves on the empty grid of ``shape`` (``kbs.grid``; the Manhattan distance without
    ``rules``), ties by (row, col). The order of the salient-cell tokens (:func:`salient_fields`);
    ``kbs.records`` orders a decision's recorded salient slots the same way."""
    r, c = int(predator[0]), int(predator[1])
    cs = [(int(a), int(b)) for a, b in cells]
    if not cs:
        return []
    d = np.array(cs, dtype=np.int64) - np.array([r, c], dtype=np.int64)
    if rules is not None and shape is None:
        raise ValueError("salient_order needs the grid's shape to measure moves")
    hw = None if shape is None else ((int(shape), int(shape)) if np.ndim(shape) == 0 else tuple(map(int, shape)))
    dist = move_distances(rules, hw, d)
    return [cs[i] for i in sorted(range(len(cs)), key=lambda i: (int(dist[i]), cs[i][0], cs[i][1]))]


def salient_fields(predators, cells, shape, n_slots: int, rules=None) -> np.ndarray:
    """The salient-cell observation fields of every predator: (B, P, 3 * n_slots) float32.

    ``predators`` (B, P, 2) int (row, col); ``cells`` one list of (row, col) per grid b (any
    length, may be empty); ``shape`` (H, W) or N. For each predator the cells nearest first
    (:func:`salient_order`: the fewest of ``rules``' moves, Manhattan without them; ties by (row, col)),
    the first ``n_slots`` as
    ``salient[s].drow, salient[s].dcol, salient[s].present`` = ``((row - own_row)/(H-1),
    (col - own_col)/(W-1), 1)`` (a grid one cell high or wide divides by 1); slots beyond the
    grid's cells are all 0. This is what ``TokenLayout.from_obs_layout(..., n_salient=n_slots)``
    reads after the core's fields.
    """
    pred = np.asarray(predators, dtype=np.int64)
    if pred.ndim != 3 or pred.shape[2] != 2:
        raise ValueError(f"predators must have shape (B, P, 2), got {pred.shape}")
    B, P, _ = pred.shape
    if len(cells) != B:
        raise ValueError(f"cells must hold one list per grid ({B}), got {len(cells)}")
    S = int(n_slots)
    if S < 0:
        raise ValueError(f"n_slots must be non-negative, got {n_slots}")
    H, W = (int(shape), int(shape)) if np.ndim(shape) == 0 else (int(shape[0]), int(shape[1]))
    out = np.zeros((B, P, S, 3), np.float32)
    C = max((len(c) for c in cells), default=0)
    if S == 0 or C == 0:
        return out.reshape(B, P, 3 * S)
    cell = np.zeros((B, C, 2), np.int64)
    valid = np.zeros((B, C), bool)
    for b, cs in enumerate(cells):
        if len(cs):
            cell[b, : len(cs)] = np.asarray(cs, dtype=np.int64).reshape(-1, 2)
            valid[b, : len(cs)] = True
    d = cell[:, None, :, :] - pred[:, :, None, :]  # (B, P, C, 2)
    dist = move_distances(rules, (H, W), d)
    # one sort key: distance, then row, then column (cells may lie anywhere, so offset them)
    lo = cell.reshape(-1, 2).min(0) if valid.any() else np.zeros(2, np.int64)
    rc = cell - lo  # non-negative
    span = int(rc[..., 1].max()) + 1
    rspan = (int(rc[..., 0].max()) + 1) * span
    key = dist * rspan + (rc[..., 0] * span + rc[..., 1])[:, None, :]
    key = np.where(valid[:, None, :], key, np.iinfo(np.int64).max)
    order = np.argsort(key, axis=-1, kind="stable")[..., :S]  # (B, P, min(S, C))
    n = order.shape[-1]
    take = np.take_along_axis(d, order[..., None], axis=2).astype(np.float32)  # (B, P, n, 2)
    ok = np.take_along_axis(np.broadcast_to(valid[:, None, :], dist.shape), order, axis=2)
    scale = np.array([max(H - 1, 1), max(W - 1, 1)], np.float32)
    out[:, :, :n, :2] = np.where(ok[..., None], take / scale, 0.0)
    out[:, :, :n, 2] = ok
    return out.reshape(B, P, 3 * S)


def _is_torch(x) -> bool:
    return type(x).__module__.startswith("torch")
