"""Who may change the daemon from the viewer page: the Origin check and the operator token.

Threat: any web page open in the user's browser can open a websocket to ``ws://127.0.0.1:8080``
(browsers do not apply the same-origin policy to websockets; they only send an ``Origin``
header), and any local user can open the page. So, like Jupyter:

* **Origin.** A websocket handshake whose ``Origin`` is not the page's own origin (``http://`` plus
  the served host or a loopback name, and the served port) is refused with HTTP 403 before Viser
  sees it; a connection that slips past (no handshake hook, see below) is closed on connect and
  never gets operator rights.
* **Token.** A random token is made at start and printed in the URL ``http://host:port/?token=...``.
  Loading the page with it sets an HttpOnly, SameSite=Strict cookie (named per port: cookies are
  shared by every port of a host); a websocket that carries the cookie is an *operator* connection.
  Every other connection is *read-only*: it sees everything, but its clicks on Tare, Reset, gains
  and re-arm are refused (:meth:`AccessGuard.is_operator`).

Viser (1.1) has no handshake hook of its own. :meth:`AccessGuard.install` takes the websockets
server from the first connection (a probe the guard opens itself at start) and wraps its
``process_request``: the one place where the page request (token -> cookie) and the websocket
handshake (Origin, cookie) are both visible. If Viser's internals change and the hook cannot be
installed, the guard fails closed: every connection is read-only and :attr:`AccessGuard.hooked`
is False (the viewer says so in its connection readout).
"""

from __future__ import annotations

import asyncio
import hmac
import http
import http.cookies
import secrets
import threading
import urllib.parse
from dataclasses import dataclass, field

import viser

#: loopback names a browser may use for a page served on 127.0.0.1
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "[::1]")
TOKEN_QUERY = "token"


def make_token() -> str:
    """A fresh URL-safe access token (128 bits)."""
    return secrets.token_urlsafe(16)


def allowed_origins(host: str, port: int) -> frozenset[str]:
    """The origins of the page itself: ``http://<host>:<port>`` and, on loopback, its other names."""
    hosts = set(LOOPBACK_HOSTS) if host in LOOPBACK_HOSTS or host in ("0.0.0.0", "::") else set()
    if host not in ("0.0.0.0", "::"):
        hosts.add(host)
    return frozenset(f"http://{name}:{port}" for name in hosts)


@dataclass
class AccessCounters:
    """What the guard refused (shown in the viewer's connection readout and read by the tests)."""

    foreign_origins: int = 0
    bad_tokens: int = 0
    refused_actions: int = 0
    last_foreign_origin: str = ""


@dataclass
class AccessGuard:
    """The Origin check and the operator token of one viewer server (see the module docstring)."""

    token: str = field(default_factory=make_token)
    counters: AccessCounters = field(default_factory=AccessCounters)

    def __post_init__(self) -> None:
        self._lock = threading.Lock()
        self._operators: set[int] = set()
        self._origins: frozenset[str] = frozenset()
        self._port = 0
        self._server: viser.ViserServer | None = None
        self.hooked = False

    @property
    def cookie_name(self) -> str:
        return f"flexserve_viewer_{self._port}"

    def url(self, base_url: str) -> str:
        """The operator URL: ``base_url/?token=...``."""
        return f"{base_url}/?{TOKEN_QUERY}={self.token}"

    # -- decisions (pure, unit-tested) ----------------------------------------------------------
    def origin_allowed(self, origin: str | None) -> bool:
        """Only the page's own origin; a handshake without Origin (not a browser) is allowed
        but never an operator without the cookie."""
        return origin is None or origin in self._origins

    def token_valid(self, token: str | None) -> bool:
        return token is not None and hmac.compare_digest(token.encode(), self.token.encode())

    def cookie_token(self, cookie_header: str | None) -> str | None:
        if not cookie_header:
            return None
        jar = http.cookies.SimpleCookie()
        try:
            jar.load(cookie_header)
        except http.cookies.CookieError:
            return None
        morsel = jar.get(self.cookie_name)
        return None if morsel is None else morsel.value

    def is_operator(self, client_id: int | None) -> bool:
        """May this client change the daemon's state? Counts a refusal."""
        with self._lock:
            allowed = client_id is not None and client_id in self._operators
            self.counters.refused_actions += not allowed
        return allowed

    # -- wiring into Viser ----------------------------------------------------------------------
    def install(self, server: viser.ViserServer, host: str) -> None:
        """Check every connection of ``server`` from now on; hook its handshake (module docstring)."""
        self._server = server
        self._port = server.get_port()
        self._origins = allowed_origins(host, self._port)
        websock = getattr(server, "_websock_server", None)  # Viser's transport (private, see the module docstring)
        if websock is None:
            return  # fail closed: nobody is an operator
        # the transport's own connect callback runs at the handshake, before any message is handled
        websock.on_client_connect(self._on_connect)
        websock.on_client_disconnect(lambda connection: self._forget(connection.client_id))
        self._probe()

    def _probe(self) -> None:
        """Open one websocket to ourselves so that :meth:`_on_connect` sees the websockets server."""
        from websockets.sync.client import connect  # viser's own transport

        origin = f"http://127.0.0.1:{self._port}"
        try:
            with connect(f"ws://127.0.0.1:{self._port}", origin=origin, open_timeout=5.0,
                         subprotocols=[f"viser-v{viser.__version__}"]) as probe:
                probe.recv(timeout=5.0)  # Viser's first message: the transport's connect callbacks have run
        except (OSError, TimeoutError, ValueError):
            pass  # not hooked: fail closed (every client read-only)

    def _connection(self, client_id: int):
        """The raw websockets connection of a Viser client (private Viser state; None if it moved)."""
        connections = getattr(getattr(self._server, "_websock_server", None), "_live_connections", None)
        return None if connections is None else connections.get(client_id)

    def _on_connect(self, client) -> None:
        """At each websocket handshake (``client``: Viser's transport connection, with ``client_id``)."""
        connection = self._connection(client.client_id)
        request = getattr(connection, "request", None)
        if request is None:
            return  # read-only
        if not self.hooked:
            self._hook(connection)
        origin = request.headers.get("Origin")
        if not self.origin_allowed(origin):
            self._count_foreign(origin)
            asyncio.run_coroutine_threadsafe(connection.close(1008, "origin not allowed"), self._server.get_event_loop())
            return
        if self.token_valid(self.cookie_token(request.headers.get("Cookie"))):
            with self._lock:
                self._operators.add(client.client_id)

    def _forget(self, client_id: int) -> None:
        with self._lock:
            self._operators.discard(client_id)

    def _count_foreign(self, origin: str | None) -> None:
        with self._lock:
            self.counters.foreign_origins += 1
            self.counters.last_foreign_origin = str(origin)

    def _hook(self, connection) -> None:
        """Wrap the websockets server's ``process_request`` (page: token -> cookie; upgrade: Origin)."""
        ws_server = getattr(connection, "server", None)
        original = getattr(ws_server, "process_request", None)
        if ws_server is None or original is None:
            return
        guard = self

        def process_request(conn, request):
            if request.headers.get("Upgrade", "").lower() == "websocket":
                origin = request.headers.get("Origin")
                if not guard.origin_allowed(origin):
                    guard._count_foreign(origin)
                    return conn.protocol.reject(http.HTTPStatus.FORBIDDEN, "origin not allowed\n")
                return original(conn, request)
            response = original(conn, request)
            query = urllib.parse.parse_qs(urllib.parse.urlsplit(request.path).query)
            given = query.get(TOKEN_QUERY, [None])[0]
            if given is not None and response is not None:
                if guard.token_valid(given):
                    response.headers["Set-Cookie"] = (
                        f"{guard.cookie_name}={guard.token}; Path=/; HttpOnly; SameSite=Strict")
                else:
                    with guard._lock:
                        guard.counters.bad_tokens += 1
            return response

        ws_server.process_request = process_request
        self.hooked = True
