"""The guidance page's server: aiohttp on its own thread and event loop, beside the training loop.

The training loop and the server share two things and never wait on each other:

- the *snapshot*: a plain dict the loop publishes (`GuideServer.publish`, a reference swap and, when
  someone watches, one `call_soon_threadsafe`); each page connection sends the newest one when it
  can (latest wins, at most every ``MIN_INTERVAL`` s), so a slow tab skips steps instead of
  slowing training;
- the *events*: validated messages of the pages (marks, pause, step, pace, ...) put on a
  thread-safe `queue.SimpleQueue` that the guidance source (`rl.guidance.WebGuidance`) drains at
  each step. With no one connected the loop does not even build a snapshot.

Security (issue 11): the server binds 127.0.0.1 unless a host is given; every request, the
WebSocket handshake included, needs ``?token=`` (``secrets.token_urlsafe(24)``, 192 bits,
compared with `hmac.compare_digest`): missing or wrong -> 401. The ``Host`` header must name the
bound address or ``localhost`` (DNS rebinding; bound to every interface, any IP address:
`GuideServer.host_ok`) -> 403 otherwise; the WebSocket ``Origin`` must be the page's own
(``http://`` and that ``Host``) -> 403. Messages over ``MAX_MESSAGE`` bytes, malformed JSON, unknown
types or fields, cells outside the grid and floods (a token bucket per connection) get an ``error`` reply;
the connection and the training go on (a message over 64 KiB, aiohttp's ``max_msg_size``, closes its
connection with 1009). Static files are package data (``rl/guide_page/``).
"""

from __future__ import annotations

import asyncio
import errno
import hmac
import ipaddress
import itertools
import json
import math
import queue
import secrets
import threading
import time
from dataclasses import dataclass, field
from importlib import resources
from typing import Any

from aiohttp import WSMsgType, web

from kbs.errors import BusyError, KbsError, UsageError

MAX_MESSAGE = 4096  #: bytes a page message may have
MIN_INTERVAL = 0.04  #: seconds between two snapshots sent to one page (25 a second at most)
RATE = 30.0  #: messages a second a page connection may send, on average
BURST = 60.0  #: ... and at once

#: client -> server messages: type -> {field: check}; anything else is refused
_NUM = (int, float)


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_num(v) -> bool:
    return isinstance(v, _NUM) and not isinstance(v, bool) and math.isfinite(v)


MESSAGES: dict[str, dict[str, Any]] = {
    "mark": {"cell": "cell", "once": bool, "shown": "shown", "latency_ms": "num"},
    "pause": {},
    "resume": {},
    "step": {},
    "pace": {"steps_per_s": "num"},
    "ask_every": {"steps": "int"},
    "select": {"agent": str},
}
REQUIRED = {"mark": {"cell"}, "pace": {"steps_per_s"}, "ask_every": {"steps"}, "select": {"agent"}}


class MessageError(ValueError):
    pass


def validate(raw: str | bytes, shape: tuple[int, int], agents: list[str]) -> dict:
    """A page message, checked: returns the message or raises MessageError (the reply's text)."""
    if len(raw) > MAX_MESSAGE:
        raise MessageError(f"message too large ({len(raw)} bytes; at most {MAX_MESSAGE})")
    try:
        msg = json.loads(raw)
    except (ValueError, UnicodeDecodeError) as e:
        raise MessageError(f"malformed JSON: {e}") from None
    if not isinstance(msg, dict) or not isinstance(msg.get("type"), str):
        raise MessageError('a message is a JSON object with a "type"')
    kind = msg["type"]
    spec = MESSAGES.get(kind)
    if spec is None:
        raise MessageError(f"unknown message type {kind!r} (one of {', '.join(MESSAGES)})")
    unknown = sorted(set(msg) - set(spec) - {"type"})
    if unknown:
        raise MessageError(f"unknown field(s) {', '.join(map(repr, unknown))} in a {kind!r} message")
    missing = sorted(REQUIRED.get(kind, set()) - set(msg))
    if missing:
        raise MessageError(f"a {kind!r} message needs {', '.join(missing)}")
    H, W = shape
    for k, check in spec.items():
        if k not in msg:
            continue
        v = msg[k]
        if check == "cell":
            if not (isinstance(v, list) and len(v) == 2 and all(_is_int(x) for x in v)):
                raise MessageError(f"cell must be [row, col] integers, got {v!r}")
            if not (0 <= v[0] < H and 0 <= v[1] < W):
                raise MessageError(f"cell {v} is outside the {H}x{W} grid")
        elif check == "shown":
            if not (isinstance(v, dict) and set(v) <= {"episode", "t", "seq"} and all(_is_int(x) for x in v.values())):
                raise MessageError('shown must be {"episode": N, "t": T, "seq": S}')
        elif check == "num":
            if not _is_num(v) or v < 0 or v > 1e9:
                raise MessageError(f"{k} must be a number in [0, 1e9], got {v!r}")
        elif check == "int":
            if not _is_int(v) or not 0 <= v <= 1_000_000:
                raise MessageError(f"{k} must be an integer in [0, 1000000], got {v!r}")
        elif not isinstance(v, check):
            raise MessageError(f"{k} must be {check.__name__}, got {v!r}")
    if kind == "select" and msg["agent"] not in agents:
        raise MessageError(f"no predator {msg['agent']!r} (the predators: {', '.join(agents)})")
    return msg


@dataclass
class _Conn:
    id: str
    ws: Any
    wake: asyncio.Event
    selected: str | None = None
    tokens: float = BURST
    stamp: float = field(default_factory=time.monotonic)
    last_sent: float = 0.0
    last_seq: int = -1

    def allow(self) -> bool:
        now = time.monotonic()
        self.tokens = min(BURST, self.tokens + (now - self.stamp) * RATE)
        self.stamp = now
        if self.tokens < 1.0:
            return False
        self.tokens -= 1.0
        return True


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def exposure_warning(host: str) -> str | None:
    """The warning ``--guide-host HOST`` earns: None for the default (empty: 127.0.0.1) and loopback
    addresses, else a sentence saying the page is reachable from elsewhere."""
    if not host or _is_loopback(host):
        return None
    return (
        f"warning: the guidance page listens on {host}, not only on this machine: anyone who can "
        "reach it and has the token can guide the training"
    )


def warn_if_exposed(host: str, file=None) -> bool:
    """Print `exposure_warning` (to stderr) if there is one; True if it was printed."""
    import sys

    text = exposure_warning(host)
    if text is not None:
        print(text, file=file if file is not None else sys.stderr, flush=True)
    return text is not None


def _listen_error(host: str, port: int, e: OSError) -> KbsError:
    """Why the page cannot listen on host:port, as a kbs error (no traceback; exit 9 or 2): a port in use
    by another process, or an address that is not one of this machine's (or no address at all)."""
    where = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
    if e.errno == errno.EADDRINUSE:
        return BusyError(
            f"the guidance page cannot listen on {where}: the port is in use by another process; "
            "give another --guide-port, or 0 (the default) for a free one"
        )
    return UsageError(
        f"the guidance page cannot listen on {where} ({e.strerror or e}): --guide-host must be an "
        "address of this machine (the default, empty, is 127.0.0.1)"
    )


class GuideServer:
    """The page and its WebSocket; see the module docstring. ``start()`` returns once it listens.
    ``first_person``: the number of the first connection's ``person-N``."""

    def __init__(
        self,
        shape: tuple[int, int],
        agents: list[str],
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        token: str | None = None,
        options=None,
        first_person: int = 1,
    ):
        self.shape = (int(shape[0]), int(shape[1]))
        self.agents = list(agents)
        self.host, self.port = host or "127.0.0.1", int(port)
        self.token = token or secrets.token_urlsafe(24)  # 192 bits
        self.events: queue.SimpleQueue = queue.SimpleQueue()
        self._options = options  # (snapshot, agent) -> the agent's options (explain.live), or None
        self._latest: dict | None = None
        self._conns: dict[str, _Conn] = {}
        self.watchers = 0  #: page connections open now (read by the training loop)
        # person-N of each connection; a resumed run's page counts on after the people its log names
        # (rl.guidance.next_person), so a new tab is not taken for one of an earlier session
        self._ids = itertools.count(max(1, int(first_person)))
        self._loop: asyncio.AbstractEventLoop | None = None
        self._wake_pending = False
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._stop: asyncio.Event | None = None
        self._error: BaseException | None = None
        self.bound: list[tuple] = []  #: the listening sockets' addresses, once started

    # ------------------------------------------------------------------ the loop's side
    @property
    def url(self) -> str:
        h = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{h}:{self.port}/?token={self.token}"

    @property
    def watching(self) -> bool:
        return self.watchers > 0

    def publish(self, snapshot: dict) -> None:
        """The newest state for the pages (never blocks; a no-op wake when no one watches)."""
        self._latest = snapshot
        if self.watchers and not self._wake_pending and self._loop is not None:
            self._wake_pending = True
            try:
                self._loop.call_soon_threadsafe(self._wake_all)
            except RuntimeError:  # the server's loop closed
                pass

    def start(self) -> GuideServer:
        self._thread = threading.Thread(target=self._serve, name="kbs-guide-server", daemon=True)
        self._thread.start()
        self._ready.wait(30)
        if isinstance(self._error, OSError):  # the port taken, a host that is not this machine's: say which
            raise _listen_error(self.host, self.port, self._error) from None
        if self._error is not None:
            raise self._error
        if not self._ready.is_set():
            raise RuntimeError("the guidance page's server did not start")
        return self

    def stop(self) -> None:
        loop, stop = self._loop, self._stop
        if loop is not None and stop is not None and not loop.is_closed():
            try:
                loop.call_soon_threadsafe(stop.set)
            except RuntimeError:
                pass
        if self._thread is not None:
            self._thread.join(10)
            self._thread = None

    # ------------------------------------------------------------------ the server's thread
    def _serve(self) -> None:
        loop = asyncio.new_event_loop()
        asyncio.set_event_loop(loop)
        self._loop = loop
        self._stop = asyncio.Event()
        app = web.Application(middlewares=[self._guard], client_max_size=MAX_MESSAGE)
        app.router.add_get("/", self._index)
        app.router.add_get("/ws", self._ws)
        app.router.add_get("/state", self._state)
        app.router.add_get("/static/{name}", self._static)
        runner = web.AppRunner(app, access_log=None, handle_signals=False)
        try:
            loop.run_until_complete(runner.setup())
            site = web.TCPSite(runner, self.host, self.port)
            loop.run_until_complete(site.start())
            server = getattr(site, "_server", None)
            if server is not None and server.sockets:
                self.bound = [sock.getsockname() for sock in server.sockets]
                self.port = self.bound[0][1]
        except BaseException as e:  # noqa: BLE001 - reported to start()
            self._error = e
            self._ready.set()
            loop.close()
            return
        self._ready.set()
        try:
            loop.run_until_complete(self._stop.wait())
            for c in list(self._conns.values()):
                loop.run_until_complete(c.ws.close())
            loop.run_until_complete(runner.cleanup())
        finally:
            loop.close()

    def _wake_all(self) -> None:
        self._wake_pending = False
        for c in self._conns.values():
            c.wake.set()

    def _allowed_hosts(self) -> set[str]:
        h = f"[{self.host}]" if ":" in self.host else self.host
        names = {f"{h}:{self.port}", f"localhost:{self.port}"}
        if _is_loopback(self.host):
            names |= {f"127.0.0.1:{self.port}", f"[::1]:{self.port}"}
        return names

    def host_ok(self, header: str) -> bool:
        """A request's ``Host`` is this server's: the bound address or localhost; bound to every
        interface (``--guide-host 0.0.0.0`` or ``::``), any IP address with our port, since a browser
        elsewhere names whichever of this machine's addresses it reached (a DNS-rebinding page's
        requests name its own host name, never an IP address)."""
        if header in self._allowed_hosts():
            return True
        try:
            wildcard = ipaddress.ip_address(self.host).is_unspecified
        except ValueError:
            return False
        name, sep, port = header.rpartition(":")
        if not (wildcard and sep and port == str(self.port)):
            return False
        try:
            ipaddress.ip_address(name[1:-1] if name.startswith("[") and name.endswith("]") else name)
        except ValueError:
            return False
        return True

    def _token_ok(self, request) -> bool:
        given = request.query.get("token", "")
        return hmac.compare_digest(given.encode(), self.token.encode())

    @web.middleware
    async def _guard(self, request, handler):
        if not self.host_ok(request.headers.get("Host", "")):
            return web.Response(status=403, text="forbidden: the Host header is not this server's address\n")
        if not self._token_ok(request):
            return web.Response(status=401, text="unauthorized: a valid ?token= is required\n")
        resp = await handler(request)
        if isinstance(resp, web.Response):
            resp.headers.setdefault("Cache-Control", "no-store")
            resp.headers.setdefault("X-Content-Type-Options", "nosniff")
            resp.headers.setdefault("Referrer-Policy", "no-referrer")
        return resp

    def _asset(self, name: str) -> bytes:
        return resources.files("rl").joinpath("guide_page", name).read_bytes()

    async def _index(self, request):
        html = self._asset("index.html").decode().replace("__TOKEN__", self.token)
        return web.Response(
            text=html,
            content_type="text/html",
            headers={
                "Content-Security-Policy": "default-src 'self'; connect-src 'self' ws: ; img-src 'self' data:",
            },
        )

    async def _static(self, request):
        name = request.match_info["name"]
        types = {"app.js": "text/javascript", "style.css": "text/css"}
        if name not in types:
            raise web.HTTPNotFound()
        return web.Response(body=self._asset(name), content_type=types[name])

    async def _state(self, request):
        return web.json_response(self._latest or {})

    async def _ws(self, request):
        origin = request.headers.get("Origin", "")  # the page's own: the origin of the address it was asked by
        if origin != f"http://{request.headers.get('Host', '')}":
            return web.Response(status=403, text="forbidden: the WebSocket Origin is not this page's\n")
        ws = web.WebSocketResponse(max_msg_size=1 << 16, heartbeat=20)
        await ws.prepare(request)
        conn = _Conn(id=f"person-{next(self._ids)}", ws=ws, wake=asyncio.Event())
        self._conns[conn.id] = conn
        self.watchers = len(self._conns)
        self.events.put(("join", conn.id, time.time()))
        sender = asyncio.ensure_future(self._sender(conn))
        try:
            await ws.send_json(
                {"type": "hello", "conn": conn.id, "shape": list(self.shape), "agents": self.agents}, dumps=json.dumps
            )
            conn.wake.set()
            async for m in ws:
                if m.type not in (WSMsgType.TEXT, WSMsgType.BINARY):
                    continue
                if not conn.allow():
                    await ws.send_json({"type": "error", "error": "rate limit: too many messages"})
                    continue
                try:
                    msg = validate(m.data, self.shape, self.agents)
                except MessageError as e:
                    await ws.send_json({"type": "error", "error": str(e)})
                    continue
                if msg["type"] == "select":
                    conn.selected = msg["agent"]
                    conn.last_seq = -1
                    conn.wake.set()
                    continue
                self.events.put(("msg", conn.id, msg, time.time()))
                await ws.send_json({"type": "ack", "of": msg["type"]})
        finally:
            sender.cancel()
            self._conns.pop(conn.id, None)
            self.watchers = len(self._conns)
            self.events.put(("leave", conn.id, time.time()))
        return ws

    async def _sender(self, conn: _Conn) -> None:
        try:
            while not conn.ws.closed:
                await conn.wake.wait()
                conn.wake.clear()
                wait = conn.last_sent + MIN_INTERVAL - time.monotonic()
                if wait > 0:
                    await asyncio.sleep(wait)
                snap = self._latest
                if snap is None or (snap.get("seq") == conn.last_seq):
                    continue
                msg = dict(snap, type="state", you=conn.id, selected=conn.selected)
                if conn.selected and self._options is not None and snap.get("predators"):
                    try:
                        msg["options"] = self._options(snap, conn.selected)
                    except Exception as e:  # noqa: BLE001 - the page shows it; training goes on
                        msg["options_error"] = str(e)
                await conn.ws.send_str(json.dumps(msg))
                conn.last_sent = time.monotonic()
                conn.last_seq = snap.get("seq", -1)
        except (ConnectionError, asyncio.CancelledError, RuntimeError):
            return
