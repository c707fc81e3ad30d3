"""The dashboard exposed safely (issue 15): loopback by default; on any other address only with a password,
stored as an scrypt hash; the gate in front of viser refuses without it, logs in with it, relays the page and
its WebSocket, and lists who is connected."""

from __future__ import annotations

import base64
import http.client
import socket
import subprocess
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest

from dashboard.access import AuthProxy, check_hash, connected_text, hash_password, is_loopback, verify_password
from dashboard.app import Options, build_parser, exposure
from tests.support import ROOT, free_port, orbitemu, wait_until

PASSWORD = "correct horse battery"


@pytest.fixture(scope="module")
def stored() -> str:
    return hash_password(PASSWORD)


def test_hash_is_salted_scrypt_and_verifies(stored: str) -> None:
    """The stored form names its algorithm and parameters; two hashes of one password differ (salt); only the
    password verifies; malformed hashes never verify."""
    assert stored.startswith("scrypt$16384$8$1$") and hash_password(PASSWORD) != stored
    assert PASSWORD not in stored
    assert verify_password(PASSWORD, stored)
    assert not verify_password(PASSWORD + "x", stored) and not verify_password("", stored)
    for bad in ("", "plain", "scrypt$1$1$1$x$y", stored.replace("scrypt", "md5")):
        assert not verify_password(PASSWORD, bad)
        with pytest.raises(ValueError, match="password_hash"):
            check_hash(bad)
    with pytest.raises(ValueError, match="8 characters"):
        hash_password("short")


def test_binding_off_loopback_needs_a_password(stored: str) -> None:
    """Loopback: no gate. Any other address: refused without a hash (naming the command that makes one),
    gated with one; flags win over the config's [options]."""
    args = build_parser().parse_args([])
    assert exposure(args, {}, Options()) == ("127.0.0.1", 8080, None)
    assert is_loopback("127.0.0.2") and is_loopback("::1") and not is_loopback("0.0.0.0")
    with pytest.raises(ValueError, match="dashboard-password"):
        exposure(args, {"host": "10.99.0.1"}, Options())
    assert exposure(args, {"host": "10.99.0.1", "port": 9000, "password_hash": stored}, Options()) == (
        "10.99.0.1", 9000, stored)
    with pytest.raises(ValueError, match="unknown key"):
        exposure(args, {"hots": "x"}, Options())


def test_dashboard_refuses_a_lab_address_without_a_password() -> None:
    """The real command: exits 2 with the reason, before binding anything."""
    r = subprocess.run(orbitemu("dashboard", "--scenario", "collision", "--host", "10.99.0.1",
                                "--listen", f"tcp/127.0.0.1:{free_port()}"),
                       capture_output=True, text=True, timeout=120, cwd=str(ROOT))
    assert r.returncode == 2, r.stdout + r.stderr
    assert "needs a password" in r.stderr, r.stderr


class _Upstream(BaseHTTPRequestHandler):
    def do_GET(self) -> None:
        if self.path == "/ws":  # a WebSocket: switch protocols and hold the connection until the client leaves
            self.send_response(101)
            self.send_header("Upgrade", "websocket")
            self.end_headers()
            self.wfile.flush()
            self.rfile.read(1)
            return
        body = b"viser page"
        self.send_response(200)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *_: object) -> None:
        pass


def test_gate_refuses_logs_in_relays_and_lists_connections(stored: str) -> None:
    """No credentials or a wrong password: 401 with a Basic challenge (counted). The password: a session cookie
    (HttpOnly, SameSite=Strict). The cookie: the upstream's page relayed; a WebSocket upgrade stays open and is
    listed with its login and address on the page's panel."""
    upstream = ThreadingHTTPServer(("127.0.0.1", 0), _Upstream)
    threading.Thread(target=upstream.serve_forever, daemon=True).start()
    proxy = AuthProxy("127.0.0.1", 0, upstream.server_address[1], stored)
    proxy.start()
    try:
        def get(headers: dict[str, str]) -> http.client.HTTPResponse:
            c = http.client.HTTPConnection("127.0.0.1", proxy.port, timeout=10)
            c.request("GET", "/", headers=headers)
            return c.getresponse()

        r = get({})
        assert r.status == 401 and "Basic" in r.getheader("WWW-Authenticate", "")
        wrong = base64.b64encode(b"lab:nope").decode()
        assert get({"Authorization": f"Basic {wrong}"}).status == 401
        assert proxy.refused == 2
        good = base64.b64encode(f"lab:{PASSWORD}".encode()).decode()
        r = get({"Authorization": f"Basic {good}"})
        cookie = r.getheader("Set-Cookie", "")
        assert r.status == 303 and cookie.startswith("orbitemu_session=") and "HttpOnly" in cookie
        assert "SameSite=Strict" in cookie
        session = cookie.split(";")[0]
        r = get({"Cookie": session})
        assert r.status == 200 and r.read() == b"viser page"
        assert get({"Cookie": "orbitemu_session=forged"}).status == 401
        ws = socket.create_connection(("127.0.0.1", proxy.port), timeout=10)
        ws.sendall(f"GET /ws HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nCookie: {session}"
                   "\r\n\r\n".encode())
        wait_until(lambda: any(c.websocket for c in proxy.connections()), 5, "the relayed WebSocket listed")
        text = connected_text(proxy, 1)
        assert "`lab` from 127.0.0.1:" in text and "1 browser(s)" in text and "refused logins: 3" in text, text
        ws.close()
        assert "this computer only" in connected_text(None, 2)
    finally:
        proxy.stop()
        upstream.shutdown()
