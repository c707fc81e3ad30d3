"""systemd's notify protocol as the units use it (Type=notify, WatchdogSec=): a real service process talks to a
fake `$NOTIFY_SOCKET` (an AF_UNIX datagram socket the test binds, exactly what systemd provides), says READY=1
once it ticks, pings WATCHDOG=1 from its loop — and a stalled loop stops the pings, which is what makes systemd
restart a hung service."""

from __future__ import annotations

import os
import signal
import socket
import threading
import time
from pathlib import Path

from services.runtime.loop import FixedRateLoop
from services.runtime.sdnotify import SdNotify
from tests.support import Proc, free_port, orbitemu, wait_until

WATCHDOG_S = 0.4  # pings due every 0.2 s (half the interval, as sd_watchdog_enabled(3) advises)


class FakeSystemd:
    """The receiving end of `$NOTIFY_SOCKET`: every datagram with its arrival time."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.settimeout(0.05)
        self.messages: list[tuple[float, str]] = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            self.messages.append((time.monotonic(), data.decode()))

    def pings(self, since: float = 0.0, until: float = float("inf")) -> list[float]:
        """Arrival times of WATCHDOG=1 in [since, until)."""
        return [t for t, m in list(self.messages) if "WATCHDOG=1" in m.split("\n") and since <= t < until]

    def has(self, line: str) -> bool:
        """Some datagram carried this line."""
        return any(line in m.split("\n") for _, m in list(self.messages))

    def close(self) -> None:
        """Stop receiving."""
        self._stop.set()
        self._t.join(2)
        self.sock.close()


def test_service_says_ready_pings_from_its_loop_and_a_stalled_loop_stops_the_pings(tmp_path: Path) -> None:
    """The recorder service (a real process, the same `run_node_service` every unit's service runs) with the
    environment systemd gives a Type=notify unit with WatchdogSec: READY=1 (with its MAINPID), pings at about
    twice the watchdog rate; SIGSTOP stalls its loop: not one ping for 1.5 s (3.75 watchdog intervals: systemd
    would have killed and restarted it); SIGCONT: pings resume; SIGTERM: STOPPING=1 and a clean exit."""
    fake = FakeSystemd(tmp_path / "notify.sock")
    env = {"NOTIFY_SOCKET": fake.path, "WATCHDOG_USEC": str(int(WATCHDOG_S * 1e6))}
    proc = Proc(orbitemu("recorder", "--out", str(tmp_path / "r.mcap"), "--listen", f"tcp/127.0.0.1:{free_port()}"),
                env=env)
    try:
        wait_until(lambda: fake.has("READY=1"), 60, "READY=1")
        assert fake.has(f"MAINPID={proc.proc.pid}")
        t0 = time.monotonic()
        wait_until(lambda: len(fake.pings(t0)) >= 5, 10, "five watchdog pings")
        gaps = [b - a for a, b in zip(fake.pings(t0), fake.pings(t0)[1:], strict=False)]
        assert max(gaps) < WATCHDOG_S, gaps  # never a whole interval without one while the loop runs
        os.kill(proc.proc.pid, signal.SIGSTOP)
        stalled = time.monotonic()
        time.sleep(1.5)  # observing the absence of pings over a span is the point here
        resumed = time.monotonic()
        assert fake.pings(stalled + 0.05, resumed) == [], "pings went on while the loop was stalled"
        os.kill(proc.proc.pid, signal.SIGCONT)
        wait_until(lambda: len(fake.pings(resumed)) >= 2, 10, "pings after the loop resumed")
        assert proc.stop() == 0, proc.text()[-2000:]
        assert fake.has("STOPPING=1")
        assert "watchdog_s=0.4" in proc.text() and "systemd_notify=True" in proc.text()
    finally:
        proc.stop()
        fake.close()


def test_pings_come_from_the_loop_not_the_process(tmp_path: Path) -> None:
    """Inside one live process: while a tick hangs (other threads running on), no ping leaves; the next tick
    after the hang pings again. This is why `ping()` sits in the tick, not in a timer thread."""
    fake = FakeSystemd(tmp_path / "n.sock")
    notify = SdNotify({"NOTIFY_SOCKET": fake.path, "WATCHDOG_USEC": "200000"})
    hang, release, stop = threading.Event(), threading.Event(), threading.Event()

    def tick(mono_ns: int) -> None:
        notify.ping(mono_ns)
        if hang.is_set():
            release.wait(5)
            hang.clear()

    loop = FixedRateLoop(100.0)
    t = threading.Thread(target=loop.run, args=(tick, stop), daemon=True)
    t.start()
    try:
        t0 = time.monotonic()
        wait_until(lambda: len(fake.pings(t0)) >= 3, 5, "pings")
        hang.set()
        wait_until(lambda: loop.stats.max_tick_s > 0 and hang.is_set(), 1, "the hang")
        h0 = time.monotonic()
        time.sleep(0.8)  # four watchdog intervals of silence expected
        h1 = time.monotonic()
        assert fake.pings(h0 + 0.02, h1) == []
        release.set()
        wait_until(lambda: len(fake.pings(h1)) >= 1, 2, "a ping after the hang")
    finally:
        release.set()
        stop.set()
        t.join(2)
        notify.close()
        fake.close()


def test_no_notify_socket_means_no_op_and_abstract_sockets_work(tmp_path: Path) -> None:
    """Outside systemd nothing is sent and nothing fails; a '@' address is the abstract namespace."""
    quiet = SdNotify({})
    assert not quiet.enabled and quiet.watchdog_s == 0.0
    quiet.ready()
    quiet.ping()
    name = f"orbitemu-test-{os.getpid()}"
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind("\0" + name)
    srv.settimeout(2)
    try:
        n = SdNotify({"NOTIFY_SOCKET": "@" + name, "WATCHDOG_USEC": "1000000", "WATCHDOG_PID": str(os.getpid())})
        assert n.enabled and n.watchdog_s == 1.0
        n.ready("x")
        assert srv.recv(100).startswith(b"READY=1\nSTATUS=x")
        other = SdNotify({"NOTIFY_SOCKET": "@" + name, "WATCHDOG_USEC": "1000000", "WATCHDOG_PID": "1"})
        assert other.watchdog_s == 0.0  # the watchdog belongs to another process
        n.close()
        other.close()
    finally:
        srv.close()
