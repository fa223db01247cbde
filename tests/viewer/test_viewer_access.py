"""The viewer's access control: the Origin check and the operator token, pure and over a real websocket."""

from __future__ import annotations

import urllib.request

import pytest
import viser
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from flexserve.viewer.access import AccessGuard, allowed_origins
from flexserve.viewer.app import ViewerApp
from flexserve.viewer.config import ViewerConfig
from flexserve.testing import free_port


@pytest.mark.unit
def test_only_the_pages_own_origins_are_allowed() -> None:
    origins = allowed_origins("127.0.0.1", 8080)
    assert {"http://127.0.0.1:8080", "http://localhost:8080"} <= origins
    assert "http://evil.example" not in origins and "http://127.0.0.1:8081" not in origins
    assert allowed_origins("192.168.1.5", 8080) == {"http://192.168.1.5:8080"}


@pytest.mark.unit
def test_token_and_cookie_decisions() -> None:
    guard = AccessGuard(token="abc")
    assert guard.token_valid("abc") and not guard.token_valid("abd") and not guard.token_valid(None)
    assert guard.url("http://127.0.0.1:8080") == "http://127.0.0.1:8080/?token=abc"
    assert guard.cookie_token(f"other=1; {guard.cookie_name}=abc") == "abc"
    assert guard.cookie_token("garbage;;==") is None and guard.cookie_token(None) is None
    assert not guard.is_operator(None) and not guard.is_operator(3)
    assert guard.counters.refused_actions == 2


def _handshake(port: int, origin: str | None, cookie: str | None = None):
    headers = {"Cookie": cookie} if cookie else None
    return connect(f"ws://127.0.0.1:{port}", origin=origin, additional_headers=headers, open_timeout=5.0,
                   subprotocols=[f"viser-v{viser.__version__}"])


@pytest.mark.live
def test_a_foreign_origin_is_refused_and_its_commands_never_run() -> None:
    zenoh_port = free_port()
    with ViewerApp(ViewerConfig(port=0, zenoh_connect=(f"tcp/127.0.0.1:{zenoh_port}",))) as viewer:
        guard, port = viewer.access, viewer.port
        assert guard.hooked
        with pytest.raises(InvalidStatus) as refused:
            _handshake(port, "http://evil.example")
        assert refused.value.response.status_code == 403
        assert guard.counters.foreign_origins == 1 and guard.counters.last_foreign_origin == "http://evil.example"
        # the page's own origin connects, but read-only: its commands raise before reaching the bus
        with _handshake(port, f"http://127.0.0.1:{port}") as own:
            own.recv(timeout=5.0)
        with pytest.raises(PermissionError, match="read-only"):
            viewer._command("tare", None, 0)


@pytest.mark.live
def test_the_token_url_sets_the_cookie_that_makes_an_operator() -> None:
    zenoh_port = free_port()
    with ViewerApp(ViewerConfig(port=0, zenoh_connect=(f"tcp/127.0.0.1:{zenoh_port}",))) as viewer:
        guard = viewer.access
        with urllib.request.urlopen(viewer.operator_url, timeout=5.0) as response:
            cookie = response.headers["Set-Cookie"]
        assert cookie.startswith(f"{guard.cookie_name}={guard.token};") and "HttpOnly" in cookie and "SameSite=Strict" in cookie
        with urllib.request.urlopen(f"{viewer.url}/?token=wrong", timeout=5.0) as response:
            assert response.headers["Set-Cookie"] is None
        assert guard.counters.bad_tokens == 1
        with _handshake(viewer.port, f"http://localhost:{viewer.port}", cookie.split(";")[0]) as operator:
            operator.recv(timeout=5.0)
            assert any(guard.is_operator(client_id) for client_id in range(8))
