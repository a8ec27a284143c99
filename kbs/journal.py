"""The recording journal: episodes handed to the recorder and not yet in the run's store.

``runs/NAME/journal/`` holds one ``.ep`` file per episode (``00000012-e12.ep``: a sequence
number, then the episode number), written to a temporary name and renamed into place, so a
process killed at any moment leaves each file whole or absent. The file holds the episode
record of `kbs.record` as raw numpy arrays: an 8-byte little-endian length, a JSON header
(the episode's scalars, and each array's dtype, shape and offset), then the arrays' bytes. No
pickle (nothing runs on reading it) and no zip (``np.savez`` costs ~0.1 ms an array): ~50 us to
write, about 20 KB for 100 steps of 3 predators, where its N-Triples are ~40 times larger.

``recorder.json`` beside them holds the vocabulary the recorder formats with (the run's action,
rule, reward-component and entity-class IRIs), so a journal is replayed into the store without
loading the ontologies (`kbs.store.LocalRunStore.recover`).

Who writes what: `kbs train` writes each finished episode here (cheap: the training loop never
waits for RDF), the recorder process formats it, commits it to the store and deletes the file.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any

import numpy as np

JOURNAL_DIR = "journal"
VOCABULARY_FILE = "recorder.json"
_NAME = re.compile(r"(\d+)-e(\d+)\.ep$")
_META = ("epoch", "episode", "kind", "shape", "success", "score", "steps_taken", "entity_types", "guides", "marks")


def journal_dir(run_dir: str | os.PathLike) -> Path:
    return Path(run_dir) / JOURNAL_DIR


def pending(run_dir: str | os.PathLike) -> list[Path]:
    """The journal's episode files, oldest first."""
    d = journal_dir(run_dir)
    if not d.is_dir():
        return []
    return sorted((p for p in d.iterdir() if _NAME.match(p.name)), key=lambda p: int(_NAME.match(p.name).group(1)))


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
        existing = [int(_NAME.match(p.name).group(1)) for p in pending(self.dir.parent)]
        self._seq = max(existing, default=0)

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


def load_vocabulary(run_dir: str | os.PathLike) -> dict | None:
    p = journal_dir(run_dir) / VOCABULARY_FILE
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError):
        return None


# ---------------------------------------------------------------------------------------- format
def encode(ep: dict[str, Any]) -> dict[str, np.ndarray]:
    """An episode record as flat numpy arrays (see `decode`)."""
    from .record import stack_steps

    st = stack_steps(ep["steps"])
    meta = {k: ep.get(k) for k in _META}
    meta["shape"] = [int(x) for x in meta["shape"]]
    meta["success"], meta["score"] = bool(meta["success"]), float(meta["score"])
    meta["steps_taken"], meta["episode"], meta["epoch"] = (
        int(meta["steps_taken"]),
        int(meta["episode"]),
        int(meta["epoch"]),
    )
    out = {"meta": np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)}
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
    """The episode record (steps stacked, as `kbs.record.stack_steps` gives) from `encode`'s arrays."""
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


def read(path: str | os.PathLike) -> dict[str, Any]:
    """The episode record a journal file holds; a file that is not one raises ValueError."""
    data = Path(path).read_bytes()
    try:
        return decode(unpack(data))
    except (ValueError, KeyError, TypeError, IndexError) as e:
        raise ValueError(f"{path} is not a readable journal episode ({e})") from None
