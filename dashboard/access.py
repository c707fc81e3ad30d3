"""The dashboard on the lab network, safely (docs/dashboard.md, "Exposing the dashboard").

On loopback (the default) the dashboard is viser alone. Bound to any other address it requires a password:
viser then listens on 127.0.0.1 only and `AuthProxy` listens on the lab address, letting through only requests
that carry a valid session cookie or the password (HTTP Basic, which browsers prompt for), then relaying the
connection — page, assets and the WebSocket that carries every command — to viser. The password is stored only
as an scrypt hash (stdlib `hashlib.scrypt`, `orbitemu deploy dashboard-password` makes one); comparisons are
constant-time. Every login, refusal and connection is logged and listed on the page ("who is connected").

Not TLS: on the lab network the password and the session cookie travel in clear text. Use it on a closed lab
network, or prefer an SSH tunnel to the loopback dashboard (docs/dashboard.md says why).
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import hashlib
import hmac
import ipaddress
import logging
import os
import secrets
import threading
import time
from dataclasses import dataclass

log = logging.getLogger("orbitemu.dashboard.access")

SCRYPT_N, SCRYPT_R, SCRYPT_P = 2**14, 8, 1  # ≈ 16 MiB and tens of ms per check: brute force stays slow
COOKIE = "orbitemu_session"
MAX_HEAD = 16 * 1024
SESSION_TTL_S = 12 * 3600.0


def hash_password(password: str) -> str:
    """`scrypt$N$r$p$salt$hash` (base64) of a password, for the dashboard config's `password_hash`."""
    if len(password) < 8:
        raise ValueError("the dashboard password needs at least 8 characters")
    salt = os.urandom(16)
    h = hashlib.scrypt(password.encode(), salt=salt, n=SCRYPT_N, r=SCRYPT_R, p=SCRYPT_P, dklen=32)
    return "$".join(["scrypt", str(SCRYPT_N), str(SCRYPT_R), str(SCRYPT_P),
                     base64.b64encode(salt).decode(), base64.b64encode(h).decode()])


def check_hash(stored: str) -> None:
    """ValueError unless `stored` is a hash made by `hash_password`."""
    parts = stored.split("$")
    if len(parts) != 6 or parts[0] != "scrypt":
        raise ValueError("password_hash: expected scrypt$N$r$p$salt$hash (orbitemu deploy dashboard-password)")
    try:
        n, r, p = int(parts[1]), int(parts[2]), int(parts[3])
        base64.b64decode(parts[4], validate=True)
        base64.b64decode(parts[5], validate=True)
    except (ValueError, binascii.Error) as err:
        raise ValueError(f"password_hash: malformed ({err})") from None
    if not (2**10 <= n <= 2**20 and 1 <= r <= 32 and 1 <= p <= 16):
        raise ValueError("password_hash: scrypt parameters out of range")


def verify_password(password: str, stored: str) -> bool:
    """True if `password` matches the stored scrypt hash (constant-time comparison)."""
    try:
        check_hash(stored)
    except ValueError:
        return False
    _, n, r, p, salt, want = stored.split("$")
    got = hashlib.scrypt(password.encode(), salt=base64.b64decode(salt), n=int(n), r=int(r), p=int(p),
                         dklen=len(base64.b64decode(want)))
    return hmac.compare_digest(got, base64.b64decode(want))


def is_loopback(host: str) -> bool:
    """True for addresses only this computer can reach (127.0.0.0/8, ::1, localhost)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@dataclass
class Connection:
    """One relayed connection: who (login name, address), since when, and whether it is the page's WebSocket."""

    user: str
    address: str
    since: float
    websocket: bool


def _response(status: str, headers: dict[str, str], body: str = "") -> bytes:
    lines = [f"HTTP/1.1 {status}", *(f"{k}: {v}" for k, v in headers.items()),
             f"Content-Length: {len(body.encode())}", "Connection: close", "", body]
    return "\r\n".join(lines).encode()


class AuthProxy:
    """Password gate in front of viser: listens on (host, port), relays authenticated connections to
    127.0.0.1:`inner_port`. Runs its own asyncio loop on a daemon thread."""

    def __init__(self, host: str, port: int, inner_port: int, password_hash: str) -> None:
        check_hash(password_hash)
        self.host, self.port, self.inner_port, self._hash = host, port, inner_port, password_hash
        self._sessions: dict[str, tuple[str, float]] = {}  # token -> (user, expires)
        self._conns: dict[int, Connection] = {}
        self._lock = threading.Lock()
        self._loop = asyncio.new_event_loop()
        self._server: asyncio.base_events.Server | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self.refused = 0
        self._thread = threading.Thread(target=self._run, name="dashboard-auth", daemon=True)

    # ---- lifecycle -------------------------------------------------------------------------------------------
    def start(self, timeout_s: float = 10.0) -> None:
        """Bind and serve (raises OSError if the address cannot be bound)."""
        self._thread.start()
        self._ready.wait(timeout_s)
        if self._error is not None:
            raise self._error
        if self._server is None:
            raise OSError(f"dashboard access gate did not start on {self.host}:{self.port}")
        self.port = self._server.sockets[0].getsockname()[1]

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._server = self._loop.run_until_complete(
                asyncio.start_server(self._handle, self.host, self.port, limit=MAX_HEAD))
        except OSError as err:
            self._error = err
            self._ready.set()
            return
        self._ready.set()
        self._loop.run_forever()
        for task in asyncio.all_tasks(self._loop):  # the relayed connections
            task.cancel()
        self._loop.run_until_complete(asyncio.sleep(0.05))
        self._loop.close()

    def stop(self) -> None:
        """Close the listener and every relayed connection."""
        if self._server is not None:
            self._loop.call_soon_threadsafe(self._server.close)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(5)

    def connections(self) -> list[Connection]:
        """The open relayed connections (the page's WebSockets are the connected browsers)."""
        with self._lock:
            return list(self._conns.values())

    # ---- one connection --------------------------------------------------------------------------------------
    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        peer = writer.get_extra_info("peername")
        addr = f"{peer[0]}:{peer[1]}" if peer else "?"
        try:
            head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), 10.0)
        except (asyncio.IncompleteReadError, asyncio.LimitOverrunError, TimeoutError, ConnectionError):
            writer.close()
            return
        user, set_cookie = await self._authenticate(head)
        if user is None:
            self.refused += 1
            log.warning("dashboard login refused", extra={"remote": addr, "refused": self.refused})
            writer.write(_response("401 Unauthorized", {"WWW-Authenticate": 'Basic realm="orbitemu dashboard"',
                                                        "Content-Type": "text/plain"}, "password required\n"))
            await self._close(writer)
            return
        if set_cookie:
            path = head.split(b" ", 2)[1].decode(errors="replace") if head.count(b" ") >= 2 else "/"
            log.info("dashboard login", extra={"remote": addr, "user": user})
            writer.write(_response("303 See Other", {"Location": path if path.startswith("/") else "/",
                                                     "Set-Cookie": set_cookie}))
            await self._close(writer)
            return
        await self._relay(head, reader, writer, user, addr)

    async def _authenticate(self, head: bytes) -> tuple[str | None, str]:
        """(user or None, Set-Cookie header value if a new session was made)."""
        headers: dict[str, str] = {}
        for line in head.decode("latin-1").split("\r\n")[1:]:
            k, sep, v = line.partition(":")
            if sep:
                headers[k.strip().lower()] = v.strip()
        now = time.monotonic()
        for part in headers.get("cookie", "").split(";"):
            k, _, v = part.strip().partition("=")
            if k == COOKIE:
                with self._lock:
                    s = self._sessions.get(v)
                if s is not None and s[1] > now:
                    return s[0], ""
        auth = headers.get("authorization", "")
        if auth[:6].lower() == "basic ":
            try:
                user, _, password = base64.b64decode(auth[6:], validate=True).decode().partition(":")
            except (binascii.Error, UnicodeDecodeError):
                return None, ""
            ok = await self._loop.run_in_executor(None, verify_password, password, self._hash)
            if ok:
                token = secrets.token_urlsafe(32)
                with self._lock:
                    self._sessions = {t: s for t, s in self._sessions.items() if s[1] > now}
                    self._sessions[token] = (user or "operator", now + SESSION_TTL_S)
                return user or "operator", f"{COOKIE}={token}; HttpOnly; SameSite=Strict; Path=/"
        return None, ""

    async def _relay(self, head: bytes, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, user: str,
                     addr: str) -> None:
        try:
            up_r, up_w = await asyncio.open_connection("127.0.0.1", self.inner_port)
        except OSError:
            writer.write(_response("502 Bad Gateway", {"Content-Type": "text/plain"}, "dashboard not up\n"))
            await self._close(writer)
            return
        ws = b"upgrade: websocket" in head.lower()
        key = id(writer)
        with self._lock:
            self._conns[key] = Connection(user, addr, time.time(), ws)
        if ws:
            log.info("dashboard client connected", extra={"remote": addr, "user": user})
        up_w.write(head)

        async def pipe(src: asyncio.StreamReader, dst: asyncio.StreamWriter) -> None:
            try:
                while data := await src.read(65536):
                    dst.write(data)
                    await dst.drain()
            except (ConnectionError, asyncio.CancelledError):
                pass
            finally:
                dst.close()

        try:
            await asyncio.gather(pipe(reader, up_w), pipe(up_r, writer))
        finally:
            with self._lock:
                self._conns.pop(key, None)
            if ws:
                log.info("dashboard client disconnected", extra={"remote": addr, "user": user})

    @staticmethod
    async def _close(writer: asyncio.StreamWriter) -> None:
        try:
            await writer.drain()
        except ConnectionError:
            pass
        writer.close()


def connected_text(proxy: AuthProxy | None, viser_clients: int) -> str:
    """The page's "connected" panel: each browser with its login and address, or loopback-only."""
    if proxy is None:
        return f"**Access:** this computer only (127.0.0.1) · {viser_clients} browser(s)"
    rows = [f"- `{c.user}` from {c.address} since {time.strftime('%H:%M:%S', time.localtime(c.since))}"
            for c in proxy.connections() if c.websocket]
    head = f"**Access:** lab network ({proxy.host}:{proxy.port}, password) · {len(rows)} browser(s)"
    return "\n".join([head, *rows, f"refused logins: {proxy.refused}"])
