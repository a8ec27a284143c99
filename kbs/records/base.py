"""RunStore: the interface every store kind implements (an embedded run store, a directory of
runs, a SPARQL 1.1 endpoint).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

from .iris import run_iri
from .sparql import Result


# ---------------------------------------------------------------------------------------- the API
class RunStore:
    """What every store offers (see `LocalRunStore`, `RunsDirectory`, `SparqlEndpointStore`)."""

    run_dir: Path | None = None

    def runs(self) -> list[str]:
        raise NotImplementedError

    def query(
        self,
        sparql: str,
        runs: Sequence[str] | None = None,
        timeout: float | None = None,
        merge: bool = False,
        allow_service: bool = False,
    ) -> Result:
        """Evaluate a SPARQL query. `timeout` (seconds, positive and finite) bounds all of it:
        the checks, opening the runs, building their union, evaluating. SERVICE is refused unless
        `allow_service` (`check_sparql`). A timed-out query leaves its worker thread to finish."""
        raise NotImplementedError

    def update(self, sparql: str, timeout: float | None = None, allow_service: bool = False) -> None:
        """Apply a SPARQL Update atomically (LOAD and SERVICE refused unless `allow_service`)."""
        raise NotImplementedError

    def add_run_quads(self, run: str, ntriples: bytes) -> None:
        """Add triples to the run's named graph (one transaction)."""
        raise NotImplementedError

    def add_episodes(self, run: str, episodes: Sequence[tuple[int, bytes, bool]], bulk: bool = False) -> None:
        """Add several episodes' N-Triples ``(number, data, replace)``; `bulk` lets a local store
        use its bulk loader (see `LocalRunStore.add_episodes_bulk`)."""
        for n, data, replace in episodes:
            self.add_episode_quads(run, n, data, replace=replace)

    def add_episode_quads(self, run: str, episode: int, ntriples: bytes, replace: bool = False) -> None:
        """Add one episode's N-Triples to the run's named graph in one transaction; with `replace`
        first remove what an earlier recording of that episode number left."""
        raise NotImplementedError

    def has_run(self, run: str) -> bool:
        g = run_iri(run)
        return bool(self.query(f"ASK {{ GRAPH <{g}> {{ <{g}> a run:Run }} }}", runs=None).boolean)

    def episode_numbers(self, run: str) -> list[int]:
        g = run_iri(run)
        r = self.query(f"SELECT ?n {{ GRAPH <{g}> {{ ?e run:inRun <{g}> ; run:episodeNumber ?n }} }}", runs=None)
        return sorted(int(v[0]) for v in r.values())

    def set_run_end(self, run: str, ntriples: bytes) -> None:
        g = run_iri(run)
        self.update(f"DELETE WHERE {{ GRAPH <{g}> {{ <{g}> prov:endedAtTime ?t }} }}")
        self.add_run_quads(run, ntriples)

    def export(self, run: str, path: str | os.PathLike, format: str = "nquads") -> Path:
        raise NotImplementedError

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
