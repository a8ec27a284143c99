"""The recording journal: episodes handed to the recorder and not yet in the run's store.

``runs/NAME/journal/`` holds one ``.ep`` file per episode (``00000012-e12.ep``: a sequence
number, then the episode number), written to a temporary name and renamed into place, so a
process killed at any moment leaves each file whole or absent. The file holds the episode
record of `kbs.records.quads` as raw numpy arrays: an 8-byte little-endian length, a JSON header
(the episode's scalars, and each array's dtype, shape and offset), then the arrays' bytes. No
pickle (nothing runs on reading it) and no zip (``np.savez`` costs ~0.1 ms an array): ~50 us to
write, about 20 KB for 100 steps of 3 predators, where its N-Triples are ~40 times larger.

``recorder.json`` beside them holds the vocabulary the recorder formats with (the run's action,
rule, reward-component and entity-class IRIs), so a journal is replayed into the store without
loading the ontologies (`kbs.records.local.LocalRunStore.recover`).

``run.json`` holds the run's provenance as the recorder first wrote it (config, ontology files
and hash, start time), so `kbs runs rebuild` can write the run's own triples again.

Who writes what: `kbs train` writes each finished episode here (cheap: the training loop never
waits for RDF), the recorder process formats it, commits it to the store and moves the file to
``journal/done/`` (kept: a few KB an episode, ~1/40 of what the store takes, and what lets
`kbs runs rebuild NAME` write a damaged store anew). A file that cannot be read is moved to
``journal/bad/`` by `kbs runs check NAME`, so the rest still loads.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from .iris import _now

_STEP_ARRAYS = {
    "t": np.int64,
    "predators": np.int64,
    "next_predators": np.int64,
    "prey": np.int64,
    "prey_alive": bool,
    "legal": bool,
    "blocked_by": bool,
    "action": np.int64,
    "explored": bool,
    "exploration_draw": bool,
    "reward": np.float64,
    "captured": bool,
    "next_prey": np.int64,
}


def stack_steps(steps) -> dict[str, Any]:
    """An episode's steps as stacked arrays (T first): from the list of per-step dicts of the
    module docstring, or a dict already holding the stacked arrays (what `kbs train` sends).

    Keys: the per-step keys, each stacked along a new first axis; ``q`` and ``attention`` are
    None when absent; ``guidance`` is a list of T lists of (row, col); ``reward_parts`` maps each
    component to a (T, P) array."""
    if isinstance(steps, dict):
        out: dict[str, Any] = {k: np.asarray(steps[k], dtype=dt) for k, dt in _STEP_ARRAYS.items() if k in steps}
        T = len(out["t"])
        P = out["predators"].shape[1] if T else 0
        Q = out["prey"].shape[1] if T else 0
        out.setdefault("prey_alive", np.ones((T, Q), bool))
        out.setdefault("captured", np.zeros((T, Q), bool))
        out.setdefault("explored", np.zeros((T, P), bool))
        out["q"] = None if steps.get("q") is None else np.asarray(steps["q"], dtype=np.float64)
        out["attention"] = None if steps.get("attention") is None else np.asarray(steps["attention"], dtype=np.float64)
        g = steps.get("guidance")
        out["guidance"] = (
            [[(int(r), int(c)) for r, c in cells] for cells in g] if g is not None else [[] for _ in range(T)]
        )
        out["reward_parts"] = {k: np.asarray(v, dtype=np.float64) for k, v in (steps.get("reward_parts") or {}).items()}
        missing = [
            k
            for k in ("predators", "next_predators", "prey", "legal", "blocked_by", "action", "reward")
            if k not in out
        ]
        if missing:
            raise KeyError(", ".join(missing))
        return out
    steps = list(steps)
    if not steps:
        return {"t": np.zeros(0, np.int64)}
    out = {}
    first = steps[0]
    for k, dt in _STEP_ARRAYS.items():
        if k in first:
            out[k] = np.stack([np.asarray(st[k], dtype=dt) for st in steps])
        elif k not in ("prey_alive", "captured", "explored", "exploration_draw", "next_prey"):
            raise KeyError(k)
    P = out["predators"].reshape(len(steps), -1, 2).shape[1]
    out["predators"] = out["predators"].reshape(len(steps), P, 2)
    out["next_predators"] = out["next_predators"].reshape(len(steps), P, 2)
    out["prey"] = out["prey"].reshape(len(steps), -1, 2)
    Q = out["prey"].shape[1]
    if "next_prey" in out:
        out["next_prey"] = out["next_prey"].reshape(len(steps), Q, 2)
    T = len(steps)
    out.setdefault("prey_alive", np.ones((T, Q), bool))
    out.setdefault("captured", np.zeros((T, Q), bool))
    out.setdefault("explored", np.zeros((T, P), bool))
    out["q"] = None if first.get("q") is None else np.stack([np.asarray(st["q"], np.float64) for st in steps])
    out["attention"] = (
        None if first.get("attention") is None else np.stack([np.asarray(st["attention"], np.float64) for st in steps])
    )
    out["guidance"] = [[(int(r), int(c)) for r, c in (st.get("guidance") or ())] for st in steps]
    names = first.get("reward_parts") or {}
    out["reward_parts"] = {k: np.stack([np.asarray(st["reward_parts"][k], np.float64) for st in steps]) for k in names}
    return out


JOURNAL_DIR = "journal"


VOCABULARY_FILE = "recorder.json"


RUN_FILE = "run.json"


DONE_DIR = "done"  # episodes committed to the store, kept for `kbs runs rebuild`


BAD_DIR = "bad"  # unreadable files, moved aside by `kbs runs check`


_NAME = re.compile(r"(\d+)-e(\d+)\.ep$")


_META = (
    "epoch",
    "episode",
    "kind",
    "shape",
    "success",
    "score",
    "steps_taken",
    "entity_types",
    "guides",
    "marks",
    "ended_at",  # when the episode ended (xsd:dateTime text): its prov:endedAtTime, kept through copies and rebuilds
)


def journal_dir(run_dir: str | os.PathLike) -> Path:
    return Path(run_dir) / JOURNAL_DIR


def _episode_files(d: Path) -> list[Path]:
    if not d.is_dir():
        return []
    numbered = [(m, p) for p in d.iterdir() if (m := _NAME.match(p.name))]
    return [p for m, p in sorted(numbered, key=lambda mp: int(mp[0].group(1)))]


def pending(run_dir: str | os.PathLike) -> list[Path]:
    """The journal's episode files not yet committed to the store, oldest first."""
    return _episode_files(journal_dir(run_dir))


def committed(run_dir: str | os.PathLike) -> list[Path]:
    """The episode files already committed to the store (``journal/done/``), oldest first."""
    return _episode_files(journal_dir(run_dir) / DONE_DIR)


def quarantined(run_dir: str | os.PathLike) -> list[Path]:
    """The files moved aside as unreadable (``journal/bad/``)."""
    d = journal_dir(run_dir) / BAD_DIR
    return sorted(d.iterdir()) if d.is_dir() else []


def sequence_of(path: str | os.PathLike) -> int:
    m = _NAME.match(Path(path).name)
    if not m:
        raise ValueError(f"{path} is not a journal episode file")
    return int(m.group(1))


def mark_committed(path: str | os.PathLike) -> None:
    """Move a committed episode's file to ``journal/done/`` (a rename: whole or absent)."""
    path = Path(path)
    done = path.parent / DONE_DIR
    done.mkdir(exist_ok=True)
    try:
        os.replace(path, done / path.name)
    except FileNotFoundError:
        pass


def quarantine(path: str | os.PathLike) -> Path:
    """Move an unreadable journal file to ``journal/bad/``; returns its new path."""
    path = Path(path)
    bad = path.parent / BAD_DIR
    bad.mkdir(exist_ok=True)
    dest = bad / path.name
    os.replace(path, dest)
    return dest


def episode_of(path: str | os.PathLike) -> int:
    m = _NAME.match(Path(path).name)
    if not m:
        raise ValueError(f"{path} is not a journal episode file")
    return int(m.group(2))


def _atomic_write(path: Path, write) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        write(f)
    os.replace(tmp, path)


class EpisodeJournal:
    """Append episodes to, and read them back from, a run's journal directory."""

    def __init__(self, run_dir: str | os.PathLike):
        self.dir = journal_dir(run_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        # numbers keep growing across committed and quarantined files: the order of recording stays known
        names = [p.name for p in pending(self.dir.parent) + committed(self.dir.parent)]
        names += [p.name for p in quarantined(self.dir.parent)]
        self._seq = max((int(m.group(1)) for m in map(_NAME.match, names) if m), default=0)

    def save_vocabulary(self, vocabulary: dict) -> None:
        data = json.dumps(vocabulary, indent=1, sort_keys=True).encode()
        _atomic_write(self.dir / VOCABULARY_FILE, lambda f: f.write(data))

    def write(self, ep: dict[str, Any]) -> Path:
        """Write one episode record; returns its file (whole once this returns)."""
        self._seq += 1
        path = self.dir / f"{self._seq:08d}-e{int(ep['episode'])}.ep"
        data = pack(encode(ep))
        _atomic_write(path, lambda f: f.write(data))
        return path

    def save_run(self, provenance: dict) -> None:
        """The run's provenance (config, ontology files, hash); the first start time is kept."""
        old = load_run(self.dir.parent) or {}
        data = {**provenance, "started": old.get("started") or provenance.get("started")}
        blob = json.dumps(data, indent=1, sort_keys=True, default=str).encode()
        _atomic_write(self.dir / RUN_FILE, lambda f: f.write(blob))


def load_run(run_dir: str | os.PathLike) -> dict | None:
    try:
        return json.loads((journal_dir(run_dir) / RUN_FILE).read_text())
    except (OSError, ValueError):
        return None


def load_vocabulary(run_dir: str | os.PathLike) -> dict | None:
    p = journal_dir(run_dir) / VOCABULARY_FILE
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError):
        return None


# ---------------------------------------------------------------------------------------- format
def encode(ep: dict[str, Any]) -> dict[str, np.ndarray]:
    """An episode record as flat numpy arrays (see `decode`)."""

    st = stack_steps(ep["steps"])
    meta: dict[str, Any] = {k: ep.get(k) for k in _META}
    meta["shape"] = [int(x) for x in meta["shape"]]
    meta["success"], meta["score"] = bool(meta["success"]), float(meta["score"])
    meta["ended_at"] = str(meta["ended_at"] or _now())  # (a file without it: its modification time, `ended_at`)
    meta["steps_taken"], meta["episode"], meta["epoch"] = (
        int(meta["steps_taken"]),
        int(meta["episode"]),
        int(meta["epoch"]),
    )
    out: dict[str, np.ndarray] = {"meta": np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)}
    for k, v in st.items():
        if k in ("reward_parts", "guidance") or v is None:
            continue
        out["s/" + k] = np.asarray(v)
    for name, v in st.get("reward_parts", {}).items():
        out["p/" + name] = np.asarray(v)
    g = st.get("guidance") or []
    out["g/count"] = np.array([len(c) for c in g], dtype=np.int64)
    out["g/cells"] = np.array([cell for c in g for cell in c], dtype=np.int64).reshape(-1, 2)
    return out


def decode(arrays) -> dict[str, Any]:
    """The episode record (steps stacked, as `kbs.records.journal.stack_steps` gives) from `encode`'s arrays."""
    meta = json.loads(arrays["meta"].tobytes())
    steps: dict[str, Any] = {"q": None, "attention": None, "reward_parts": {}}
    for key in arrays:
        if key.startswith("s/"):
            steps[key[2:]] = arrays[key]
        elif key.startswith("p/"):
            steps["reward_parts"][key[2:]] = arrays[key]
    counts, cells = arrays["g/count"], arrays["g/cells"].tolist()
    guidance, i = [], 0
    for n in counts.tolist():
        guidance.append([tuple(c) for c in cells[i : i + n]])
        i += n
    steps["guidance"] = guidance
    return {**meta, "steps": steps}


def pack(arrays: dict[str, np.ndarray]) -> bytes:
    """Arrays as bytes: 8-byte header length, JSON header {name: [dtype, shape, offset]}, buffers."""
    header, chunks, off = {}, [], 0
    for k, a in arrays.items():
        a = np.ascontiguousarray(a)
        if a.dtype.kind in "OUS":
            raise TypeError(f"journal array {k!r} has dtype {a.dtype}: only numbers and booleans")
        header[k] = [a.dtype.str, list(a.shape), off]
        b = a.tobytes()
        chunks.append(b)
        off += len(b)
    head = json.dumps(header).encode()
    return len(head).to_bytes(8, "little") + head + b"".join(chunks)


def unpack(data: bytes) -> dict[str, np.ndarray]:
    n = int.from_bytes(data[:8], "little")
    header = json.loads(data[8 : 8 + n])
    body = memoryview(data)[8 + n :]
    out = {}
    for k, (dt, shape, off) in header.items():
        dtype = np.dtype(dt)
        size = int(np.prod(shape)) * dtype.itemsize
        out[k] = np.frombuffer(body[off : off + size], dtype=dtype).reshape(shape)
    return out


def ended_at(ep: dict[str, Any], path: str | os.PathLike) -> str:
    """The episode's end time: the one its journal file holds, or (files written before it held one)
    the file's modification time, which a copy or a restore may have changed."""
    from .iris import file_time

    return ep.get("ended_at") or file_time(path)


def read(path: str | os.PathLike) -> dict[str, Any]:
    """The episode record a journal file holds; a file that is not one raises ValueError."""
    data = Path(path).read_bytes()
    try:
        return decode(unpack(data))
    except (ValueError, KeyError, TypeError, IndexError, AttributeError) as e:
        raise ValueError(f"{path} is not a readable journal episode ({e})") from None
