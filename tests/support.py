"""Helpers for tests that start real processes and talk to them over real Zenoh sessions on loopback.

Every wait is bounded and synchronised on liveliness, replies or published state — never on a fixed sleep —
and every child is killed in a `finally`.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TypeVar

import msgspec
import zenoh

from services.interfaces import codec
from services.interfaces.keys import Keys
from services.interfaces.messages import OdsControlReply, OdsControlRequest
from services.runtime.zenoh_bus import QueryError, ZenohOptions, make_config, query
from services.up import die_with_parent

ROOT = Path(__file__).resolve().parents[1]
T = TypeVar("T", bound=msgspec.Struct)


def free_port() -> int:
    """A free TCP port on 127.0.0.1."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_until(pred: Callable[[], object], timeout_s: float, what: str, poll_s: float = 0.02) -> object:
    """Poll `pred` until it returns something truthy; AssertionError naming `what` after `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while True:
        v = pred()
        if v:
            return v
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(poll_s)


class ZenohTap:
    """A test's own Zenoh session: records every message under the prefix, tracks liveliness, sends queries.

    The transport callback only stores (key, payload, receive time); messages are decoded when a test asks for
    them (`of`, `last`, `snapshot`), once each. Decoding every message of a live run (thousands per second) in
    the callback made the test process itself a load on a 2-core machine, and its backlog delayed what a test
    saw by up to a second.
    """

    def __init__(self, endpoint: str, keys: Keys | None = None) -> None:
        self.keys = keys or Keys()
        self.session = zenoh.open(make_config(ZenohOptions(listen=("tcp/127.0.0.1:0",), connect=(endpoint,))))
        self.lock = threading.Lock()
        self._raw: list[tuple[str, bytes, int]] = []
        self._decoded: list[msgspec.Struct | bool | None] = []  # False: not decoded yet; None: not decodable
        self._by_key: dict[str, list[int]] = {}
        self.alive: set[str] = set()
        self.alive_events: list[tuple[int, str, bool]] = []
        self._sub = self.session.declare_subscriber(self.keys.everything, self._on_sample)
        self._liv = self.session.liveliness().declare_subscriber(self.keys.alive_all, self._on_alive, history=True)

    def _on_sample(self, s: zenoh.Sample) -> None:
        key, payload, t = str(s.key_expr), s.payload.to_bytes(), time.time_ns()
        with self.lock:
            self._by_key.setdefault(key, []).append(len(self._raw))
            self._raw.append((key, payload, t))
            self._decoded.append(False)

    def _msg(self, i: int) -> msgspec.Struct | None:
        """Message `i`, decoded (None: not a known type, or malformed — tests publish malformed payloads on
        purpose; the services must reject them, the tap skips them). Caller holds the lock."""
        m = self._decoded[i]
        if m is False:
            key, payload, _ = self._raw[i]
            typ = self.keys.message_type(key)
            try:
                m = codec.decode(payload, typ) if typ is not None else None
            except (msgspec.DecodeError, msgspec.ValidationError):
                m = None
            self._decoded[i] = m
        return m  # type: ignore[return-value]

    def _on_alive(self, s: zenoh.Sample) -> None:
        key = str(s.key_expr)
        up = s.kind == zenoh.SampleKind.PUT
        with self.lock:
            (self.alive.add if up else self.alive.discard)(key)
            self.alive_events.append((time.time_ns(), key, up))

    def of(self, key: str, since_ns: int = 0) -> list[tuple[int, msgspec.Struct]]:
        """(recv_ns, msg) on one key received after `since_ns`."""
        with self.lock:
            idx = list(self._by_key.get(key, ()))
            out = []
            for i in idx:
                t = self._raw[i][2]
                if t >= since_ns and (m := self._msg(i)) is not None:
                    out.append((t, m))
            return out

    def last(self, key: str) -> msgspec.Struct | None:
        """The newest message on a key."""
        with self.lock:
            for i in reversed(self._by_key.get(key, ())):
                if (m := self._msg(i)) is not None:
                    return m
        return None

    def received_keys(self) -> set[str]:
        """Every key a sample arrived on."""
        with self.lock:
            return set(self._by_key)

    def snapshot(self) -> list[tuple[str, msgspec.Struct, int]]:
        """A copy of everything received (decoded), in order of receipt."""
        with self.lock:
            out = []
            for i in range(len(self._raw)):
                if (m := self._msg(i)) is not None:
                    out.append((self._raw[i][0], m, self._raw[i][2]))
            return out

    def wait_alive(self, names: list[str], timeout_s: float = 60.0) -> None:
        """Wait for liveliness tokens `emu/alive/<name>`."""
        want = {self.keys.alive(*n.split("/")) for n in names}
        try:
            wait_until(lambda: want <= self.alive, timeout_s, f"liveliness of {sorted(want - self.alive)}")
        except AssertionError as err:
            raise AssertionError(f"{err}; {self.diagnosis(want)}") from None

    def diagnosis(self, keys: set[str]) -> str:
        """Why a token may not show: the tap's own events on those keys, what a liveliness query answers now
        (a token that is there but whose PUT event was lost or overtaken by an older DELETE), and which peers
        this session has a direct link to (Zenoh peers do not forward for each other)."""
        with self.lock:
            events = [(round(t * 1e-9, 3), k, up) for t, k, up in self.alive_events if k in keys][-6:]
        try:
            now = sorted(str(r.ok.key_expr) for r in self.session.liveliness().get(self.keys.alive_all, timeout=2.0)
                         if r.ok is not None)
        except Exception as err:  # the diagnosis must not hide the failure it explains
            now = [f"query failed: {err}"]
        peers = sorted(str(z) for z in self.session.info.peers_zid())
        return f"tap events {events}; liveliness query now {now}; tap's peer links {peers}"

    def ods(self, command: str, timeout_s: float = 2.0) -> OdsControlReply:
        """One ODS control query."""
        return query(self.session, self.keys.ods_control, OdsControlRequest(command=command), OdsControlReply,
                     timeout_s)[0]

    def start(self, timeout_s: float = 30.0) -> OdsControlReply:
        """Start the scenario, retrying while the ODS does not yet see every peer's token (its own liveliness
        view can lag ours by a few ms) or its reply does not come within a query's timeout (a loaded machine: a
        start that did run answers the retry "already running", ok)."""
        def once() -> OdsControlReply | None:
            try:
                r = self.ods("start", timeout_s=5.0)
            except QueryError:
                return None
            return r if r.ok else None

        return wait_until(once, timeout_s, "the ODS to accept start")  # type: ignore[return-value]

    def query(self, key: str, req: msgspec.Struct, reply_type: type[T], timeout_s: float = 2.0) -> T:
        """One typed query."""
        return query(self.session, key, req, reply_type, timeout_s)[0]

    def close(self) -> None:
        """Close the session."""
        self.session.close()


class Proc:
    """A child process whose combined output is collected line by line."""

    def __init__(self, argv: list[str], env: dict[str, str] | None = None) -> None:
        self.argv = argv
        self.lines: list[str] = []
        self.proc = subprocess.Popen(
            argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=str(ROOT),
            env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}, start_new_session=True,
            # a test run killed (a timeout's SIGTERM, SIGKILL) takes its services with it: `up` then stops its own
            preexec_fn=die_with_parent(os.getpid()),
        )
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line)

    def text(self) -> str:
        """Everything printed so far."""
        return "".join(self.lines)

    def wait_line(self, pattern: str, timeout_s: float) -> re.Match[str]:
        """The first output line matching a regex."""
        rx = re.compile(pattern)

        def find() -> re.Match[str] | None:
            if self.proc.poll() is not None and not any(rx.search(x) for x in self.lines):
                raise AssertionError(f"process exited ({self.proc.returncode}) before printing {pattern!r}:\n"
                                     + self.text()[-3000:])
            return next((mm for x in list(self.lines) if (mm := rx.search(x))), None)

        return wait_until(find, timeout_s, f"output {pattern!r}")  # type: ignore[return-value]

    def stop(self, timeout_s: float = 15.0) -> int:
        """SIGTERM the process group, SIGKILL after `timeout_s`; returns the exit code. A process still running then
        is first asked with SIGUSR1 for every thread's stack (services dump them: `faulthandler`), so a test that
        fails on a hung shutdown shows where it hung in the output."""
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                n = len(self.lines)
                with contextlib.suppress(ProcessLookupError):
                    os.kill(self.proc.pid, signal.SIGUSR1)
                deadline = time.monotonic() + 3.0  # the dump is written at once; bounded if there is none
                while time.monotonic() < deadline and self.proc.poll() is None and not any(
                        "most recent call first" in x for x in self.lines[n:]):
                    time.sleep(0.05)
                time.sleep(0.2)  # the rest of the dump (other threads) through the pipe
                self.lines.append(f"[tests.support] still running {timeout_s} s after SIGTERM: SIGKILL\n")
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(timeout=10)
        return int(self.proc.returncode)


def orbitemu(*args: str) -> list[str]:
    """argv running the orbitemu CLI with this interpreter."""
    return [sys.executable, "-m", "services.cli", *args]


@contextlib.contextmanager
def running_up(scenario: str, *extra: str) -> Iterator[tuple[Proc, ZenohTap, str]]:
    """`orbitemu up SCENARIO --headless --no-start` with a tap connected; everything alive on entry."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    up = Proc(orbitemu("up", scenario, "--headless", "--no-start", "--zenoh-port", str(port), *extra))
    tap: ZenohTap | None = None
    try:
        up.wait_line(r"^zenoh: ", 60)
        tap = ZenohTap(endpoint)
        up.wait_line(r"all services alive", 90)
        yield up, tap, endpoint
    finally:
        if tap is not None:
            tap.close()
        code = up.stop()
        assert code in (0, -15), f"orbitemu up exited with {code}:\n{up.text()[-3000:]}"


def child_pids(up: Proc) -> dict[str, int]:
    """Child name → pid, from the supervisor's `started` log lines."""
    out = {}
    for line in up.lines:
        m = re.search(r"msg=started child=(\S+) pid=(\d+)", line)
        if m:
            out[m.group(1)] = int(m.group(2))
    return out


@contextlib.contextmanager
def realtime_threads(priority: int) -> Iterator[bool]:
    """Run every current thread of this (test) process under SCHED_FIFO while inside (root only; yields whether
    it applied): a timing measurement taken in Zenoh callback threads is then not hostage to the machine's other
    load. Restores normal scheduling on exit."""
    from services.runtime.service import set_realtime

    applied = os.geteuid() == 0 and not set_realtime(priority)
    try:
        yield applied
    finally:
        if applied:
            for tid in (int(t) for t in os.listdir("/proc/self/task")):
                try:
                    os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
                except OSError:  # a thread that ended meanwhile
                    pass
