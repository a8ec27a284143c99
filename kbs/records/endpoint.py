"""A SPARQL 1.1 endpoint as a run store (Graph Store Protocol posts; bounded timeouts and retries)."""

from __future__ import annotations

import http.client
import os
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Sequence
from pathlib import Path

from .base import RunStore
from .errors import EndpointUnavailableError, QueryTimeout, StoreError, UnknownRunError
from .guard import Shape, check_timeout
from .iris import run_iri
from .sparql import (
    PREFIXES,
    Result,
    _delete_episode_update,
    _fmt,
    _local_syntax_check,
    _materialize,
    _with_deadline,
    check_sparql,
)


class SparqlEndpointStore(RunStore):
    """An external SPARQL 1.1 endpoint (Protocol, Update, Graph Store Protocol).

    ``SparqlEndpointStore("http://127.0.0.1:7878")`` uses Oxigraph's layout (``/query``,
    ``/update``, ``/store``); for another server pass ``query_url``, ``update_url``, ``gsp_url``.
    """

    def __init__(
        self,
        url: str,
        *,
        query_url: str | None = None,
        update_url: str | None = None,
        gsp_url: str | None = None,
        timeout: float | None = None,
        connect_timeout: float | None = None,
        retries: int | None = None,
    ):
        base = url.rstrip("/")
        for suffix in ("/query", "/sparql"):
            if base.endswith(suffix) and query_url is None:
                query_url, base = base, base[: -len(suffix)]
        self.url = base
        self.query_url = query_url or base + "/query"
        self.update_url = update_url or base + "/update"
        self.gsp_url = gsp_url or base + "/store"
        self.http_timeout = _env_float("KBS_HTTP_TIMEOUT", 60.0) if timeout is None else float(timeout)
        self.connect_timeout = (
            _env_float("KBS_HTTP_CONNECT_TIMEOUT", 10.0) if connect_timeout is None else float(connect_timeout)
        )
        self.retries = max(1, int(_env_float("KBS_HTTP_RETRIES", 3) if retries is None else retries))

    def _request(
        self,
        url,
        data: bytes | None,
        content_type: str | None,
        accept: str | None,
        timeout: float | None,
        method: str = "POST",
        idempotent: bool = False,
    ) -> bytes:
        """One HTTP request with a connect timeout and a read timeout (`timeout`, else the
        store's). A request that never reached the server (refused, connect timeout) is tried
        `retries` times with backoff; an `idempotent` one (the recorder's GSP POSTs: RDF graphs
        are sets) also after a read timeout, a dropped connection or an HTTP 5xx."""
        read_timeout = timeout or self.http_timeout
        headers = {}
        if content_type:
            headers["Content-Type"] = content_type
        if accept:
            headers["Accept"] = accept
        last: BaseException | None = None
        for attempt in range(self.retries):
            if attempt:
                time.sleep(min(8.0, 0.5 * 2 ** (attempt - 1)))
            try:
                return _http(method, url, data, headers, self.connect_timeout, read_timeout)
            except _HttpStatus as e:
                if e.code >= 500 and idempotent:
                    last = e
                    continue
                raise StoreError(f"the endpoint {url} answered HTTP {e.code}: {e.body.strip()}") from None
            except _ConnectFailed as e:
                last = e
                continue
            except (TimeoutError, OSError, http.client.HTTPException) as e:
                if idempotent:
                    last = e
                    continue
                if isinstance(e, TimeoutError) or "timed out" in str(e):
                    raise QueryTimeout(f"the endpoint {url} did not answer within {read_timeout:g} s") from None
                raise EndpointUnavailableError(f"the SPARQL endpoint {url} failed: {e}") from None
        tries = f"{self.retries} tr{'ies' if self.retries != 1 else 'y'}"
        if isinstance(last, _ConnectFailed):
            raise EndpointUnavailableError(
                f"cannot reach the SPARQL endpoint {url} ({last}; {tries}, connect timeout {self.connect_timeout:g} s)"
            ) from None
        if isinstance(last, _HttpStatus):
            raise EndpointUnavailableError(
                f"the endpoint {url} answered HTTP {last.code} ({tries}): {last.body.strip()[:300]}"
            ) from None
        if isinstance(last, TimeoutError) or "timed out" in str(last):
            raise EndpointUnavailableError(
                f"the endpoint {url} did not answer within {read_timeout:g} s ({tries})"
            ) from None
        raise EndpointUnavailableError(f"the SPARQL endpoint {url} failed ({tries}): {last}") from None

    @staticmethod
    def _with_prefixes(sparql: str) -> str:
        return "".join(f"PREFIX {p}: <{ns}>\n" for p, ns in PREFIXES.items()) + sparql

    def runs(self, timeout: float | None = None) -> list[str]:
        r = self.query(
            "SELECT DISTINCT ?g ?n WHERE { GRAPH ?g { ?g a run:Run ; run:runName ?n } }", runs=[], timeout=timeout
        )
        return sorted({str(v[1]) for v in r.values()})

    def query(self, sparql, runs=None, timeout=None, merge=False, allow_service=False) -> Result:
        timeout = check_timeout(timeout)
        deadline = None if timeout is None else time.monotonic() + timeout
        left = lambda: None if deadline is None else max(0.001, deadline - time.monotonic())  # noqa: E731
        return _with_deadline(lambda: self._query(sparql, runs, left, allow_service), timeout, "the query")

    def _query(self, sparql, runs, left, allow_service) -> Result:
        import pyoxigraph as ox

        sh = check_sparql(sparql, allow_service=allow_service)  # nothing leaves this machine before it
        _local_syntax_check(sparql, sh)  # line and column of a mistake
        form = sh.form
        params = []
        if runs:
            known = self.runs(timeout=left())
            for n in runs:
                if n not in known:
                    raise UnknownRunError(n, known, self.url)
            for n in runs:
                params += [("default-graph-uri", run_iri(n)), ("named-graph-uri", run_iri(n))]
        else:
            params.append(("union-default-graph", ""))  # Oxigraph: the default graph is the union
        url = self.query_url + ("?" + urllib.parse.urlencode(params) if params else "")
        accept = "application/n-triples" if form == "graph" else "application/sparql-results+json"
        body = self._request(url, self._with_prefixes(sparql).encode(), "application/sparql-query", accept, left())
        if form == "graph":
            return Result(
                "graph",
                triples=[q.triple for q in ox.parse(body, format=ox.RdfFormat.N_TRIPLES)] if body.strip() else [],
            )
        return _materialize(ox.parse_query_results(body, format=ox.QueryResultsFormat.JSON))

    def update(self, sparql: str, timeout: float | None = None, allow_service: bool = False) -> None:
        timeout = check_timeout(timeout)

        def run():
            sh = check_sparql(sparql, allow_service=allow_service, update=True)
            _local_syntax_check(sparql, Shape("update", sh.service, sh.load))  # a query is a syntax error here
            data = self._with_prefixes(sparql).encode()
            self._request(self.update_url, data, "application/sparql-update", None, timeout)

        _with_deadline(run, timeout, "the update")

    def add_run_quads(self, run: str, ntriples: bytes) -> None:
        url = self.gsp_url + "?" + urllib.parse.urlencode({"graph": run_iri(run)})
        # GSP POST: merge into the graph (idempotent, so tried again after a timeout)
        self._request(url, ntriples, "application/n-triples", None, None, idempotent=True)

    def add_episode_quads(self, run: str, episode: int, ntriples: bytes, replace: bool = False) -> None:
        if replace:
            self.update(_delete_episode_update(run, episode))
        self.add_run_quads(run, ntriples)

    def add_episodes(self, run: str, episodes: Sequence[tuple[int, bytes, bool]], bulk: bool = False) -> None:
        """One Graph Store Protocol POST for the batch (after deleting the episodes it replaces)."""
        for n, _, replace in episodes:
            if replace:
                self.update(_delete_episode_update(run, n))
        if episodes:
            self.add_run_quads(run, b"".join(d for _, d, _ in episodes))

    def has_run(self, run: str) -> bool:
        g = run_iri(run)
        return bool(self.query(f"ASK {{ GRAPH <{g}> {{ <{g}> a run:Run }} }}").boolean)

    def export(self, run: str, path, format: str = "nquads") -> Path:
        import pyoxigraph as ox

        g = run_iri(run)
        url = self.gsp_url + "?" + urllib.parse.urlencode({"graph": g})
        body = self._request(url, None, None, "application/n-triples", None, method="GET")
        graph = ox.NamedNode(g)
        quads = [
            ox.Quad(q.subject, q.predicate, q.object, graph) for q in ox.parse(body, format=ox.RdfFormat.N_TRIPLES)
        ]
        path = Path(path)
        fmt = _fmt(format)
        path.write_bytes(
            ox.serialize(quads, format=fmt, prefixes=PREFIXES)
            if fmt == ox.RdfFormat.TRIG
            else ox.serialize(quads, format=fmt)
        )
        return path


def _env_float(name: str, default: float) -> float:
    try:
        v = float(os.environ.get(name, default))
    except ValueError:
        return default
    import math

    return v if v > 0 and math.isfinite(v) else default


class _ConnectFailed(OSError):
    """The request never reached the server (refused, unreachable, connect timeout)."""


class _HttpStatus(Exception):
    def __init__(self, code: int, body: str):
        self.code, self.body = code, body
        super().__init__(f"HTTP {code}")


def _http(method: str, url: str, data, headers: dict, connect_timeout: float, read_timeout: float) -> bytes:
    """One request: connect within `connect_timeout`, then each read within `read_timeout`."""
    u = urllib.parse.urlsplit(url)
    cls = http.client.HTTPSConnection if u.scheme == "https" else http.client.HTTPConnection
    conn = cls(u.hostname or "", u.port, timeout=connect_timeout)
    try:
        try:
            conn.connect()
        except OSError as e:
            raise _ConnectFailed(str(e) or type(e).__name__) from None
        conn.sock.settimeout(read_timeout)
        target = u.path or "/"
        if u.query:
            target += "?" + u.query
        conn.request(method, target, body=data, headers=headers)
        resp = conn.getresponse()
        body = resp.read()
        if resp.status >= 400:
            raise _HttpStatus(resp.status, body.decode(errors="replace")[:2000])
        return body
    finally:
        conn.close()
