"""Entity tokens: a flat predator observation split into the state ontology's observed entities.

The knowledge attention network (:mod:`rl.networks`) does not read the observation as one flat
vector: it reads a set of *entity tokens*, one per thing the predator observes, each typed by its
class in the state ontology (``ontologies/state.owl``, subclasses of ``st:ObservedEntity``):

==========================  =====================================  ==============================
class (``ENTITY_CLASSES``)  one token per                          features (padded to width F)
==========================  =====================================  ==============================
``SelfLocation``            the predator itself                    (row, col, 0)
``PreyLocation``            prey q                                 (drow, dcol, alive)
``OtherPredatorLocation``   other predator j                       (drow, dcol, 0)
``SalientCellLocation``     salient cell s (appended by guidance)  (drow, dcol, present)
==========================  =====================================  ==============================

Token order is self, prey in index order, other predators in index order, salient cells, so
token ``e`` of :attr:`TokenLayout.names` names the entity an attention weight belongs to.
A token is *present* unless its presence field (prey ``alive``, salient ``present``) is 0: a
captured prey or an absent salient cell is masked out of attention.

Type ids index :data:`ENTITY_CLASSES` (always all four classes, so a network trained without
salient cells has the same parameter shapes as one with them). Splitting is vectorized — one
gather — and works for numpy arrays and torch tensors of any leading shape::

    layout = TokenLayout.from_obs_layout(core.obs_layout)
    tokens, types, mask = layout.split(obs)   # (..., D) -> (..., E, F), (E,), (..., E)
    ENTITY_CLASSES[types[e]]                  # the ontology class of token e, e.g. "PreyLocation"
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

ENTITY_CLASSES: tuple[str, ...] = ("SelfLocation", "PreyLocation", "OtherPredatorLocation", "SalientCellLocation")
SELF, PREY, OTHER, SALIENT = range(4)
N_TYPES = len(ENTITY_CLASSES)
FEATURE_DIM = 3
"""F: the common token width (the widest entity, prey and salient cells, has 3 features)."""

_LABEL = re.compile(r"^(self|prey|other|salient)(?:\[(\d+)\])?\.(\w+)$")
_FIELDS = {
    "self": ("row", "col"),
    "prey": ("drow", "dcol", "alive"),
    "other": ("drow", "dcol"),
    "salient": ("drow", "dcol", "present"),
}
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
    names: (E,) entity names, e.g. ``("self", "prey[0]", "other[0]", "other[1]", "salient[0]")``.
    """

    obs_dim: int
    gather: np.ndarray
    types: np.ndarray
    presence: np.ndarray
    names: tuple[str, ...]

    classes = ENTITY_CLASSES
    feature_dim = FEATURE_DIM

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_obs_layout(cls, obs_layout, n_salient: int = 0) -> TokenLayout:
        """Build the layout from ``PursuitCore.obs_layout`` ((label, index) pairs).

        Labels are ``self.row``, ``self.col``, ``prey[q].drow|dcol|alive``,
        ``other[j].drow|dcol`` and, if the observation already has them,
        ``salient[s].drow|dcol|present``. ``n_salient`` more salient-cell tokens are appended after
        the last field (three features each: drow, dcol, present), where the guidance feature puts
        them. Raises ``ValueError`` on an unknown label, a missing or duplicated field.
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
                    f"unknown observation field {label!r}; expected self.row|col, "
                    f"prey[q].drow|dcol|alive, other[j].drow|dcol or salient[s].drow|dcol|present"
                )
            kind, number, field = m.group(1), m.group(2), m.group(3)
            if (kind == "self") != (number is None):
                raise ValueError(f"observation field {label!r}: only 'self' has no [index]")
            if field not in _FIELDS[kind]:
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
        E = len(keys)
        gather = np.full((E, FEATURE_DIM), obs_dim, dtype=np.int64)
        types = np.empty(E, dtype=np.int64)
        presence = np.full(E, -1, dtype=np.int64)
        names = []
        for e, (kind, number) in enumerate(keys):
            entity = fields[(kind, number)]
            missing = [f for f in _FIELDS[kind] if f not in entity]
            if missing:
                raise ValueError(f"entity {kind}[{number}] lacks observation field(s) {missing}")
            for i, f in enumerate(_FIELDS[kind]):
                gather[e, i] = entity[f]
            types[e] = _TYPE[kind]
            if kind in _PRESENCE:
                presence[e] = entity[_PRESENCE[kind]]
            names.append("self" if kind == "self" else f"{kind}[{number}]")
        for a in (gather, types, presence):
            a.setflags(write=False)
        return cls(obs_dim=obs_dim, gather=gather, types=types, presence=presence, names=tuple(names))

    @classmethod
    def for_task(cls, n_predators: int, n_prey: int, n_salient: int = 0) -> TokenLayout:
        """The layout of ``PursuitCore``'s observation for P predators and Q prey (no core needed)."""
        layout = [("self.row", 0), ("self.col", 1)]
        i = 2
        for q in range(int(n_prey)):
            layout += [(f"prey[{q}].drow", i), (f"prey[{q}].dcol", i + 1), (f"prey[{q}].alive", i + 2)]
            i += 3
        for k in range(int(n_predators) - 1):
            layout += [(f"other[{k}].drow", i), (f"other[{k}].dcol", i + 1)]
            i += 2
        return cls.from_obs_layout(layout, n_salient=n_salient)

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
        ``mask`` is False for a token whose presence field is 0 (a captured prey, an absent
        salient cell). Works for numpy arrays and torch tensors (the results have the input's
        kind, dtype and device). Padding features are 0.
        """
        D = obs.shape[-1]
        if D != self.obs_dim:
            raise ValueError(f"observation width {D} does not match the token layout's {self.obs_dim} ({self!r})")
        if _is_torch(obs):
            import torch

            cache = self.__dict__.setdefault("_torch_cache", {})
            key = obs.device
            if key not in cache:
                cache[key] = (
                    torch.tensor(self.gather.reshape(-1), device=obs.device),
                    torch.tensor(np.where(self.presence < 0, self.obs_dim, self.presence), device=obs.device),
                    torch.tensor(self.types, device=obs.device),
                )
            gather, presence, types = cache[key]
            # obs_dim indexes a padding column: 0 for features, 1 for "always present"
            padded = torch.cat([obs, obs.new_zeros(obs.shape[:-1] + (1,))], dim=-1)
            tokens = padded.index_select(-1, gather).reshape(obs.shape[:-1] + self.gather.shape)
            padded_p = torch.cat([obs, obs.new_ones(obs.shape[:-1] + (1,))], dim=-1)
            mask = padded_p.index_select(-1, presence) > 0.5
            return tokens, types, mask
        obs = np.asarray(obs)
        padded = np.concatenate([obs, np.zeros(obs.shape[:-1] + (1,), obs.dtype)], axis=-1)
        tokens = padded[..., self.gather]
        mask = np.ones(obs.shape[:-1] + (self.n_entities,), dtype=bool)
        has = self.presence >= 0
        mask[..., has] = obs[..., self.presence[has]] > 0.5
        return tokens, self.types, mask


def _is_torch(x) -> bool:
    return type(x).__module__.startswith("torch")
