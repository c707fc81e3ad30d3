"""Driver and emulator in two processes over python-can's `udp_multicast`, inside a loopback-only network
namespace this test creates (docs/stack_facts.md: udp_multicast otherwise sends through the default route, off the
machine). Skipped, with the reason, when msgpack (udp_multicast's dependency) is missing or namespaces cannot be
made."""

from __future__ import annotations

import importlib.util
import json
import os
import select
import shutil
import subprocess
import sys
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
GROUP = "239.74.163.2"  # python-can's default IPv4 group; only ever joined inside the private namespace

EMULATOR = """
import sys, can, numpy as np
sys.path.insert(0, {root!r})
from services.ftsensor.ati_emulator import AtiNetCanEmulator
bus = can.Bus(interface="udp_multicast", channel={group!r})
emu = AtiNetCanEmulator(bus, gauge_offset=np.zeros(6)).start()
emu.set_wrench(np.array([1.0, -2.0, 3.0]), np.array([0.1, 0.0, -0.1]))
print("ready", flush=True)
for line in sys.stdin:
    if line.strip() == "fault":
        emu.set_status_bits(1 << 6)
        print("faulted", flush=True)
    elif line.strip() == "quit":
        break
emu.stop(); bus.shutdown()
"""

DRIVER = """
import sys, json, can, numpy as np
sys.path.insert(0, {root!r})
from services.ftsensor.ati_netcan import AtiNetCanDriver
bus = can.Bus(interface="udp_multicast", channel={group!r})
drv = AtiNetCanDriver(bus, timeout_s=0.5)
info = drv.start(tare_samples=0)
r = drv.poll()
print(json.dumps({{"serial": info.serial, "wrench": r.wrench_sensor.tolist(), "faulty": r.faulty}}), flush=True)
sys.stdin.readline()
r = drv.poll()
print(json.dumps({{"faulty": r.faulty, "names": list(r.status_names)}}), flush=True)
bus.shutdown()
"""


def _readline(proc: subprocess.Popen, timeout_s: float) -> str:
    ready, _, _ = select.select([proc.stdout], [], [], timeout_s)
    if not ready:
        raise AssertionError(f"no output from pid {proc.pid} within {timeout_s} s")
    return proc.stdout.readline()


@pytest.fixture
def netns() -> Iterator[str]:
    if importlib.util.find_spec("msgpack") is None:
        pytest.skip("python-can udp_multicast needs msgpack, which is not installed in the venv")
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("network namespaces need root and iproute2")
    name = f"orbitemu-can-{uuid.uuid4().hex[:8]}"
    made = subprocess.run(["ip", "netns", "add", name], capture_output=True, timeout=10)
    if made.returncode != 0:
        pytest.skip(f"cannot create a network namespace: {made.stderr.decode().strip()}")
    try:
        for cmd in (["ip", "link", "set", "lo", "up"], ["ip", "link", "set", "lo", "multicast", "on"],
                    ["ip", "route", "add", "224.0.0.0/4", "dev", "lo"]):
            subprocess.run(["ip", "netns", "exec", name, *cmd], check=True, capture_output=True, timeout=10)
        yield name
    finally:
        subprocess.run(["ip", "netns", "del", name], capture_output=True, timeout=10)


def test_driver_and_emulator_in_two_processes(netns: str) -> None:
    """Truth: the wrench set in the emulator process is read in the driver process (one gauge count of
    quantisation), and a status bit injected on the bus makes the next poll faulty."""
    def spawn(code: str) -> subprocess.Popen:
        return subprocess.Popen(
            ["ip", "netns", "exec", netns, sys.executable, "-c", code.format(root=str(ROOT), group=GROUP)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
        )

    emu = spawn(EMULATOR)
    drv = None
    try:
        assert _readline(emu, 10.0).strip() == "ready"
        drv = spawn(DRIVER)
        first = json.loads(_readline(drv, 10.0))
        assert first["serial"] == "FT31337" and not first["faulty"]
        expected = [1.0, -2.0, 3.0, 0.1, 0.0, -0.1]  # no tare: the emulator's gauge offset is zero here
        assert all(abs(a - b) < 0.01 for a, b in zip(first["wrench"], expected, strict=True))
        emu.stdin.write("fault\n")
        emu.stdin.flush()
        assert _readline(emu, 5.0).strip() == "faulted"
        drv.stdin.write("go\n")
        drv.stdin.flush()
        second = json.loads(_readline(drv, 10.0))
        assert second["faulty"] and "bad_calibration" in second["names"]
    finally:
        for p in (drv, emu):
            if p is None:
                continue
            try:
                p.stdin.write("quit\n")
                p.stdin.flush()
            except (BrokenPipeError, ValueError):
                pass
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5)
