"""A directory of runs (runs/): each run's own store, queried together."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

from kbs.errors import ResourceLimitError

from .base import RunStore
from .errors import StoreLockedError, UnknownRunError
from .guard import check_timeout
from .journal import JOURNAL_DIR as PENDING_DIR  # runs/NAME/journal/
from .local import STORE_DIR, SWAP_MARKER, LocalRunStore, _pending
from .sparql import Result, _execute, _with_deadline, check_sparql, is_per_run

MAX_UNION_QUADS = 3_000_000
"""The most quads a query over several runs copies into one in-memory dataset (`RunsDirectory.query`,
``kbs query --max-union-quads``): copying costs ~10 s and ~400 MB a million quads (Oxigraph decodes
every term of a run's store to dump it), so a paper run of 1.2M quads takes ~13 s; an experiment's 40
runs would take minutes and tens of GB. Above it the query is refused (exit 7), saying what to do."""


class RunsDirectory(RunStore):
    """Every run under a ``runs/`` directory, each a named graph; stores opened read-only, lazily."""

    def __init__(
        self, runs_dir: str | os.PathLike = "runs", *, recover: bool = True, max_union_quads: int = MAX_UNION_QUADS
    ):
        self.runs_dir = Path(runs_dir)
        self.max_union_quads = int(max_union_quads)
        self._open: dict[str, LocalRunStore] = {}
        self._recover = recover

    def runs(self) -> list[str]:
        if not self.runs_dir.is_dir():
            return []
        return sorted(
            p.name
            for p in self.runs_dir.iterdir()
            if p.is_dir() and ((p / STORE_DIR).is_dir() or (p / PENDING_DIR).is_dir() or (p / SWAP_MARKER).exists())
        )

    def store_of(self, name: str) -> LocalRunStore:
        if name not in self._open:
            known = self.runs()
            if name not in known:
                raise UnknownRunError(name, known, str(self.runs_dir))
            d = self.runs_dir / name
            st = None
            if self._recover and bool(_pending(d)):
                try:  # a killed run left episodes in its journal: commit them first
                    st = LocalRunStore(d, create=False)
                except StoreLockedError:
                    st = None  # still being recorded: the live recorder commits them
                if st is not None:
                    try:
                        st.recover()
                    except BaseException:
                        st.close()
                        raise
            self._open[name] = st or LocalRunStore(d, read_only=True)
        return self._open[name]

    def query(self, sparql, runs=None, timeout=None, merge=False, allow_service=False) -> Result:
        timeout = check_timeout(timeout)
        return _with_deadline(lambda: self._query(sparql, runs, merge, allow_service), timeout, "the query")

    def _query(self, sparql, runs, merge, allow_service) -> Result:
        check_sparql(sparql, allow_service=allow_service)
        names = list(dict.fromkeys(runs)) if runs else self.runs()  # (a run named twice is one run)
        known = self.runs()
        for n in names:
            if n not in known:
                raise UnknownRunError(n, known, str(self.runs_dir))
        if not names:
            import pyoxigraph as ox

            return _execute(ox.Store(), sparql)
        if len(names) == 1:
            return self.store_of(names[0])._evaluate(sparql)
        if merge or not is_per_run(sparql):
            import pyoxigraph as ox

            self._check_union(names, merge)
            mem = ox.Store()
            for n in names:
                self.store_of(n).load_into(mem)
            res = _execute(mem, sparql, use_default_graph_as_union=True)
            res.note = f"evaluated over an in-memory union of {len(names)} runs"
            return res
        parts = [self.store_of(n)._evaluate(sparql) for n in names]
        out = parts[0]
        if out.kind == "ask":
            return Result("ask", boolean=any(p.boolean for p in parts))
        for p in parts[1:]:
            if out.kind == "select":
                if p.variables != out.variables:  # SELECT * may order variables differently
                    idx = [p.variables.index(v) if v in p.variables else None for v in out.variables]
                    out.rows.extend(tuple(r[i] if i is not None else None for i in idx) for r in p.rows)
                else:
                    out.rows.extend(p.rows)
            else:
                out.triples.extend(p.triples)
        out.note = f"evaluated run by run over {len(names)} runs"
        return out

    def _check_union(self, names: list[str], merge: bool = False) -> None:
        """Refuse a union of more than `max_union_quads` quads (counting stops once past it)."""
        total = 0
        for k, n in enumerate(names):
            total += self.store_of(n).count()
            if total > self.max_union_quads:
                more = f", and {len(names) - k - 1} more run(s) not counted" if k + 1 < len(names) else ""
                raise ResourceLimitError(
                    f"this query needs the {len(names)} selected runs copied into one in-memory dataset "
                    f"({'merge=True' if merge else 'it aggregates, sorts, limits or removes duplicates across them'}): "
                    f"{', '.join(names[: k + 1])} hold "
                    f"{total:,} quads{more}, above the limit of {self.max_union_quads:,} (--max-union-quads; ~10 s "
                    "and ~400 MB a million quads). Query fewer runs (--run NAME), or one run at a time, or load the "
                    "runs into a SPARQL endpoint (kbs.records.export writes N-Quads) and query it (--store URL)"
                )

    def update(
        self,
        sparql: str,
        timeout: float | None = None,
        allow_service: bool = False,
        runs: Sequence[str] | None = None,
    ) -> None:
        """Apply the update to each selected run's store (each atomically; run by run)."""
        timeout = check_timeout(timeout)

        def run():
            check_sparql(sparql, allow_service=allow_service, update=True)
            names = list(dict.fromkeys(runs)) if runs else self.runs()  # (a run named twice is updated once)
            for n in names:
                st = self.store_of(n)
                if st.read_only:
                    st.close()
                    self._open[n] = st = LocalRunStore(self.runs_dir / n, create=False)
                    st.recover()
                st.update(sparql, allow_service=allow_service)

        _with_deadline(run, timeout, "the update")

    def export(self, run, path, format="nquads") -> Path:
        return self.store_of(run).export(run, path, format)

    def close(self):
        for s in self._open.values():
            s.close()
        self._open.clear()


def _has_runs(p: Path) -> bool:
    return p.is_dir() and any((c / STORE_DIR).is_dir() for c in p.iterdir() if c.is_dir())


def open_runs(runs_dir: str | os.PathLike = "runs", *, max_union_quads: int = MAX_UNION_QUADS) -> RunsDirectory:
    return RunsDirectory(runs_dir, max_union_quads=max_union_quads)
